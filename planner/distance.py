"""Distance-minimal assembly (paper Sec. III-C, Algorithm 2, and a stronger default).

Cost structure (planner/distance_model.py). A component always sits where its master is: the
master of a meta-module never moves while that meta-module is assembled, and a dock moves the
docking part so that its docking master vm lands next to the tag module. Writing
x(c) = start(module on cell c) - w*cell c (3-D, z = start height) for every cell, the part
whose docking master is v flies |x(v) - x(m)| where m is the master it docks onto, so

    total = sum over docks of |D| * |x(vm) - x(m)|

and the final structure ends where the final master started. The reference
(planner/assignment.py) is the best placement and straight flights: sum |x(c) - T|.

Strategies:
  - "path" (the paper): a short Hamiltonian path over the starts (networkx Christofides, the
    longest edge of the tour dropped), split recursively into contiguous parts balanced by
    path length whose sizes fit a valid split of the target; the module whose path edge was
    cut becomes the docking part's virtual master (and takes the split's docking-master cell).
    No step budget.
  - "assign" (default): the final master and its cell are picked from the reference
    placement (the module whose implied translation is nearest the best one), the other
    modules get their optimal cells for that placement (linear_sum_assignment), then a split
    tree within a step budget is built top-down over the TARGET cells, choosing at every node
    the split and docking-master cell with the smallest estimate
    |D| * |x(vm) - x(m)| + sum_D |x - x(vm)| + sum_W |x - x(m)| (the dock plus straight
    gathering inside each part) among splits whose parts still fit the budget. Then a
    pairwise-swap local search over which module sits on which cell lowers the exact total
    (only the docks touching the two cells change), and the tree is rebuilt for the improved
    assignment; the best of those rounds is kept. Budgets from the steps planner's count up to
    +EXTRA_STEPS are tried and the plan with the least distance wins, except that a plan with
    fewer steps is preferred while it is within STEP_TRADE of the best distance.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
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
    assign_fixing,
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
STEP_TRADE = 0.02  # one more docking step must save more than 2 % of the distance
ROOT_CANDIDATES = 3  # final-master choices tried (1 above LARGE_MODULES)
ROOT_POOL_MAX = 4096  # (module, cell) pairs whose placement cost is computed exactly
ROOT_POOL_LARGE = 16
LARGE_MODULES = 300
SPLITS_SMALL = 64  # candidate splits scored per node (most balanced first)
SPLITS_LARGE = 12
SWAP_ALL_PAIRS_MAX = 48  # up to this many modules every pair is tried; beyond, neighbours
SWAP_NEIGHBOURS = 12
SWAP_PASSES = 12
TREE_ROUNDS = 3  # build tree -> swap -> rebuild ...
EPS = 1e-9
KICKS_SMALL = 10  # iterated local search restarts (up to LOOKAHEAD_MAX_MODULES modules)
KICKS_LARGE = 2
KICK_SWAPS = 3
LOOKAHEAD = 3  # options completed and compared exactly per node (1: pure greedy)
LOOKAHEAD_MIN_CELLS = 4
LOOKAHEAD_MAX_MODULES = 30  # above, lookahead costs minutes (measured: 64 modules 115-160 s)


@dataclass
class DistancePlan:
    plan: Plan
    total_m: float
    reference_m: float


def plan_distance(
    shape: Shape,
    starts: Mapping[int, Point] | None,
    progress: ProgressFn | None = None,
    strategy: str = "assign",
    width: float = DEFAULT_MODULE_WIDTH_M,
    extra_steps: int = EXTRA_STEPS,
) -> Plan:
    """A distance-minimal plan: module id i (from `starts`) ends on the cell it is given."""
    if starts is None:
        raise InputError("algorithm 'distance' needs start positions (--starts STARTS.json)")
    if strategy not in STRATEGIES:
        raise InputError(f"unknown distance strategy {strategy!r} ({', '.join(STRATEGIES)})")
    started = time.perf_counter()
    cells = shape.sorted_cells()
    n = len(cells)
    points = np.array([starts[i] for i in range(1, n + 1)], dtype=float)
    if progress:
        progress("reference placement", 0.0)
    reference = reference_placement(points, cells, width)
    if n == 1:
        result = _single(cells, points, width)
    elif strategy == "path":
        result = _path_strategy(cells, points, width)
    else:
        result = _assign_strategy(cells, points, width, reference, extra_steps, progress)
    plan = result
    total = total_distance_m(plan)
    assert total is not None
    # The plan's own placement with straight flights is also a valid reference candidate.
    own = _own_placement_cost(plan, points, cells, width)
    reference_m = min(reference.cost_m, own)
    plan.metrics = {
        "docking_steps": plan.docking_steps,
        "lower_bound_steps": lower_bound_steps(n),
        "total_distance_m": total,
        "reference_distance_m": round(reference_m, 6),
        "distance_ratio": round(total / reference_m, 6) if reference_m > 0 else 1.0,
        "strategy": strategy,
        "planning_time_s": round(time.perf_counter() - started, 4),
    }
    return plan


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


class _TreeBuilder:
    """Top-down split tree over the target cells, scored by the distance estimate."""

    def __init__(
        self, cells: list[Cell], assignment: _Assignment, splits_per_node: int, lookahead: int
    ):
        self.lookahead = lookahead
        self.memo: dict[tuple[frozenset[Cell], Cell, int], tuple[float, MetaModule | None]] = {}
        self.index = {c: k for k, c in enumerate(cells)}
        self.x = assignment.x
        self.splits_per_node = splits_per_node
        self.feasible_memo: dict[tuple[frozenset[Cell], Cell, int], bool] = {}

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

    def gather(self, cells: frozenset[Cell], centre: Cell) -> float:
        idx = [self.index[c] for c in cells]
        diff = self.x[idx] - self.x[self.index[centre]]
        return float(np.sqrt((diff * diff).sum(axis=1)).sum())

    def options(self, cells: frozenset[Cell], master: Cell, budget: int) -> list[tuple]:
        xm = self.x[self.index[master]]
        scored = []
        seen: set[tuple[frozenset[Cell], Cell]] = set()
        wait_cost: dict[frozenset[Cell], float] = {}
        splits = candidate_splits(cells, master, 2 ** (budget - 1))
        for split in islice(splits, self.splits_per_node):
            if split.waiting not in wait_cost:
                wait_cost[split.waiting] = self.gather(split.waiting, master)
            dx, dy = split.direction.vector
            for vm in split.docking:
                tag = (vm[0] + dx, vm[1] + dy)
                if tag not in split.waiting or (split.docking, vm) in seen:
                    continue
                seen.add((split.docking, vm))
                fly = len(split.docking) * float(np.linalg.norm(self.x[self.index[vm]] - xm))
                score = fly + self.gather(split.docking, vm) + wait_cost[split.waiting]
                variant = Split(split.docking, split.waiting, split.direction, vm, tag)
                scored.append((score, len(scored), variant))
        scored.sort(key=lambda s: (s[0], s[1]))
        return scored

    def build(self, cells: frozenset[Cell], master: Cell, budget: int) -> MetaModule | None:
        return self.best(cells, master, budget)[1]

    def best(
        self, cells: frozenset[Cell], master: Cell, budget: int
    ) -> tuple[float, MetaModule | None]:
        """(exact cost of the subtree's docks, subtree): the best of the `lookahead` best
        estimated feasible options, each completed the same way (memoised)."""
        if len(cells) == 1:
            return 0.0, MetaModule(cells, master)
        key = (cells, master, budget)
        if key in self.memo:
            return self.memo[key]
        width = self.lookahead if len(cells) >= LOOKAHEAD_MIN_CELLS else 1
        result: tuple[float, MetaModule | None] = (math.inf, None)
        tried = 0
        xm = self.x[self.index[master]]
        for _score, _order, split in self.options(cells, master, budget):
            if tried >= width:
                break
            if not (
                self.feasible(split.docking, split.docking_master, budget - 1)
                and self.feasible(split.waiting, master, budget - 1)
            ):
                continue
            d_cost, docking = self.best(split.docking, split.docking_master, budget - 1)
            w_cost, waiting = self.best(split.waiting, master, budget - 1)
            if docking is None or waiting is None:
                continue  # only if a feasibility check was optimistic
            tried += 1
            vm = self.x[self.index[split.docking_master]]
            cost = len(split.docking) * float(np.linalg.norm(vm - xm)) + d_cost + w_cost
            if cost < result[0] - EPS:
                steps = 1 + max(docking.steps, waiting.steps)
                result = (cost, MetaModule(cells, master, split, docking, waiting, steps))
        self.memo[key] = result
        return result


def _swap_partners(points: np.ndarray) -> list[np.ndarray] | None:
    """Per module index the module indices worth swapping with (None: all pairs)."""
    n = len(points)
    if n <= SWAP_ALL_PAIRS_MAX:
        return None
    k = min(n, SWAP_NEIGHBOURS + 1)
    _, near = cKDTree(points).query(points, k=k)
    return [row[1:] for row in near]


def _local_search(
    tree: _Tree,
    assignment: _Assignment,
    root: int,
    partners: list[np.ndarray] | None,
) -> None:
    """Swap modules between cells while the exact total falls (the root cell stays)."""
    n = len(assignment.x)
    x = assignment.x

    def local(cells: tuple[int, ...]) -> float:
        edges = {e[:2]: e[2] for c in cells for e in tree.incident(c)}
        return sum(w * float(np.linalg.norm(x[a] - x[b])) for (a, b), w in edges.items())

    for _ in range(SWAP_PASSES):
        improved = False
        for a in range(n):
            if a == root:
                continue
            if partners is None:
                others = range(a + 1, n)
            else:
                cell_of = np.empty(n, dtype=int)
                cell_of[assignment.module_at] = np.arange(n)
                others = cell_of[partners[assignment.module_at[a]]]
            for b in others:
                b = int(b)
                if b in (root, a):
                    continue
                before = local((a, b))
                assignment.swap(a, b)
                if local((a, b)) < before - EPS:
                    improved = True
                else:
                    assignment.swap(a, b)
        if not improved:
            break


def _iterated_local_search(
    tree: _Tree, assignment: _Assignment, root: int, partners: list[np.ndarray] | None
) -> _Assignment:
    """Local search, then KICKS times: a few random swaps (a fixed seed: plans are
    reproducible) and local search again, keeping the result when the total falls. Escapes
    the optimum where a far module holds a hub cell that a near module should hold."""
    _local_search(tree, assignment, root, partners)
    n = len(assignment.x)
    kicks = KICKS_SMALL if n <= LOOKAHEAD_MAX_MODULES else KICKS_LARGE
    if n < 4:
        return assignment
    rng = np.random.default_rng(n)
    best_cost = tree.cost(assignment.x)
    movable = np.array([c for c in range(n) if c != root])
    for _ in range(kicks):
        trial = assignment.copy()
        for _ in range(KICK_SWAPS):
            a, b = rng.choice(movable, size=2, replace=False)
            trial.swap(int(a), int(b))
        _local_search(tree, trial, root, partners)
        cost = tree.cost(trial.x)
        if cost < best_cost - EPS:
            assignment, best_cost = trial, cost
    return assignment


def _root_candidates(
    cells: list[Cell], points: np.ndarray, offsets: np.ndarray, reference: Placement, count: int
) -> list[tuple[int, int]]:
    """(module index, cell index) pairs for the final master, by their placement's cost.

    The final structure ends where its master started, so the straight-line cost of that
    placement bounds the plan from below: small instances try every (module, cell) pair,
    large ones the modules whose implied translation lies nearest the reference's.
    """
    allowed = [k for k, c in enumerate(cells) if c in _master_cells(cells)]
    n = len(cells)
    if n * len(allowed) <= ROOT_POOL_MAX:
        pool = [(i, c) for i in range(n) for c in allowed]
    else:
        implied = points - offsets[reference.cell_of_module]
        gap = np.linalg.norm(implied - reference.translation, axis=1)
        allowed_set = set(allowed)
        pool = []
        for module in np.argsort(gap, kind="stable"):
            cell = int(reference.cell_of_module[module])
            if cell in allowed_set:
                pool.append((int(module), cell))
            if len(pool) == ROOT_POOL_LARGE:
                break
    costs = [assign_fixing(points, offsets, points[i] - offsets[c], i, c).cost_m for i, c in pool]
    order = np.argsort(costs, kind="stable")[:count]
    return [pool[k] for k in order]


def _assign_strategy(
    cells: list[Cell],
    points: np.ndarray,
    width: float,
    reference: Placement,
    extra_steps: int,
    progress: ProgressFn | None,
) -> Plan:
    n = len(cells)
    offsets = cell_positions(cells, width)
    large = n > LARGE_MODULES
    splits_per_node = SPLITS_LARGE if large else SPLITS_SMALL
    lookahead = 1 if n > LOOKAHEAD_MAX_MODULES else LOOKAHEAD
    base_steps = plan_assembly(Shape(frozenset(cells))).docking_steps
    roots = _root_candidates(cells, points, offsets, reference, 1 if large else ROOT_CANDIDATES)
    partners = _swap_partners(points)
    best_by_budget: dict[int, tuple[float, Plan]] = {}
    for budget in range(base_steps, base_steps + extra_steps + 1):
        for r_index, (module, cell) in enumerate(roots):
            if progress:
                done = (budget - base_steps) * len(roots) + r_index
                progress("distance search", done / ((extra_steps + 1) * len(roots)))
            found = _plan_for_root(
                cells,
                points,
                offsets,
                width,
                module,
                cell,
                budget,
                splits_per_node,
                partners,
                lookahead,
            )
            if found is None:
                continue
            total, plan = found
            if (
                plan.docking_steps not in best_by_budget
                or total < best_by_budget[plan.docking_steps][0] - EPS
            ):
                best_by_budget[plan.docking_steps] = (total, plan)
    if not best_by_budget:
        raise PlanningError("no distance plan found within the step budgets (planner bug)")
    return _choose(best_by_budget)


def _choose(best_by_budget: dict[int, tuple[float, Plan]]) -> Plan:
    """The least distance, or fewer steps while each step saved costs < STEP_TRADE more."""
    least_steps = min(best_by_budget, key=lambda s: best_by_budget[s][0])
    least = best_by_budget[least_steps][0]
    for steps in sorted(best_by_budget):
        total, plan = best_by_budget[steps]
        if steps >= least_steps or total <= least * (1 + STEP_TRADE * (least_steps - steps)):
            return plan
    return best_by_budget[least_steps][1]


def _plan_for_root(
    cells: list[Cell],
    points: np.ndarray,
    offsets: np.ndarray,
    width: float,
    root_module: int,
    root_cell: int,
    budget: int,
    splits_per_node: int,
    partners: list[np.ndarray] | None,
    lookahead: int,
) -> tuple[float, Plan] | None:
    translation = points[root_module] - offsets[root_cell]
    placed = assign_fixing(points, offsets, translation, root_module, root_cell)
    assignment = _Assignment(points, offsets, placed.cell_of_module)
    master = cells[root_cell]
    best: tuple[float, MetaModule, _Assignment] | None = None
    for _ in range(TREE_ROUNDS):
        builder = _TreeBuilder(cells, assignment, splits_per_node, lookahead)
        root = builder.build(frozenset(cells), master, budget)
        if root is None:
            return None
        tree = _Tree(root, builder.index)
        before = tree.cost(assignment.x)
        if best is None or before < best[0] - EPS:
            best = (before, root, assignment.copy())
        assignment = _iterated_local_search(tree, assignment, root_cell, partners)
        after = tree.cost(assignment.x)
        if after < best[0] - EPS:
            best = (after, root, assignment.copy())
        if after >= before - EPS:
            break
    assert best is not None
    total, root, final = best
    cell_of_module = np.empty(len(cells), dtype=int)
    cell_of_module[final.module_at] = np.arange(len(cells))
    order = [cells[k] for k in cell_of_module]
    heading = orient_master(cells, master)
    plan = tree_to_plan(root, order, master, heading, algorithm="distance")
    plan.module_width_m = width
    return total, _with_starts(plan, points)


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
