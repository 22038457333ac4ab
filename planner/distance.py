"""Distance-minimal assembly (paper Sec. III-C, Algorithm 2, and a stronger default).

Cost structure (planner/distance_model.py). A component always sits where its master is: the
master of a meta-module never moves while that meta-module is assembled, and a dock moves the
docking part so that its docking master vm lands next to the tag module. Writing
x(c) = start(module on cell c) - w*cell c (3-D, z = start height) for every cell, the part
whose docking master is v flies |x(v) - x(m)| where m is the master it docks onto, so

    total = sum over docks of |D| * |x(vm) - x(m)|

and the final structure ends where the final master started. The reference
(planner/assignment.py) is the best placement and straight flights: sum |x(c) - T|.

Writing T = x(final master) for where the structure ends, that is

    total = sum_c |x(c) - T| + sum over docks |D| * (|x(vm) - x(m)| + |x(m) - T| - |x(vm) - T|)

straight flights plus a detour per dock that vanishes when the hub x(m) lies on the line from
x(vm) to T (a dock onto the final master's own part costs no detour at all). A part therefore
has to form at a module that sits between its members and where they are going.

Strategies:
  - "path" (the paper, kept as the baseline): a short Hamiltonian path over the starts
    (networkx Christofides, the longest edge of the tour dropped), split recursively into
    contiguous parts balanced by path length whose sizes fit a valid split of the target;
    the module whose path edge was cut becomes the docking part's virtual master (and takes
    the split's docking-master cell). No step budget.
  - "assign" (default): the final master and its cell come from the cheapest attainable
    placements (planner/assignment.py `best_root_placements`: the module left unmoved and
    its cell, the others optimally assigned). Then the split tree is built top-down over the
    target cells, and at each node it also decides which modules go to the docking part
    (`_GroupBuilder`): for every candidate split, docking-master cell and hub module h (the
    module that will sit on that cell), the part's modules are h and the members for which
    flying via h is cheapest compared with flying straight to the node's master; the
    cheapest option whose parts fit the step budget is taken (randomised rebuilds were
    measured: no better). Trees are built for ROOT_CANDIDATES final masters, the budgets
    from the steps planner's count up to +EXTRA_STEPS (+EXTRA_STEPS_SMALL up to
    SMALL_MODULES modules, where that tree is also rebuilt by a nested pilot, see
    `_PilotBuilder`) and (small instances) two numbers of
    candidate splits per node, sharing one `_SplitCache`. Up to PILOT_MAX_MODULES modules
    the PILOT_TREES cheapest per step count are rebuilt by the pilot method
    (`_PilotBuilder`: at every node the PILOT_OPTIONS best-scored options are completed
    greedily and the cheapest completed one is taken, which sees the detours below the
    node that the score does not). The POLISH cheapest greedy trees and every pilot tree per
    step count get a pairwise-swap local search over which module sits on which cell (exact
    total; only the docks touching the two cells change) with a few seeded random kicks.
    Then the step trade: step counts whose plan flies more than DISTANCE_GOAL x
    the reference are passed over while a count that meets it exists, and from the fewest
    steps left each step more is taken only if it saves STEP_TRADE of the distance
    (`choose_steps`).
    `StepTrade` lets the caller cap the budgets, set that charge and the goal
    (`modquad-gcs plan --max-steps N --step-trade PCT --distance-goal R`); the metrics record
    the least distance found per step count (`distance_by_steps`) so the trade is visible.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from itertools import islice, pairwise

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree

from planner.assembly import (
    MetaModule,
    ProgressFn,
    Split,
    assemble,
    candidate_splits,
    lower_bound_steps,
    plan_assembly,
    tree_to_plan,
)
from planner.assignment import (
    Placement,
    RootPlacement,
    assign_fixing,
    best_root_placements,
    cell_positions,
    reference_placement,
)
from planner.distance_model import total_distance_m
from planner.errors import InputError, PlanningError
from planner.geometry import Cell, Direction, neighbours
from planner.master import orient_master, select_master
from planner.plan import DEFAULT_MODULE_WIDTH_M, Plan, Point
from planner.shapes import Shape

STRATEGIES = ("assign", "path")
EXTRA_STEPS = 2  # budgets tried above the steps planner's count
EXTRA_STEPS_SMALL = 3  # up to SMALL_MODULES (the depth binds most there; trees are cheap)
EXTRA_STEPS_LARGE = 1  # above LARGE_MODULES (each tree there takes seconds)
# One more docking step must save 3 % of the distance: a step costs every module a stage and a
# camera approach (tens of seconds) and is one more dock that can fail, while 3 % of the
# distance is under a metre per module on the benchmark's 50 m box (benchmarks/distance.py
# measured 1 %, 2 %, 3 %: 3 % keeps 15/15 within the goal at +1 step median, 1 % at +2).
STEP_TRADE = 0.03
DISTANCE_GOAL = 1.10  # fewer steps than needed to fly within 1.10 x the reference: not taken
SMALL_MODULES = 32
ROOT_CANDIDATES = 3  # final-master choices tried (1 above LARGE_MODULES)
ROOT_POOL = 12  # cheapest attainable placements found (the final master's are among them)
LARGE_MODULES = 300
SPLITS_SMALL = (24, 64)  # candidate splits scored per node (most balanced first), per tree
VARIANTS_MAX_MODULES = 48  # beyond, only the last of SPLITS_SMALL
SPLITS_LARGE = 8
HUB_CANDIDATES = 48  # hub modules tried per split: the members nearest the master
VM_CANDIDATES = 3  # docking-master cells tried per split: the contact line's middle ones
SWAP_ALL_PAIRS_MAX = 48  # up to this many modules every pair is tried; beyond, neighbours
SWAP_NEIGHBOURS = 12
SWAP_PASSES = 12
EPS = 1e-9
KICKS_SMALL = 10  # iterated local search restarts (up to KICKS_SMALL_MAX_MODULES modules)
KICKS_SMALL_MAX_MODULES = 64
KICKS_LARGE = 0
POLISH = 4  # trees per step count that get the swap search (the cheapest as built)
KICK_SWAPS = 3
PILOT_MAX_MODULES = 64  # beyond, greedy trees only
PILOT_TREES = 2  # greedy trees per step count rebuilt with the pilot builder
PILOT_TREES_MEDIUM = 1  # above VARIANTS_MAX_MODULES (measured: the same plans, 2/3 the CPU)
PILOT_OPTIONS = 8  # options completed per node by the pilot builder
PILOT_MIN_CELLS = 3  # smaller nodes: greedy (a 2-cell node has one option anyway)
# Up to SMALL_MODULES, the cheapest greedy tree of the largest budget is also rebuilt by a
# nested pilot: each node completes its 16 best options with the pilot (8 options each,
# greedy below). About 8 s of CPU at 24 modules; 16/4 and 12/6 were measured too (5-6 s,
# bridge24 seed 1 stays at 1.109 with them, 1.096 with 16/8).
NESTED_PILOT_OPTIONS = (16, PILOT_OPTIONS)


@dataclass(frozen=True)
class StepTrade:
    """What the caller accepts in docking steps for less distance.

    `max_steps`: no plan with more docking steps (None: the budgets stop `_extra_steps` above
    the steps planner's count; a larger cap does not raise that). `per_step`: the fraction of the distance one more step must
    save to be taken (0: the least distance found at any step count). `goal`: step counts
    whose distance exceeds goal x the reference are not taken while some count meets it."""

    max_steps: int | None = None
    per_step: float = STEP_TRADE
    goal: float = DISTANCE_GOAL

    def __post_init__(self) -> None:
        # Worded for `--max-steps`, `--step-trade PCT`, `--distance-goal`, which pass through.
        if self.max_steps is not None and self.max_steps < 1:
            raise InputError(f"max steps {self.max_steps}: must be at least 1")
        if not (math.isfinite(self.per_step) and 0.0 <= self.per_step <= 1.0):
            raise InputError(f"step trade {self.per_step * 100:g} %: must be from 0 to 100 %")
        if not (math.isfinite(self.goal) and self.goal >= 1.0):
            raise InputError(f"distance goal {self.goal:g}: must be a ratio of 1 or more")


def plan_distance(
    shape: Shape,
    starts: Mapping[int, Point] | None,
    progress: ProgressFn | None = None,
    strategy: str = "assign",
    width: float = DEFAULT_MODULE_WIDTH_M,
    trade: StepTrade = StepTrade(),
) -> Plan:
    """A distance-minimal plan: module id i (from `starts`) ends on the cell it is given;
    `trade` caps the step budgets and prices a step."""
    if starts is None:
        raise InputError("algorithm 'distance' needs start positions (--starts STARTS.json)")
    if strategy not in STRATEGIES:
        raise InputError(f"unknown distance strategy {strategy!r} ({', '.join(STRATEGIES)})")
    if strategy == "path" and trade != StepTrade():
        raise InputError(
            "the paper's path strategy has no step budget (max steps, step trade, distance goal)"
        )
    started = time.perf_counter()
    cells = shape.sorted_cells()
    n = len(cells)
    points = np.array([starts[i] for i in range(1, n + 1)], dtype=float)
    if progress:
        progress("reference placement", 0.0)
    reference = reference_placement(points, cells, width)
    offsets = cell_positions(cells, width)
    placements = best_root_placements(points, offsets, ROOT_POOL, near=reference.translation)
    by_steps: dict[int, tuple[float, Plan]] = {}
    if n == 1:
        plan = _single(cells, points, width)
    elif strategy == "path":
        plan = _path_strategy(cells, points, width)
    else:
        roots = _root_candidates(cells, points, offsets, placements, reference)
        by_steps = _assign_strategy(cells, points, width, roots, trade, progress)
        totals = {steps: total for steps, (total, _) in by_steps.items()}
        plan = by_steps[choose_steps(totals, trade, reference.cost_m)][1]
    total = total_distance_m(plan)
    assert total is not None
    # The plan's own placement with straight flights bounds both references from above
    # (the attainable one is exact only up to EXACT_ROOTS_MAX modules).
    own = _own_placement_cost(plan, points, cells, width)
    reference_m = min(reference.cost_m, own)
    attainable_m = min(placements[0].placement.cost_m, own)
    plan.metrics = {
        "docking_steps": plan.docking_steps,
        "lower_bound_steps": lower_bound_steps(n),
        "total_distance_m": total,
        "reference_distance_m": round(reference_m, 6),
        "distance_ratio": _ratio(total, reference_m),
        "placement_reference_m": round(attainable_m, 6),
        "placement_ratio": _ratio(total, attainable_m),
        "strategy": strategy,
        "planning_time_s": round(time.perf_counter() - started, 4),
    }
    if by_steps:  # the trade the step budget offered: least distance found per step count
        plan.metrics["distance_by_steps"] = {
            str(steps): round(total, 6) for steps, (total, _) in sorted(by_steps.items())
        }
    return plan


def _ratio(total: float, reference: float) -> float:
    return round(total / reference, 6) if reference > 0 else 1.0


# ---------------------------------------------------------------- shared pieces


def _with_starts(plan: Plan, points: np.ndarray) -> Plan:
    for module in plan.modules:
        module.start = tuple(float(v) for v in points[module.id - 1])  # type: ignore[assignment]
    return plan


def _own_placement_cost(plan: Plan, points: np.ndarray, cells: list[Cell], width: float) -> float:
    """Straight-line cost with the plan's own final placement and the optimal assignment."""
    master = plan.module(plan.master)
    offsets = cell_positions(cells, width)
    index = {c: k for k, c in enumerate(cells)}
    translation = points[master.id - 1] - offsets[index[master.cell]]
    placed = assign_fixing(points, offsets, translation, master.id - 1, index[master.cell])
    return placed.cost_m


def _single(cells: list[Cell], points: np.ndarray, width: float) -> Plan:
    heading = orient_master(cells, cells[0])
    plan = tree_to_plan(MetaModule(frozenset(cells), cells[0]), cells, cells[0], heading)
    plan.algorithm = "distance"
    plan.module_width_m = width
    return _with_starts(plan, points)


def _master_cells(cells: list[Cell]) -> set[Cell]:
    cell_set = set(cells)
    return {c for c in cells if any(nb not in cell_set for nb in neighbours(c))}


class _Tree:
    """The docking tree of a split tree: each docking master's parent master and weight."""

    def __init__(self, root: MetaModule, index: Mapping[Cell, int]) -> None:
        n = len(index)
        self.parent = np.full(n, -1)
        self.weight = np.zeros(n)
        self.children: list[list[int]] = [[] for _ in range(n)]
        stack = [root]
        while stack:
            node = stack.pop()
            if node.split is None or node.docking is None or node.waiting is None:
                continue
            v, m = index[node.split.docking_master], index[node.master]
            self.parent[v] = m
            self.weight[v] = len(node.split.docking)
            self.children[m].append(v)
            stack += [node.docking, node.waiting]

    def cost(self, x: np.ndarray) -> float:
        has = self.parent >= 0
        diff = x[has] - x[self.parent[has]]
        return float((self.weight[has] * np.sqrt((diff * diff).sum(axis=1))).sum())

    def incident(self, c: int) -> list[tuple[int, int, float]]:
        """Edges (child, parent, weight) touching cell index c."""
        edges = [(k, c, self.weight[k]) for k in self.children[c]]
        if self.parent[c] >= 0:
            edges.append((c, int(self.parent[c]), self.weight[c]))
        return edges


# ---------------------------------------------------------------- strategy "assign"


class _Assignment:
    """Modules on cells and the implied translations x(c) = start - w*cell."""

    def __init__(self, points: np.ndarray, offsets: np.ndarray, cell_of_module: np.ndarray):
        self.points = points
        self.offsets = offsets
        self.module_at = np.empty(len(points), dtype=int)
        self.module_at[cell_of_module] = np.arange(len(points))
        self.x = points[self.module_at] - offsets

    def copy(self) -> _Assignment:
        other = object.__new__(_Assignment)
        other.points, other.offsets = self.points, self.offsets
        other.module_at, other.x = self.module_at.copy(), self.x.copy()
        return other

    def swap(self, a: int, b: int) -> None:
        self.module_at[a], self.module_at[b] = self.module_at[b], self.module_at[a]
        self.x[a] = self.points[self.module_at[a]] - self.offsets[a]
        self.x[b] = self.points[self.module_at[b]] - self.offsets[b]

    def cell_of_module(self) -> np.ndarray:
        cell_of = np.empty(len(self.module_at), dtype=int)
        cell_of[self.module_at] = np.arange(len(self.module_at))
        return cell_of


@dataclass(frozen=True)
class _Option:
    """A split of a node, the module group that goes to its docking part and that part's hub."""

    score: float
    order: int
    split: Split
    group: np.ndarray  # module indices of the docking part (the hub included)
    hub: int  # module index on split.docking_master


@dataclass(frozen=True)
class _Candidate:
    """A split as the builder scores it: part centroids and docking-master cells in metres."""

    split: Split
    docking_shift: np.ndarray  # w * (centroid of D, 0)
    waiting_shift: np.ndarray
    contacts: list[tuple[Split, np.ndarray]]  # (split with that vm and tag, w * (vm, 0))


class _SplitCache:
    """Candidate splits and feasibility per (cells, master, budget), shared by the builders of
    one instance (different final masters and budgets visit many of the same parts)."""

    def __init__(self, width: float, count: int) -> None:
        self.width = width
        self.count = count
        self.split_memo: dict[tuple[frozenset[Cell], Cell, int], list[_Candidate]] = {}
        self.feasible_memo: dict[tuple[frozenset[Cell], Cell, int], bool] = {}

    def splits(self, cells: frozenset[Cell], master: Cell, budget: int) -> list[_Candidate]:
        key = (cells, master, budget)
        if key not in self.split_memo:
            found = islice(candidate_splits(cells, master, 2 ** (budget - 1)), self.count)
            self.split_memo[key] = [self._candidate(split) for split in found]
        return self.split_memo[key]

    def _candidate(self, split: Split) -> _Candidate:
        contacts = [
            (
                Split(split.docking, split.waiting, split.direction, vm, tag),
                self._shift(vm),
            )
            for vm, tag in _contact_cells(split)[:VM_CANDIDATES]
        ]
        return _Candidate(
            split,
            self._shift(_centroid(split.docking)),
            self._shift(_centroid(split.waiting)),
            contacts,
        )

    def _shift(self, cell: tuple[float, float]) -> np.ndarray:
        return self.width * np.array([cell[0], cell[1], 0.0])

    def feasible(self, cells: frozenset[Cell], master: Cell, budget: int) -> bool:
        if len(cells) == 1:
            return True
        if lower_bound_steps(len(cells)) > budget:
            return False
        key = (cells, master, budget)
        if key not in self.feasible_memo:
            tree = assemble(cells, master, Direction.PX, budget)
            self.feasible_memo[key] = tree is not None
        return self.feasible_memo[key]


class _GroupBuilder:
    """Top-down split tree that also decides which modules form each part.

    At a node (cells, master cell, member modules, master module m) every candidate split D|W
    and docking-master cell vm is scored with every hub module h (the module that will sit on
    vm): the modules of D are h and the |D| - 1 members for which flying to h and then with
    h's part to m is cheapest compared with flying straight to m,
        cost_i(h) = |xD_i - x_h| + |x_h - x_m| - |xW_i - x_m|,
    where xD_i / xW_i place module i on the centroid of D / W (its cell is not decided yet).
    The option with the least sum (plus the straight cost of W) whose parts fit the budget is
    taken, and both parts are built the same way. So a part forms at a hub lying between its
    members and the master, and the members fly almost straight (see the module docstring).
    """

    def __init__(
        self,
        cells: list[Cell],
        points: np.ndarray,
        width: float,
        splits: int,
        cache: _SplitCache,
    ) -> None:
        self.index = {c: k for k, c in enumerate(cells)}
        self.points = points
        self.width = width
        self.splits_per_node = splits
        self.cache = cache  # shared by the builders of one instance
        self.cell_of_module = np.full(len(points), -1)

    def _shifted(self, modules: np.ndarray, cell: tuple[float, float]) -> np.ndarray:
        return self.points[modules] - self.width * np.array([cell[0], cell[1], 0.0])

    def options(
        self, cells: frozenset[Cell], master: Cell, members: np.ndarray, m: int, budget: int
    ) -> list[_Option]:
        others = members[members != m]
        points = self.points[others]
        x_m = self._shifted(np.array([m]), master)[0]
        # Hubs worth trying lie near the master (a hub far out costs its whole part a detour).
        near = np.argsort(np.linalg.norm(points - x_m, axis=1), kind="stable")
        hub_rows = np.sort(near[:HUB_CANDIDATES])
        hubs = others[hub_rows]
        hub_points = points[hub_rows]
        rows = np.arange(len(hubs))
        scored: list[_Option] = []
        for candidate in self.cache.splits(cells, master, budget)[: self.splits_per_node]:
            k = len(candidate.split.docking)
            x_d = points - candidate.docking_shift
            straight_w = np.linalg.norm(points - candidate.waiting_shift - x_m, axis=1)
            base = float(straight_w.sum())
            for variant, vm_shift in candidate.contacts:
                x_h = hub_points - vm_shift
                hop = np.linalg.norm(x_h - x_m, axis=1)
                via = np.linalg.norm(x_d[None, :, :] - x_h[:, None, :], axis=2)
                cost = via + (hop[:, None] - straight_w[None, :])
                # The hub itself sits on vm (its own x_h), not on D's centroid.
                cost[rows, hub_rows] = -np.inf
                # The k smallest per row (unordered): the hub (-inf) and k - 1 more.
                smallest = np.partition(cost, k - 1, axis=1)[:, :k]
                others_sum = np.where(np.isfinite(smallest), smallest, 0.0).sum(axis=1)
                sums = others_sum + hop - straight_w[hub_rows]
                best = int(np.argmin(sums))
                group = np.sort(others[np.argpartition(cost[best], k - 1)[:k]])
                score = float(sums[best]) + base
                scored.append(_Option(score, len(scored), variant, group, int(hubs[best])))
        scored.sort(key=lambda o: (o.score, o.order))
        return scored

    def build(
        self, cells: frozenset[Cell], master: Cell, members: np.ndarray, m: int, budget: int
    ) -> tuple[float, MetaModule] | None:
        """(exact cost of the node's docks, the node's tree) from the best-scored option whose
        parts fit the budget; records each module's cell in `cell_of_module`."""
        if len(cells) == 1:
            self.cell_of_module[m] = self.index[master]
            return 0.0, MetaModule(cells, master)
        for option in self.feasible_options(cells, master, members, m, budget):
            built = self.complete(cells, master, members, m, budget, option)
            if built is not None:
                return built
        return None

    def feasible_options(
        self, cells: frozenset[Cell], master: Cell, members: np.ndarray, m: int, budget: int
    ) -> Iterator[_Option]:
        """The options best-scored first whose two parts fit budget - 1 steps."""
        for option in self.options(cells, master, members, m, budget):
            split = option.split
            if self.cache.feasible(
                split.docking, split.docking_master, budget - 1
            ) and self.cache.feasible(split.waiting, master, budget - 1):
                yield option

    def complete(
        self,
        cells: frozenset[Cell],
        master: Cell,
        members: np.ndarray,
        m: int,
        budget: int,
        option: _Option,
    ) -> tuple[float, MetaModule] | None:
        """The node split by `option`, both parts built by `build`."""
        split = option.split
        rest = np.setdiff1d(members, option.group, assume_unique=True)
        docking = self.build(
            split.docking, split.docking_master, option.group, option.hub, budget - 1
        )
        waiting = self.build(split.waiting, master, rest, m, budget - 1)
        if docking is None or waiting is None:
            return None  # only if a feasibility check was optimistic
        hop = self._shifted(np.array([option.hub]), split.docking_master)[0]
        hop -= self._shifted(np.array([m]), master)[0]
        cost = len(split.docking) * float(np.linalg.norm(hop)) + docking[0] + waiting[0]
        steps = 1 + max(docking[1].steps, waiting[1].steps)
        return cost, MetaModule(cells, master, split, docking[1], waiting[1], steps)


class _PilotBuilder(_GroupBuilder):
    """The pilot method over `_GroupBuilder`: at every node of PILOT_MIN_CELLS or more, the
    PILOT_OPTIONS best-scored feasible options are each completed greedily and the one whose
    completed tree costs least (exact) is taken; its parts are then built the same way.

    Never costlier than the greedy tree (before the swap search): the greedy choice is among
    those completed (unless PILOT_OPTIONS completions fail first, never seen), and by
    induction each part's pilot tree costs at most its greedy one. Should a pilot tree not
    come out at all, the greedy trees still stand (`_pilot_trees` skips it).
    The greedy score sees only the node's own dock and straight flights below; completing
    the options sees the detours of every dock below too (measured: 1.145 -> 1.077 on
    random25_branchy_s1 seed 1 at 7 steps).

    `options` per level nests it: with (16, 8) each node completes its 16 best options by
    the pilot of 8 (greedy below that); by the same induction never costlier than the pilot
    of 8, whose choice is among the 16 completed."""

    def __init__(
        self,
        cells: list[Cell],
        points: np.ndarray,
        width: float,
        splits: int,
        cache: _SplitCache,
        options: tuple[int, ...] = (PILOT_OPTIONS,),
    ) -> None:
        super().__init__(cells, points, width, splits, cache)
        self.options_per_level = options
        self.level = 0  # completions under way above this node (0: the tree being built)

    def build(
        self, cells: frozenset[Cell], master: Cell, members: np.ndarray, m: int, budget: int
    ) -> tuple[float, MetaModule] | None:
        if self.level >= len(self.options_per_level) or len(cells) < PILOT_MIN_CELLS:
            return super().build(cells, master, members, m, budget)
        best: tuple[float, _Option] | None = None
        options = self.feasible_options(cells, master, members, m, budget)
        for option in islice(options, self.options_per_level[self.level]):
            self.level += 1
            try:
                built = self.complete(cells, master, members, m, budget, option)
            finally:
                self.level -= 1
            if built is not None and (best is None or built[0] < best[0]):
                best = (built[0], option)
        if best is None:
            return None
        # The members' cells are written again by this last build (pilot below).
        return self.complete(cells, master, members, m, budget, best[1])


def _centroid(cells: frozenset[Cell]) -> tuple[float, float]:
    return (sum(c[0] for c in cells) / len(cells), sum(c[1] for c in cells) / len(cells))


def _contact_cells(split: Split) -> list[tuple[Cell, Cell]]:
    """(vm, tag) pairs of the split, the contact line's middle first (as assembly does)."""
    dx, dy = split.direction.vector
    px, py = -dy, dx
    pairs = [(c, (c[0] + dx, c[1] + dy)) for c in split.docking]
    pairs = [p for p in pairs if p[1] in split.waiting]
    across = [p[0][0] * px + p[0][1] * py for p in pairs]
    middle = (min(across) + max(across)) / 2
    order = sorted(range(len(pairs)), key=lambda i: (abs(across[i] - middle), across[i]))
    return [pairs[i] for i in order]


def _swap_partners(points: np.ndarray) -> list[list[int]] | None:
    """Per module index the module indices worth swapping with (None: all pairs)."""
    n = len(points)
    if n <= SWAP_ALL_PAIRS_MAX:
        return None
    k = min(n, SWAP_NEIGHBOURS + 1)
    _, near = cKDTree(points).query(points, k=k)
    return [row[1:] for row in near]


class _SwapSearch:
    """Pairwise swaps of the modules on two cells of a fixed tree while the exact total falls.

    Swapping the modules on cells a and b changes only the docks touching a or b, so each try
    costs O(degree); plain floats (math.dist) since numpy is slow on 3-vectors.
    """

    def __init__(self, tree: _Tree, root: int, partners: list[list[int]] | None) -> None:
        n = len(tree.parent)
        self.adjacent: list[list[tuple[int, float]]] = [[] for _ in range(n)]
        for child in range(n):
            parent = int(tree.parent[child])
            if parent >= 0:
                weight = float(tree.weight[child])
                self.adjacent[child].append((parent, weight))
                self.adjacent[parent].append((child, weight))
        self.root = root
        self.partners = partners

    def run(self, assignment: _Assignment) -> None:
        points = assignment.points.tolist()
        offsets = assignment.offsets.tolist()
        module_at = assignment.module_at.tolist()
        cell_of = assignment.cell_of_module().tolist()
        x = assignment.x.tolist()
        n = len(module_at)
        for _ in range(SWAP_PASSES):
            improved = False
            for a in range(n):
                if a == self.root:
                    continue
                if self.partners is None:
                    others: Iterable[int] = range(a + 1, n)
                else:
                    others = [cell_of[m] for m in self.partners[module_at[a]]]
                for b in others:
                    if b == self.root or b == a:
                        continue
                    xa = _minus(points[module_at[b]], offsets[a])
                    xb = _minus(points[module_at[a]], offsets[b])
                    gain = self._local(a, b, x[a], x[b], x) - self._local(a, b, xa, xb, x)
                    if gain > EPS:
                        module_at[a], module_at[b] = module_at[b], module_at[a]
                        cell_of[module_at[a]], cell_of[module_at[b]] = a, b
                        x[a], x[b] = xa, xb
                        improved = True
            if not improved:
                break
        assignment.module_at[:] = module_at
        assignment.x[:] = np.asarray(x)

    def _local(self, a: int, b: int, xa: list[float], xb: list[float], x: list) -> float:
        """The docks touching a or b, with a at xa and b at xb."""
        total = 0.0
        for other, weight in self.adjacent[a]:
            total += weight * math.dist(xa, xb if other == b else x[other])
        for other, weight in self.adjacent[b]:
            if other != a:
                total += weight * math.dist(xb, x[other])
        return total


def _minus(p: list[float], q: list[float]) -> list[float]:
    return [p[0] - q[0], p[1] - q[1], p[2] - q[2]]


def _iterated_local_search(
    tree: _Tree, assignment: _Assignment, root: int, partners: list[list[int]] | None
) -> _Assignment:
    """Local search, then KICKS times: a few random swaps (a fixed seed: plans are
    reproducible) and local search again, keeping the result when the total falls. Escapes
    the optimum where a far module holds a hub cell that a near module should hold."""
    search = _SwapSearch(tree, root, partners)
    search.run(assignment)
    n = len(assignment.x)
    if n < 4:
        return assignment
    kicks = KICKS_SMALL if n <= KICKS_SMALL_MAX_MODULES else KICKS_LARGE
    rng = np.random.default_rng(n)
    best_cost = tree.cost(assignment.x)
    movable = np.array([c for c in range(n) if c != root])
    for _ in range(kicks):
        trial = assignment.copy()
        for _ in range(KICK_SWAPS):
            a, b = rng.choice(movable, size=2, replace=False)
            trial.swap(int(a), int(b))
        search.run(trial)
        cost = tree.cost(trial.x)
        if cost < best_cost - EPS:
            assignment, best_cost = trial, cost
    return assignment


def _root_candidates(
    cells: list[Cell],
    points: np.ndarray,
    offsets: np.ndarray,
    placements: list[RootPlacement],
    reference: Placement,
) -> list[tuple[int, int]]:
    """(module index, cell index) pairs for the final master, cheapest placement first.

    The final structure ends where its master started, so the straight-line cost of that
    placement bounds the plan from below; the master needs a cell with a free face.
    """
    count = 1 if len(cells) > LARGE_MODULES else ROOT_CANDIDATES
    master_cells = _master_cells(cells)
    allowed = {k for k, c in enumerate(cells) if c in master_cells}
    chosen = [p for p in placements if p.cell in allowed][:count]
    if not chosen:
        chosen = best_root_placements(points, offsets, count, allowed, reference.translation)
    return [(p.module, p.cell) for p in chosen]


def _assign_strategy(
    cells: list[Cell],
    points: np.ndarray,
    width: float,
    roots: list[tuple[int, int]],
    trade: StepTrade,
    progress: ProgressFn | None,
) -> dict[int, tuple[float, Plan]]:
    """The least-distance plan found per docking step count, with its distance."""
    n = len(cells)
    offsets = cell_positions(cells, width)
    base_steps = plan_assembly(Shape(frozenset(cells))).docking_steps
    extra_steps = _extra_steps(n)
    if trade.max_steps is not None:
        if trade.max_steps < base_steps:
            raise InputError(
                f"max steps {trade.max_steps}: the planner needs {base_steps} docking steps "
                f"for this shape (the steps planner's count)"
            )
        extra_steps = min(extra_steps, trade.max_steps - base_steps)
    variants = _split_variants(n)
    cache = _SplitCache(width, max(variants))
    built: dict[int, list[_Built]] = {}
    budgets = range(base_steps, base_steps + extra_steps + 1)
    tries = [(b, r, splits) for b in budgets for r in roots for splits in variants]
    for done, (budget, (module, cell), splits) in enumerate(tries):
        if progress:
            progress("distance search", done / (len(tries) + 1))
        found = _build_for_root(
            _GroupBuilder(cells, points, width, splits, cache), offsets, module, cell, budget
        )
        if found is not None:
            built.setdefault(found.root.steps, []).append(found)
    if not built:
        raise PlanningError("no distance plan found within the step budgets (planner bug)")
    if progress:
        progress("swapping modules", len(tries) / (len(tries) + 1))
    # The swap search is the slow part: only the POLISH best greedy trees per step count get
    # it, and every pilot tree (cheaper as built, but the swaps do not keep that order).
    chosen = {steps: sorted(found, key=lambda b: b.cost)[:POLISH] for steps, found in built.items()}
    if n <= PILOT_MAX_MODULES:
        per_steps = PILOT_TREES if n <= VARIANTS_MAX_MODULES else PILOT_TREES_MEDIUM
        for pilot in _pilot_trees(built, cells, points, offsets, width, cache, per_steps):
            chosen.setdefault(pilot.root.steps, []).append(pilot)
    partners = _swap_partners(points)
    best_by_budget: dict[int, tuple[float, Plan]] = {}
    for steps, candidates in chosen.items():
        polished = [_polish(cells, width, b, partners) for b in candidates]
        best_by_budget[steps] = min(polished, key=lambda p: p[0])
    return best_by_budget


def _extra_steps(n: int) -> int:
    """Budgets tried above the steps planner's count (the depth binds most on small shapes,
    where trees are cheap; above LARGE_MODULES each tree takes seconds)."""
    if n > LARGE_MODULES:
        return EXTRA_STEPS_LARGE
    return EXTRA_STEPS_SMALL if n <= SMALL_MODULES else EXTRA_STEPS


def _split_variants(n: int) -> tuple[int, ...]:
    """Candidate splits per node, one tree per entry: the estimate is greedy, and on small
    instances trees from two different numbers of candidates differ by a few per cent either
    way (measured on the benchmark), so both are built and the cheaper kept."""
    if n > LARGE_MODULES:
        return (SPLITS_LARGE,)
    return SPLITS_SMALL if n <= VARIANTS_MAX_MODULES else SPLITS_SMALL[-1:]


def choose_steps(totals: Mapping[int, float], trade: StepTrade, reference_m: float) -> int:
    """The step count the trade takes, given the least distance found per count: from the
    fewest steps whose distance meets the goal (the fewest found when none does), the least
    distance with each step above them counted as `trade.per_step` more, so one more step is
    taken only when it saves that much. (Comparing every step count with the least-distance
    plan instead, as once, could take a plan two steps shorter within 2 % of it while the
    plan one step shorter was clearly better than that one.)"""
    within = [steps for steps, total in totals.items() if total <= trade.goal * reference_m]
    fewest = min(within or totals)

    def charged(steps: int) -> tuple[float, int]:
        return totals[steps] * (1 + trade.per_step) ** (steps - fewest), steps

    return min((steps for steps in totals if steps >= fewest), key=charged)


@dataclass
class _Built:
    """A split tree with the module assignment its builder chose, before the swap search."""

    root: MetaModule
    tree: _Tree
    assignment: _Assignment
    root_module: int
    root_cell: int
    budget: int
    splits: int
    cost: float


def _build_for_root(
    builder: _GroupBuilder, offsets: np.ndarray, root_module: int, root_cell: int, budget: int
) -> _Built | None:
    cells = list(builder.index)
    everyone = np.arange(len(cells))
    built = builder.build(frozenset(cells), cells[root_cell], everyone, root_module, budget)
    if built is None:
        return None
    root = built[1]
    assignment = _Assignment(builder.points, offsets, builder.cell_of_module)
    tree = _Tree(root, builder.index)
    cost = tree.cost(assignment.x)
    return _Built(
        root, tree, assignment, root_module, root_cell, budget, builder.splits_per_node, cost
    )


def _pilot_trees(
    built: dict[int, list[_Built]],
    cells: list[Cell],
    points: np.ndarray,
    offsets: np.ndarray,
    width: float,
    cache: _SplitCache,
    per_steps: int,
) -> list[_Built]:
    """The `per_steps` cheapest greedy trees per step count rebuilt by the pilot builder
    (each costs about PILOT_OPTIONS times its depth greedy trees, so not all of them), and up
    to SMALL_MODULES the cheapest greedy tree of the largest budget by the nested pilot."""
    rebuilds = [
        (b, (PILOT_OPTIONS,))
        for steps in sorted(built)
        for b in sorted(built[steps], key=lambda b: b.cost)[:per_steps]
    ]
    if len(cells) <= SMALL_MODULES:
        everything = [b for found in built.values() for b in found]
        top = max(b.budget for b in everything)
        deepest = min((b for b in everything if b.budget == top), key=lambda b: b.cost)
        rebuilds.append((deepest, NESTED_PILOT_OPTIONS))
    pilots = []
    for b, options in rebuilds:
        builder = _PilotBuilder(cells, points, width, b.splits, cache, options)
        found = _build_for_root(builder, offsets, b.root_module, b.root_cell, b.budget)
        if found is not None:
            pilots.append(found)
    return pilots


def _polish(
    cells: list[Cell], width: float, built: _Built, partners: list[list[int]] | None
) -> tuple[float, Plan]:
    """Swap search on the built tree, then the plan (ids = module index + 1)."""
    assignment = _iterated_local_search(
        built.tree, built.assignment.copy(), built.root_cell, partners
    )
    master = cells[built.root_cell]
    order = [cells[k] for k in assignment.cell_of_module()]
    heading = orient_master(cells, master)
    plan = tree_to_plan(built.root, order, master, heading, algorithm="distance")
    plan.module_width_m = width
    return built.tree.cost(assignment.x), _with_starts(plan, built.assignment.points)


# ---------------------------------------------------------------- strategy "path" (paper)


def hamiltonian_path(points: np.ndarray) -> list[int]:
    """A short Hamiltonian path over the points: Christofides' tour minus its longest edge."""
    n = len(points)
    if n <= 2:
        return list(range(n))
    graph = nx.Graph()
    for i in range(n):
        for j in range(i + 1, n):
            graph.add_edge(i, j, weight=float(np.linalg.norm(points[i] - points[j])))
    path = nx.approximation.traveling_salesman_problem(
        graph, weight="weight", cycle=False, method=nx.approximation.christofides
    )
    return [int(v) for v in path]


class _PathSplitter:
    def __init__(self, points: np.ndarray) -> None:
        self.points = points
        self.cell_of_module: dict[int, Cell] = {}

    def edge(self, a: int, b: int) -> float:
        return float(np.linalg.norm(self.points[a] - self.points[b]))

    def cuts(self, segment: list[int], master: int) -> list[tuple[list[int], list[int], int]]:
        """(docking, waiting, virtual master) per cut, most balanced by path length first."""
        lengths = [self.edge(a, b) for a, b in pairwise(segment)]
        total = sum(lengths)
        j = segment.index(master)
        options = []
        prefix = 0.0
        for k in range(1, len(segment)):
            left, right = segment[:k], segment[k:]
            left_len, right_len = prefix, total - prefix - lengths[k - 1]
            prefix += lengths[k - 1]
            if j < k:
                options.append((abs(left_len - right_len), right, left, segment[k]))
            else:
                options.append((abs(left_len - right_len), left, right, segment[k - 1]))
        options.sort(key=lambda o: o[0])
        return [(d, w, vm) for _, d, w, vm in options]

    def split(
        self, cells: frozenset[Cell], master_cell: Cell, segment: list[int], master: int
    ) -> MetaModule:
        if len(segment) == 1:
            self.cell_of_module[segment[0]] = master_cell
            return MetaModule(cells, master_cell)
        by_size: dict[int, Split] = {}
        for split in candidate_splits(cells, master_cell):
            by_size.setdefault(len(split.docking), split)
        for docking, waiting, vm in self.cuts(segment, master):
            target = by_size.get(len(docking))
            if target is None:
                continue
            d_node = self.split(target.docking, target.docking_master, docking, vm)
            w_node = self.split(target.waiting, master_cell, waiting, master)
            steps = 1 + max(d_node.steps, w_node.steps)
            return MetaModule(cells, master_cell, target, d_node, w_node, steps)
        raise PlanningError(f"no path cut fits a split of {len(cells)} cells (planner bug)")


def _path_strategy(cells: list[Cell], points: np.ndarray, width: float) -> Plan:
    path = hamiltonian_path(points)
    centre = np.median(points, axis=0)
    root = int(np.argmin(np.linalg.norm(points - centre, axis=1)))
    master_cell = select_master(cells)
    splitter = _PathSplitter(points)
    tree = splitter.split(frozenset(cells), master_cell, path, root)
    order = [splitter.cell_of_module[i] for i in range(len(cells))]
    heading = orient_master(cells, master_cell)
    plan = tree_to_plan(tree, order, master_cell, heading, algorithm="distance")
    plan.module_width_m = width
    return _with_starts(plan, points)


def path_length(points: np.ndarray, path: list[int]) -> float:
    return sum(math.dist(points[a], points[b]) for a, b in pairwise(path))
