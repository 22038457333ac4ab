"""Master selection (paper Sec. III-A) and ORIENTMASTER.

The master is the module that guides a structure in later dockings. It is the most "central"
module by betweenness centrality over the module graph (4-adjacent cells), excluding modules
whose four faces are all occupied (the master needs a free face for its camera). Ties (values
within a relative tolerance) go to the module with the fewest neighbours (likely on the
boundary, so its view is unobstructed); a remaining tie goes to the lower median of the tied
set in reading order (`Shape.sorted_cells()`: top row first, left to right).

Cost: exact betweenness (Brandes) is O(n * m) -- measured on this machine (2 cores) a
20x20 square takes 0.32 s and a 30x30 square 1.8 s. Up to EXACT_BETWEENNESS_MAX_MODULES we
compute it exactly; beyond, networkx samples k source nodes with a fixed seed (so plans are
reproducible), with k chosen so that k * n stays near SAMPLED_WORK (about 0.5 s here; a
100x100 square uses k = 16). The sampled master is central to within sampling noise.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import networkx as nx

from planner.geometry import DIRECTIONS, Cell, Direction, neighbours, step

EXACT_BETWEENNESS_MAX_MODULES = 300
SAMPLED_WORK = 150_000  # k * n for the sampled estimate
MIN_SAMPLES = 16
SAMPLE_SEED = 20210301
TIE_REL_TOLERANCE = 1e-9
TIE_ABS_TOLERANCE = 1e-12


def module_graph(cells: Iterable[Cell]) -> nx.Graph:
    """Modules as nodes, an edge between every pair of 4-adjacent cells."""
    cell_set = set(cells)
    graph = nx.Graph()
    graph.add_nodes_from(cell_set)
    for x, y in cell_set:
        if (x + 1, y) in cell_set:
            graph.add_edge((x, y), (x + 1, y))
        if (x, y + 1) in cell_set:
            graph.add_edge((x, y), (x, y + 1))
    return graph


def betweenness(cells: Iterable[Cell]) -> dict[Cell, float]:
    """Betweenness centrality of every module: exact for small shapes, seeded sample beyond."""
    graph = module_graph(cells)
    n = graph.number_of_nodes()
    if n <= EXACT_BETWEENNESS_MAX_MODULES:
        return nx.betweenness_centrality(graph)
    samples = min(n, max(MIN_SAMPLES, SAMPLED_WORK // n))
    return nx.betweenness_centrality(graph, k=samples, seed=SAMPLE_SEED)


def reading_order(cells: Iterable[Cell]) -> list[Cell]:
    return sorted(cells, key=lambda c: (-c[1], c[0]))


def select_master(cells: Iterable[Cell]) -> Cell:
    """The master cell of a shape by argmin DEG(argmax betweenness), median on a tie."""
    cell_set = set(cells)
    if not cell_set:
        raise ValueError("cannot select a master of an empty shape")
    if len(cell_set) == 1:
        return next(iter(cell_set))
    degree = {c: sum(1 for n in neighbours(c) if n in cell_set) for c in cell_set}
    candidates = [c for c in cell_set if degree[c] < 4]
    # A polyomino always has a module with a free face (its extreme cells), so never empty.
    scores = betweenness(cell_set)
    best = max(scores[c] for c in candidates)
    central = [
        c
        for c in candidates
        if math.isclose(scores[c], best, rel_tol=TIE_REL_TOLERANCE, abs_tol=TIE_ABS_TOLERANCE)
    ]
    fewest = min(degree[c] for c in central)
    tied = reading_order(c for c in central if degree[c] == fewest)
    return tied[(len(tied) - 1) // 2]


def orient_master(cells: Iterable[Cell], master: Cell) -> Direction:
    """ORIENTMASTER: a heading for the master that points to an empty neighbouring cell.

    Preference: a face whose whole ray outward is empty (a clear field of view for docking
    others later), then the one pointing most away from the shape's centroid, then the fixed
    order +x, -x, +y, -y.
    """
    cell_set = set(cells)
    free = [d for d in DIRECTIONS if step(master, d) not in cell_set]
    if not free:
        raise ValueError(f"master {master} has all four faces occupied")
    cx = sum(c[0] for c in cell_set) / len(cell_set)
    cy = sum(c[1] for c in cell_set) / len(cell_set)

    def preference(d: Direction) -> tuple[bool, float, int]:
        dx, dy = d.vector
        outward = (master[0] - cx) * dx + (master[1] - cy) * dy
        return (not _ray_clear(cell_set, master, d), -outward, DIRECTIONS.index(d))

    return min(free, key=preference)


def _ray_clear(cell_set: set[Cell], origin: Cell, direction: Direction) -> bool:
    xs = [c[0] for c in cell_set]
    ys = [c[1] for c in cell_set]
    reach = max(max(xs) - min(xs), max(ys) - min(ys)) + 1
    return all(step(origin, direction, t) not in cell_set for t in range(1, reach + 1))
