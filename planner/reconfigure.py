"""Least-breaking reconfiguration (paper Sec. III-D, Algorithm 3).

An existing structure (module ids, cells, camera headings) becomes a target shape. Pieces of
the structure that fit the target as they are stay attached; the rest is broken further.

1. Pieces. Top-down over the existing structure, largest piece first: a piece that fits the
   still-free target cells by a translation (no rotation: the validator does not model it)
   is placed there; one that does not is split in two (an undockable split: both parts
   connected, one can slide away) choosing the split whose larger placeable part is biggest,
   then the most balanced. Single modules always fit. Among the translations of a piece, the
   one leaving the free target cells in the fewest pieces is taken.
2. Undock. A disassembly tree over the pieces of the existing structure: each node splits a
   group of pieces into two connected groups, the moving one sliding clear (the reverse of a
   dock), the shallowest tree found (budget search as in Algorithm 1); a node at depth k
   undocks in step k + 1, all nodes of one depth in parallel.
3. Dock. An assembly tree over the target whose leaves are the placed pieces: the split
   search of Algorithm 1 at piece granularity, with the headings of kept modules fixed
   (`HeadingConstraints`: a module never alone keeps its heading, so a kept docking master
   must already face the docking direction and a kept tag module must not face back at it);
   the final master is the step planner's choice when its camera can face out, else another
   boundary cell. Modules alone get their headings from the tree (docking masters face their
   docking direction).
   A kept piece that can host no docking master (no kept camera facing a target cell
   outside it whose module does not face straight back, sliding clear: a "dead" piece) must
   hold the final master, so two dead pieces reject the set at once and one confines the
   final master choices to it. Per docking part and direction up to CONTACT_PAIRS docking
   masters are tried (the choice fixes headings further down).
If the pieces admit no dock tree (a kept heading in the way, interlocking pieces), the dead
pieces are split and the set retried (up to MAX_DEAD_ROUNDS times), then pieces are split
further (the largest placeable one, then every piece above a size cap halved per retry)
and everything is retried, for at most MAX_RETRIES such rounds and RETRY_TIME_S
seconds (so the result can depend on machine speed for large, hard pairs); full disassembly (every
module alone, the step planner's trees) always works and is the fallback. The plan with
fewer total steps of (least breaking, full disassembly) is returned, so a reconfiguration
never takes more steps than breaking everything. Why piece sets were rejected is kept in
the plan's metrics (`piece_sets_tried`, `piece_sets_rejected`; see SearchLog).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import combinations, islice

from planner.assembly import (
    HeadingConstraints,
    MetaModule,
    assemble,
    candidate_splits,
    lower_bound_steps,
)
from planner.errors import InputError, PlanningError
from planner.geometry import (
    DIRECTIONS,
    Cell,
    Direction,
    components,
    neighbours,
    slides_clear,
    step,
)
from planner.master import orient_master, select_master
from planner.plan import (
    DockAction,
    InitialModule,
    Plan,
    PlanModule,
    Step,
    UndockAction,
)
from planner.shapes import Shape, Structure

EXHAUSTIVE_PIECES_MAX = 10  # up to this many pieces every bipartition is a candidate split
EXTRA_BUDGETS = 2
MAX_NODE_EXPANSIONS = 600  # per budget try
MAX_FREE_EXPANSIONS = 1500  # the budget-free try: beyond this the pieces count as stuck
MAX_MASTER_CHOICES = 3
RETRY_TIME_S = 20.0  # no new piece set is tried after this long (full disassembly stands)
MAX_RETRIES = 12  # piece sets tried (each splitting one more kept piece) before giving up
CONTACT_PAIRS = 2  # docking masters tried per docking part and direction
MAX_DEAD_ROUNDS = 4  # per retry: split the pieces that could not dock, and try again
PLACEMENT_SPLITS = 40  # candidate splits of an unplaceable piece that are looked at


@dataclass(frozen=True)
class PieceSplit:
    docking: frozenset[int]  # piece indices
    waiting: frozenset[int]
    direction: Direction  # docking direction (undock: the moving part leaves opposite)
    docking_master: Cell | None
    tag: Cell | None


@dataclass
class PieceNode:
    pieces: frozenset[int]
    master: Cell | None
    split: PieceSplit | None = None
    children: tuple[PieceNode, PieceNode] | None = None  # (docking, waiting)
    height: int = 0


class _Exhausted(Exception):
    pass


@dataclass
class PieceSolver:
    """Binary trees over groups of pieces (leaves: single pieces), within a height budget.

    With `docking` True the splits are docks (master in W, a contact pair obeying the
    heading constraints); otherwise undocks (no master, no camera: only connectivity and a
    clear slide).
    """

    piece_cells: list[frozenset[Cell]]
    docking: bool
    fixed_headings: dict[Cell, Direction] = field(default_factory=dict)
    failures: set[tuple] = field(default_factory=set)
    expansions: int = 0
    exhausted: bool = False  # the last solve_min gave up on its budget-free try
    adjacent: list[set[int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        owner = {c: p for p, cells in enumerate(self.piece_cells) for c in cells}
        self.adjacent = [set() for _ in self.piece_cells]
        for c, p in owner.items():
            for nb in neighbours(c):
                q = owner.get(nb)
                if q is not None and q != p:
                    self.adjacent[p].add(q)

    def connected(self, pieces: frozenset[int]) -> bool:
        start = next(iter(pieces))
        seen = {start}
        frontier = [start]
        while frontier:
            for q in self.adjacent[frontier.pop()]:
                if q in pieces and q not in seen:
                    seen.add(q)
                    frontier.append(q)
        return len(seen) == len(pieces)

    def cells(self, pieces: frozenset[int]) -> frozenset[Cell]:
        return frozenset().union(*(self.piece_cells[p] for p in pieces))

    def solve_min(self, master: Cell | None) -> PieceNode | None:
        everything = frozenset(range(len(self.piece_cells)))
        start = HeadingConstraints(dict(self.fixed_headings)) if self.docking else None
        bound = lower_bound_steps(len(self.piece_cells))
        self.exhausted = False
        for budget in [bound + e for e in range(EXTRA_BUDGETS + 1)] + [None]:
            self.expansions = 0
            try:
                node = self.solve(everything, master, budget, start)
            except _Exhausted:
                self.exhausted = budget is None
                continue
            if node is not None:
                return node
        return None

    def solve(
        self,
        pieces: frozenset[int],
        master: Cell | None,
        budget: int | None,
        constraints: HeadingConstraints | None,
    ) -> PieceNode | None:
        if len(pieces) == 1:
            return PieceNode(pieces, master)
        if budget is not None and lower_bound_steps(len(pieces)) > budget:
            return None
        key = (pieces, master, budget, None if constraints is None else constraints.key())
        if key in self.failures:
            return None
        self.expansions += 1
        if self.expansions > (MAX_NODE_EXPANSIONS if budget is not None else MAX_FREE_EXPANSIONS):
            raise _Exhausted
        sub = None if budget is None else budget - 1
        for split in self.splits(pieces, master, constraints):
            if constraints is not None:
                d_c, w_c = constraints.after_split(_as_cell_split(split, self))
            else:
                d_c = w_c = None
            d_node = self.solve(split.docking, split.docking_master, sub, d_c)
            if d_node is None:
                continue
            w_node = self.solve(split.waiting, master, sub, w_c)
            if w_node is None:
                continue
            height = 1 + max(d_node.height, w_node.height)
            return PieceNode(pieces, master, split, (d_node, w_node), height)
        self.failures.add(key)
        return None

    def splits(
        self,
        pieces: frozenset[int],
        master: Cell | None,
        constraints: HeadingConstraints | None,
    ) -> Iterator[PieceSplit]:
        """Valid splits of a group, most balanced (by modules) first."""
        ordered = sorted(pieces)
        total = sum(len(self.piece_cells[p]) for p in ordered)
        groups = _bipartitions(ordered, self.piece_cells, master)
        ranked = []
        for docking in groups:
            waiting = pieces - docking
            if not (self.connected(docking) and self.connected(waiting)):
                continue
            d_cells, w_cells = self.cells(docking), self.cells(waiting)
            size = len(d_cells)
            for d in DIRECTIONS:
                if not slides_clear(d_cells, set(w_cells), d):
                    continue
                if not self.docking:
                    ranked.append((abs(2 * size - total), len(ranked), docking, waiting, d, None))
                    continue
                allowed = (
                    vm
                    for vm, tag in _contact_pairs(d_cells, w_cells, d)
                    if constraints is None or constraints.allows_pair(vm, tag, d)
                )
                # Which pair docks fixes headings below: a second one is an alternative.
                for vm in islice(allowed, CONTACT_PAIRS):
                    ranked.append((abs(2 * size - total), len(ranked), docking, waiting, d, vm))
        ranked.sort(key=lambda r: (r[0], r[1]))
        for _, _, docking, waiting, d, vm in ranked:
            tag = None if vm is None else step(vm, d)
            yield PieceSplit(docking, waiting, d, vm, tag)


def _as_cell_split(split: PieceSplit, solver: PieceSolver):
    from planner.assembly import Split

    assert split.docking_master is not None and split.tag is not None
    return Split(
        solver.cells(split.docking),
        solver.cells(split.waiting),
        split.direction,
        split.docking_master,
        split.tag,
    )


def _contact_pairs(
    docking: frozenset[Cell], waiting: frozenset[Cell], d: Direction
) -> list[tuple[Cell, Cell]]:
    """(vm, tag) pairs across the joint, nearest the middle of the contact line first."""
    dx, dy = d.vector
    px, py = -dy, dx
    pairs = [(c, (c[0] + dx, c[1] + dy)) for c in docking if (c[0] + dx, c[1] + dy) in waiting]
    if not pairs:
        return []
    across = [c[0] * px + c[1] * py for c, _ in pairs]
    middle = (min(across) + max(across)) / 2
    return [p for _, p in sorted(zip(across, pairs, strict=True), key=lambda a: abs(a[0] - middle))]


def _bipartitions(
    ordered: list[int], piece_cells: list[frozenset[Cell]], master: Cell | None
) -> list[frozenset[int]]:
    """Candidate docking groups: every subset for few pieces, else prefixes of line orders."""
    anchor = next((p for p in ordered if master in piece_cells[p]), ordered[0])
    rest = [p for p in ordered if p != anchor]
    if len(ordered) <= EXHAUSTIVE_PIECES_MAX:
        return [frozenset(c) for k in range(1, len(rest) + 1) for c in combinations(rest, k)]
    seen: set[frozenset[int]] = set()
    groups = []
    for d in DIRECTIONS:
        dx, dy = d.vector
        for slope in (0.0, 1.0, -1.0, 0.5, -0.5):

            def key(c: Cell, dx: int = dx, dy: int = dy, slope: float = slope) -> float:
                return c[0] * dx + c[1] * dy + slope * (-c[0] * dy + c[1] * dx)

            order = sorted(ordered, key=lambda p: max(key(c) for c in piece_cells[p]))
            for k in range(1, len(order)):
                group = frozenset(order[:k])
                if anchor not in group and group not in seen:
                    seen.add(group)
                    groups.append(group)
    return groups


# ---------------------------------------------------------------- choosing the pieces


def _normalised(cells: frozenset[Cell]) -> frozenset[Cell]:
    mx = min(c[0] for c in cells)
    my = min(c[1] for c in cells)
    return frozenset((x - mx, y - my) for x, y in cells)


def _offsets(piece: list[Cell], free: set[Cell]) -> list[Cell]:
    """Translations putting every cell of the piece on a free target cell."""
    anchor = piece[0]
    found = []
    for t in free:
        off = (t[0] - anchor[0], t[1] - anchor[1])
        if all((c[0] + off[0], c[1] + off[1]) in free for c in piece):
            found.append(off)
    return found


def _best_offset(piece: list[Cell], free: set[Cell], offsets: list[Cell]) -> Cell:
    def score(off: Cell) -> tuple[int, int, Cell]:
        left = free - {(c[0] + off[0], c[1] + off[1]) for c in piece}
        pieces = components(left) if left else []
        smallest = min((len(p) for p in pieces), default=0)
        return (len(pieces), -smallest, off)

    return min(offsets, key=score)


def choose_pieces(
    current: dict[int, Cell],
    headings: dict[int, Direction],
    target: frozenset[Cell],
    forced_splits: int = 0,
    max_piece: int | None = None,
    dead: set[frozenset[int]] | None = None,
) -> list[tuple[frozenset[int], Cell]]:
    """Pieces of the existing structure (module id sets) and their translations into target.

    Retries when the pieces admit no dock tree: `forced_splits` splits that many of the
    largest placeable pieces further, `max_piece` splits every piece above that size, and
    a piece in `dead` (one that could not dock where it was placed last time) is split.
    """
    dead = dead or set()
    free = set(target)
    queue: list[frozenset[int]] = [frozenset(current)]
    placed: list[tuple[frozenset[int], Cell]] = []
    splits_left = forced_splits
    while queue:
        queue.sort(key=len)
        piece = queue.pop()
        cells = sorted(current[i] for i in piece)
        offsets = _placements(piece, current, headings, free, target)
        too_big = (max_piece is not None and len(piece) > max_piece) or piece in dead
        must_split = len(piece) > 1 and bool(offsets) and (splits_left > 0 or too_big)
        if offsets and not must_split:
            off = _best_offset(cells, free, offsets)
            free -= {(c[0] + off[0], c[1] + off[1]) for c in cells}
            placed.append((piece, off))
            continue
        if must_split and not too_big:
            splits_left -= 1
        queue += _split_piece(piece, current, headings, free, target, not must_split)
    return placed


def _placements(
    piece: frozenset[int],
    current: dict[int, Cell],
    headings: dict[int, Direction],
    free: set[Cell],
    target: frozenset[Cell],
) -> list[Cell]:
    """Translations of a piece onto free cells where some kept camera faces another target
    cell (else the piece could never dock: its docking master would need a new heading)."""
    cells = sorted(current[i] for i in piece)
    found = _offsets(cells, free)
    if len(piece) == 1 or len(piece) == len(target):
        return found
    own = set(cells)
    outward = [
        step(current[i], headings[i]) for i in piece if step(current[i], headings[i]) not in own
    ]
    return [o for o in found if any((c[0] + o[0], c[1] + o[1]) in target for c in outward)]


def _split_piece(
    piece: frozenset[int],
    current: dict[int, Cell],
    headings: dict[int, Direction],
    free: set[Cell],
    target: frozenset[Cell],
    prefer_placeable: bool,
) -> list[frozenset[int]]:
    """Two connected, undockable parts of a piece (prefer the biggest placeable part)."""
    owner = {current[i]: i for i in piece}
    cells = frozenset(owner)
    best: tuple[tuple[int, int], list[frozenset[int]]] | None = None
    # Any cell can be the 'master' of an undock split; the first in reading order is.
    anchor = min(cells, key=lambda c: (-c[1], c[0]))
    for split in islice(candidate_splits(cells, anchor), PLACEMENT_SPLITS):
        parts = [
            frozenset(owner[c] for c in split.docking),
            frozenset(owner[c] for c in split.waiting),
        ]
        placeable = max(
            (len(p) for p in parts if _placements(p, current, headings, free, target)),
            default=0,
        )
        score = (placeable if prefer_placeable else 0, -abs(len(parts[0]) - len(parts[1])))
        if best is None or score > best[0]:
            best = (score, parts)
    if best is None:
        raise PlanningError(f"cannot split a piece of {len(piece)} modules (planner bug)")
    return best[1]


# ---------------------------------------------------------------- the plan


@dataclass
class ReconfigurationResult:
    plan: Plan
    pieces: list[frozenset[int]]


def plan_reconfiguration(structure: Structure, target: Shape) -> Plan:
    """The reconfiguration plan of `structure` into `target` (ids are the structure's)."""
    started = time.perf_counter()
    current = {m.id: m.cell for m in structure.modules}
    headings = {m.id: m.heading for m in structure.modules}
    n = len(current)
    if n != len(target):
        raise InputError(
            f"the existing structure has {n} modules, the target {target.name!r} "
            f"{len(target)} cells"
        )
    if sorted(current) != list(range(1, n + 1)):
        raise InputError(f"module ids must be exactly 1..{n} (plan format)")
    if len(components(current.values())) != 1:
        raise InputError("the existing structure is not 4-connected")
    target_cells = _normalised(target.cells)
    full = _full_disassembly(current, headings, target_cells)
    best = full
    deadline = time.perf_counter() + RETRY_TIME_S
    log = SearchLog()
    attempt = _least_breaking(current, headings, target_cells, deadline, log)
    if attempt is not None and _total_steps(attempt.plan) <= _total_steps(best.plan):
        best = attempt
    plan = best.plan
    kept = sum(len(p) for p in best.pieces if len(p) > 1)
    undock_steps = sum(1 for s in plan.steps if s.kind == "undock")
    plan.metrics = {
        "docking_steps": plan.docking_steps,
        "undocking_steps": undock_steps,
        "total_steps": len(plan.steps),
        "pieces": len(best.pieces),
        "kept_modules": kept,
        "largest_piece": max(len(p) for p in best.pieces),
        "full_disassembly_steps": len(full.plan.steps),
        "planning_time_s": round(time.perf_counter() - started, 4),
        "piece_sets_tried": log.tried,
        "piece_sets_rejected": dict(log.rejected),
    }
    return plan


def _least_breaking(
    current: dict[int, Cell],
    headings: dict[int, Direction],
    target: frozenset[Cell],
    deadline: float,
    log: SearchLog,
) -> ReconfigurationResult | None:
    """The first piece set admitting a dock tree, or None (full disassembly stands).

    Per retry of `_retries`, a failed piece set is looked at for dead pieces (kept pieces
    that can never dock: see `_dead_pieces`); those are split and the same retry is run
    again, up to MAX_DEAD_ROUNDS times, before the next retry breaks more.
    """
    for cap, forced in _retries(len(current)):
        dead: set[frozenset[int]] = set()
        for _ in range(MAX_DEAD_ROUNDS + 1):
            if time.perf_counter() > deadline:
                log.reject("time")
                return None
            pieces = choose_pieces(current, headings, target, forced, cap, dead)
            if all(len(p) == 1 for p, _ in pieces):
                log.reject("all-singletons")
                return None
            log.tried += 1
            attempt = _plan_with_pieces(current, headings, target, pieces, log)
            if attempt is not None:
                return attempt
            newly = _dead_pieces(current, headings, target, pieces) - dead
            if not newly:
                break
            dead |= newly
    log.reject("retries-used-up")
    return None


@dataclass
class SearchLog:
    """Why piece sets were rejected (plan metrics: what stops the least-breaking search).

    Reasons: `dead-pieces` (two or more kept pieces can host no docking master: each would
    need the final master), `undock` (no undock tree found), `dock` (no dock tree for any
    final master choice among the splits looked at: pieces interlock or kept headings point
    the wrong way), `dock-search-limit` (as `dock`, but some master's search stopped at
    MAX_FREE_EXPANSIONS rather than running out of splits), and how the
    search ended: `time` (RETRY_TIME_S), `all-singletons`, `retries-used-up`.
    """

    tried: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1


def _dead_pieces(
    current: dict[int, Cell],
    headings: dict[int, Direction],
    target: frozenset[Cell],
    pieces: list[tuple[frozenset[int], Cell]],
) -> set[frozenset[int]]:
    """Kept pieces with no way to dock in their place: no kept camera facing a target cell
    outside the piece whose module (if kept) does not face straight back, with the piece
    sliding clear of that cell. Such a piece can only hold the final master; all but the
    largest of them are dead for sure, and the largest is too if a final master elsewhere
    is wanted, so all are split (it is a retry heuristic: the result is validated anyway)."""
    final = {i: (current[i][0] + o[0], current[i][1] + o[1]) for p, o in pieces for i in p}
    kept_heading = {final[i]: headings[i] for p, _ in pieces if len(p) > 1 for i in p}
    dead = set()
    for piece, _ in pieces:
        if len(piece) == 1:
            continue
        cells = frozenset(final[i] for i in piece)
        if not any(
            _can_dock_from(final[i], headings[i], cells, target, kept_heading) for i in piece
        ):
            dead.add(piece)
    return dead


def _can_dock_from(
    cell: Cell,
    heading: Direction,
    piece: frozenset[Cell],
    target: frozenset[Cell],
    kept_heading: dict[Cell, Direction],
) -> bool:
    tag = step(cell, heading)
    if tag not in target or tag in piece or kept_heading.get(tag) == heading.opposite:
        return False
    return slides_clear(piece, {tag}, heading)


def _retries(n: int) -> list[tuple[int, int]]:
    """(largest piece allowed, forced splits) per attempt: halve the cap until pairs."""
    attempts = []
    cap = n
    while cap >= 2:
        attempts += [(cap, 0), (cap, 1)]
        cap //= 2
    return attempts[:MAX_RETRIES]


def _total_steps(plan: Plan) -> int:
    return len(plan.steps)


def _full_disassembly(
    current: dict[int, Cell], headings: dict[int, Direction], target: frozenset[Cell]
) -> ReconfigurationResult:
    """Every module alone: undock along the reverse of the step planner's tree of the current
    structure, then the step planner's assembly of the target."""
    owner = {c: i for i, c in current.items()}
    cells = frozenset(owner)
    master = select_master(cells)
    undock_tree = assemble(cells, master, orient_master(cells, master))
    if undock_tree is None:
        raise PlanningError("no disassembly of the existing structure (planner bug)")
    undock_steps = _undock_steps(_meta_splits(undock_tree), owner)
    # Assign modules to target cells in reading order of both (any assignment works).
    order = sorted(current, key=lambda i: (-current[i][1], current[i][0]))
    target_order = sorted(target, key=lambda c: (-c[1], c[0]))
    final = {i: c for i, c in zip(order, target_order, strict=True)}
    t_master = select_master(target)
    heading = orient_master(target, t_master)
    dock_tree = assemble(target, t_master, heading)
    if dock_tree is None:
        raise PlanningError("no assembly of the target (planner bug)")
    by_cell = {c: i for i, c in final.items()}
    final_headings: dict[int, Direction] = {by_cell[t_master]: heading}
    dock_steps = _dock_steps(_meta_splits(dock_tree), by_cell, final_headings, len(undock_steps))
    plan = _assemble_plan(current, headings, final, final_headings, by_cell[t_master])
    plan.steps = undock_steps + dock_steps
    return ReconfigurationResult(plan, [frozenset((i,)) for i in current])


def _assemble_plan(
    current: dict[int, Cell],
    headings: dict[int, Direction],
    final: dict[int, Cell],
    final_headings: dict[int, Direction],
    master: int,
) -> Plan:
    missing = [i for i in current if i not in final_headings]
    if missing:
        raise PlanningError(f"modules {missing[:5]} got no heading (planner bug)")
    modules = [PlanModule(i, final[i], final_headings[i]) for i in sorted(current)]
    initial = [InitialModule(i, current[i], headings[i]) for i in sorted(current)]
    return Plan("reconfigure", modules, master, [], initial=initial)


def _plan_with_pieces(
    current: dict[int, Cell],
    headings: dict[int, Direction],
    target: frozenset[Cell],
    pieces: list[tuple[frozenset[int], Cell]],
    log: SearchLog,
) -> ReconfigurationResult | None:
    final = {
        i: (current[i][0] + off[0], current[i][1] + off[1]) for piece, off in pieces for i in piece
    }
    by_cell = {c: i for i, c in final.items()}
    kept = {i for piece, _ in pieces if len(piece) > 1 for i in piece}
    fixed = {final[i]: headings[i] for i in kept}
    # A piece that can host no docking master must hold the final master: two cannot.
    dead = _dead_pieces(current, headings, target, pieces)
    if len(dead) > 1:
        log.reject("dead-pieces")
        return None
    # Undock: pieces at their current cells.
    current_pieces = [frozenset(current[i] for i in piece) for piece, _ in pieces]
    undocker = PieceSolver(current_pieces, docking=False)
    undock_tree = undocker.solve_min(None)
    if undock_tree is None:
        log.reject("undock")
        return None
    owner = {c: i for i, c in current.items()}
    undock_steps = _undock_steps(_piece_splits(undock_tree, undocker), owner)
    # Dock: pieces at their final cells, kept headings fixed.
    final_pieces = [frozenset(final[i] for i in piece) for piece, _ in pieces]
    docker = PieceSolver(final_pieces, docking=True, fixed_headings=fixed)
    within = frozenset(final[i] for piece in dead for i in piece)
    gave_up = False
    for master_cell in _master_choices(target, fixed, within):
        master_heading = fixed.get(master_cell) or orient_master(target, master_cell)
        docker.fixed_headings = {**fixed, master_cell: master_heading}
        docker.failures = set()
        dock_tree = docker.solve_min(master_cell)
        if dock_tree is None:
            gave_up = gave_up or docker.exhausted
            continue
        final_headings = {i: headings[i] for i in kept}
        final_headings[by_cell[master_cell]] = master_heading
        splits = _piece_splits(dock_tree, docker)
        dock_steps = _dock_steps(splits, by_cell, final_headings, len(undock_steps))
        plan = _assemble_plan(current, headings, final, final_headings, by_cell[master_cell])
        plan.steps = undock_steps + dock_steps
        return ReconfigurationResult(plan, [p for p, _ in pieces])
    log.reject("dock-search-limit" if gave_up else "dock")
    return None


def _master_choices(
    target: frozenset[Cell], fixed: dict[Cell, Direction], within: frozenset[Cell]
) -> list[Cell]:
    """Final master cells whose camera can face out (among `within` unless empty): the step
    planner's choice first."""
    preferred = select_master(target)
    boundary = sorted(
        (c for c in (within or target) if any(nb not in target for nb in neighbours(c))),
        key=lambda c: (c != preferred, -c[1], c[0]),
    )
    usable = [c for c in boundary if c not in fixed or step(c, fixed[c]) not in target]
    return usable[:MAX_MASTER_CHOICES]


@dataclass(frozen=True)
class TreeSplit:
    """One split of a disassembly or assembly tree in cells, whatever tree it came from."""

    docking: frozenset[Cell]
    waiting: frozenset[Cell]
    direction: Direction  # docking direction (undock: the moving part leaves opposite)
    docking_master: Cell | None
    tag: Cell | None
    depth: int  # 1 at the root
    height: int  # 1 for a split of two leaves


def _meta_splits(tree: MetaModule) -> list[TreeSplit]:
    """The splits of a step planner's tree (leaves: single modules)."""
    found = []
    stack = [(tree, 1)]
    while stack:
        node, depth = stack.pop()
        if node.split is None or node.docking is None or node.waiting is None:
            continue
        s = node.split
        found.append(
            TreeSplit(s.docking, s.waiting, s.direction, s.docking_master, s.tag, depth, node.steps)
        )
        stack += [(node.docking, depth + 1), (node.waiting, depth + 1)]
    return found


def _piece_splits(tree: PieceNode, solver: PieceSolver) -> list[TreeSplit]:
    """The splits of a tree over pieces, in cells."""
    found = []
    stack = [(tree, 1)]
    while stack:
        node, depth = stack.pop()
        if node.split is None or node.children is None:
            continue
        s = node.split
        docking, waiting = solver.cells(s.docking), solver.cells(s.waiting)
        found.append(
            TreeSplit(docking, waiting, s.direction, s.docking_master, s.tag, depth, node.height)
        )
        stack += [(child, depth + 1) for child in node.children]
    return found


def _undock_steps(splits: list[TreeSplit], owner: dict[Cell, int]) -> list[Step]:
    """The tree taken apart root first: a split at depth k undocks in step k."""
    by_depth: dict[int, list[UndockAction]] = {}
    for s in splits:
        by_depth.setdefault(s.depth, []).append(
            UndockAction(
                moving=sorted(owner[c] for c in s.docking),
                staying=sorted(owner[c] for c in s.waiting),
                direction=s.direction.opposite,
            )
        )
    return [
        Step(k, "undock", sorted(by_depth[k], key=lambda a: min(a.moving)))
        for k in sorted(by_depth)
    ]


def _dock_steps(
    splits: list[TreeSplit],
    by_cell: dict[Cell, int],
    final_headings: dict[int, Direction],
    offset: int,
) -> list[Step]:
    """The tree put together leaves first: a split of height h docks in step offset + h.
    A docking master without a heading yet (a module alone) faces its docking direction;
    kept ones already do (the dock search's heading constraints)."""
    by_height: dict[int, list[DockAction]] = {}
    for s in splits:
        if s.docking_master is None or s.tag is None:
            raise PlanningError("a dock split without a docking master (planner bug)")
        final_headings.setdefault(by_cell[s.docking_master], s.direction)
        by_height.setdefault(s.height, []).append(
            DockAction(
                docking=sorted(by_cell[c] for c in s.docking),
                waiting=sorted(by_cell[c] for c in s.waiting),
                docking_master=by_cell[s.docking_master],
                tag_module=by_cell[s.tag],
                direction=s.direction,
            )
        )
    return [
        Step(offset + k, "dock", sorted(by_height[k], key=lambda a: a.docking_master))
        for k in sorted(by_height)
    ]
