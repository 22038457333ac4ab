"""The plan validator: checks a `modquad-plan/1` plan against every docking rule.

Independent of every planner: it replays the plan step by step, tracking which modules are
attached to which (components) and where each sits within its component (current cells),
and reports each broken rule as a `Violation`. `RULES` lists every rule id; the rules are
documented in docs/PLAN_FORMAT.md. Numbering in messages: `step` is the step's 1-based
position in `steps` (its `index` when the plan is well-formed), `action` the 1-based position
of the action within its step.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from planner.distance_model import total_distance_m
from planner.geometry import Cell, Direction, components, is_connected, slides_clear, step
from planner.multi_geometry import (
    SEARCH_ROOM_M,
    STANDOFF_M,
    Approach,
    conflicts,
    multi_lower_bound_steps,
)
from planner.plan import ALGORITHMS, DockAction, Plan, Step, UndockAction
from planner.shapes import Shape

ASSEMBLY_ALGORITHMS = ("steps", "distance", "multi")
# Plans whose steps may dock several parts into one waiting component (planner/multi_geometry.py).
MULTI_ALGORITHMS = ("multi",)
WAITING = "waiting"  # the role of a component that other parts dock into
DISTANCE_REL_TOL = 1e-6
# Plan files keep starts to 6 decimals (Plan.to_json), so a total computed before writing may
# differ from the one recomputed from the file: per module moved in a dock, by at most the
# rounding of three starts (its own, the docking master's, the tag module's).
START_ROUNDING_M = 0.5e-6
DISTANCE_ABS_TOL_PER_MOVE_M = 3 * math.sqrt(3) * START_ROUNDING_M
MAX_LISTED = 8  # module ids quoted in one message before eliding

# Every rule id with a one-line summary (docs/PLAN_FORMAT.md explains each in full).
RULES: dict[str, str] = {
    "algorithm": "algorithm is one of steps, distance, reconfigure, multi",
    "module-width": "module_width_m is a positive finite number",
    "module-ids": "module ids are exactly 1..n, each once (n >= 1)",
    "cells-unique": "no two modules share a final cell",
    "cells-connected": "the final cells are 4-connected",
    "master": "master is a module id",
    "master-camera-blocked": "the final master's camera face is free",
    "initial-missing": "a reconfiguration plan has `initial`",
    "initial-unexpected": "an assembly plan has no `initial`",
    "initial-ids": "`initial` lists exactly the module ids, each once",
    "initial-cells": "no two modules share an initial cell",
    "target-shape": "the final cells equal the --target shape up to a translation",
    "step-index": "step indices are 1..k in order",
    "step-kind": "a step's kind is dock or undock and its actions are of that kind",
    "empty-step": "a step has at least one action",
    "empty-list": "no module list of an action is empty",
    "duplicate-id": "no module id appears twice in one action",
    "unknown-module": "every module id in an action is a module of the plan",
    "action-overlap": "the two sides of an action share no module",
    "component-busy": "a component takes part in at most one action per step (multi: or waits "
    "in several docks)",
    "dock-component": "docking and waiting are each exactly one current component, not the same",
    "docking-master-side": "docking_master is in docking",
    "tag-module-side": "tag_module is in waiting",
    "arrangement": "(reconfigure) both sides of a dock are arranged as in the final structure",
    "camera-direction": "the docking master's heading is the docking direction",
    "camera-blocked": "the docking master's camera is not blocked by its own component",
    "tag-adjacent": "cell(docking_master) + direction == cell(tag_module)",
    "camera-faces-camera": "the tracked face of the tag module is not its camera face",
    "slide": "the docking component arrives along direction without passing a waiting cell",
    "multi-sweep": "(multi) the swept paths of two dockers of one waiting part share no cell",
    "multi-standoff": "(multi) no docker's path or room enters another's stand-off room",
    "multi-view": "(multi) no docker's final cells block another's view of its tag",
    "undock-component": "moving and staying together are exactly one current component",
    "undock-split": "moving and staying are each 4-connected",
    "undock-slide": "the moving part slides away along direction without passing a staying cell",
    "not-assembled": "after the last step all modules form one component",
    "final-arrangement": "(reconfigure) the final component is arranged as the final cells",
    "heading-change": "(reconfigure) a module turns only while alone: attached, it keeps its heading",
    "metrics-type": "known metrics have the right type and are not negative",
    "metrics-docking-steps": "metrics.docking_steps is present and counts the dock steps",
    "metrics-lower-bound": "(assembly) metrics.lower_bound_steps is the algorithm's bound if present",
    "start-missing": "every module has a start if total_distance_m is given or algorithm is distance",
    "metrics-distance": "metrics.total_distance_m equals the distance model's total",
}


@dataclass(frozen=True)
class Violation:
    rule: str  # a key of RULES
    message: str  # one line naming step index, action index and module ids
    step: int | None
    action: int | None
    modules: tuple[int, ...]

    def __str__(self) -> str:
        return f"{self.rule}: {self.message}"


def validate_plan(plan: Plan, target: Shape | None = None) -> list[Violation]:
    """Every rule the plan breaks ([] for a valid plan), in plan order."""
    checker = _Checker(plan)
    checker.check_header()
    checker.check_modules()
    checker.check_master()
    checker.check_initial()
    if target is not None:
        checker.check_target(target)
    checker.replay()
    checker.check_final()
    checker.check_metrics()
    return checker.violations


# ---------------------------------------------------------------- helpers


def _ids(ids: Iterable[int]) -> str:
    """Module ids as a short sorted list for messages."""
    ordered = sorted(set(ids))
    shown = ", ".join(str(i) for i in ordered[:MAX_LISTED])
    more = f", ... ({len(ordered)} in all)" if len(ordered) > MAX_LISTED else ""
    return f"[{shown}{more}]"


def _repeated(ids: Iterable[int]) -> list[int]:
    seen: set[int] = set()
    twice: set[int] = set()
    for i in ids:
        (twice if i in seen else seen).add(i)
    return sorted(twice)


def _where(step_no: int | None, action_no: int | None) -> str:
    if step_no is None:
        return ""
    if action_no is None:
        return f"step {step_no}: "
    return f"step {step_no} action {action_no}: "


def _translation_of(cells: Mapping[int, Cell], reference: Mapping[int, Cell]) -> bool:
    """True if `cells` equals `reference` (same ids) shifted by one common offset."""
    offsets = {(c[0] - reference[i][0], c[1] - reference[i][1]) for i, c in cells.items()}
    return len(offsets) <= 1


def _normalised(cells: Iterable[Cell]) -> frozenset[Cell]:
    cell_list = list(cells)
    if not cell_list:
        return frozenset()
    min_x = min(c[0] for c in cell_list)
    min_y = min(c[1] for c in cell_list)
    return frozenset((x - min_x, y - min_y) for x, y in cell_list)


def _blocker(
    moving: Mapping[int, Cell], fixed: Mapping[int, Cell], sweep: Direction
) -> tuple[int, int, int] | None:
    """The first (moving id, fixed id, t) where a fixed cell lies at c + t*sweep (t >= 0) of a
    moving cell c, nearest first: what a moving module sweeps through (t = 0: sits on)."""
    sx, sy = sweep.vector
    hits = []
    for mid, (mx, my) in moving.items():
        for fid, (fx, fy) in fixed.items():
            dx, dy = fx - mx, fy - my
            t = dx * sx + dy * sy
            if t >= 0 and (dx, dy) == (sx * t, sy * t):
                hits.append((t, mid, fid))
    if not hits:
        return None
    t, mid, fid = min(hits)
    return mid, fid, t


def _sweep_words(t: int) -> str:
    return "sits on" if t == 0 else "would pass through"


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_amount(value: Any) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value >= 0
    )


def _merged(changes: list[list[frozenset[int]]]) -> list[frozenset[int]]:
    """The step's new components: those sharing a module (docks into one waiting
    component) are one."""
    merged: list[set[int]] = []
    for new_components in changes:
        for members in new_components:
            joined = set(members)
            for other in [m for m in merged if m & joined]:
                joined |= other
                merged.remove(other)
            merged.append(joined)
    return [frozenset(m) for m in merged]


# ---------------------------------------------------------------- the checker


@dataclass
class _Checker:
    plan: Plan
    violations: list[Violation] = field(default_factory=list)
    final_cell: dict[int, Cell] = field(default_factory=dict)
    final_heading: dict[int, Direction] = field(default_factory=dict)
    # Replay state: each module's component (a frozenset of ids) and its cell within it.
    component: dict[int, frozenset[int]] = field(default_factory=dict)
    current: dict[int, Cell] = field(default_factory=dict)
    # A module's actual heading while attached; only a module alone can turn (to its final
    # heading, which it has from its next dock on).
    heading: dict[int, Direction] = field(default_factory=dict)
    heading_reported: set[int] = field(default_factory=set)
    # The step's docks whose geometry was checked: (waiting, action number, docker, approach).
    step_docks: list[tuple[frozenset[int], int, DockAction, Approach]] = field(default_factory=list)

    def __post_init__(self) -> None:
        for m in self.plan.modules:  # the first entry wins for a duplicated id
            self.final_cell.setdefault(m.id, m.cell)
            self.final_heading.setdefault(m.id, m.heading)

    @property
    def reconfigure(self) -> bool:
        return self.plan.algorithm == "reconfigure"

    @property
    def multi(self) -> bool:
        return self.plan.algorithm in MULTI_ALGORITHMS

    def report(
        self,
        rule: str,
        message: str,
        modules: Iterable[int] = (),
        step_no: int | None = None,
        action_no: int | None = None,
    ) -> None:
        assert rule in RULES, rule
        self.violations.append(
            Violation(
                rule,
                _where(step_no, action_no) + message,
                step_no,
                action_no,
                tuple(sorted(set(modules))),
            )
        )

    # ------------------------------------------------------------ the whole plan

    def check_header(self) -> None:
        if self.plan.algorithm not in ALGORITHMS:
            self.report(
                "algorithm",
                f"algorithm {self.plan.algorithm!r} is not one of {', '.join(ALGORITHMS)}",
            )
        width = self.plan.module_width_m
        if not (isinstance(width, int | float) and math.isfinite(width) and width > 0):
            self.report("module-width", f"module_width_m {width!r} is not a positive number")

    def check_modules(self) -> None:
        ids = [m.id for m in self.plan.modules]
        n = len(ids)
        if n == 0:
            self.report("module-ids", "the plan has no modules")
            return
        twice = _repeated(ids)
        if twice:
            self.report("module-ids", f"module ids listed more than once: {_ids(twice)}", twice)
        expected = set(range(1, n + 1))
        stray = sorted(set(ids) - expected)
        missing = sorted(expected - set(ids))
        if stray or missing:
            self.report(
                "module-ids",
                f"module ids must be exactly 1..{n}: missing {_ids(missing)}, "
                f"unexpected {_ids(stray)}",
                stray,
            )
        owner: dict[Cell, int] = {}
        for m in self.plan.modules:
            if m.cell in owner and owner[m.cell] != m.id:
                self.report(
                    "cells-unique",
                    f"modules {owner[m.cell]} and {m.id} share the final cell {list(m.cell)}",
                    (owner[m.cell], m.id),
                )
            owner.setdefault(m.cell, m.id)
        pieces = components(owner)
        if len(pieces) > 1:
            # The main piece: the largest, ties going to the one holding the smallest id.
            pieces.sort(key=lambda p: (-len(p), min(owner[c] for c in p)))
            main = min(owner[c] for c in pieces[0])
            cut_off = [owner[c] for piece in pieces[1:] for c in piece]
            self.report(
                "cells-connected",
                f"the final cells are not 4-connected ({len(pieces)} pieces): modules "
                f"{_ids(cut_off)} are cut off from the piece holding module {main}",
                cut_off,
            )

    def check_master(self) -> None:
        master = self.plan.master
        if master not in self.final_cell:
            self.report("master", f"master {master} is not a module of the plan", (master,))
            return
        ahead = step(self.final_cell[master], self.final_heading[master])
        blocking = [i for i, c in self.final_cell.items() if c == ahead]
        if blocking:
            self.report(
                "master-camera-blocked",
                f"master {master} faces {self.final_heading[master].value} at "
                f"{list(self.final_cell[master])}, but module {blocking[0]} is in front of "
                "its camera in the final structure",
                (master, blocking[0]),
            )

    def check_initial(self) -> None:
        initial = self.plan.initial
        if not self.reconfigure:
            if initial is not None:
                self.report(
                    "initial-unexpected",
                    f"`initial` is only for reconfiguration plans, not {self.plan.algorithm!r}",
                )
            return
        if initial is None:
            self.report("initial-missing", "a reconfiguration plan needs `initial`")
            return
        ids = [m.id for m in initial]
        twice = _repeated(ids)
        missing = sorted(set(self.final_cell) - set(ids))
        stray = sorted(set(ids) - set(self.final_cell))
        if twice or missing or stray:
            self.report(
                "initial-ids",
                f"`initial` must list every module once: twice {_ids(twice)}, "
                f"missing {_ids(missing)}, unknown {_ids(stray)}",
                [*twice, *missing, *stray],
            )
        owner: dict[Cell, int] = {}
        for m in initial:
            if m.cell in owner and owner[m.cell] != m.id:
                self.report(
                    "initial-cells",
                    f"modules {owner[m.cell]} and {m.id} share the initial cell {list(m.cell)}",
                    (owner[m.cell], m.id),
                )
            owner.setdefault(m.cell, m.id)

    def check_target(self, target: Shape) -> None:
        ours = _normalised(self.final_cell.values())
        theirs = _normalised(target.cells)
        if ours == theirs:
            return
        if len(ours) != len(theirs):
            detail = f"the plan has {len(ours)} cells, the target {len(theirs)}"
        else:
            detail = "same number of cells, but not the same shape up to a translation"
        self.report("target-shape", f"final cells differ from target {target.name!r}: {detail}")

    # ------------------------------------------------------------ replay

    def start_state(self) -> None:
        modules = list(self.final_cell)
        initial = {m.id: m for m in self.plan.initial or [] if m.id in self.final_cell}
        initial_cells = [m.cell for m in initial.values()]
        usable = len(initial) == len(modules) and len(set(initial_cells)) == len(initial_cells)
        if self.reconfigure and usable:
            self.current = {i: initial[i].cell for i in modules}
            self.heading = {i: initial[i].heading for i in modules}
            owner = {c: i for i, c in self.current.items()}
            for piece in components(owner):
                members = frozenset(owner[c] for c in piece)
                for i in members:
                    self.component[i] = members
        else:  # assembly, or an `initial` too broken to start from: singletons at final cells
            self.current = dict(self.final_cell)
            self.heading = dict(self.final_heading)
            for i in modules:
                self.component[i] = frozenset((i,))

    def replay(self) -> None:
        self.start_state()
        for position, plan_step in enumerate(self.plan.steps, start=1):
            self.run_step(position, plan_step)

    def run_step(self, step_no: int, plan_step: Step) -> None:
        if plan_step.index != step_no:
            self.report(
                "step-index",
                f"index is {plan_step.index}, expected {step_no} (steps run 1..k in order)",
                step_no=step_no,
            )
        if not plan_step.actions:
            self.report("empty-step", "a step needs at least one action", step_no=step_no)
            return
        expected = {"dock": DockAction, "undock": UndockAction}.get(plan_step.kind)
        if expected is None:
            self.report(
                "step-kind", f"kind {plan_step.kind!r} is not dock or undock", step_no=step_no
            )
            return
        # component -> (action number that uses it, WAITING when it waits in a multi plan)
        used: dict[frozenset[int], tuple[int, str]] = {}
        self.step_docks = []
        changes: list[list[frozenset[int]]] = []
        for action_no, action in enumerate(plan_step.actions, start=1):
            if not isinstance(action, expected):
                self.report(
                    "step-kind",
                    f"a {type(action).__name__} in a {plan_step.kind} step",
                    step_no=step_no,
                    action_no=action_no,
                )
                continue
            if isinstance(action, DockAction):
                change = self.check_dock(step_no, action_no, action, used)
            else:
                change = self.check_undock(step_no, action_no, action, used)
            if change:
                changes.append(change)
        self.check_multi_docks(step_no)
        # Actions of one step run in parallel: apply them together after checking all (docks
        # into one waiting component in a multi plan merge into one).
        self.apply(_merged(changes))

    def apply(self, new_components: list[frozenset[int]]) -> None:
        for members in new_components:
            for i in members:
                self.component[i] = members

    def common_checks(
        self,
        step_no: int,
        action_no: int,
        lists: dict[str, list[int]],
        singles: dict[str, int],
        used: dict[frozenset[int], tuple[int, str]],
        shareable: str | None = None,
    ) -> bool:
        """Checks shared by dock and undock; False if the action cannot be evaluated further."""
        where = {"step_no": step_no, "action_no": action_no}
        for name, ids in lists.items():
            if not ids:
                self.report("empty-list", f"`{name}` is empty", **where)
                return False
        for name, ids in lists.items():
            twice = _repeated(ids)
            if twice:
                self.report("duplicate-id", f"`{name}` lists {_ids(twice)} twice", twice, **where)
        mentioned = [i for ids in lists.values() for i in ids] + list(singles.values())
        unknown = sorted({i for i in mentioned if i not in self.final_cell})
        if unknown:
            self.report("unknown-module", f"unknown module ids {_ids(unknown)}", unknown, **where)
            return False
        (a_name, a_ids), (b_name, b_ids) = lists.items()
        both = sorted(set(a_ids) & set(b_ids))
        if both:
            self.report(
                "action-overlap", f"{_ids(both)} in both `{a_name}` and `{b_name}`", both, **where
            )
            return False
        touched = {self.component[i] for ids in lists.values() for i in ids}
        # A multi plan's waiting component may wait in several docks of the step.
        shared = {self.component[i] for i in lists.get(shareable or "", ())}
        clash = {c for c in touched if c in used and not (c in shared and used[c][1] == WAITING)}
        busy = sorted({used[c][0] for c in clash})
        if busy:
            others = ", ".join(str(b) for b in busy)
            members = [i for c in clash for i in c]
            self.report(
                "component-busy",
                f"modules {_ids(members)} already take part in action {others} of this step",
                members,
                **where,
            )
            return False
        for c in touched:
            used.setdefault(c, (action_no, WAITING if c in shared else ""))
        return True

    def side_component(
        self, ids: list[int], name: str, step_no: int, action_no: int, rule: str
    ) -> frozenset[int] | None:
        """The one component `ids` is, or None after reporting the mismatch."""
        touched = {self.component[i] for i in ids}
        if len(touched) == 1 and next(iter(touched)) == frozenset(ids):
            return frozenset(ids)
        if len(touched) > 1:
            parts = "; ".join(_ids(c & set(ids)) for c in sorted(touched, key=min))
            message = f"`{name}` {_ids(ids)} spans {len(touched)} components ({parts})"
        else:
            extra = next(iter(touched)) - set(ids)
            message = f"`{name}` {_ids(ids)} is part of a component that also holds {_ids(extra)}"
        self.report(rule, message, ids, step_no, action_no)
        return None

    # ------------------------------------------------------------ dock

    def check_dock(
        self,
        step_no: int,
        action_no: int,
        a: DockAction,
        used: dict[frozenset[int], tuple[int, str]],
    ) -> list[frozenset[int]] | None:
        lists = {"docking": list(a.docking), "waiting": list(a.waiting)}
        singles = {"docking_master": a.docking_master, "tag_module": a.tag_module}
        shareable = "waiting" if self.multi else None
        if not self.common_checks(step_no, action_no, lists, singles, used, shareable):
            return None
        touched = {self.component[i] for ids in lists.values() for i in ids}
        merged = frozenset(i for c in touched for i in c)
        for lone in (c for c in touched if len(c) == 1):
            self.heading.update({i: self.final_heading[i] for i in lone})  # turned while alone
        if len(touched) == 1:
            self.report(
                "dock-component",
                f"`docking` {_ids(a.docking)} and `waiting` {_ids(a.waiting)} are already "
                f"one component {_ids(merged)}",
                merged,
                step_no,
                action_no,
            )
            return None
        docking = self.side_component(a.docking, "docking", step_no, action_no, "dock-component")
        waiting = self.side_component(a.waiting, "waiting", step_no, action_no, "dock-component")
        if docking is None or waiting is None:
            self.current.update({i: self.final_cell[i] for i in merged})
            return [merged]
        where = {"step_no": step_no, "action_no": action_no}
        dm, tag = a.docking_master, a.tag_module
        sides_ok = True
        if dm not in docking:
            self.report(
                "docking-master-side",
                f"docking_master {dm} is not in docking {_ids(docking)}",
                (dm,),
                **where,
            )
            sides_ok = False
        if tag not in waiting:
            self.report(
                "tag-module-side",
                f"tag_module {tag} is not in waiting {_ids(waiting)}",
                (tag,),
                **where,
            )
            sides_ok = False
        if self.reconfigure:
            self.check_arrangement(docking, "docking", step_no, action_no)
            self.check_arrangement(waiting, "waiting", step_no, action_no)
        if sides_ok:
            self.check_attached_heading(dm, "docking master", docking, step_no, action_no)
            self.check_attached_heading(tag, "tag module", waiting, step_no, action_no)
            self.check_dock_geometry(step_no, action_no, a, docking, waiting)
            cells = frozenset(self.final_cell[i] for i in docking)
            approach = Approach(cells, a.direction, self.final_cell[tag])
            self.step_docks.append((waiting, action_no, a, approach))
        self.current.update({i: self.final_cell[i] for i in merged})
        return [merged]

    def check_attached_heading(
        self, module: int, role: str, side: frozenset[int], step_no: int, action_no: int
    ) -> None:
        """Dock geometry uses final headings; an attached module must really have it."""
        actual, final = self.heading[module], self.final_heading[module]
        if len(side) == 1 or actual == final or module in self.heading_reported:
            return
        self.heading_reported.add(module)
        self.report(
            "heading-change",
            f"{role} {module} faces {actual.value}, not its final {final.value}: it has not "
            "been alone since the start, so it cannot have turned",
            (module,),
            step_no,
            action_no,
        )

    def check_arrangement(
        self, side: frozenset[int], name: str, step_no: int, action_no: int
    ) -> None:
        cells = {i: self.current[i] for i in side}
        if not _translation_of(cells, self.final_cell):
            self.report(
                "arrangement",
                f"`{name}` {_ids(side)} is not arranged as in the final structure "
                "(its cells are not the final cells shifted)",
                side,
                step_no,
                action_no,
            )

    def check_dock_geometry(
        self,
        step_no: int,
        action_no: int,
        a: DockAction,
        docking: frozenset[int],
        waiting: frozenset[int],
    ) -> None:
        where = {"step_no": step_no, "action_no": action_no}
        dm, tag, d = a.docking_master, a.tag_module, a.direction
        cell = self.final_cell
        dm_heading = self.final_heading[dm]
        if dm_heading != d:
            self.report(
                "camera-direction",
                f"docking master {dm} faces {dm_heading.value}, but docking goes {d.value}",
                (dm,),
                **where,
            )
        ahead = step(cell[dm], d)
        own = [i for i in sorted(docking) if cell[i] == ahead]
        if own:
            self.report(
                "camera-blocked",
                f"docking master {dm}'s camera ({d.value}) is blocked by module {own[0]} of "
                "its own component",
                (dm, own[0]),
                **where,
            )
        elif ahead != cell[tag]:
            self.report(
                "tag-adjacent",
                f"tag module {tag} at {list(cell[tag])} is not next to docking master {dm} at "
                f"{list(cell[dm])} in direction {d.value}",
                (dm, tag),
                **where,
            )
        if self.final_heading[tag] == d.opposite:
            self.report(
                "camera-faces-camera",
                f"tag module {tag} faces {d.opposite.value}, so docking master {dm} would "
                "track its camera face, which has no tag",
                (dm, tag),
                **where,
            )
        moving = {i: cell[i] for i in docking}
        fixed = {i: cell[i] for i in waiting}
        if not slides_clear(moving.values(), set(fixed.values()), d):
            mid, fid, t = _blocker(moving, fixed, d.opposite) or (dm, tag, 1)
            self.report(
                "slide",
                f"docking module {mid} {_sweep_words(t)} waiting module {fid}'s cell "
                f"arriving along {d.value}",
                (mid, fid),
                **where,
            )

    def check_multi_docks(self, step_no: int) -> None:
        """The multi-dock model (planner/multi_geometry.py) for each waiting component that
        several docks of this step close in on."""
        width = self.plan.module_width_m
        if not (isinstance(width, int | float) and math.isfinite(width) and width > 0):
            return
        by_waiting: dict[frozenset[int], list[tuple[int, DockAction, Approach]]] = {}
        for waiting, action_no, action, approach in self.step_docks:
            by_waiting.setdefault(waiting, []).append((action_no, action, approach))
        for docks in by_waiting.values():
            if len(docks) < 2:
                continue
            for conflict in conflicts([approach for _, _, approach in docks], width):
                hurt_no, hurt, _ = docks[conflict.hurt]
                cause_no, cause, _ = docks[conflict.cause]
                self.report_multi(
                    step_no, conflict.rule, conflict.cell, hurt_no, hurt, cause_no, cause
                )

    def report_multi(
        self,
        step_no: int,
        rule: str,
        cell: Cell | None,
        hurt_no: int,
        hurt: DockAction,
        cause_no: int,
        cause: DockAction,
    ) -> None:
        dm, other = hurt.docking_master, cause.docking_master
        theirs = f"docking {_ids(cause.docking)} (action {cause_no})"
        if rule == "multi-sweep":
            message = (
                f"the path of docking {_ids(hurt.docking)} and that of {theirs} into the same "
                f"waiting part cross at cell {list(cell or ())}"
            )
            modules: tuple[int, ...] = (dm, other)
        elif rule == "multi-standoff":
            message = (
                f"{theirs} enters the stand-off room of docking {_ids(hurt.docking)} (its box "
                f"{STANDOFF_M:.2f} m back from its place, grown by {SEARCH_ROOM_M} m), or their "
                "rooms overlap"
            )
            modules = (dm, other)
        else:
            blocker = next(i for i in cause.docking if self.final_cell[i] == cell)
            message = (
                f"module {blocker} of {theirs} blocks docking master {dm}'s view of tag module "
                f"{hurt.tag_module}"
            )
            modules = (dm, blocker)
        self.report(rule, message, modules, step_no, hurt_no)

    # ------------------------------------------------------------ undock

    def check_undock(
        self,
        step_no: int,
        action_no: int,
        a: UndockAction,
        used: dict[frozenset[int], tuple[int, str]],
    ) -> list[frozenset[int]] | None:
        lists = {"moving": list(a.moving), "staying": list(a.staying)}
        if not self.common_checks(step_no, action_no, lists, {}, used):
            return None
        moving, staying = frozenset(a.moving), frozenset(a.staying)
        whole = self.side_component(
            [*a.moving, *a.staying], "moving + staying", step_no, action_no, "undock-component"
        )
        # Best effort when the sides are wrong: every touched component loses the moving part.
        touched = {self.component[i] for i in moving | staying}
        new_components = [moving, *(c - moving for c in touched if c - moving)]
        if whole is None:
            return new_components
        where = {"step_no": step_no, "action_no": action_no}
        for name, part in (("moving", moving), ("staying", staying)):
            if not is_connected(self.current[i] for i in part):
                self.report(
                    "undock-split",
                    f"`{name}` {_ids(part)} is not 4-connected in the current structure",
                    part,
                    **where,
                )
        moving_cells = {i: self.current[i] for i in moving}
        staying_cells = {i: self.current[i] for i in staying}
        d = a.direction
        if not slides_clear(moving_cells.values(), set(staying_cells.values()), d.opposite):
            mid, fid, t = _blocker(moving_cells, staying_cells, d) or (
                min(moving),
                min(staying),
                1,
            )
            self.report(
                "undock-slide",
                f"moving module {mid} {_sweep_words(t)} staying module {fid}'s cell "
                f"sliding away along {d.value}",
                (mid, fid),
                **where,
            )
        return new_components

    # ------------------------------------------------------------ after the last step

    def check_final(self) -> None:
        if not self.final_cell:
            return
        pieces = sorted({c for c in self.component.values()}, key=min)
        if len(pieces) != 1:
            listed = "; ".join(_ids(p) for p in pieces[:MAX_LISTED])
            more = " ..." if len(pieces) > MAX_LISTED else ""
            self.report(
                "not-assembled",
                f"after the last step there are {len(pieces)} components, not one: {listed}{more}",
                [min(p) for p in pieces],
            )
        if not self.reconfigure:
            return
        if len(pieces) == 1 and not _translation_of(self.current, self.final_cell):
            self.report(
                "final-arrangement",
                f"the assembled structure {_ids(self.final_cell)} is not arranged as the "
                "final cells (not the final cells shifted)",
                self.final_cell,
            )
        for i in sorted(self.final_cell):
            actual, final = self.heading[i], self.final_heading[i]
            if len(self.component[i]) == 1 or actual == final or i in self.heading_reported:
                continue
            self.report(
                "heading-change",
                f"module {i} faces {actual.value} initially and {final.value} finally, "
                "but is never alone to turn",
                (i,),
            )

    def check_metrics(self) -> None:
        metrics = self.plan.metrics
        counts = ("docking_steps", "lower_bound_steps")
        amounts = ("total_distance_m", "planning_time_s")
        ok: dict[str, Any] = {}
        for name in (*counts, *amounts):
            if name not in metrics:
                continue
            value = metrics[name]
            if (name in counts and not _is_count(value)) or (
                name in amounts and not _is_amount(value)
            ):
                kind = "a non-negative integer" if name in counts else "a non-negative number"
                self.report("metrics-type", f"metrics.{name} is {value!r}, expected {kind}")
            else:
                ok[name] = value
        self.check_step_metrics(ok)
        self.check_distance_metric(ok)

    def check_step_metrics(self, ok: dict[str, Any]) -> None:
        dock_steps = sum(1 for s in self.plan.steps if s.kind == "dock")
        if "docking_steps" not in self.plan.metrics:
            self.report("metrics-docking-steps", "metrics.docking_steps is missing")
        elif "docking_steps" in ok and ok["docking_steps"] != dock_steps:
            self.report(
                "metrics-docking-steps",
                f"metrics.docking_steps is {ok['docking_steps']}, the plan has {dock_steps} "
                "dock steps",
            )
        n = len(self.plan.modules)
        if self.plan.algorithm in ASSEMBLY_ALGORITHMS and "lower_bound_steps" in ok and n:
            if self.multi:
                bound = multi_lower_bound_steps(n)
                name = f"the multi-dock bound for {n} modules"
            else:
                bound = (n - 1).bit_length()  # ceil(log2 n), exactly, for integers n >= 1
                name = f"ceil(log2 {n})"
            if ok["lower_bound_steps"] != bound:
                self.report(
                    "metrics-lower-bound",
                    f"metrics.lower_bound_steps is {ok['lower_bound_steps']}, {name} is {bound}",
                )

    def check_distance_metric(self, ok: dict[str, Any]) -> None:
        given = "total_distance_m" in self.plan.metrics
        if not (given or self.plan.algorithm == "distance"):
            return
        no_start = sorted({m.id for m in self.plan.modules if m.start is None})
        if no_start:
            why = "metrics.total_distance_m is given" if given else "the algorithm is distance"
            self.report(
                "start-missing", f"{why}, but modules {_ids(no_start)} have no start", no_start
            )
            return
        if "total_distance_m" not in ok:
            return
        expected = total_distance_m(self.plan)
        if expected is None:  # an action names an unknown module: reported already
            return
        claimed = float(ok["total_distance_m"])
        moves = sum(
            len(a.docking) for s in self.plan.steps for a in s.actions if isinstance(a, DockAction)
        )
        tolerance = DISTANCE_ABS_TOL_PER_MOVE_M * moves + 1e-9
        if not math.isclose(claimed, expected, rel_tol=DISTANCE_REL_TOL, abs_tol=tolerance):
            self.report(
                "metrics-distance",
                f"metrics.total_distance_m is {claimed:.6f}, the distance model gives "
                f"{expected:.6f}",
            )
