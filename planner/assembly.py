"""Docking-step-minimal assembly (paper Sec. III-B, Algorithm 1) and the reusable split machinery.

A meta-module M (a connected cell set with a master cell m) is assembled by docking a docking
part D onto a waiting part W (m in W) along a direction d, after D and W were each assembled
(in parallel). The docking master ("virtual master") vm in D flies with its camera along d
and tracks the tag on the face of the tag module t = vm + d in W.

Valid splits. D can arrive along d without overlapping W (`geometry.slides_clear`) exactly
when, on every grid line parallel to d, all of D's cells come before all of W's cells along d.
Any prefix of the cells sorted by f(c) = a*(c.d) + b*(c.perp) (a > 0, ties broken by c.perp)
has that property, so candidates are prefixes of such orders: straight cuts (b = 0, tie-break
+perp or -perp: a straight cut plus a partial line) and slopes b/a in +-1, +-0.5, +-2. Both
parts must be connected and touch along d (some vm in D with vm + d in W).

Headings. Every meta-module's master has a fixed heading pointing out of the meta-module (the
final master: ORIENTMASTER; a docking master: d, at the module it docks onto). Splitting adds
two constraints: heading(vm) = d and heading(t) != -d (t's face towards vm must carry a tag,
not the camera). In this top-down scheme both always hold -- t's own heading later points at
a cell of W while t - d = vm lies in D, and vm's earlier tag constraints point into parts it
was never in -- but the checks are kept (`HeadingConstraints`) so that planners starting from
existing headings (reconfiguration) can reuse the machinery. Each module is docking master at
most once: vm stays on the waiting side of every later split of D.

Contact pair. Among the allowed (vm, t) pairs the one nearest the middle of the contact line
is chosen: the joint then closes from its centre, so the magnets' pull and the small yaw
error of the tracking camera act symmetrically on both halves of the joint, and the docking
master sits near the docking part's centre line (a shorter lever for the whole part).

Step count. step(M) = 1 + max(step(D), step(W)), a single module 0; the plan needs step(root)
docking steps, at least ceil(log2 n). To fit a budget b, both parts of M must fit 2**(b-1)
modules (unbalanced splits such as 9 -> 1 + 8 are allowed, which is what makes holes and
concavities tractable). The search is depth first with backtracking, candidates ranked by
size difference plus contact length, straight middle cuts before anything else (so a
rectangle costs one sort and two BFS per node: O(n log^2 n) in all), failures memoised on
(cells, master, budget, candidate limit, constraints). Each budget try is bounded by a
node-expansion counter and is made twice, first with only the best 3 candidates per node,
then with all; on failure the budget grows by one (up to bound + EXTRA_BUDGETS), and last a
budget-free search (any valid split, still best first) gives a valid if longer plan. That
last search has a much larger counter (FALLBACK_FACTOR times); if even it runs out the
planner raises PlanningError rather than hang (never seen: on 720 random polyominoes of
5..160 modules the budget-free search never backtracked at all).

Reusable API (for the distance-minimal and reconfiguration planners):
  - `Split`: docking/waiting cells, direction, docking_master (vm) and tag cells.
  - `HeadingConstraints(fixed, forbidden)`: `allows(split)`, `after_split(split)` -> the
    constraints for D and for W, `restrict(cells)`.
  - `candidate_splits(cells, master, max_part=None, constraints=None)`: every valid one-level
    split of a meta-module, most balanced first (lazy).
  - `find_split(cells, master, budget, constraints=None)`: the first split whose parts can
    themselves be assembled within budget - 1 steps (None if none is found).
  - `assemble(cells, master, master_heading, budget=None, constraints=None)`: a full
    `MetaModule` tree; `plan_assembly(shape)`: the `modquad-plan/1` Plan.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field

from planner.errors import PlanningError
from planner.geometry import DIRECTIONS, Cell, Direction
from planner.master import orient_master, select_master
from planner.plan import DockAction, Plan, PlanModule, Step
from planner.shapes import Shape

ProgressFn = Callable[[str, float], None]

# Node expansions allowed per budget try beyond the n - 1 a tree needs anyway (backtracking
# work); measured on random 200-module polyominoes this keeps a failing try under a second
# (see benchmarks/planning.py).
DEFAULT_MAX_EXPANSIONS = 4000
# Budgets tried above the lower bound before the budget-free fallback.
EXTRA_BUDGETS = 2
# Candidates tried per node: a narrow try (the best 3 only) and then a wide one (all). Measured
# on random 500..1000-module blobs, the narrow try reaches bound + 1 where the wide one spends
# its counter deep in one subtree; the wide try then finds the tight cases narrow misses.
NARROW_THEN_WIDE: tuple[int | None, ...] = (3, None)
# Counter of the budget-free search, in multiples of a budget try's counter.
FALLBACK_FACTOR = 50

# Order families per direction, in the order they are tried: (name, tie sign, slope).
# f(c) = 2*(c.d) + 2*slope*(c.perp), ties by tie_sign*(c.perp); 2* keeps the keys integral.
_ORDER_GROUPS: tuple[tuple[tuple[str, int, float], ...], ...] = (
    (("straight+", 1, 0.0), ("straight-", -1, 0.0)),
    (("slope+1", 1, 1.0), ("slope-1", 1, -1.0)),
    (("slope+0.5", 1, 0.5), ("slope-0.5", 1, -0.5), ("slope+2", 1, 2.0), ("slope-2", 1, -2.0)),
)


def lower_bound_steps(n: int) -> int:
    """ceil(log2 n): each docking step at most halves the number of components."""
    return max(0, math.ceil(math.log2(n))) if n > 1 else 0


def _connected(cells: list[Cell] | frozenset[Cell]) -> bool:
    """geometry.is_connected, inlined for the hot path (no Direction lookups)."""
    cell_set = set(cells)
    if not cell_set:
        return False
    start = next(iter(cell_set))
    seen = {start}
    frontier = [start]
    while frontier:
        x, y = frontier.pop()
        for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if n in cell_set and n not in seen:
                seen.add(n)
                frontier.append(n)
    return len(seen) == len(cell_set)


def _perp(d: Direction) -> Cell:
    dx, dy = d.vector
    return (-dy, dx)


# ---------------------------------------------------------------- splits and constraints


@dataclass(frozen=True)
class Split:
    """D docks onto W along `direction`; `docking_master` + direction == `tag`."""

    docking: frozenset[Cell]
    waiting: frozenset[Cell]
    direction: Direction
    docking_master: Cell
    tag: Cell


@dataclass(frozen=True)
class HeadingConstraints:
    """Headings fixed so far and headings forbidden so far (per cell)."""

    fixed: Mapping[Cell, Direction] = field(default_factory=dict)
    forbidden: Mapping[Cell, frozenset[Direction]] = field(default_factory=dict)

    def allows_pair(self, vm: Cell, tag: Cell, d: Direction) -> bool:
        vm_fixed = self.fixed.get(vm)
        if vm_fixed is not None and vm_fixed != d:
            return False
        if d in self.forbidden.get(vm, ()):
            return False
        tag_fixed = self.fixed.get(tag)
        if tag_fixed is not None:
            return tag_fixed != d.opposite
        # The tag module still needs some heading other than the forbidden ones.
        return len(self.forbidden.get(tag, frozenset()) | {d.opposite}) < len(DIRECTIONS)

    def allows(self, split: Split) -> bool:
        return self.allows_pair(split.docking_master, split.tag, split.direction)

    def restrict(self, cells: frozenset[Cell]) -> HeadingConstraints:
        return HeadingConstraints(_restrict(self.fixed, cells), _restrict(self.forbidden, cells))

    def after_split(self, split: Split) -> tuple[HeadingConstraints, HeadingConstraints]:
        """Constraints for (D, W) after `split`: vm heads d, t must not head -d."""
        docking = self.restrict(split.docking)
        fixed_d = dict(docking.fixed)
        fixed_d[split.docking_master] = split.direction
        waiting = self.restrict(split.waiting)
        forbidden_w = dict(waiting.forbidden)
        if split.tag not in waiting.fixed:
            previous = forbidden_w.get(split.tag, frozenset())
            forbidden_w[split.tag] = previous | {split.direction.opposite}
        return (
            HeadingConstraints(fixed_d, docking.forbidden),
            HeadingConstraints(waiting.fixed, forbidden_w),
        )

    def key(self) -> tuple[frozenset, frozenset]:
        return frozenset(self.fixed.items()), frozenset(self.forbidden.items())


def _restrict(mapping: Mapping, cells: frozenset[Cell]) -> dict:
    if len(mapping) <= len(cells):
        return {c: v for c, v in mapping.items() if c in cells}
    return {c: mapping[c] for c in cells if c in mapping}


def _order(cells: Iterable[Cell], d: Direction, tie_sign: int, slope: float) -> list[Cell]:
    dx, dy = d.vector
    px, py = _perp(d)
    s2 = 2 * slope

    def key(c: Cell) -> tuple[float, int]:
        across = c[0] * px + c[1] * py
        return (2 * (c[0] * dx + c[1] * dy) + s2 * across, tie_sign * across)

    return sorted(cells, key=key)


def _prefix_connected(order: list[Cell]) -> tuple[list[bool], list[int]]:
    """For k = 0..len: is order[:k] connected, and how many adjacent pairs it holds
    (incremental union-find)."""
    parent: dict[Cell, Cell] = {}

    def find(c: Cell) -> Cell:
        root = c
        while parent[root] != root:
            root = parent[root]
        while parent[c] != root:
            parent[c], c = root, parent[c]
        return root

    connected = [False]
    pairs = [0]
    pieces = 0
    inside = 0
    for cell in order:
        parent[cell] = cell
        pieces += 1
        x, y = cell
        for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if n in parent:
                inside += 1
                a, b = find(cell), find(n)
                if a != b:
                    parent[a] = b
                    pieces -= 1
        connected.append(pieces == 1)
        pairs.append(inside)
    return connected, pairs


def _contact_pair(
    docking: frozenset[Cell],
    waiting: frozenset[Cell],
    d: Direction,
    constraints: HeadingConstraints | None,
) -> tuple[Cell, Cell] | None:
    """The allowed (vm, t) pair nearest the middle of the contact line, or None."""
    px, py = _perp(d)
    dx, dy = d.vector
    pairs = []
    for c in docking:
        t = (c[0] + dx, c[1] + dy)
        if t in waiting:
            pairs.append((c[0] * px + c[1] * py, c, t))
    if not pairs:
        return None
    lo = min(p[0] for p in pairs)
    hi = max(p[0] for p in pairs)
    middle = (lo + hi) / 2
    pairs.sort(key=lambda p: (abs(p[0] - middle), p[0]))
    for _, vm, t in pairs:
        if constraints is None or constraints.allows_pair(vm, t, d):
            return vm, t
    return None


def _make_split(
    order: list[Cell],
    k: int,
    d: Direction,
    constraints: HeadingConstraints | None,
) -> Split | None:
    docking = frozenset(order[:k])
    waiting = frozenset(order[k:])
    pair = _contact_pair(docking, waiting, d, constraints)
    if pair is None:
        return None
    return Split(docking, waiting, d, pair[0], pair[1])


def _admissible_range(size: int, max_part: int, master_index: int) -> range:
    """Sizes k of D = order[:k] with both parts <= max_part and the master in W."""
    lo = max(1, size - max_part)
    hi = min(max_part, size - 1, master_index)
    return range(lo, hi + 1)


def _directions_by_extent(cells: frozenset[Cell]) -> list[Direction]:
    xs = [c[0] for c in cells]
    ys = [c[1] for c in cells]
    wide = (max(xs) - min(xs)) >= (max(ys) - min(ys))
    return list(DIRECTIONS) if wide else [Direction.PY, Direction.NY, Direction.PX, Direction.NX]


def _fast_splits(
    cells: frozenset[Cell],
    master: Cell,
    max_part: int,
    constraints: HeadingConstraints | None,
) -> Iterator[Split]:
    """The straight middle cut across the longer extent, each way: one sort, two BFS each."""
    size = len(cells)
    for d in _directions_by_extent(cells)[:2]:
        order = _order(cells, d, 1, 0.0)
        ks = _admissible_range(size, max_part, order.index(master))
        if not ks:
            continue
        k = min(max(size // 2, ks.start), ks.stop - 1)
        if _connected(order[:k]) and _connected(order[k:]):
            split = _make_split(order, k, d, constraints)
            if split is not None:
                yield split


def candidate_splits(
    cells: Iterable[Cell],
    master: Cell,
    max_part: int | None = None,
    constraints: HeadingConstraints | None = None,
) -> Iterator[Split]:
    """Every valid one-level split of the meta-module (cells, master), lazily.

    Both parts are connected and at most `max_part` modules, the master is in W, D slides in
    along d without touching W, and the contact pair obeys `constraints`. Order: straight
    middle cuts across the longer extent first, then by order family (straight, slope +-1,
    slope +-0.5/+-2), within a family by (size difference + contact length), smallest
    first. No split is yielded twice.
    """
    cell_set = frozenset(cells)
    size = len(cell_set)
    if size < 2:
        return
    cap = size - 1 if max_part is None else max_part
    seen: set[tuple[frozenset[Cell], Direction]] = set()
    for split in _fast_splits(cell_set, master, cap, constraints):
        seen.add((split.docking, split.direction))
        yield split
    directions = _directions_by_extent(cell_set)
    for group in _ORDER_GROUPS:
        # Rank: size difference of the parts plus the length of their contact (a short cut
        # leaves compact parts, which split well later); measured on random polyominoes this
        # finds bound-reaching trees as often as balance alone, with less backtracking.
        ranked: list[tuple[int, int, int, list[Cell], Direction]] = []
        for d_index, d in enumerate(directions):
            for _name, tie_sign, slope in group:
                order = _order(cell_set, d, tie_sign, slope)
                ks = _admissible_range(size, cap, order.index(master))
                if not ks:
                    continue
                head, head_pairs = _prefix_connected(order)
                tail, tail_pairs = _prefix_connected(order[::-1])
                total_pairs = head_pairs[size]
                for k in ks:
                    if head[k] and tail[size - k]:
                        cut = total_pairs - head_pairs[k] - tail_pairs[size - k]
                        ranked.append((abs(2 * k - size) + cut, d_index, k, order, d))
        ranked.sort(key=lambda r: (r[0], r[1], r[2]))
        for _rank, _d_index, k, order, d in ranked:
            key = (frozenset(order[:k]), d)
            if key in seen:
                continue
            seen.add(key)
            split = _make_split(order, k, d, constraints)
            if split is not None:
                yield split


# ---------------------------------------------------------------- the recursive search


@dataclass
class MetaModule:
    """A node of the assembly tree: leaves are single modules."""

    cells: frozenset[Cell]
    master: Cell
    split: Split | None = None
    docking: MetaModule | None = None
    waiting: MetaModule | None = None
    steps: int = 0


class SearchExhausted(Exception):
    """The node-expansion counter of one budget try ran out."""


class _Search:
    def __init__(
        self,
        total: int,
        max_expansions: int | None,
        progress: ProgressFn | None,
    ) -> None:
        self.failures: set[tuple] = set()
        self.max_candidates: int | None = None
        self.max_expansions = None if max_expansions is None else max_expansions + total - 1
        self.expansions = 0
        self.total = total
        self.progress = progress
        self.placed = 0
        self.best_placed = 0
        self.last_report = 0.0

    def solve(
        self,
        cells: frozenset[Cell],
        master: Cell,
        budget: int | None,
        constraints: HeadingConstraints | None,
    ) -> MetaModule | None:
        """None constraints: pure top-down assembly, where no heading constraint can bind
        (see the module docstring), so none are tracked and failures memoise more widely."""
        size = len(cells)
        if size == 1:
            self._placed(1)
            return MetaModule(cells, master)
        if budget is not None and lower_bound_steps(size) > budget:
            return None
        key = (
            cells,
            master,
            budget,
            self.max_candidates,
            None if constraints is None else constraints.key(),
        )
        if key in self.failures:
            return None
        self.expansions += 1
        if self.max_expansions is not None and self.expansions > self.max_expansions:
            raise SearchExhausted
        max_part = None if budget is None else 2 ** (budget - 1)
        sub_budget = None if budget is None else budget - 1
        for tried, split in enumerate(candidate_splits(cells, master, max_part, constraints)):
            if self.max_candidates is not None and tried >= self.max_candidates:
                break
            d_constraints, w_constraints = (
                (None, None) if constraints is None else constraints.after_split(split)
            )
            placed_before = self.placed
            docking = self.solve(split.docking, split.docking_master, sub_budget, d_constraints)
            if docking is not None:
                waiting = self.solve(split.waiting, master, sub_budget, w_constraints)
                if waiting is not None:
                    steps = 1 + max(docking.steps, waiting.steps)
                    return MetaModule(cells, master, split, docking, waiting, steps)
            self.placed = placed_before
        self.failures.add(key)
        return None

    def _placed(self, count: int) -> None:
        self.placed += count
        if self.progress is None or self.placed <= self.best_placed:
            return
        self.best_placed = self.placed
        now = time.monotonic()
        if now - self.last_report > 0.1 or self.placed == self.total:
            self.last_report = now
            self.progress("splitting", self.placed / self.total)


def assemble(
    cells: Iterable[Cell],
    master: Cell,
    master_heading: Direction,
    budget: int | None = None,
    constraints: HeadingConstraints | None = None,
    max_expansions: int | None = DEFAULT_MAX_EXPANSIONS,
    progress: ProgressFn | None = None,
) -> MetaModule | None:
    """An assembly tree of the meta-module within `budget` docking steps (None: any number).

    `constraints` None: pure assembly (no module has a heading yet; none is tracked, none can
    bind). Given constraints are tracked and checked at every split, the master's heading
    added to their fixed headings.

    Tries budget, then (when `budget` is None) the lower bound, +1, ... +EXTRA_BUDGETS, then a
    budget-free search. Returns None if no tree is found (within the expansion counters).
    """
    cell_set = frozenset(cells)
    if master not in cell_set:
        raise ValueError(f"master {master} is not one of the cells")
    start: HeadingConstraints | None = None
    if constraints is not None:
        fixed = dict(constraints.fixed)
        fixed[master] = master_heading
        start = HeadingConstraints(fixed, constraints.forbidden).restrict(cell_set)
    search = _Search(len(cell_set), max_expansions, progress)
    if budget is not None:
        budgets: list[int | None] = [budget]
    else:
        bound = lower_bound_steps(len(cell_set))
        budgets = [bound + extra for extra in range(EXTRA_BUDGETS + 1)]
        budgets.append(None)
    for current in budgets:
        # Narrow first (few candidates per node: the search cannot sink into one subtree),
        # then wide; the budget-free search has neither limit, so it always finishes.
        for max_candidates in NARROW_THEN_WIDE if current is not None else (None,):
            search.expansions = 0
            search.placed = 0
            search.max_candidates = max_candidates
            search.max_expansions = _counter(max_expansions, len(cell_set), current is None)
            try:
                tree = search.solve(cell_set, master, current, start)
            except SearchExhausted:
                continue
            if tree is not None:
                return tree
    return None


def _counter(max_expansions: int | None, size: int, fallback: bool) -> int | None:
    if max_expansions is None:
        return None
    base = max_expansions + size
    return base * FALLBACK_FACTOR if fallback else base


def find_split(
    cells: Iterable[Cell],
    master: Cell,
    budget: int,
    constraints: HeadingConstraints | None = None,
    max_expansions: int | None = DEFAULT_MAX_EXPANSIONS,
) -> Split | None:
    """The top split of an assembly of (cells, master) in at most `budget` docking steps.

    `constraints` must fix the master's heading if it matters (assembly fixes it by
    ORIENTMASTER); returns None if no such split is found within the expansion counter.
    """
    cell_set = frozenset(cells)
    search = _Search(len(cell_set), max_expansions, None)
    start = None if constraints is None else constraints.restrict(cell_set)
    try:
        tree = search.solve(cell_set, master, budget, start)
    except SearchExhausted:
        return None
    return None if tree is None else tree.split


# ---------------------------------------------------------------- tree -> plan


def plan_assembly(
    shape: Shape,
    max_expansions: int | None = DEFAULT_MAX_EXPANSIONS,
    progress: ProgressFn | None = None,
) -> Plan:
    """Algorithm 1: master, heading, step-minimal split tree, as a `modquad-plan/1` Plan."""
    started = time.perf_counter()
    cells = shape.sorted_cells()
    if progress:
        progress("selecting master", 0.0)
    master = select_master(cells)
    heading = orient_master(cells, master)
    tree = assemble(cells, master, heading, None, None, max_expansions, progress)
    if tree is None:
        raise PlanningError(f"{shape.name}: no assembly plan found (planner bug)")
    plan = tree_to_plan(tree, cells, master, heading)
    plan.metrics = {
        "docking_steps": plan.docking_steps,
        "lower_bound_steps": lower_bound_steps(len(cells)),
        "planning_time_s": round(time.perf_counter() - started, 4),
    }
    return plan


def dock_action(split: Split, ids: Mapping[Cell, int]) -> DockAction:
    """The plan's dock action for `split`, cells given as module ids."""
    return DockAction(
        docking=sorted(ids[c] for c in split.docking),
        waiting=sorted(ids[c] for c in split.waiting),
        docking_master=ids[split.docking_master],
        tag_module=ids[split.tag],
        direction=split.direction,
    )


def tree_to_plan(
    tree: MetaModule,
    cells_in_id_order: list[Cell],
    master: Cell,
    master_heading: Direction,
    algorithm: str = "steps",
) -> Plan:
    """Plan from a tree: ids 1..n in the given order, each dock at step(meta-module)."""
    ids = {cell: index + 1 for index, cell in enumerate(cells_in_id_order)}
    headings: dict[Cell, Direction] = {master: master_heading}
    by_step: dict[int, list[DockAction]] = {}
    stack = [tree]
    while stack:
        node = stack.pop()
        if node.split is None or node.docking is None or node.waiting is None:
            continue
        split = node.split
        headings[split.docking_master] = split.direction
        by_step.setdefault(node.steps, []).append(dock_action(split, ids))
        stack.append(node.docking)
        stack.append(node.waiting)
    missing = [c for c in cells_in_id_order if c not in headings]
    if missing:
        raise PlanningError(f"modules {missing[:5]} got no heading (planner bug)")
    modules = [PlanModule(ids[c], c, headings[c]) for c in cells_in_id_order]
    steps = [
        Step(index, "dock", sorted(by_step[index], key=lambda a: a.docking_master))
        for index in sorted(by_step)
    ]
    return Plan(algorithm, modules, ids[master], steps)
