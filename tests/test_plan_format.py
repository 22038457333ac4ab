"""The `modquad-plan/1` file form (planner/plan.py): round trip, ill-formed plans rejected with
the JSON path of the fault, random input never a traceback; docs/PLAN_FORMAT.md kept true."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.errors import PlanFormatError
from planner.geometry import Direction
from planner.plan import (
    DockAction,
    InitialModule,
    Plan,
    PlanModule,
    Step,
    UndockAction,
    load_plan,
    parse_plan,
    plan_from_dict,
)
from planner.validate import RULES, validate_plan

DOC = Path(__file__).resolve().parents[1] / "docs" / "PLAN_FORMAT.md"


def sample() -> dict[str, Any]:
    """A reconfiguration plan using every field: 3 undocks from the row 1-2-3 and docks on 2."""
    return {
        "format": "modquad-plan/1",
        "algorithm": "reconfigure",
        "module_width_m": 0.4,
        "modules": [
            {"id": 1, "cell": [0, 0], "heading": "+x", "start": [0.0, 0.0, 2.0]},
            {"id": 2, "cell": [1, 0], "heading": "+x", "start": [0.4, 0.0, 2.0]},
            {"id": 3, "cell": [1, 1], "heading": "-y", "start": [0.8, 0.0, 2.0]},
        ],
        "initial": [
            {"id": 1, "cell": [0, 0], "heading": "+x"},
            {"id": 2, "cell": [1, 0], "heading": "+x"},
            {"id": 3, "cell": [2, 0], "heading": "+x"},
        ],
        "master": 2,
        "steps": [
            {
                "index": 1,
                "kind": "undock",
                "actions": [{"moving": [3], "staying": [1, 2], "direction": "+x"}],
            },
            {
                "index": 2,
                "kind": "dock",
                "actions": [
                    {
                        "docking": [3],
                        "waiting": [1, 2],
                        "docking_master": 3,
                        "tag_module": 2,
                        "direction": "-y",
                    }
                ],
            },
        ],
        "metrics": {"docking_steps": 1, "total_distance_m": 0.565685, "planning_time_s": 0.0},
    }


def test_sample_reads_into_the_data_classes() -> None:
    plan = plan_from_dict(sample())
    assert plan.algorithm == "reconfigure" and plan.module_width_m == 0.4
    assert plan.modules[2] == PlanModule(3, (1, 1), Direction.NY, (0.8, 0.0, 2.0))
    assert plan.initial is not None and plan.initial[2] == InitialModule(3, (2, 0), Direction.PX)
    assert plan.steps[0] == Step(1, "undock", [UndockAction([3], [1, 2], Direction.PX)])
    assert plan.steps[1].actions == [DockAction([3], [1, 2], 3, 2, Direction.NY)]
    assert plan.module(2).cell == (1, 0) and plan.docking_steps == 1


def test_sample_is_a_valid_plan() -> None:
    # 3 flies from (0.8, 0, 2) to (0.4, 0.4, 2): 0.4 * sqrt(2) = 0.565685 m.
    assert validate_plan(plan_from_dict(sample())) == []


def test_round_trip_through_json_text() -> None:
    plan = plan_from_dict(sample())
    again = parse_plan(plan.to_json(), "again")
    assert again == plan
    assert json.loads(plan.to_json()) == sample()


def test_write_then_load(tmp_path: Path) -> None:
    plan = plan_from_dict(sample())
    path = tmp_path / "plan.json"
    plan.write(path)
    assert load_plan(path) == plan
    assert [p.name for p in tmp_path.iterdir()] == ["plan.json"]  # no temporary left behind


def test_writing_sorts_id_lists_and_rounds_starts() -> None:
    plan = Plan(
        "steps",
        [PlanModule(2, (1, 0), Direction.PX, (1 / 3, 0.0, 1.0)), PlanModule(1, (0, 0), Direction.PX)],
        2,
        [Step(1, "dock", [DockAction([1], [2], 1, 2, Direction.PX)])],
        metrics={"docking_steps": 1},
    )  # fmt: skip
    data = json.loads(plan.to_json())
    assert data["modules"][0]["start"] == [0.333333, 0.0, 1.0]
    assert "start" not in data["modules"][1] and "initial" not in data
    assert list(data) == [
        "format",
        "algorithm",
        "module_width_m",
        "modules",
        "master",
        "steps",
        "metrics",
    ]


def test_optional_fields_take_their_defaults() -> None:
    data = sample()
    for key in ("module_width_m", "metrics", "initial"):
        del data[key]
    data["algorithm"] = "steps"
    plan = plan_from_dict(data)
    assert plan.module_width_m == 0.5 and plan.metrics == {} and plan.initial is None


# ---------------------------------------------------------------- ill-formed plans


def broken(path: tuple[Any, ...], value: Any = None, delete: bool = False) -> dict[str, Any]:
    data = copy.deepcopy(sample())
    target: Any = data
    for key in path[:-1]:
        target = target[key]
    if delete:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return data


MISSING = [
    (("algorithm",), "algorithm: missing"),
    (("modules",), "modules: missing"),
    (("steps",), "steps: missing"),
    (("master",), "master: expected an integer, got null"),
    (("modules", 1, "cell"), "modules[1].cell: missing"),
    (("modules", 0, "heading"), "modules[0].heading: missing"),
    (("modules", 2, "id"), "modules[2].id: missing"),
    (("initial", 0, "heading"), "initial[0].heading: missing"),
    (("steps", 0, "kind"), "steps[0].kind: missing"),
    (("steps", 1, "index"), "steps[1].index: missing"),
    (("steps", 1, "actions"), "steps[1].actions: missing"),
    (("steps", 1, "actions", 0, "tag_module"), "steps[1].actions[0].tag_module: missing"),
    (("steps", 1, "actions", 0, "docking"), "steps[1].actions[0].docking: missing"),
    (("steps", 0, "actions", 0, "staying"), "steps[0].actions[0].staying: missing"),
]

WRONG = [
    (("format",), "modquad-plan/2", "format: expected 'modquad-plan/1', got \"modquad-plan/2\""),
    (("format",), None, "format: expected 'modquad-plan/1', got null"),
    (("algorithm",), "fastest", "algorithm: expected one of steps, distance, reconfigure"),
    (("algorithm",), 3, "algorithm: expected str, got 3"),
    (("module_width_m",), -1, "module_width_m: must be positive"),
    (("module_width_m",), "0.5", 'module_width_m: expected a finite number, got "0.5"'),
    (("modules",), {}, "modules: expected list"),
    (("modules", 0), 7, "modules[0]: expected an object"),
    (("modules", 0, "id"), 1.5, "modules[0].id: expected int, got 1.5"),
    (("modules", 0, "id"), True, "modules[0].id: expected int, got true"),
    (("modules", 1, "cell"), [1], "modules[1].cell: expected [x, y], got [1]"),
    (("modules", 1, "cell"), [1, "0"], 'modules[1].cell[1]: expected an integer, got "0"'),
    (("modules", 0, "heading"), "+z", "modules[0].heading: unknown direction '+z'"),
    (("modules", 0, "heading"), 1, "modules[0].heading: expected str, got 1"),
    (("modules", 0, "start"), [0, 0], "modules[0].start: expected [x_m, y_m, z_m]"),
    (("modules", 0, "start"), [0, 0, "high"], "modules[0].start[2]: expected a finite number"),
    (("initial",), None, "initial: expected list, got null"),
    (("master",), "2", 'master: expected an integer, got "2"'),
    (("steps", 0, "kind"), "hover", "steps[0].kind: expected 'dock' or 'undock', got 'hover'"),
    (("steps", 0, "actions"), [], "steps[0].actions: a step needs at least one action"),
    (("steps", 1, "index"), "2", 'steps[1].index: expected int, got "2"'),
    (("steps", 1, "actions", 0, "direction"), "north", "steps[1].actions[0].direction: unknown direction 'north'"),
    (("steps", 1, "actions", 0, "docking"), [], "steps[1].actions[0].docking: expected a non-empty list"),
    (("steps", 1, "actions", 0, "waiting"), [1, None], "steps[1].actions[0].waiting[1]: expected an integer, got null"),
    (("steps", 0, "actions", 0, "moving"), 3, "steps[0].actions[0].moving: expected list, got 3"),
    (("metrics",), [1], "metrics: expected an object"),
]  # fmt: skip


@pytest.mark.parametrize(("path", "expected"), MISSING)
def test_missing_field_names_its_json_path(path: tuple[Any, ...], expected: str) -> None:
    with pytest.raises(PlanFormatError) as info:
        plan_from_dict(broken(path, delete=True), "p.json")
    assert str(info.value).startswith(f"p.json: {expected}"), str(info.value)


@pytest.mark.parametrize(("path", "value", "expected"), WRONG)
def test_wrong_value_names_its_json_path(path: tuple[Any, ...], value: Any, expected: str) -> None:
    with pytest.raises(PlanFormatError) as info:
        plan_from_dict(broken(path, value), "p.json")
    assert str(info.value).startswith(f"p.json: {expected}"), str(info.value)
    assert "\n" not in str(info.value)


def test_not_an_object() -> None:
    with pytest.raises(PlanFormatError, match=r"^p.json: expected a JSON object$"):
        parse_plan("[1, 2]", "p.json")


@pytest.mark.parametrize(
    ("text", "place"),
    [("{", "p.json:1:2:"), ('{\n "format": "modquad-plan/1",\n}', "p.json:3:1:"), ("", "p.json:1:1:")],
)  # fmt: skip
def test_invalid_json_names_line_and_column(text: str, place: str) -> None:
    with pytest.raises(PlanFormatError) as info:
        parse_plan(text, "p.json")
    assert str(info.value).startswith(f"{place} invalid JSON: ")


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(PlanFormatError, match="no such file"):
        load_plan(tmp_path / "none.json")
    binary = tmp_path / "b.json"
    binary.write_bytes(b"\xff\xfe\xfa")
    with pytest.raises(PlanFormatError, match="not a text file"):
        load_plan(binary)
    with pytest.raises(PlanFormatError, match="cannot read"):
        load_plan(tmp_path)


# Known bugs in planner/plan.py (reported to the lead): these JSON inputs raise RecursionError,
# ValueError or OverflowError instead of PlanFormatError. `modquad-gcs validate` guards against
# them (tests/test_validate.py); strict, so the marks must go once plan.py is fixed.
UNDECODABLE = {
    "deep": "[" * 100_000,
    "long-int": '{"format": "modquad-plan/1", "algorithm": "steps", "module_width_m": 1'
    + "0" * 5000
    + "}",
    "huge-int": '{"format": "modquad-plan/1", "algorithm": "steps", "module_width_m": 1'
    + "0" * 400
    + "}",
}


@pytest.mark.parametrize("name", sorted(UNDECODABLE))
def test_undecodable_json_is_a_plan_format_error(name: str) -> None:
    with pytest.raises(PlanFormatError):
        parse_plan(UNDECODABLE[name], "p.json")


# ---------------------------------------------------------------- random input


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=200))
def test_random_text_gives_a_plan_or_a_format_error(text: str) -> None:
    try:
        parse_plan(text, "r")
    except PlanFormatError as exc:
        assert "\n" not in str(exc)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**6), 10**6) | st.floats() | st.text(max_size=5),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=5), children, max_size=4)
    ),
    max_leaves=20,
)


def mutated_sample(draw: st.DrawFn) -> dict[str, Any]:
    """The sample with one field, anywhere in it, replaced by random JSON."""
    data = sample()
    target: Any = data
    while True:
        keys = list(target) if isinstance(target, dict) else list(range(len(target)))
        key = draw(st.sampled_from(keys))
        if not isinstance(target[key], dict | list) or not target[key] or draw(st.booleans()):
            target[key] = draw(json_values)
            return data
        target = target[key]


@settings(max_examples=400, deadline=None)
@given(st.one_of(json_values, st.composite(mutated_sample)()))
def test_random_json_gives_a_plan_or_a_format_error(data: Any) -> None:
    try:
        plan = plan_from_dict(data, "r")
    except PlanFormatError as exc:
        assert "\n" not in str(exc)
        return
    validate_plan(plan)  # a readable plan is always judged, never a crash


# ---------------------------------------------------------------- the document


def test_doc_lists_every_rule_id_and_only_those() -> None:
    text = DOC.read_text(encoding="utf-8")
    rules_section = text.split("## Validator rules", 1)[1]
    documented = re.findall(r"^\| `([a-z-]+)` \|", rules_section, flags=re.MULTILINE)
    assert sorted(documented) == sorted(RULES)  # each once


def test_doc_example_is_a_valid_plan() -> None:
    text = DOC.read_text(encoding="utf-8")
    example = re.search(r"```json\n(.*?)```", text, flags=re.DOTALL)
    assert example is not None
    assert validate_plan(parse_plan(example.group(1), "PLAN_FORMAT.md")) == []
