"""Grid geometry shared by every planner module: cells, directions, adjacency.

The grid is horizontal: x points right/east, y points up/north. A cell is one module.
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import Enum

Cell = tuple[int, int]


class Direction(Enum):
    """A horizontal grid direction; its value is the name used in plan files."""

    PX = "+x"
    NX = "-x"
    PY = "+y"
    NY = "-y"

    @property
    def vector(self) -> Cell:
        return _VECTORS[self]

    @property
    def opposite(self) -> Direction:
        return _OPPOSITE[self]

    @property
    def yaw_deg(self) -> float:
        """Yaw in the ENU convention: 0 deg faces +x (east), counter-clockwise positive."""
        return _YAW_DEG[self]

    @classmethod
    def parse(cls, text: str) -> Direction:
        try:
            return cls(text)
        except ValueError:
            names = ", ".join(repr(d.value) for d in cls)
            raise ValueError(f"unknown direction {text!r} (expected one of {names})") from None

    @classmethod
    def from_vector(cls, vector: Cell) -> Direction:
        for direction, v in _VECTORS.items():
            if v == vector:
                return direction
        raise ValueError(f"{vector} is not a unit grid vector")


_VECTORS: dict[Direction, Cell] = {
    Direction.PX: (1, 0),
    Direction.NX: (-1, 0),
    Direction.PY: (0, 1),
    Direction.NY: (0, -1),
}
_OPPOSITE = {
    Direction.PX: Direction.NX,
    Direction.NX: Direction.PX,
    Direction.PY: Direction.NY,
    Direction.NY: Direction.PY,
}
_YAW_DEG = {Direction.PX: 0.0, Direction.PY: 90.0, Direction.NX: 180.0, Direction.NY: 270.0}

DIRECTIONS: tuple[Direction, ...] = (Direction.PX, Direction.NX, Direction.PY, Direction.NY)


def step(cell: Cell, direction: Direction, times: int = 1) -> Cell:
    dx, dy = direction.vector
    return (cell[0] + dx * times, cell[1] + dy * times)


def neighbours(cell: Cell) -> list[Cell]:
    return [step(cell, d) for d in DIRECTIONS]


def is_connected(cells: Iterable[Cell]) -> bool:
    """True if the cells form one 4-connected piece (an empty set is not connected)."""
    cell_set = set(cells)
    if not cell_set:
        return False
    start = next(iter(cell_set))
    seen = {start}
    frontier = [start]
    while frontier:
        current = frontier.pop()
        for n in neighbours(current):
            if n in cell_set and n not in seen:
                seen.add(n)
                frontier.append(n)
    return len(seen) == len(cell_set)


def components(cells: Iterable[Cell]) -> list[set[Cell]]:
    """The 4-connected pieces of a cell set, largest first."""
    remaining = set(cells)
    pieces: list[set[Cell]] = []
    while remaining:
        start = remaining.pop()
        piece = {start}
        frontier = [start]
        while frontier:
            current = frontier.pop()
            for n in neighbours(current):
                if n in remaining:
                    remaining.discard(n)
                    piece.add(n)
                    frontier.append(n)
        pieces.append(piece)
    pieces.sort(key=len, reverse=True)
    return pieces


def slides_clear(moving: Iterable[Cell], fixed: set[Cell], direction: Direction) -> bool:
    """True if `moving` can arrive at its cells travelling along `direction` from far away
    without any of its cells ever overlapping `fixed`.

    Equivalently: for every moving cell c and t >= 1, c - t*direction is not in `fixed`.
    Per grid line parallel to `direction`, every fixed cell must lie ahead of every moving one.
    """
    dx, dy = direction.vector
    if dx != 0:
        # Lines are rows (fixed y); position along the line is x * dx.
        fixed_min: dict[int, int] = {}
        for fx, fy in fixed:
            pos = fx * dx
            if fy not in fixed_min or pos < fixed_min[fy]:
                fixed_min[fy] = pos
        return all(my not in fixed_min or mx * dx < fixed_min[my] for mx, my in moving)
    fixed_min = {}
    for fx, fy in fixed:
        pos = fy * dy
        if fx not in fixed_min or pos < fixed_min[fx]:
            fixed_min[fx] = pos
    return all(mx not in fixed_min or my * dy < fixed_min[mx] for mx, my in moving)


def bounding_box(cells: Iterable[Cell]) -> tuple[int, int, int, int]:
    """(min_x, min_y, max_x, max_y) of a non-empty cell set."""
    xs, ys = zip(*cells, strict=True)
    return min(xs), min(ys), max(xs), max(ys)
