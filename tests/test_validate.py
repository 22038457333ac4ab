"""The plan validator: hand-made valid plans pass; each hand-made invalid plan breaks one rule
and is reported with that rule id, naming the right step, action and modules."""

from __future__ import annotations

import copy
import json
import random
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs.cli import main as cli_main
from planner.distance_model import total_distance_m
from planner.errors import PlanFormatError
from planner.geometry import DIRECTIONS, Direction, slides_clear, step
from planner.plan import DockAction, Plan, Step, UndockAction, load_plan, plan_from_dict
from planner.random_shapes import random_polyomino
from planner.shapes import Shape, load_shape
from planner.validate import RULES, Violation, validate_plan
from tests.support.cli import run_gcs, run_main

# ---------------------------------------------------------------- plan builders

PX = Direction.PX

Json = dict[str, Any]


def mod(i: int, cell: tuple[int, int], heading: str, start: list[float] | None = None) -> Json:
    m: Json = {"id": i, "cell": list(cell), "heading": heading}
    if start is not None:
        m["start"] = start
    return m


def dock(docking: list[int], waiting: list[int], dm: int, tag: int, d: str) -> Json:
    return {
        "docking": docking,
        "waiting": waiting,
        "docking_master": dm,
        "tag_module": tag,
        "direction": d,
    }


def undock(moving: list[int], staying: list[int], d: str) -> Json:
    return {"moving": moving, "staying": staying, "direction": d}


def steps(*kinds_and_actions: tuple[str, list[Json]]) -> list[Json]:
    return [
        {"index": i, "kind": kind, "actions": actions}
        for i, (kind, actions) in enumerate(kinds_and_actions, start=1)
    ]


def plan_json(
    modules: list[Json],
    master: int,
    plan_steps: list[Json],
    metrics: Json,
    algorithm: str = "steps",
    initial: list[Json] | None = None,
) -> Json:
    data: Json = {
        "format": "modquad-plan/1",
        "algorithm": algorithm,
        "module_width_m": 0.5,
        "modules": modules,
        "master": master,
        "steps": plan_steps,
        "metrics": metrics,
    }
    if initial is not None:
        data["initial"] = initial
    return data


def two() -> Json:
    """1 docks onto the back of 2, travelling +x; 2's camera (+x) stays free."""
    return plan_json(
        [mod(1, (0, 0), "+x"), mod(2, (1, 0), "+x")],
        2,
        steps(("dock", [dock([1], [2], 1, 2, "+x")])),
        {"docking_steps": 1, "lower_bound_steps": 1},
    )


def square() -> Json:
    """A 2x2 square in two parallel steps: two pairs, then pair onto pair (+y)."""
    return plan_json(
        [mod(1, (0, 0), "+x"), mod(2, (1, 0), "+y"), mod(3, (0, 1), "+x"), mod(4, (1, 1), "+x")],
        4,
        steps(
            ("dock", [dock([1], [2], 1, 2, "+x"), dock([3], [4], 3, 4, "+x")]),
            ("dock", [dock([1, 2], [3, 4], 2, 4, "+y")]),
        ),
        {"docking_steps": 2, "lower_bound_steps": 2, "planning_time_s": 0.01},
    )


def u_slot() -> Json:
    """A U of five modules (legs 4 and 5 hang below the bar 1-2-3), then 6 fills the slot
    between the legs from below (+y): the only way in that does not pass through a leg."""
    return plan_json(
        [
            mod(1, (0, 1), "+x"),
            mod(2, (1, 1), "+y"),
            mod(3, (2, 1), "-x"),
            mod(4, (0, 0), "+y"),
            mod(5, (2, 0), "+y"),
            mod(6, (1, 0), "+y"),
        ],
        2,
        steps(
            ("dock", [dock([4], [1], 4, 1, "+y"), dock([5], [3], 5, 3, "+y")]),
            ("dock", [dock([1, 4], [2], 1, 2, "+x")]),
            ("dock", [dock([3, 5], [1, 2, 4], 3, 2, "-x")]),
            ("dock", [dock([6], [1, 2, 3, 4, 5], 6, 2, "+y")]),
        ),
        {"docking_steps": 4, "lower_bound_steps": 3},
    )


def reconfigure() -> Json:
    """A row 1-2-3 becomes an L: 3 undocks (+x), turns while alone, docks onto 2 from above."""
    return plan_json(
        [mod(1, (0, 0), "+x"), mod(2, (1, 0), "+x"), mod(3, (1, 1), "-y")],
        2,
        steps(
            ("undock", [undock([3], [1, 2], "+x")]),
            ("dock", [dock([3], [1, 2], 3, 2, "-y")]),
        ),
        {"docking_steps": 1},
        algorithm="reconfigure",
        initial=[mod(1, (0, 0), "+x"), mod(2, (1, 0), "+x"), mod(3, (2, 0), "+x")],
    )


def reconfigure_pieces() -> Json:
    """Initial: a pair 1-2 (kept whole, shifted) and a lone 3 elsewhere; 3 docks onto 1."""
    return plan_json(
        [mod(1, (0, 0), "-x"), mod(2, (0, 1), "+y"), mod(3, (1, 0), "-x")],
        2,
        steps(("dock", [dock([3], [1, 2], 3, 1, "-x")])),
        {"docking_steps": 1},
        algorithm="reconfigure",
        initial=[mod(1, (4, 4), "-x"), mod(2, (4, 5), "+y"), mod(3, (9, 9), "+x")],
    )


def reconfigure_singletons() -> Json:
    """Three lone modules (initial cells far apart) assemble into a row."""
    return plan_json(
        [mod(1, (0, 0), "+x"), mod(2, (1, 0), "+x"), mod(3, (2, 0), "+x")],
        3,
        steps(
            ("dock", [dock([1], [2], 1, 2, "+x")]),
            ("dock", [dock([1, 2], [3], 2, 3, "+x")]),
        ),
        {"docking_steps": 2},
        algorithm="reconfigure",
        initial=[mod(1, (0, 0), "-y"), mod(2, (5, 0), "-y"), mod(3, (9, 0), "-y")],
    )


def with_distance() -> Json:
    """`two` with starts: 1 flies from (0,0,1) to 0.5 m west of 2 at (3,0,1): 2.5 m."""
    data = two()
    data["algorithm"] = "distance"
    data["modules"][0]["start"] = [0.0, 0.0, 1.0]
    data["modules"][1]["start"] = [3.0, 0.0, 1.0]
    data["metrics"]["total_distance_m"] = 2.5
    return data


def multi_t() -> Json:
    """A multi plan: three lone modules dock into the lone master 1 at once, from the left
    (+x), the right (-x) and above (-y): a T in one step."""
    return plan_json(
        [mod(1, (0, 0), "-y"), mod(2, (-1, 0), "+x"), mod(3, (1, 0), "-x"), mod(4, (0, 1), "-y")],
        1,
        steps(
            (
                "dock",
                [
                    dock([2], [1], 2, 1, "+x"),
                    dock([3], [1], 3, 1, "-x"),
                    dock([4], [1], 4, 1, "-y"),
                ],
            )
        ),
        {"docking_steps": 1, "lower_bound_steps": 1},
        algorithm="multi",
    )


def multi_side_by_side() -> Json:
    """Multi: 3 and 4 dock side by side into the pair 1-2, both from above (-y): their
    stand-off rooms overlap."""
    return plan_json(
        [mod(1, (0, 0), "-x"), mod(2, (1, 0), "-x"), mod(3, (0, 1), "-y"), mod(4, (1, 1), "-y")],
        1,
        steps(
            ("dock", [dock([2], [1], 2, 1, "-x")]),
            ("dock", [dock([3], [1, 2], 3, 1, "-y"), dock([4], [1, 2], 4, 2, "-y")]),
        ),
        {"docking_steps": 2, "lower_bound_steps": 1},
        algorithm="multi",
    )


def multi_crossing() -> Json:
    """Multi: 2 docks into 1 from the left (+x) along row 0 while the part 3-6 docks into 1
    from below (+y); 6 ends on row 0 left of 2, so 2's path crosses it."""
    return plan_json(
        [
            mod(1, (0, 0), "+x"),
            mod(2, (-1, 0), "+x"),
            mod(3, (0, -1), "+y"),
            mod(4, (-1, -1), "+x"),
            mod(5, (-2, -1), "+x"),
            mod(6, (-2, 0), "-y"),
        ],
        1,
        steps(
            ("dock", [dock([4], [3], 4, 3, "+x"), dock([6], [5], 6, 5, "-y")]),
            ("dock", [dock([5, 6], [3, 4], 5, 4, "+x")]),
            ("dock", [dock([2], [1], 2, 1, "+x"), dock([3, 4, 5, 6], [1], 3, 1, "+y")]),
        ),
        {"docking_steps": 3, "lower_bound_steps": 2},
        algorithm="multi",
    )


def multi_blocked_view() -> Json:
    """Multi: 2 docks into 1 from the left (+x) while the row 3-4-5 docks into 1 from above
    (-y); 5 ends above 2's approach, inside its view of the tag on 1."""
    return plan_json(
        [
            mod(1, (0, 0), "-y"),
            mod(2, (-1, 0), "+x"),
            mod(3, (0, 1), "-y"),
            mod(4, (-1, 1), "+x"),
            mod(5, (-2, 1), "+x"),
        ],
        1,
        steps(
            ("dock", [dock([5], [4], 5, 4, "+x")]),
            ("dock", [dock([4, 5], [3], 4, 3, "+x")]),
            ("dock", [dock([2], [1], 2, 1, "+x"), dock([3, 4, 5], [1], 3, 1, "-y")]),
        ),
        {"docking_steps": 3, "lower_bound_steps": 2},
        algorithm="multi",
    )


VALID = {
    "multi_t": multi_t,
    "two": two,
    "square": square,
    "u_slot": u_slot,
    "reconfigure": reconfigure,
    "reconfigure_pieces": reconfigure_pieces,
    "reconfigure_singletons": reconfigure_singletons,
    "with_distance": with_distance,
}


def parsed(data: Json) -> Plan:
    return plan_from_dict(copy.deepcopy(data), "test")


# ---------------------------------------------------------------- valid plans


@pytest.mark.parametrize("name", sorted(VALID))
def test_hand_made_valid_plans_are_accepted(name: str) -> None:
    assert validate_plan(parsed(VALID[name]())) == []


@pytest.mark.parametrize("name", sorted(VALID))
def test_valid_plans_survive_a_json_round_trip(name: str) -> None:
    plan = parsed(VALID[name]())
    again = plan_from_dict(json.loads(plan.to_json()), "again")
    assert again == plan
    assert validate_plan(again) == []


def test_target_matches_up_to_translation() -> None:
    plan = parsed(square())
    shifted = Shape(frozenset({(10, -3), (11, -3), (10, -2), (11, -2)}), "sq2")
    assert validate_plan(plan, shifted) == []
    assert validate_plan(parsed(u_slot()), Shape(frozenset(
        (x, y) for x in range(3) for y in range(2)), "rect")) == []  # fmt: skip


# ---------------------------------------------------------------- invalid plans


def edit(base: Callable[[], Json], change: Callable[[Json], None]) -> Callable[[], Plan]:
    def build() -> Plan:
        data = base()
        change(data)
        return parsed(data)

    return build


def as_is(base: Callable[[], Json]) -> Callable[[], Plan]:
    return lambda: parsed(base())


def on_plan(base: Callable[[], Json], change: Callable[[Plan], None]) -> Callable[[], Plan]:
    """Edits the Plan object itself, for mistakes the JSON reader already refuses."""

    def build() -> Plan:
        plan = parsed(base())
        change(plan)
        return plan

    return build


def setter(*path_and_value: Any) -> Callable[[Json], None]:
    *path, value = path_and_value

    def change(data: Json) -> None:
        target: Any = data
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return change


def deleter(*path: Any) -> Callable[[Json], None]:
    def change(data: Json) -> None:
        target: Any = data
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return change


def both(*changes: Callable[[Json], None]) -> Callable[[Json], None]:
    def change(data: Json) -> None:
        for c in changes:
            c(data)

    return change


def append_step(kind: str, actions: list[Any]) -> Callable[[Plan], None]:
    def change(plan: Plan) -> None:
        plan.steps.append(Step(len(plan.steps) + 1, kind, actions))

    return change


def camera_faces_camera() -> Json:
    """Pair 1-2 is prebuilt; lone 3 docks onto 2 travelling -y while 2's camera looks +y."""
    return plan_json(
        [mod(1, (0, 0), "-x"), mod(2, (1, 0), "+y"), mod(3, (1, 1), "-y")],
        1,
        steps(("dock", [dock([3], [1, 2], 3, 2, "-y")])),
        {"docking_steps": 1},
        algorithm="reconfigure",
        initial=[mod(1, (0, 0), "-x"), mod(2, (1, 0), "+y"), mod(3, (7, 7), "+x")],
    )


def three_with_shared_cell() -> Json:
    """2 docks onto 1 (-x), then 3 docks onto 1 from the very cell 2 holds."""
    return plan_json(
        [mod(1, (0, 0), "+y"), mod(2, (1, 0), "-x"), mod(3, (1, 0), "-x")],
        1,
        steps(("dock", [dock([2], [1], 2, 1, "-x")]), ("dock", [dock([3], [1, 2], 3, 1, "-x")])),
        {"docking_steps": 2, "lower_bound_steps": 2},
    )


def zero_step_reconfigure() -> Json:
    """Initial pair side by side, final pair stacked, and no steps to get there."""
    return plan_json(
        [mod(1, (0, 0), "+x"), mod(2, (0, 1), "+x")],
        2,
        [],
        {"docking_steps": 0},
        algorithm="reconfigure",
        initial=[mod(1, (0, 0), "+x"), mod(2, (1, 0), "+x")],
    )


def wrong_arrangement() -> Json:
    """Initial pair 1-2 lies side by side, final 1-2 are stacked; 3 docks onto the pair."""
    data = reconfigure_pieces()
    data["initial"] = [mod(1, (4, 4), "-x"), mod(2, (5, 4), "+y"), mod(3, (9, 9), "+x")]
    return data


def split_undock() -> Json:
    """A T (2 on top of the row 1-2-3... as 4); the middle column undocks, leaving 1 and 3."""
    return plan_json(
        [mod(1, (0, 0), "+x"), mod(2, (1, 0), "-y"), mod(3, (2, 0), "-x"), mod(4, (1, -1), "-y")],
        4,
        steps(("undock", [undock([2, 4], [1, 3], "-y")])),
        {"docking_steps": 0},
        algorithm="reconfigure",
        initial=[
            mod(1, (0, 0), "+x"),
            mod(2, (1, 0), "-y"),
            mod(3, (2, 0), "-x"),
            mod(4, (1, -1), "-y"),
        ],
    )


@dataclass
class Case:
    rule: str
    build: Callable[[], Plan]
    step: int | None = None
    action: int | None = None
    modules: tuple[int, ...] = ()
    # Rules that necessarily follow from the one mistake (none for most cases).
    also: frozenset[str] = field(default_factory=frozenset)
    target: str | None = None


CASES: dict[str, Case] = {
    "algorithm": Case("algorithm", on_plan(two, lambda p: setattr(p, "algorithm", "magic"))),
    "module-width": Case("module-width", on_plan(two, lambda p: setattr(p, "module_width_m", 0))),
    "module-ids-gap": Case(
        "module-ids",
        edit(
            two,
            both(
                setter("modules", 1, "id", 3),
                setter("master", 3),
                setter("steps", 0, "actions", 0, "waiting", [3]),
                setter("steps", 0, "actions", 0, "tag_module", 3),
            ),
        ),
        modules=(3,),
    ),
    "module-ids-none": Case(
        "module-ids",
        edit(two, both(setter("modules", []), setter("steps", []), setter("metrics", {}))),
        also=frozenset({"master", "metrics-docking-steps"}),
    ),
    "cells-unique": Case(
        "cells-unique",
        as_is(three_with_shared_cell),
        modules=(2, 3),
        also=frozenset({"slide"}),  # 3 arrives on 2's cell
    ),
    "cells-connected": Case(
        "cells-connected",
        edit(two, both(setter("modules", 1, "cell", [3, 0]))),
        modules=(2,),
        also=frozenset({"tag-adjacent"}),  # a dock joins only neighbours
    ),
    "master": Case("master", edit(two, setter("master", 9)), modules=(9,)),
    "master-camera-blocked": Case(
        "master-camera-blocked", edit(two, setter("master", 1)), modules=(1, 2)
    ),
    "initial-missing": Case(
        "initial-missing", edit(two, setter("algorithm", "reconfigure")), also=frozenset()
    ),
    "initial-unexpected": Case(
        "initial-unexpected",
        edit(two, setter("initial", [mod(1, (0, 0), "+x"), mod(2, (1, 0), "+x")])),
    ),
    "initial-ids": Case(
        "initial-ids",
        edit(reconfigure, lambda d: d["initial"].append(mod(4, (8, 8), "+x"))),
        modules=(4,),
    ),
    "initial-cells": Case(
        "initial-cells",
        edit(reconfigure_singletons, setter("initial", 1, "cell", [0, 0])),
        modules=(1, 2),
    ),
    "target-shape": Case("target-shape", lambda: parsed(square()), target="square3"),
    "step-index": Case("step-index", edit(square, setter("steps", 1, "index", 3)), 2),
    "step-kind-unknown": Case(
        "step-kind", on_plan(square, append_step("hover", [UndockAction([1], [2], PX)])), 3
    ),
    "step-kind-mismatch": Case(
        "step-kind",
        on_plan(square, append_step("undock", [DockAction([1], [2], 1, 2, PX)])),
        3,
        1,
    ),
    "empty-step": Case("empty-step", on_plan(square, append_step("undock", [])), 3),
    "empty-list": Case(
        "empty-list",
        on_plan(square, append_step("undock", [UndockAction([], [1, 2, 3, 4], PX)])),
        3,
        1,
    ),
    "duplicate-id": Case(
        "duplicate-id",
        edit(square, setter("steps", 0, "actions", 0, "docking", [1, 1])),
        1,
        1,
        (1,),
    ),
    "unknown-module": Case(
        "unknown-module",
        edit(square, setter("steps", 1, "actions", 0, "waiting", [3, 4, 9])),
        2,
        1,
        (9,),
        also=frozenset({"not-assembled"}),  # the action cannot be carried out
    ),
    "action-overlap": Case(
        "action-overlap",
        edit(square, setter("steps", 1, "actions", 0, "waiting", [2, 3, 4])),
        2,
        1,
        (2,),
        also=frozenset({"not-assembled"}),
    ),
    "component-busy": Case(
        "component-busy",
        edit(square, lambda d: d["steps"][0]["actions"].append(dock([2], [1], 2, 1, "-x"))),
        1,
        3,
        (1, 2),
    ),
    "dock-component-part": Case(
        "dock-component",
        edit(square, setter("steps", 1, "actions", 0, "docking", [2])),
        2,
        1,
        (2,),
    ),
    "dock-component-spans": Case(
        "dock-component",
        edit(
            square,
            both(
                setter("steps", 1, "actions", 0, "docking", [1, 2, 3]),
                setter("steps", 1, "actions", 0, "waiting", [4]),
            ),
        ),
        2,
        1,
        (1, 2, 3),
    ),
    "dock-component-same": Case(
        "dock-component",
        on_plan(square, append_step("dock", [DockAction([1], [2], 1, 2, PX)])),
        3,
        1,
        (1, 2, 3, 4),
        also=frozenset({"metrics-docking-steps"}),  # a third dock step, uncounted
    ),
    "docking-master-side": Case(
        "docking-master-side",
        edit(square, setter("steps", 1, "actions", 0, "docking_master", 3)),
        2,
        1,
        (3,),
    ),
    "tag-module-side": Case(
        "tag-module-side",
        edit(square, setter("steps", 1, "actions", 0, "tag_module", 1)),
        2,
        1,
        (1,),
    ),
    "arrangement": Case("arrangement", as_is(wrong_arrangement), 1, 1, (1, 2)),
    "camera-direction": Case(
        "camera-direction", edit(square, setter("modules", 1, "heading", "+x")), 2, 1, (2,)
    ),
    "camera-blocked": Case(
        "camera-blocked",
        edit(
            square,
            both(
                setter("steps", 1, "actions", 0, "docking_master", 1),
                setter("steps", 1, "actions", 0, "direction", "+x"),
            ),
        ),
        2,
        1,
        (1, 2),
    ),
    "tag-adjacent": Case(
        "tag-adjacent",
        edit(square, setter("steps", 1, "actions", 0, "tag_module", 3)),
        2,
        1,
        (2, 3),
    ),
    "camera-faces-camera": Case("camera-faces-camera", as_is(camera_faces_camera), 1, 1, (2, 3)),
    "slide": Case(
        "slide",
        edit(
            u_slot,
            both(
                setter("modules", 5, "heading", "+x"),
                setter("steps", 3, "actions", 0, "direction", "+x"),
                setter("steps", 3, "actions", 0, "tag_module", 5),
            ),
        ),
        4,
        1,
        (4, 6),
    ),
    "undock-component": Case(
        "undock-component",
        edit(reconfigure, setter("steps", 0, "actions", 0, "staying", [1])),
        1,
        1,
        (1, 3),
    ),
    "undock-split": Case(
        "undock-split",
        as_is(split_undock),
        1,
        1,
        (1, 3),
        # The two halves of the row cannot be one component again, nor be rejoined.
        also=frozenset({"not-assembled"}),
    ),
    "undock-slide": Case(
        "undock-slide",
        edit(reconfigure, setter("steps", 0, "actions", 0, "direction", "-x")),
        1,
        1,
        (2, 3),
    ),
    "not-assembled": Case(
        "not-assembled",
        edit(two, both(setter("steps", []), setter("metrics", {"docking_steps": 0}))),
        modules=(1, 2),
    ),
    "final-arrangement": Case("final-arrangement", as_is(zero_step_reconfigure), modules=(1, 2)),
    "heading-change": Case(
        "heading-change", edit(reconfigure, setter("initial", 0, "heading", "-y")), modules=(1,)
    ),
    # 2 really faces +y when 3 docks onto it from above: 3 would track its camera face.
    "heading-change-at-dock": Case(
        "heading-change", edit(reconfigure, setter("initial", 1, "heading", "+y")), 2, 1, (2,)
    ),
    "metrics-type": Case("metrics-type", edit(square, setter("metrics", "docking_steps", "2"))),
    "metrics-type-negative-time": Case(
        "metrics-type", edit(square, setter("metrics", "planning_time_s", -1))
    ),
    "metrics-docking-steps-wrong": Case(
        "metrics-docking-steps", edit(square, setter("metrics", "docking_steps", 3))
    ),
    "metrics-docking-steps-missing": Case(
        "metrics-docking-steps", edit(square, deleter("metrics", "docking_steps"))
    ),
    "metrics-lower-bound": Case(
        "metrics-lower-bound", edit(u_slot, setter("metrics", "lower_bound_steps", 2))
    ),
    "metrics-lower-bound-multi": Case(
        "metrics-lower-bound", edit(multi_t, setter("metrics", "lower_bound_steps", 2))
    ),
    "component-busy-not-multi": Case(
        # Only multi plans may dock several parts into one waiting part at once.
        "component-busy",
        edit(multi_t, setter("algorithm", "steps")),
        1,
        2,
        (1,),
        frozenset({"not-assembled", "metrics-lower-bound"}),
    ),
    "multi-standoff": Case("multi-standoff", as_is(multi_side_by_side), 2, 1, (3, 4)),
    "multi-sweep": Case(
        "multi-sweep",
        as_is(multi_crossing),
        3,
        1,
        (2, 3),
        frozenset({"multi-standoff", "multi-view"}),
    ),
    "multi-view": Case("multi-view", as_is(multi_blocked_view), 3, 1, (2, 5)),
    "start-missing-total": Case(
        "start-missing",
        edit(with_distance, both(setter("algorithm", "steps"), deleter("modules", 1, "start"))),
        modules=(2,),
    ),
    "start-missing-distance": Case(
        "start-missing",
        edit(
            with_distance,
            both(
                deleter("modules", 0, "start"),
                deleter("modules", 1, "start"),
                deleter("metrics", "total_distance_m"),
            ),
        ),
        modules=(1, 2),
    ),
    "metrics-distance": Case(
        "metrics-distance", edit(with_distance, setter("metrics", "total_distance_m", 2.6))
    ),
}


def _check_case(case: Case, violations: list[Violation]) -> Violation:
    rules = {v.rule for v in violations}
    assert case.rule in rules, violations
    assert rules <= {case.rule} | case.also, violations
    found = next(v for v in violations if v.rule == case.rule)
    assert (found.step, found.action) == (case.step, case.action), found
    assert found.modules == case.modules, found
    if case.step is not None:
        place = f"step {case.step}" + (f" action {case.action}" if case.action else "")
        assert found.message.startswith(place + ":"), found.message
    for module_id in case.modules:
        assert re.search(rf"\b{module_id}\b", found.message), found.message
    assert "\n" not in found.message
    return found


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_broken_rule_is_reported_with_its_place(name: str) -> None:
    case = CASES[name]
    target = load_shape(case.target) if case.target else None
    _check_case(case, validate_plan(case.build(), target))


def test_every_rule_has_a_case() -> None:
    assert {case.rule for case in CASES.values()} == set(RULES)


def test_violation_interface() -> None:
    (v,) = validate_plan(CASES["camera-direction"].build())
    assert isinstance(v, Violation)
    assert str(v) == f"camera-direction: {v.message}"
    with pytest.raises(AttributeError):
        v.rule = "other"  # type: ignore[misc]


def test_several_mistakes_are_all_reported_in_plan_order() -> None:
    data = square()
    data["steps"][0]["actions"][1]["direction"] = "+y"  # 3 faces +x: camera-direction
    data["master"] = 1  # blocked by 2
    data["metrics"]["docking_steps"] = 5
    rules = [v.rule for v in validate_plan(parsed(data))]
    assert rules[0] == "master-camera-blocked"
    assert "camera-direction" in rules and "tag-adjacent" in rules
    assert rules[-1] == "metrics-docking-steps"


def test_lower_bound_is_not_checked_for_reconfiguration() -> None:
    data = reconfigure()
    data["metrics"]["lower_bound_steps"] = 7
    assert validate_plan(parsed(data)) == []


def test_a_heading_is_judged_when_it_matters_not_only_at_the_end() -> None:
    # Pairs 1-3 and 2-4 exist; 1 faces -y (final: +x) yet guides its pair onto 2-4 while
    # attached. Being split off alone and docking again later does not undo that dock.
    data = plan_json(
        [mod(1, (0, 0), "+x"), mod(2, (1, 0), "+y"), mod(3, (0, 1), "+x"), mod(4, (1, 1), "+x")],
        4,
        steps(
            ("dock", [dock([1, 3], [2, 4], 1, 2, "+x")]),
            ("undock", [undock([1], [2, 3, 4], "-y")]),
            ("dock", [dock([1], [2, 3, 4], 1, 2, "+x")]),
        ),
        {"docking_steps": 2},
        algorithm="reconfigure",
        initial=[
            mod(1, (0, 0), "-y"),
            mod(2, (5, 0), "+y"),
            mod(3, (0, 1), "+x"),
            mod(4, (5, 1), "+x"),
        ],
    )
    (v,) = validate_plan(parsed(data))
    assert (v.rule, v.step, v.action, v.modules) == ("heading-change", 1, 1, (1,))
    assert v.message.startswith("step 1 action 1: docking master 1 faces -y, not its final +x")
    data["initial"][0]["heading"] = "+x"
    assert validate_plan(parsed(data)) == []


def test_a_module_alone_after_an_undock_may_turn() -> None:
    # In `reconfigure`, module 3 heads +x initially and -y finally: fine, it was alone.
    data = reconfigure()
    assert data["initial"][2]["heading"] != data["modules"][2]["heading"]
    assert validate_plan(parsed(data)) == []


def test_total_distance_survives_the_rounding_of_starts(tmp_path: Path) -> None:
    # Module 1 is 0.4 um short of its docked place: the total computed before writing is
    # 4e-7 m, but the file keeps starts to 6 decimals, so recomputed from the file it is 0.
    data = with_distance()
    data["modules"][1]["start"] = [0.5000004, 0.0, 1.0]
    plan = parsed(data)
    plan.metrics["total_distance_m"] = total_distance_m(plan)
    assert plan.metrics["total_distance_m"] == pytest.approx(4e-7)
    assert validate_plan(plan) == []
    plan.write(tmp_path / "p.json")
    reread = load_plan(tmp_path / "p.json")
    assert total_distance_m(reread) == 0.0
    assert validate_plan(reread) == []
    reread.metrics["total_distance_m"] = 1e-5  # beyond rounding: a wrong total
    assert [v.rule for v in validate_plan(reread)] == ["metrics-distance"]


def test_single_module_plan_is_valid() -> None:
    data = plan_json([mod(1, (0, 0), "+y")], 1, [], {"docking_steps": 0, "lower_bound_steps": 0})
    assert validate_plan(parsed(data)) == []


# ---------------------------------------------------------------- the CLI


def write(tmp: Path, name: str, content: str | bytes) -> str:
    path = tmp / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    return str(path)


def test_cli_valid_plan_exits_0(tmp_path: Path) -> None:
    path = write(tmp_path, "sq.json", json.dumps(square()))
    result = run_gcs("validate", path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines() == [f"{path}: valid (4 modules, 2 steps (2 dock))"]
    shifted = write(tmp_path, "sq.txt", "##\n##\n")
    assert run_main("validate", path, "--target", shifted).returncode == 0


def test_cli_invalid_plan_prints_each_violation_and_exits_1(tmp_path: Path) -> None:
    data = square()
    data["steps"][0]["actions"][1]["direction"] = "+y"
    data["metrics"]["docking_steps"] = 5
    path = write(tmp_path, "bad.json", json.dumps(data))
    result = run_gcs("validate", path)
    assert result.returncode == 1
    lines = result.stdout.strip().splitlines()
    assert lines[0].startswith("camera-direction: step 1 action 2: docking master 3")
    assert any(line.startswith("tag-adjacent: step 1 action 2:") for line in lines)
    assert lines[-2].startswith("metrics-docking-steps: ")
    assert (
        lines[-1] == f"{path}: INVALID: {len(lines) - 1} violations (4 modules, 2 steps (2 dock))"
    )


def test_cli_target_mismatch_exits_1(tmp_path: Path) -> None:
    path = write(tmp_path, "sq.json", json.dumps(square()))
    result = run_main("validate", path, "--target", "square3")
    assert result.returncode == 1
    assert result.stdout.startswith("target-shape: final cells differ from target 'square3'")


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("{", "invalid JSON"),
        (b"\xff\xfe\x00binary", "not a text file"),
        ('{"format": "modquad-plan/2"}', "format: expected 'modquad-plan/1'"),
        ("[" * 100_000, "nested too deeply"),
        (
            '{"format": "modquad-plan/1", "algorithm": "steps", "module_width_m": 1'
            + "0" * 5000
            + "}",
            "cannot be read",
        ),
    ],
)
def test_cli_unreadable_plan_exits_2_with_one_line(
    tmp_path: Path, content: str | bytes, expected: str
) -> None:
    path = write(tmp_path, "plan.json", content)
    result = run_main("validate", path)
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr.count("\n") == 1 and expected in result.stderr, result.stderr
    assert result.stderr.startswith(f"modquad-gcs: error: {path}")


def test_cli_process_never_shows_a_traceback_for_undecodable_json(tmp_path: Path) -> None:
    path = write(tmp_path, "deep.json", "[" * 100_000)
    result = run_gcs("validate", path)
    assert result.returncode == 2
    assert result.stderr == f"modquad-gcs: error: {path}: cannot be read: nested too deeply\n"


def test_cli_missing_plan_and_bad_arguments_exit_2(tmp_path: Path) -> None:
    missing = run_main("validate", str(tmp_path / "nope.json"))
    assert missing.returncode == 2 and "no such file" in missing.stderr
    no_args = run_main("validate")
    assert no_args.returncode == 2 and no_args.stderr.count("\n") == 1
    unknown = run_main("validate", "x.json", "--frobnicate")
    assert unknown.returncode == 2 and "unrecognized arguments" in unknown.stderr


# ---------------------------------------------------------------- never a traceback


def _cli_in_process(content: bytes) -> int:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "plan.json"
        path.write_bytes(content)
        return cli_main(["validate", str(path)])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300))
def test_random_bytes_never_crash_the_cli(content: bytes) -> None:
    assert _cli_in_process(content) in (1, 2)


small_ids = st.integers(min_value=0, max_value=5)
directions = st.sampled_from(["+x", "-x", "+y", "-y"])
cells = st.lists(st.integers(min_value=-2, max_value=2), min_size=2, max_size=2)
module_entries = st.fixed_dictionaries(
    {"id": small_ids, "cell": cells, "heading": directions},
    optional={"start": st.lists(st.floats(-10, 10), min_size=3, max_size=3)},
)
id_lists = st.lists(small_ids, min_size=1, max_size=4)
dock_actions = st.fixed_dictionaries(
    {
        "docking": id_lists,
        "waiting": id_lists,
        "docking_master": small_ids,
        "tag_module": small_ids,
        "direction": directions,
    }
)
undock_actions = st.fixed_dictionaries(
    {"moving": id_lists, "staying": id_lists, "direction": directions}
)
plan_steps = st.one_of(
    st.fixed_dictionaries(
        {
            "index": st.integers(0, 4),
            "kind": st.just("dock"),
            "actions": st.lists(dock_actions, min_size=1, max_size=3),
        }
    ),
    st.fixed_dictionaries(
        {
            "index": st.integers(0, 4),
            "kind": st.just("undock"),
            "actions": st.lists(undock_actions, min_size=1, max_size=3),
        }
    ),
)
metric_values = st.one_of(st.integers(-1, 5), st.floats(allow_nan=True), st.text(max_size=3))
near_plans = st.fixed_dictionaries(
    {
        "format": st.just("modquad-plan/1"),
        "algorithm": st.sampled_from(["steps", "distance", "reconfigure"]),
        "modules": st.lists(module_entries, min_size=0, max_size=5),
        "master": small_ids,
        "steps": st.lists(plan_steps, max_size=4),
        "metrics": st.dictionaries(
            st.sampled_from(
                ["docking_steps", "lower_bound_steps", "total_distance_m", "planning_time_s"]
            ),
            metric_values,
        ),
    },
    optional={"initial": st.lists(module_entries, max_size=5)},
)


@settings(max_examples=400, deadline=None)
@given(near_plans)
def test_near_valid_random_plans_give_violations_never_exceptions(data: Json) -> None:
    try:
        plan = plan_from_dict(data, "random")
    except PlanFormatError:
        return
    violations = validate_plan(plan)
    assert all(v.rule in RULES and "\n" not in v.message for v in violations)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(near_plans)
def test_random_plans_through_the_cli_exit_0_1_or_2(data: Json) -> None:
    code = _cli_in_process(json.dumps(data).encode())
    assert code in (0, 1, 2)
    if code == 0:
        assert validate_plan(plan_from_dict(data)) == []


# ---------------------------------------------------------------- random legal plans
#
# An independent random generator of legal assembly plans (greedy random docks between
# adjacent components, headings fixed as roles demand): the validator must accept every one,
# and every reconfiguration derived from one by undoing and redoing its last docking steps.


def random_legal_assembly(shape: Shape, rng: random.Random) -> Json | None:
    """A random plan obeying every rule for `shape`, or None if the random choices got stuck."""
    ids = {cell: i for i, cell in enumerate(shape.sorted_cells(), start=1)}
    cell_of = {i: c for c, i in ids.items()}
    heading: dict[int, Direction] = {}
    forbidden: dict[int, set[Direction]] = {i: set() for i in cell_of}
    parts: list[frozenset[int]] = [frozenset((i,)) for i in cell_of]
    plan_steps: list[tuple[str, list[Json]]] = []
    while len(parts) > 1:
        rng.shuffle(parts)
        free, actions, merged = list(parts), [], []
        while free:
            a = free.pop()
            partner = next(
                (
                    (b, dock_)
                    for b in free
                    for dock_ in _legal_docks(a, b, cell_of, heading, forbidden, rng)
                ),
                None,
            )
            if partner is None:
                merged.append(a)
                continue
            b, (dm, tag, d) = partner
            free.remove(b)
            heading[dm] = d
            forbidden[tag].add(d.opposite)
            actions.append(dock(sorted(a), sorted(b), dm, tag, d.value))
            merged.append(a | b)
        if not actions:
            return None
        parts = merged
        plan_steps.append(("dock", actions))
    occupied = set(ids)
    for i in cell_of:
        if i not in heading:
            choices = [d for d in DIRECTIONS if d not in forbidden[i]]
            if not choices:  # tags on all four faces tracked: no face left for the camera
                return None
            heading[i] = rng.choice(choices)
    masters = [i for i in cell_of if step(cell_of[i], heading[i]) not in occupied]
    if not masters:
        return None
    n = len(cell_of)
    return plan_json(
        [mod(i, cell_of[i], heading[i].value) for i in sorted(cell_of)],
        rng.choice(masters),
        steps(*plan_steps),
        {"docking_steps": len(plan_steps), "lower_bound_steps": (n - 1).bit_length()},
    )


def _legal_docks(
    a: frozenset[int],
    b: frozenset[int],
    cell_of: dict[int, tuple[int, int]],
    heading: dict[int, Direction],
    forbidden: dict[int, set[Direction]],
    rng: random.Random,
) -> list[tuple[int, int, Direction]]:
    """Every (docking master in a, tag module in b, direction) a may dock onto b with."""
    cells_b = {cell_of[i]: i for i in b}
    found = []
    for dm in a:
        for d in DIRECTIONS:
            tag = cells_b.get(step(cell_of[dm], d))
            if tag is None or heading.get(dm, d) != d or d in forbidden[dm]:
                continue
            if heading.get(tag) == d.opposite:
                continue
            if slides_clear([cell_of[i] for i in a], set(cells_b), d):
                found.append((dm, tag, d))
    rng.shuffle(found)
    return found


def undo_and_redo(assembly: Json, k: int, rng: random.Random) -> Json:
    """A reconfiguration from the assembled structure (shifted) that undocks the last k
    docking steps in reverse and docks them again; modules left alone get random headings."""
    dock_steps = assembly["steps"][len(assembly["steps"]) - k :]
    alone: set[int] = set()
    for s in dock_steps:
        for a in s["actions"]:
            alone |= {i for side in (a["docking"], a["waiting"]) if len(side) == 1 for i in side}
    initial = [
        mod(
            m["id"],
            (m["cell"][0] + 7, m["cell"][1] - 3),
            rng.choice(list(FLIP)) if m["id"] in alone else m["heading"],
        )
        for m in assembly["modules"]
    ]
    undocks = [
        ("undock", [undock(a["docking"], a["waiting"], FLIP[a["direction"]]) for a in s["actions"]])
        for s in reversed(dock_steps)
    ]
    redocks = [("dock", s["actions"]) for s in dock_steps]
    return plan_json(
        assembly["modules"],
        assembly["master"],
        steps(*undocks, *redocks),
        {"docking_steps": k},
        algorithm="reconfigure",
        initial=initial,
    )


FLIP = {"+x": "-x", "-x": "+x", "+y": "-y", "-y": "+y"}


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 24), st.integers(0, 10**6))
def test_random_legal_plans_and_their_reconfigurations_are_valid(n: int, seed: int) -> None:
    rng = random.Random(seed)
    shape = random_polyomino(n, seed)
    assembly = next(
        (p for p in (random_legal_assembly(shape, rng) for _ in range(20)) if p is not None), None
    )
    if assembly is None:  # the greedy generator got stuck 20 times: nothing to judge
        return
    assert validate_plan(parsed(assembly), shape) == []
    k = rng.randint(0, len(assembly["steps"]))
    reconfiguration = undo_and_redo(assembly, k, rng)
    assert validate_plan(parsed(reconfiguration), shape) == []
    # A module that stays attached throughout cannot have started with another heading.
    kept = _never_alone(assembly, k)
    if kept:
        victim = rng.choice(sorted(kept))
        entry = reconfiguration["initial"][victim - 1]
        entry["heading"] = FLIP[entry["heading"]]
        found = validate_plan(parsed(reconfiguration), shape)
        assert {v.rule for v in found} == {"heading-change"}, found
        assert any(v.modules == (victim,) for v in found)


def _never_alone(assembly: Json, k: int) -> set[int]:
    """Modules in a component of two or more throughout the undo-redo of the last k steps."""
    dock_steps = assembly["steps"][len(assembly["steps"]) - k :]
    ids = {m["id"] for m in assembly["modules"]}
    for s in dock_steps:
        for a in s["actions"]:
            for side in (a["docking"], a["waiting"]):
                if len(side) == 1:
                    ids -= set(side)
    return ids
