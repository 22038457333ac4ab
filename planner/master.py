"""Master selection (paper Sec. III-A) and ORIENTMASTER.

The master is the module that guides a structure in later dockings. It is the most "central"
module by betweenness centrality over the module graph (4-adjacent cells), excluding modules
whose four faces are all occupied (the master needs a free face for its camera). Ties (values
within a relative tolerance) go to the module with the fewest neighbours (likely on the
boundary, so its view is unobstructed); a remaining tie goes to the lower median of the tied
set in reading order (`Shape.sorted_cells()`: top row first, left to right).

Cost: exact betweenness (Brandes) is O(n * m) -- measured on this machine (2 cores) a
20x20 square takes 0.32 s and a 30x30 square 1.8 s. Up to EXACT_BETWEENNESS_MAX_MODULES we
compute it exactly. Beyond, we approximate on a coarsened graph: the plane is cut into b x b
tiles, each connected piece of a tile's cells becomes one node (so thin arms in one tile stay
apart), pieces are linked where their cells touch, and each module scores its piece's exact
betweenness; b is the smallest tile size giving at most COARSE_MAX_NODES pieces (b = 6 for a
100x100 square, about 0.3 s). networkx's sampled estimate (`betweenness_centrality(k, seed)`)
was measured first and rejected: at an affordable k (16 sources, 0.5 s on 10,000 modules) the
modules next to a sampled source get a dependency of order n / 4, which swamps the small true
betweenness of boundary modules (the only candidates in a solid shape), so it picked arbitrary
edge cells ((35, 100) on a 100x101 square, (0, 27) on a 30x31 one).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import networkx as nx

from planner.geometry import DIRECTIONS, Cell, Direction, components, neighbours, step

EXACT_BETWEENNESS_MAX_MODULES = 300
COARSE_MAX_NODES = 300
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
    """Betweenness centrality of every module: exact for small shapes, coarsened beyond."""
    cell_set = set(cells)
    if len(cell_set) <= EXACT_BETWEENNESS_MAX_MODULES:
        return nx.betweenness_centrality(module_graph(cell_set))
    tile = max(2, math.isqrt(len(cell_set) // COARSE_MAX_NODES))
    while True:
        piece_of = _tile_pieces(cell_set, tile)
        if len(set(piece_of.values())) <= COARSE_MAX_NODES:
            break
        tile += 1
    coarse = nx.Graph()
    coarse.add_nodes_from(set(piece_of.values()))
    for (x, y), piece in piece_of.items():
        for other in ((x + 1, y), (x, y + 1)):
            if other in piece_of and piece_of[other] != piece:
                coarse.add_edge(piece, piece_of[other])
    scores = nx.betweenness_centrality(coarse)
    return {c: scores[piece] for c, piece in piece_of.items()}


def _tile_pieces(cell_set: set[Cell], tile: int) -> dict[Cell, tuple[int, int, int]]:
    """Each cell's piece: (tile x, tile y, index of the connected piece within the tile)."""
    by_tile: dict[tuple[int, int], set[Cell]] = {}
    for c in cell_set:
        by_tile.setdefault((c[0] // tile, c[1] // tile), set()).add(c)
    piece_of: dict[Cell, tuple[int, int, int]] = {}
    for (tx, ty), members in by_tile.items():
        for index, piece in enumerate(components(members)):
            for c in piece:
                piece_of[c] = (tx, ty, index)
    return piece_of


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
