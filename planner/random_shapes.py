"""Seeded random polyominoes for tests and benchmarks (reproducible from (n, seed, style)).

Styles:
  - "blob": Eden growth -- each new cell is drawn uniformly from the empty cells next to the
    shape; compact shapes with ragged edges and the occasional hole.
  - "branchy": each new cell grows from a uniformly drawn existing cell in a random
    direction (retried until it lands on an empty cell); thinner, tree-like shapes with
    concavities.
  - "mixed": a per-shape choice between the two, drawn from the seed.
"""

from __future__ import annotations

import random

from planner.geometry import Cell, neighbours
from planner.shapes import Shape

STYLES = ("blob", "branchy", "mixed")


def random_polyomino(n: int, seed: int = 0, style: str = "mixed") -> Shape:
    """A 4-connected shape of exactly n cells, the same for the same (n, seed, style)."""
    if n < 1:
        raise ValueError("a polyomino needs at least one cell")
    if style not in STYLES:
        raise ValueError(f"unknown style {style!r} (expected one of {', '.join(STYLES)})")
    rng = random.Random(f"{n}:{seed}:{style}")
    if style == "mixed":
        style = rng.choice(("blob", "branchy"))
    cells = _blob(n, rng) if style == "blob" else _branchy(n, rng)
    return Shape(frozenset(cells), f"random{n}_{style}_s{seed}")


def _blob(n: int, rng: random.Random) -> set[Cell]:
    cells: set[Cell] = {(0, 0)}
    frontier: list[Cell] = neighbours((0, 0))
    in_frontier = set(frontier)
    while len(cells) < n:
        index = rng.randrange(len(frontier))
        # Swap-remove keeps the draw O(1).
        frontier[index], frontier[-1] = frontier[-1], frontier[index]
        cell = frontier.pop()
        in_frontier.discard(cell)
        cells.add(cell)
        for nb in neighbours(cell):
            if nb not in cells and nb not in in_frontier:
                frontier.append(nb)
                in_frontier.add(nb)
    return cells


def _branchy(n: int, rng: random.Random) -> set[Cell]:
    order: list[Cell] = [(0, 0)]
    cells: set[Cell] = {(0, 0)}
    while len(cells) < n:
        base = order[rng.randrange(len(order))]
        cell = rng.choice(neighbours(base))
        if cell not in cells:
            cells.add(cell)
            order.append(cell)
    return cells
