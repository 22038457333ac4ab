"""The world's structures: which module belongs to which rigid body, on which grid cell, latched
to whom; and the grid and latch-graph operations that docking and undocking are made of.

Part of :class:`sitl_mock.world.World` (which owns one :class:`Structures`). Rows are vehicle
id - 1. A structure is named by its MASTER row; each member sits at an integer grid cell
(multiples of the module width) with a quarter-turn orientation, both relative to the master.
Faces are numbered by quarter-turns from the front, counter-clockwise: front 0, left 1, back 2,
right 3; grid directions likewise (+x 0, +y 1, -x 2, -y 3).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence

import numpy as np

from onboard.interfaces.faces import Face

_QUARTER_VECTORS = {0: (1, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1)}
_QUARTER_OF_VECTOR = {v: q for q, v in _QUARTER_VECTORS.items()}

Cell = tuple[int, int]
# One latched (or released) face pair as events report it: [id, face, other id, other face].
LatchRecord = list[int | str]


class Structures:
    """Membership, grid placement and latches of every module (see module doc)."""

    def __init__(self, n: int, width: float) -> None:
        self.width = width
        self.master = np.arange(n)  # row -> its structure's master row
        self.cell = np.zeros((n, 2), dtype=int)
        self.quarter = np.zeros(n, dtype=int)
        self.members: dict[int, list[int]] = {i: [i] for i in range(n)}  # master row -> rows
        self.latch: list[dict[Face, int]] = [{} for _ in range(n)]  # row -> face -> other row
        # Latches opened by partial undocks while their structure held together: (row, other
        # row, face, other face); they re-snap only after the split and the RESNAP gap.
        self.opened: set[tuple[int, int, Face, Face]] = set()
        # Row pairs just undocked: they may not re-snap until their gap has opened.
        self.no_resnap: set[tuple[int, int]] = set()

    def master_of(self, r: int) -> int:
        return int(self.master[r])

    def size(self, master: int) -> int:
        return len(self.members[master])

    def ids(self, master: int) -> list[int]:
        """The vehicle ids of ``master``'s structure, sorted."""
        return sorted(r + 1 for r in self.members[master])

    def reach_m(self, master: int) -> float:
        """Distance from the master's centre to the structure's outermost corner."""
        rows = self.members[master]
        return max(math.hypot(*self.cell[r]) for r in rows) * self.width + self.width / math.sqrt(2)

    # ----------------------------------------------------------------- docking
    def placement(
        self, docking: int, docking_face: Face, waiting: int, waiting_face: Face
    ) -> dict[int, tuple[Cell, int]] | None:
        """Cell and quarter-turn, on the waiting structure's grid, of every row of the docking
        structure once ``docking_face`` of row ``docking`` lies against ``waiting_face`` of row
        ``waiting``; None if a cell is taken."""
        direction = _QUARTER_VECTORS[(self.quarter[waiting] + waiting_face.quarter) % 4]
        cell_a = (
            int(self.cell[waiting, 0]) + direction[0],
            int(self.cell[waiting, 1]) + direction[1],
        )
        # The docking face must point back along -direction in the waiting frame.
        quarter_a = (_QUARTER_OF_VECTOR[direction] + 2 - docking_face.quarter) % 4
        turn = (quarter_a - int(self.quarter[docking])) % 4
        waiting_rows = self.members[int(self.master[waiting])]
        occupied = {(int(self.cell[r, 0]), int(self.cell[r, 1])) for r in waiting_rows}
        placed = {}
        for r in self.members[int(self.master[docking])]:
            rel = (
                int(self.cell[r, 0] - self.cell[docking, 0]),
                int(self.cell[r, 1] - self.cell[docking, 1]),
            )
            dx, dy = _rot_quarter(rel, turn)
            cell = (cell_a[0] + dx, cell_a[1] + dy)
            if cell in occupied:
                return None
            placed[r] = (cell, (int(self.quarter[r]) + turn) % 4)
        return placed

    def merge(
        self, waiting_master: int, docking_master: int, placed: dict[int, tuple[Cell, int]]
    ) -> list[LatchRecord]:
        """Move the docking structure onto the waiting one at ``placed``; latch every face pair
        that now touches and return them."""
        waiting_rows = self.members[waiting_master]
        docking_rows = self.members.pop(docking_master)
        for r, (cell, quarter) in placed.items():
            self.master[r] = waiting_master
            self.cell[r] = cell
            self.quarter[r] = quarter
        waiting_rows.extend(docking_rows)
        return self._latch_touching(docking_rows, waiting_rows)

    def _face_on(self, r: int, direction: Cell) -> Face:
        """The face of member r whose outward normal points along a grid direction."""
        return Face.from_quarter(_QUARTER_OF_VECTOR[direction] - int(self.quarter[r]))

    def _latch_touching(self, docking_rows: list[int], all_rows: list[int]) -> list[LatchRecord]:
        by_cell = {(int(self.cell[r, 0]), int(self.cell[r, 1])): r for r in all_rows}
        docking = set(docking_rows)
        latched = []
        for r in docking_rows:
            cx, cy = int(self.cell[r, 0]), int(self.cell[r, 1])
            for direction in _QUARTER_VECTORS.values():
                other = by_cell.get((cx + direction[0], cy + direction[1]))
                if other is None or other in docking:
                    continue
                fr, fo = (
                    self._face_on(r, direction),
                    self._face_on(other, (-direction[0], -direction[1])),
                )
                self.latch[r][fr] = other
                self.latch[other][fo] = r
                latched.append([r + 1, fr.value, other + 1, fo.value])
        return latched

    # ----------------------------------------------------------------- undocking
    def cut_single(
        self, i: int, other: int, members: list[int]
    ) -> tuple[list[int], list[int]] | None:
        """Sides after releasing only the latch i-other, or None if still connected."""
        side = _reachable(i, self.latch, banned={(i, other), (other, i)}, allowed=set(members))
        if other in side:
            return None
        return sorted(side), [m for m in members if m not in side]

    def cut_line(
        self, i: int, face: Face, members: list[int]
    ) -> tuple[list[int], list[int]] | None:
        """Sides of the straight grid line behind ``face`` of i, if both are connected."""
        direction = _QUARTER_VECTORS[(int(self.quarter[i]) + face.quarter) % 4]
        ci = self.cell[i]

        def beyond(r: int) -> bool:
            return int((self.cell[r] - ci) @ np.array(direction)) >= 1

        near = [m for m in members if not beyond(m)]
        far = [m for m in members if beyond(m)]
        if not far or not self.connected(near) or not self.connected(far):
            return None
        return near, far

    def connected(self, rows: Sequence[int]) -> bool:
        """Whether ``rows`` are connected through latches among themselves."""
        if not rows:
            return False
        allowed = set(rows)
        return _reachable(rows[0], self.latch, allowed=allowed) == allowed

    def detach(self, part: list[int], new_master: int) -> list[LatchRecord]:
        """Make ``part`` (rows, not holding its structure's master) a structure commanded by
        ``new_master``: release every latch (and partially opened latch) across the cut, which
        may not re-snap until apart; return the released face pairs."""
        old = int(self.master[new_master])
        part_set = set(part)
        released = []
        for r in part:
            for f, o in list(self.latch[r].items()):
                if o not in part_set:
                    of = next(k for k, v in self.latch[o].items() if v == r)
                    del self.latch[r][f], self.latch[o][of]
                    released.append([r + 1, f.value, o + 1, of.value])
                    self.no_resnap.add((min(r, o), max(r, o)))
        for pair in [p for p in self.opened if (p[0] in part_set) != (p[1] in part_set)]:
            self.opened.discard(pair)
            self.no_resnap.add((min(pair[0], pair[1]), max(pair[0], pair[1])))
            released.append([pair[0] + 1, pair[2].value, pair[1] + 1, pair[3].value])
        self.members[old] = [m for m in self.members[old] if m not in part_set]
        self.members[new_master] = sorted(part)
        self.reroot(part, new_master)
        return released

    def make_master(self, new: int) -> list[int]:
        """Re-root ``new``'s whole structure in ``new``'s frame; return its rows."""
        rows = self.members.pop(int(self.master[new]))
        self.members[new] = rows
        self.reroot(rows, new)
        return rows

    def reroot(self, rows: Sequence[int], master: int) -> None:
        """Cells and quarter-turns of ``rows`` relative to ``master``, which commands them."""
        base_cell, base_q = self.cell[master].copy(), int(self.quarter[master])
        for r in rows:
            rel = (int(self.cell[r, 0] - base_cell[0]), int(self.cell[r, 1] - base_cell[1]))
            self.cell[r] = _rot_quarter(rel, -base_q)
            self.quarter[r] = (int(self.quarter[r]) - base_q) % 4
            self.master[r] = master

    def open_latch(self, i: int, face: Face, other: int) -> Face:
        """Open one latch of a structure that stays connected without it (partial undock);
        return the other module's face."""
        other_face = next(k for k, v in self.latch[other].items() if v == i)
        del self.latch[i][face], self.latch[other][other_face]
        self.opened.add((i, other, face, other_face))
        return other_face


def _rot_quarter(v: Cell, quarters: int) -> Cell:
    x, y = v
    for _ in range(quarters % 4):
        x, y = -y, x
    return (x, y)


def _reachable(
    start: int,
    latch: list[dict[Face, int]],
    banned: Collection[tuple[int, int]] = frozenset(),
    allowed: Collection[int] | None = None,
) -> set[int]:
    seen, todo = {start}, [start]
    while todo:
        r = todo.pop()
        for o in latch[r].values():
            if o in seen or (r, o) in banned or (allowed is not None and o not in allowed):
                continue
            seen.add(o)
            todo.append(o)
    return seen
