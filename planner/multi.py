"""Multi-dock assembly (`"algorithm": "multi"`): several docking parts close in on one waiting
part in the same step, so a shape needs fewer steps than ceil(log2 n) (issue 22).

Top-down like Algorithm 1 (planner/assembly.py): a meta-module M (cells, master m) is a waiting
part W (m in W) and k = 1..K dockers D_1..D_k, each along its own direction d_i, each with its
docking master vm_i (vm_i + d_i = t_i in W, nearest the middle of the contact line). Every
docker satisfies each binary rule against W; the dockers together satisfy the multi-dock model
(planner/multi_geometry.py: swept paths, stand-off rooms, views). step(M) = 1 + the largest
step of its parts.

Candidates. The dockers are peeled off M one after another, each in a direction not used yet:
D_i is a prefix of the cells left (M minus D_1..D_(i-1)) sorted along d_i (straight cut, ties
across d_i one way or the other, as in Algorithm 1), of about |M| / (k + 1) modules, connected,
leaving a connected rest that holds m. A prefix slides in along d_i without meeting anything
left after it, so every docker slides clear of W (and of the later dockers). Every ordered
sequence of k = 2..K distinct directions and both tie orders are tried (2 x 60 per node; parts
above SMALL_PART modules: the 2 x 20 going round the part, one prefix size each); the valid
ones are tried largest part first, then the fewest dockers; after them come Algorithm 1's
binary splits (`candidate_splits`), so the search never has fewer choices than the binary
planner. Headings need no tracking (as in Algorithm 1): each docking master stays on the
waiting side of every split below it, and the tracked faces point out of the part below.

Search. Budget b: every part must be assemblable in b - 1 steps, so no part may exceed
(K + 1) ** (b - 1) modules. Budgets from one under the binary plan's step count down (each
success is followed by a try one step under it, down to ceil(log_(K+1) n)), each try bounded
by a node-expansion counter (first the best NARROW candidates per node, then all), failures
memoised; if none succeeds below the binary plan's step count, the binary plan is returned
(a binary plan is a multi plan with one docker per waiting part).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import permutations

from planner.assembly import (
    DEFAULT_MAX_EXPANSIONS,
    ProgressFn,
    SearchExhausted,
    Split,
    _connected,
    _contact_pair,
    _order,
    _prefix_connected,
    candidate_splits,
    dock_action,
    lower_bound_steps,
    plan_assembly,
)
from planner.errors import PlanningError
from planner.geometry import DIRECTIONS, Cell, Direction
from planner.master import orient_master, select_master
from planner.multi_geometry import (
    Approach,
    compatible,
    dockers_lower_bound_steps,
    multi_lower_bound_steps,
    rooms_conflict,
    sweep_crossing,
)
from planner.plan import DEFAULT_MODULE_WIDTH_M, DockAction, Plan, PlanModule, Step
from planner.shapes import Shape

DEFAULT_MAX_DOCKERS = 4  # one per direction
NARROW_CANDIDATES = 4
# Prefix sizes tried around the target, as offsets in this order (the first valid ones kept).
SIZE_OFFSETS = (0, -1, 1, -2, 2, -3, 3)
# Up to this many modules a part tries SMALL_PART_SIZES prefix sizes per docker (small parts
# are where one module more or less decides a step), every order of directions and, per
# budget, a narrow then a wide search; above, the nearest valid size, the orders going round
# the part and the narrow search only.
SMALL_PART = 48
SMALL_PART_SIZES = 3
# Node expansions per budget try beyond the tree's own: a multi node costs up to 2 x 60 peel
# sequences, so far fewer than Algorithm 1's 4000 (measured on hourglass41 and random
# 100..1000-module shapes: more buys a step now and then at minutes of planning).
MULTI_MAX_EXPANSIONS = 300
# The first budget try's counter, in multiples of MULTI_MAX_EXPANSIONS (measured: a
# 200-module blob's narrow first try ran out at 1x and fell back to the binary plan).
FIRST_TRY_FACTOR = 10


@dataclass
class MultiNode:
    """A node of the multi assembly tree: a waiting part and its dockers (leaves: one module)."""

    cells: frozenset[Cell]
    master: Cell
    waiting: MultiNode | None = None
    dockers: list[tuple[Split, MultiNode]] = field(default_factory=list)
    steps: int = 0


@dataclass(frozen=True)
class MultiSplit:
    """W and its dockers: each Split's `waiting` is W."""

    waiting: frozenset[Cell]
    dockers: tuple[Split, ...]

    @property
    def largest(self) -> int:
        return max(len(self.waiting), *(len(s.docking) for s in self.dockers))


def _peels(
    rest: frozenset[Cell], master: Cell, d: Direction, tie: int, target: int, cap: int, sizes: int
) -> list[frozenset[Cell]]:
    """Up to `sizes` prefixes of `rest` sorted along d, of sizes nearest `target`, each
    connected and leaving a connected rest that holds the master."""
    order = _order(rest, d, tie, 0.0)
    limit = min(order.index(master), cap)  # the master stays in the rest
    head, _ = _prefix_connected(order)
    tail, _ = _prefix_connected(order[::-1])
    size = len(order)
    found = []
    for offset in SIZE_OFFSETS:
        k = target + offset
        if 1 <= k <= limit and head[k] and tail[size - k]:
            found.append(frozenset(order[:k]))
            if len(found) == sizes:
                break
    return found


def peeled_splits(
    cells: frozenset[Cell],
    master: Cell,
    cap: int,
    max_dockers: int,
    width: float,
    cache: dict | None = None,
) -> list[MultiSplit]:
    """The valid peeled multi-splits of 2..max_dockers dockers, largest part first.

    `cache` (any dict, kept between calls) remembers prefixes and pair checks: the sequences
    of one node share their first peels, and nodes share parts."""
    cache = {} if cache is None else cache
    size = len(cells)
    sizes = SMALL_PART_SIZES if size <= SMALL_PART else 1
    found: dict[tuple, MultiSplit] = {}
    for k in range(2, min(max_dockers, len(DIRECTIONS)) + 1):
        target = -(-size // (k + 1))
        for sequence in permutations(DIRECTIONS, k) if size <= SMALL_PART else _turning(k):
            for tie in (1, -1):
                for split in _peeled(
                    cells, master, sequence, tie, target, cap, sizes, width, cache
                ):
                    key = (split.waiting, frozenset(s.docking for s in split.dockers))
                    found.setdefault(key, split)
    return sorted(found.values(), key=lambda s: (s.largest, len(s.dockers)))


def _turning(k: int) -> list[tuple[Direction, ...]]:
    """Sequences going round the part (each next side a quarter turn on, either way; two
    dockers: opposite sides): the ones large parts try, 8 instead of up to 24."""
    ring = (Direction.PX, Direction.NY, Direction.NX, Direction.PY)  # left, top, right, bottom
    if k == 2:
        return [(d, d.opposite) for d in DIRECTIONS]
    sequences = []
    for start in range(4):
        for way in (1, -1):
            sequences.append(tuple(ring[(start + way * i) % 4] for i in range(k)))
    return sequences


def _peeled(
    cells: frozenset[Cell],
    master: Cell,
    sequence: tuple[Direction, ...],
    tie: int,
    target: int,
    cap: int,
    sizes: int,
    width: float,
    cache: dict,
) -> Iterator[MultiSplit]:
    """Multi-splits peeling one docker per direction of `sequence`, in that order."""

    def extend(
        rest: frozenset[Cell], parts: list[tuple[frozenset[Cell], Direction]]
    ) -> Iterator[MultiSplit]:
        if len(parts) == len(sequence):
            split = _finish(rest, parts, cap, width)
            if split is not None:
                yield split
            return
        d = sequence[len(parts)]
        key = ("peels", rest, master, d, tie, target, cap, sizes)
        if key not in cache:
            cache[key] = _peels(rest, master, d, tie, target, cap, sizes)
        for part in cache[key]:
            # Paths and rooms do not depend on W: prune early (views wait for the tags).
            if all(_apart(part, d, other, e, width, cache) for other, e in parts):
                yield from extend(rest - part, [*parts, (part, d)])

    yield from extend(cells, [])


def _apart(
    a: frozenset[Cell], da: Direction, b: frozenset[Cell], db: Direction, width: float, cache: dict
) -> bool:
    """The rules that do not depend on the tags: paths apart, rooms clear."""
    key = ("apart", a, da, b, db)
    if key not in cache:
        # The tag is not used by these two rules: any cell stands in for it.
        first, second = Approach(a, da, (0, 0)), Approach(b, db, (0, 0))
        cache[key] = sweep_crossing(first, second) is None and not rooms_conflict(
            first, second, width
        )
    return cache[key]


def _finish(
    rest: frozenset[Cell], parts: list[tuple[frozenset[Cell], Direction]], cap: int, width: float
) -> MultiSplit | None:
    if len(rest) > cap or not _connected(rest):
        return None
    dockers: list[Split] = []
    approaches: list[Approach] = []
    for part, d in parts:
        pair = _contact_pair(part, rest, d, None)
        if pair is None:
            return None
        approach = Approach(part, d, pair[1])
        if not compatible(approach, approaches, width):
            return None
        approaches.append(approach)
        dockers.append(Split(part, rest, d, pair[0], pair[1]))
    return MultiSplit(rest, tuple(dockers))


class _MultiSearch:
    def __init__(self, total: int, max_dockers: int, width: float) -> None:
        self.max_dockers = max_dockers
        self.width = width
        self.failures: set[tuple] = set()
        self.splits: dict[tuple, list[MultiSplit]] = {}
        self.cache: dict = {}
        self.max_candidates: int | None = None
        self.max_expansions: int | None = None
        self.expansions = 0
        self.total = total

    def solve(self, cells: frozenset[Cell], master: Cell, budget: int) -> MultiNode | None:
        size = len(cells)
        if size == 1:
            return MultiNode(cells, master)
        if dockers_lower_bound_steps(size, self.max_dockers) > budget:
            return None
        key = (cells, master, budget, self.max_candidates)
        if key in self.failures:
            return None
        self.expansions += 1
        if self.max_expansions is not None and self.expansions > self.max_expansions:
            raise SearchExhausted
        cap = (self.max_dockers + 1) ** (budget - 1)
        for tried, split in enumerate(self._candidates(cells, master, cap)):
            if self.max_candidates is not None and tried >= self.max_candidates:
                break
            node = self._try(cells, master, budget, split)
            if node is not None:
                return node
        self.failures.add(key)
        return None

    def _candidates(self, cells: frozenset[Cell], master: Cell, cap: int) -> Iterator[MultiSplit]:
        # Peeled candidates once per (cells, master, cap), reused by every budget try.
        key = (cells, master, cap)
        if key not in self.splits:
            self.splits[key] = peeled_splits(
                cells, master, cap, self.max_dockers, self.width, self.cache
            )
        yield from self.splits[key]
        for split in candidate_splits(cells, master, cap):
            yield MultiSplit(split.waiting, (split,))

    def _try(
        self, cells: frozenset[Cell], master: Cell, budget: int, split: MultiSplit
    ) -> MultiNode | None:
        dockers = []
        for docker in sorted(split.dockers, key=lambda s: -len(s.docking)):
            node = self.solve(docker.docking, docker.docking_master, budget - 1)
            if node is None:
                return None
            dockers.append((docker, node))
        waiting = self.solve(split.waiting, master, budget - 1)
        if waiting is None:
            return None
        steps = 1 + max(waiting.steps, *(node.steps for _, node in dockers))
        return MultiNode(cells, master, waiting, dockers, steps)


def assemble_multi(
    cells: frozenset[Cell],
    master: Cell,
    max_dockers: int,
    below: int,
    width: float = DEFAULT_MODULE_WIDTH_M,
    max_expansions: int = MULTI_MAX_EXPANSIONS,
) -> MultiNode | None:
    """The multi tree of fewest steps found, fewer than `below` steps, or None.

    Budgets go down: the first try (below - 1, a loose cap) takes the best candidate almost
    everywhere and comes back fast; each success is followed by a try one step under it,
    until one fails. Only that last try runs out its counter (going up from the bound, every
    budget below the answer would)."""
    search = _MultiSearch(len(cells), max_dockers, width)
    floor = dockers_lower_bound_steps(len(cells), max_dockers)
    # Large shapes: the narrow try only (a wide one there costs minutes, rarely a step).
    tries = (NARROW_CANDIDATES, None) if len(cells) <= SMALL_PART else (NARROW_CANDIDATES,)
    best: MultiNode | None = None
    budget = below - 1
    while budget >= floor:
        tree = None
        # The first, loosest try must not fail for want of counter: it is all there is.
        counter = max_expansions * (FIRST_TRY_FACTOR if best is None else 1) + len(cells)
        for max_candidates in tries:
            search.expansions = 0
            search.max_candidates = max_candidates
            search.max_expansions = counter
            try:
                tree = search.solve(cells, master, budget)
            except SearchExhausted:
                continue
            if tree is not None:
                break
        if tree is None:
            break
        best = tree
        budget = tree.steps - 1
    return best


def plan_multi(
    shape: Shape,
    max_dockers: int = DEFAULT_MAX_DOCKERS,
    max_expansions: int = DEFAULT_MAX_EXPANSIONS,
    progress: ProgressFn | None = None,
) -> Plan:
    """The multi-dock plan of `shape` with up to `max_dockers` dockers per waiting part.

    max_dockers 1 is Algorithm 1's plan itself (`"algorithm": "steps"`, unchanged)."""
    if not 1 <= max_dockers <= len(DIRECTIONS):
        raise ValueError(f"max_dockers must be 1..{len(DIRECTIONS)}, got {max_dockers}")
    started = time.perf_counter()
    binary = plan_assembly(shape, max_expansions, progress)
    if max_dockers == 1:
        return binary
    cells = shape.sorted_cells()
    master = select_master(cells)
    heading = orient_master(cells, master)
    if progress:
        progress("multi-dock splitting", 0.5)
    tree = assemble_multi(frozenset(cells), master, max_dockers, binary.docking_steps)
    plan = (
        multi_tree_to_plan(tree, cells, master, heading)
        if tree is not None
        else Plan("multi", binary.modules, binary.master, binary.steps)
    )
    n = len(cells)
    plan.metrics = {
        "docking_steps": plan.docking_steps,
        "lower_bound_steps": multi_lower_bound_steps(n),
        "binary_lower_bound_steps": lower_bound_steps(n),
        "binary_docking_steps": binary.docking_steps,
        "max_dockers": max_dockers,
        "dockers_lower_bound_steps": dockers_lower_bound_steps(n, max_dockers),
        "most_dockers": most_dockers(plan),
        "planning_time_s": round(time.perf_counter() - started, 4),
    }
    return plan


def most_dockers(plan: Plan) -> int:
    """The most dock actions into one waiting component in one step (1 for a binary plan)."""
    most = 0
    for step in plan.steps:
        counts: dict[tuple[int, ...], int] = {}
        for action in step.actions:
            if isinstance(action, DockAction):
                key = tuple(sorted(action.waiting))
                counts[key] = counts.get(key, 0) + 1
        most = max(most, *counts.values(), 0)
    return most


def multi_tree_to_plan(
    tree: MultiNode, cells_in_id_order: list[Cell], master: Cell, master_heading: Direction
) -> Plan:
    """Plan from a multi tree: ids 1..n in the given order, each dock at step(meta-module),
    the dockers of one waiting part one action each, all naming the same `waiting`."""
    ids = {cell: index + 1 for index, cell in enumerate(cells_in_id_order)}
    headings: dict[Cell, Direction] = {master: master_heading}
    by_step: dict[int, list[DockAction]] = {}
    stack = [tree]
    while stack:
        node = stack.pop()
        if node.waiting is None:
            continue
        for split, docker in node.dockers:
            headings[split.docking_master] = split.direction
            by_step.setdefault(node.steps, []).append(dock_action(split, ids))
            stack.append(docker)
        stack.append(node.waiting)
    missing = [c for c in cells_in_id_order if c not in headings]
    if missing:
        raise PlanningError(f"modules {missing[:5]} got no heading (planner bug)")
    modules = [PlanModule(ids[c], c, headings[c]) for c in cells_in_id_order]
    steps = [
        Step(
            index,
            "dock",
            sorted(by_step[index], key=lambda a: (a.waiting[0], a.docking_master)),
        )
        for index in sorted(by_step)
    ]
    return Plan("multi", modules, ids[master], steps)
