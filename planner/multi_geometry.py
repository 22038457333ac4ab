"""The multi-dock model: several docking parts close in on one waiting part in the same step.

Shared by the multi planner (planner/multi.py) and the validator (planner/validate.py), so both
judge a step by the same geometry. Each docker is an `Approach`: its final cells, the direction
d it travels, and the tag module's cell it docks onto (the docking master's cell + d). Cells
are grid cells; metres are cells times `module_width_m`, a cell (x, y) covering
[x w, (x + 1) w] x [y w, (y + 1) w].

What is modelled, per pair of dockers A, B of one waiting part (both orders):

- Swept path (`multi-sweep`): A comes from far away along d, so it sweeps every cell
  c - t d (c in A, t >= 0), its final cells included; that is a half-infinite strip per lane
  (row or column) of A. The sweeps of A and B share no cell: neither path crosses the other's
  path or the other's final cells, whatever the timing.
- Stand-off room (`multi-standoff`): before closing in, a docker hovers at its stand-off pose,
  its final place moved back STANDOFF_M against d (the camera STANDOFF_M from the tag face, as
  gcs/missions.py stages it), and hovers or searches anywhere within SEARCH_ROOM_M of it (GPS
  error and the onboard search moves). The room is A's bounding box at the stand-off pose grown
  by SEARCH_ROOM_M on every side. Rooms of A and B do not overlap, and B's swept path (which
  holds B's final cells) does not enter A's room.
- View (`multi-view`): A needs its tag from its room until contact; the camera loop pulls it
  onto the docking line as it closes in, so its camera is within the triangle from the tracked
  face's centre (apex) to the segment of half-length SEARCH_ROOM_M across the line, STANDOFF_M
  back from the face. Every sight line from there to the face centre lies in that triangle.
  Since the dockers may latch in any order, B is taken at its final position: no final cell of
  B may overlap A's view triangle. (While A is on the docking line its view is its own lane,
  which B's final cells cannot be in by the sweep rule.)

Close-in order (`close_in_after`, the flight's, not a rule a plan can break): dockers whose
places touch, or where one's path runs along the other's place, latch one after the other
(the one sliding along first); the ground station holds the later one back (gcs/missions.py).

Overlap means a common area: shapes that only touch along an edge or at a corner do not
overlap. Not modelled: the flights to the stand-off poses (the executor routes them), dockers
of different waiting parts (the executor keeps parallel actions apart), and the waiting
part's own cells in a docker's view (the same as in a binary dock).

Lower bound (`multi_lower_bound_steps`): a part made in s steps is a waiting part made in s - 1
steps plus dockers made in s - 1 steps, each docking onto its own boundary face of the waiting
part; a part of m >= 2 modules has at most 2 m + 2 boundary faces and one module at most 3 tag
faces. So at most g(0) = 1, g(1) = 4, g(s) = g(s-1) (2 g(s-1) + 3) modules: 44 in two steps,
4004 in three. That is the only bound the rules give (the rooms limit how many dockers fit in
practice, not by a count this simple); with at most K dockers per waiting part a plan also
needs ceil(log_(K+1) n) steps (`dockers_lower_bound_steps`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import networkx as nx

from planner.geometry import DIRECTIONS, Cell, Direction, bounding_box, neighbours, step

# gcs StagingConfig().standoff_m at the default 1 m GPS sigma: 2 sqrt(2) sigma + 0.5 m (a test
# keeps the two equal).
STANDOFF_M = 2 * math.sqrt(2) * 1.0 + 0.5
# The GPS relative error of two vehicles (sqrt(2) sigma = 1.4 m at 1 m sigma) rounded up; the
# executor's corner shift (gcs/missions.py OPEN_SIDE_SHIFT_M) is the same 1.5 m.
SEARCH_ROOM_M = 1.5
# Overlaps thinner than this (metres) are touching (floating-point slack).
TOUCH_M = 1e-9

Rect = tuple[float, float, float, float]  # min x, min y, max x, max y (may be infinite)
Point = tuple[float, float]


@dataclass(frozen=True)
class Approach:
    """One docker of a multi-dock: its final cells, travel direction and tag module's cell."""

    cells: frozenset[Cell]
    direction: Direction
    tag: Cell


@dataclass(frozen=True)
class Conflict:
    """A broken multi-dock rule: docker `cause` (an index) is in the way of docker `hurt`."""

    rule: str  # "multi-sweep", "multi-standoff" or "multi-view"
    cause: int
    hurt: int
    cell: Cell | None  # sweep: a cell both paths cross; view: the cause's cell in the way


# ---------------------------------------------------------------- lower bounds


def multi_lower_bound_steps(n: int) -> int:
    """The fewest docking steps any multi plan of n modules can have (module docstring)."""
    steps, most = 0, 1
    while most < n:
        most = most * (2 * most + 3) if steps else 4
        steps += 1
    return steps


def dockers_lower_bound_steps(n: int, max_dockers: int) -> int:
    """ceil(log_(K+1) n): each step at most divides the number of components by K + 1."""
    steps, most = 0, 1
    while most < n:
        most *= max_dockers + 1
        steps += 1
    return steps


# ---------------------------------------------------------------- swept paths (cells)


def _lanes(a: Approach) -> dict[int, int]:
    """Lane (the coordinate across d) -> the front position (along d) of A on that lane."""
    dx, dy = a.direction.vector
    fronts: dict[int, int] = {}
    for x, y in a.cells:
        lane, position = (y, x * dx) if dx else (x, y * dy)
        if lane not in fronts or position > fronts[lane]:
            fronts[lane] = position
    return fronts


def _cell_on(a_direction: Direction, lane: int, position: int) -> Cell:
    dx, dy = a_direction.vector
    return (position * dx, lane) if dx else (lane, position * dy)


def sweep_crossing(a: Approach, b: Approach) -> Cell | None:
    """A cell both dockers sweep (final cells included), or None if their paths are apart."""
    fa, fb = _lanes(a), _lanes(b)
    da, db = a.direction, b.direction
    if da == db:
        for lane in sorted(fa.keys() & fb.keys()):
            return _cell_on(da, lane, min(fa[lane], fb[lane]))
        return None
    if da == db.opposite:
        # On a shared lane A covers positions <= fa along da, B those >= -fb along da.
        for lane in sorted(fa.keys() & fb.keys()):
            if -fb[lane] <= fa[lane]:
                return _cell_on(da, lane, fa[lane])
        return None
    ax, _ = da.vector
    bx, _ = db.vector
    sa = sum(da.vector)
    sb = sum(db.vector)
    for lane_a in sorted(fa):
        for lane_b in sorted(fb):
            # The crossing cell: A's lane is one coordinate, B's lane the other.
            cell = (lane_b, lane_a) if ax else (lane_a, lane_b)
            along_a = (cell[0] if ax else cell[1]) * sa
            along_b = (cell[0] if bx else cell[1]) * sb
            if along_a <= fa[lane_a] and along_b <= fb[lane_b]:
                return cell
    return None


# ---------------------------------------------------------------- rooms and views (metres)


def _overlap(r: Rect, s: Rect) -> bool:
    return (
        min(r[2], s[2]) - max(r[0], s[0]) > TOUCH_M and min(r[3], s[3]) - max(r[1], s[1]) > TOUCH_M
    )


def standoff_room(a: Approach, width: float) -> Rect:
    """A's bounding box at its stand-off pose, grown by SEARCH_ROOM_M (metres)."""
    xs = [c[0] for c in a.cells]
    ys = [c[1] for c in a.cells]
    dx, dy = a.direction.vector
    back_x, back_y = -dx * STANDOFF_M, -dy * STANDOFF_M
    return (
        min(xs) * width + back_x - SEARCH_ROOM_M,
        min(ys) * width + back_y - SEARCH_ROOM_M,
        (max(xs) + 1) * width + back_x + SEARCH_ROOM_M,
        (max(ys) + 1) * width + back_y + SEARCH_ROOM_M,
    )


def sweep_strips(a: Approach, width: float) -> list[Rect]:
    """A's swept path in metres: one half-infinite strip per lane, up to its front cell."""
    dx, dy = a.direction.vector
    strips = []
    for lane, front in sorted(_lanes(a).items()):
        across = (lane * width, (lane + 1) * width)
        sign = dx or dy
        coordinate = front * sign  # the front cell's coordinate on the travel axis
        if sign > 0:
            along = (-math.inf, (coordinate + 1) * width)
        else:
            along = (coordinate * width, math.inf)
        if dx:
            strips.append((along[0], across[0], along[1], across[1]))
        else:
            strips.append((across[0], along[0], across[1], along[1]))
    return strips


def room_entered(a: Approach, b: Approach, width: float) -> bool:
    """True if B's swept path (its final cells included) enters A's stand-off room."""
    room = standoff_room(a, width)
    return any(_overlap(room, strip) for strip in sweep_strips(b, width))


def rooms_conflict(a: Approach, b: Approach, width: float) -> bool:
    """True if the rooms of A and B overlap or either's path enters the other's room."""
    return (
        _overlap(standoff_room(a, width), standoff_room(b, width))
        or room_entered(a, b, width)
        or room_entered(b, a, width)
    )


def view_triangle(a: Approach, width: float) -> tuple[Point, Point, Point]:
    """Apex at the centre of the tracked face; base STANDOFF_M back, SEARCH_ROOM_M each side."""
    dx, dy = a.direction.vector
    tx, ty = a.tag
    apex = ((tx + 0.5) * width - dx * width / 2, (ty + 0.5) * width - dy * width / 2)
    base = (apex[0] - dx * STANDOFF_M, apex[1] - dy * STANDOFF_M)
    px, py = -dy, dx
    return (
        apex,
        (base[0] + px * SEARCH_ROOM_M, base[1] + py * SEARCH_ROOM_M),
        (base[0] - px * SEARCH_ROOM_M, base[1] - py * SEARCH_ROOM_M),
    )


def _triangle_meets_square(triangle: Sequence[Point], square: Rect) -> bool:
    """Separating axes: the square's two axes and the triangle's three edge normals."""
    corners = [
        (square[0], square[1]),
        (square[2], square[1]),
        (square[2], square[3]),
        (square[0], square[3]),
    ]
    axes = [(1.0, 0.0), (0.0, 1.0)]
    for i in range(3):
        (x0, y0), (x1, y1) = triangle[i], triangle[(i + 1) % 3]
        axes.append((y1 - y0, x0 - x1))
    for ax, ay in axes:
        t = [px * ax + py * ay for px, py in triangle]
        s = [px * ax + py * ay for px, py in corners]
        scale = math.hypot(ax, ay)
        if min(max(t), max(s)) - max(min(t), min(s)) <= TOUCH_M * scale:
            return False
    return True


def view_blocker(a: Approach, b: Approach, width: float) -> Cell | None:
    """A final cell of B inside A's view triangle (sorted, the first), or None."""
    triangle = view_triangle(a, width)
    xs = [p[0] for p in triangle]
    ys = [p[1] for p in triangle]
    box = (min(xs), min(ys), max(xs), max(ys))
    for x, y in sorted(b.cells):
        square = (x * width, y * width, (x + 1) * width, (y + 1) * width)
        if _overlap(box, square) and _triangle_meets_square(triangle, square):
            return (x, y)
    return None


# ---------------------------------------------------------------- all rules


def pair_conflicts(
    a: Approach, b: Approach, width: float, i: int = 0, j: int = 1
) -> list[Conflict]:
    """Every rule dockers A (index i) and B (index j) of one waiting part break together."""
    found = []
    crossing = sweep_crossing(a, b)
    if crossing is not None:
        found.append(Conflict("multi-sweep", j, i, crossing))
    if _overlap(standoff_room(a, width), standoff_room(b, width)) or room_entered(a, b, width):
        found.append(Conflict("multi-standoff", j, i, None))
    elif room_entered(b, a, width):
        found.append(Conflict("multi-standoff", i, j, None))
    for hurt, cause, p, q in ((a, b, i, j), (b, a, j, i)):
        blocker = view_blocker(hurt, cause, width)
        if blocker is not None:
            found.append(Conflict("multi-view", q, p, blocker))
    return found


def conflicts(approaches: Sequence[Approach], width: float) -> list[Conflict]:
    """Every multi-dock rule broken among the dockers of one waiting part, pair by pair."""
    found: list[Conflict] = []
    for i in range(len(approaches)):
        for j in range(i + 1, len(approaches)):
            found.extend(pair_conflicts(approaches[i], approaches[j], width, i, j))
    return found


def compatible(new: Approach, others: Iterable[Approach], width: float) -> bool:
    """True if `new` breaks no multi-dock rule with any of `others` (the planner's test)."""
    return all(not pair_conflicts(new, other, width) for other in others)


# ---------------------------------------------------------------- close-in order (flight)


def _touch(cells: Iterable[Cell], others: frozenset[Cell]) -> bool:
    """True if a cell of `cells` shares an edge with a cell of `others`."""
    return any(n in others for cell in cells for n in neighbours(cell))


def slides_along(a: Approach, b: Approach) -> bool:
    """True if A, on its way in (its final cells included), moves along a side of B's place:
    a cell of its path shares with a cell of B an edge parallel to A's direction. Were B
    there already, A would scrape along it; where B's place only meets A's front, A arrives
    head-on beside it instead (as in a binary dock into a corner)."""
    min_x, min_y, max_x, max_y = bounding_box(a.cells)
    span = 1 + max(max_x - min_x, max_y - min_y)
    across = [d for d in DIRECTIONS if d not in (a.direction, a.direction.opposite)]
    for cell in b.cells:
        for side in (step(cell, d) for d in across):
            if side not in b.cells and any(
                step(side, a.direction, t) in a.cells for t in range(span + 1)
            ):
                return True
    return False


def close_in_after(approaches: Sequence[Approach]) -> list[frozenset[int]]:
    """For each docker of one waiting part, the dockers (indices) that must latch before it
    closes in its last metre. Two dockers whose places touch, or where one passes along the
    other's place on its way in, never close in together: the one latching first would strike
    the other's side (measured: a 1.4 mm approach knocked to 11.7 mm, and latched at 5.3 mm,
    benchmarks/results/multi_flight.md). The one sliding along the other's place goes first
    (later it would scrape along it; the other then arrives head-on beside it); otherwise the
    one with more such neighbours (then the lower index), so a docker touching several goes
    before all of them and they follow together: the fewest waves. The flight holds each
    docker back until its list has latched (gcs/missions.py)."""
    n = len(approaches)
    ordered: dict[tuple[int, int], bool] = {}  # (i < j) -> i goes first, by the sliding rule
    touching: list[tuple[int, int]] = []
    for i in range(n):
        for j in range(i + 1, n):
            a, b = approaches[i], approaches[j]
            i_slides, j_slides = slides_along(a, b), slides_along(b, a)
            if i_slides != j_slides:
                ordered[(i, j)] = i_slides
            elif i_slides or _touch(a.cells, b.cells):
                touching.append((i, j))
    degree = [0] * n
    for i, j in (*ordered, *touching):
        degree[i] += 1
        degree[j] += 1
    rules = [((i, j) if first else (j, i)) for (i, j), first in ordered.items()]
    rules += [((i, j) if degree[i] >= degree[j] else (j, i)) for i, j in touching]
    waits = nx.DiGraph()  # early -> late
    waits.add_nodes_from(range(n))
    # A cycle (A before B before C before A) would hold every docker of it for ever: a rule
    # that would close one is left out (those two close in together, as before).
    for early, late in rules:
        if not nx.has_path(waits, late, early):
            waits.add_edge(early, late)
    return [frozenset(waits.predecessors(k)) for k in range(n)]
