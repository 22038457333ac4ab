"""Multi-dock plans (issue 22): the model's geometry, the planner's plans, the command line.

The validator's rules for multi plans are broken one by one in tests/test_validate.py (CASES).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import networkx as nx
import pytest

from gcs.staging import StagingConfig
from planner.api import make_plan
from planner.assembly import lower_bound_steps, plan_assembly
from planner.geometry import Direction, slides_clear
from planner.multi import DEFAULT_MAX_DOCKERS, most_dockers, plan_multi
from planner.multi_geometry import (
    STANDOFF_M,
    Approach,
    close_in_after,
    conflicts,
    dockers_lower_bound_steps,
    multi_lower_bound_steps,
    sweep_crossing,
    view_blocker,
)
from planner.plan import DockAction, Plan, load_plan, plan_from_dict
from planner.random_shapes import random_polyomino
from planner.shapes import bundled_shape_names, load_shape
from planner.validate import validate_plan
from tests.support.cli import run_gcs, run_main

PX, NX, PY, NY = Direction.PX, Direction.NX, Direction.PY, Direction.NY

# square3's pinwheel-free two-step answer, checked by hand in planner/multi_geometry.py's
# terms: the waiting column (1,0)-(1,1), a pair from the left, a pair from above, a column
# from the right.
LEFT = Approach(frozenset({(0, 0), (0, 1)}), PX, (1, 1))
TOP = Approach(frozenset({(0, 2), (1, 2)}), NY, (1, 1))
RIGHT = Approach(frozenset({(2, 0), (2, 1), (2, 2)}), NX, (1, 1))


# ---------------------------------------------------------------- the model


def test_stand_off_is_the_ground_stations() -> None:
    assert math.isclose(STANDOFF_M, StagingConfig().standoff_m)


def test_lower_bounds() -> None:
    assert [multi_lower_bound_steps(n) for n in (1, 2, 4, 5, 44, 45, 4004, 4005)] == [
        0, 1, 1, 2, 2, 3, 3, 4,
    ]  # fmt: skip
    assert [dockers_lower_bound_steps(n, 4) for n in (1, 5, 6, 25, 26)] == [0, 1, 2, 2, 3]
    assert all(dockers_lower_bound_steps(n, 1) == lower_bound_steps(n) for n in range(1, 300))


def test_three_dockers_round_one_waiting_part_break_no_rule() -> None:
    assert conflicts([LEFT, TOP, RIGHT], 0.5) == []


def test_sweeps_cross_or_not() -> None:
    # Opposite sides of one row: paths lead away from each other.
    assert sweep_crossing(Approach(frozenset({(0, 0)}), PX, (1, 0)),
                          Approach(frozenset({(2, 0)}), NX, (1, 0))) is None  # fmt: skip
    # The same lane from the same side: one passes through the other.
    assert sweep_crossing(Approach(frozenset({(0, 0)}), PX, (1, 0)),
                          Approach(frozenset({(-3, 0)}), PX, (9, 9))) == (-3, 0)  # fmt: skip
    # Perpendicular: the part from below reaches round onto the left docker's row.
    left = Approach(frozenset({(-1, 0)}), PX, (0, 0))
    below = Approach(frozenset({(0, -1), (-1, -1), (-2, -1), (-2, 0)}), PY, (0, 0))
    assert sweep_crossing(left, below) == (-2, 0)
    assert sweep_crossing(below, left) == (-2, 0)
    # Perpendicular and apart: the left pair and the top pair of square3.
    assert sweep_crossing(LEFT, TOP) is None


def test_view_is_blocked_only_inside_the_triangle() -> None:
    left = Approach(frozenset({(-1, 0)}), PX, (0, 0))
    # A cell right beside the docker's final cell is outside the triangle ...
    assert view_blocker(left, Approach(frozenset({(-1, 1)}), NY, (9, 9)), 0.5) is None
    # ... a cell two back along the line, one lane over, is inside.
    assert view_blocker(left, Approach(frozenset({(-2, 1)}), NY, (9, 9)), 0.5) == (-2, 1)


def test_side_by_side_dockers_share_a_room() -> None:
    a = Approach(frozenset({(0, 1)}), NY, (0, 0))
    b = Approach(frozenset({(1, 1)}), NY, (1, 0))
    assert [c.rule for c in conflicts([a, b], 0.5)] == ["multi-standoff"]
    # Far enough apart across the line (more than twice the room), they do not.
    far = Approach(frozenset({(8, 1)}), NY, (8, 0))
    assert conflicts([a, far], 0.5) == []


def _waves(after: list[frozenset[int]]) -> int:
    """How many rounds of closing in the waits make (the longest chain of them)."""
    graph = nx.DiGraph([(early, late) for late, s in enumerate(after) for early in s])
    graph.add_nodes_from(range(len(after)))
    return len(list(nx.topological_generations(graph)))


def test_dockers_whose_places_touch_close_in_one_after_the_other() -> None:
    # LEFT slides along TOP's place in its last cell (their shared edge lies along LEFT's
    # path), TOP along RIGHT's: each goes before the one it would scrape, which then arrives
    # head-on beside it.
    after = close_in_after([LEFT, TOP, RIGHT])
    assert after == [frozenset(), frozenset({0}), frozenset({1})]
    assert _waves(after) == 3
    # square3's planned step 2: both rows slide along the column's place; they go together,
    # the column comes in head-on after both.
    top = Approach(frozenset({(0, 2), (1, 2)}), NY, (1, 1))
    column = Approach(frozenset({(2, 0), (2, 1), (2, 2)}), NX, (1, 1))
    bottom = Approach(frozenset({(0, 0), (1, 0)}), PY, (1, 1))
    assert close_in_after([top, column, bottom]) == [frozenset(), {0, 2}, frozenset()]
    # Apart, they close in together.
    far = Approach(frozenset({(5, 0)}), NX, (1, 0))
    assert close_in_after([LEFT, far]) == [frozenset(), frozenset()]


def test_the_docker_passing_beside_anothers_place_goes_first() -> None:
    # A comes along row 0 past (-2, 0), beside B's place (-2, 1): B latched first would scrape
    # A's side all the way in. Whichever index A has, A goes first.
    a = Approach(frozenset({(-1, 0)}), PX, (0, 0))
    b = Approach(frozenset({(-2, 1)}), NY, (-2, 0))
    assert close_in_after([a, b]) == [frozenset(), frozenset({0})]
    assert close_in_after([b, a]) == [frozenset({1}), frozenset()]


@pytest.mark.parametrize("name", ["square3", "hourglass41"])
def test_the_close_in_order_of_a_multi_plan_has_no_cycle_and_two_waves(name: str) -> None:
    """Every docker can go (the waits form no cycle), and the planned steps need two waves."""
    plan = make_plan(load_shape(name), "multi")
    cell = {m.id: m.cell for m in plan.modules}
    part = {m.id: frozenset({m.id}) for m in plan.modules}
    waves = []
    for step in plan.steps:
        by_waiting: dict[frozenset[int], list[DockAction]] = {}
        for action in step.actions:
            assert isinstance(action, DockAction)
            by_waiting.setdefault(part[action.tag_module], []).append(action)
        for actions in by_waiting.values():
            approaches = [
                Approach(frozenset(cell[i] for i in a.docking), a.direction, cell[a.tag_module])
                for a in actions
            ]
            waves.append(_waves(close_in_after(approaches)))
        for action in step.actions:
            merged = part[action.docking_master] | part[action.tag_module]
            part.update(dict.fromkeys(merged, merged))
    assert max(waves) == 2  # some dockers wait, for one wave at most


# ---------------------------------------------------------------- the planner


@pytest.mark.parametrize("name", bundled_shape_names())
def test_bundled_shapes_take_fewer_steps_than_any_binary_plan(name: str) -> None:
    shape = load_shape(name)
    plan = plan_multi(shape)
    again = plan_from_dict(json.loads(plan.to_json()), name)
    assert validate_plan(again, shape) == []
    n = len(shape)
    steps = plan.docking_steps
    assert plan.metrics["docking_steps"] == steps
    assert plan.metrics["lower_bound_steps"] == multi_lower_bound_steps(n) <= steps
    assert plan.metrics["binary_lower_bound_steps"] == lower_bound_steps(n)
    assert steps <= plan.metrics["binary_docking_steps"]
    if n >= 5:
        assert steps < lower_bound_steps(n), (name, steps)
    if name == "square3":
        assert steps == 2
    assert plan.metrics["most_dockers"] == most_dockers(plan) >= 2


def test_square3_in_two_steps_docks_three_parts_into_one() -> None:
    plan = plan_multi(load_shape("square3"))
    last = plan.steps[-1].actions
    assert len(last) >= 3
    assert len({tuple(a.waiting) for a in last if isinstance(a, DockAction)}) == 1


def test_one_docker_is_todays_plan() -> None:
    shape = load_shape("hourglass41")
    one, binary = plan_multi(shape, max_dockers=1), plan_assembly(shape)
    del one.metrics["planning_time_s"], binary.metrics["planning_time_s"]
    assert one.to_json() == binary.to_json()


def test_max_dockers_is_checked() -> None:
    with pytest.raises(ValueError, match="max_dockers"):
        plan_multi(load_shape("t5"), max_dockers=5)


@pytest.mark.parametrize("seed", range(4))
def test_random_polyominoes_give_valid_plans_no_longer_than_binary(seed: int) -> None:
    shape = random_polyomino(10 + 5 * seed, seed)
    plan = plan_multi(shape)
    assert validate_plan(plan, shape) == []
    assert plan.docking_steps <= plan.metrics["binary_docking_steps"]
    assert plan.docking_steps >= plan.metrics["dockers_lower_bound_steps"]


def test_fewer_dockers_never_need_fewer_steps_on_square3() -> None:
    shape = load_shape("square3")
    by_k = [plan_multi(shape, max_dockers=k).docking_steps for k in (1, 2, 3, DEFAULT_MAX_DOCKERS)]
    assert by_k[0] == 4 and by_k[-1] == 2
    assert by_k == sorted(by_k, reverse=True)


def test_make_plan_dispatches_and_refuses_a_step_trade() -> None:
    plan = make_plan(
        load_shape("t5"), "multi", starts={i: (3.0 * i, 0.0, 1.0) for i in range(1, 6)}
    )
    assert plan.algorithm == "multi"
    assert validate_plan(plan) == []  # with starts and the distance model's total
    assert "total_distance_m" in plan.metrics


# ---------------------------------------------------------------- the command line


def test_cli_plans_and_validates_a_multi_plan(tmp_path: Path) -> None:
    result = run_gcs(
        "plan", "square3", "--algorithm", "multi", "--out", "p.json", "--plot", "p.png",
        cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "docking steps 2 (lower bound 2)" in result.stdout
    assert "binary plan 4 steps" in result.stdout
    plan: Plan = load_plan(tmp_path / "p.json")
    assert plan.algorithm == "multi" and (tmp_path / "p.png").stat().st_size > 0
    checked = run_gcs("validate", "p.json", "--target", "square3", cwd=tmp_path)
    assert checked.returncode == 0, checked.stdout
    assert "valid (9 modules, 2 steps (2 dock), target square3)" in checked.stdout


def test_cli_validate_reports_a_broken_multi_rule(tmp_path: Path) -> None:
    plan = plan_multi(load_shape("square3"))
    data = json.loads(plan.to_json())
    # Every dock of the last step turned into a plain binary plan: one waiting part, busy.
    data["algorithm"] = "steps"
    (tmp_path / "p.json").write_text(json.dumps(data), encoding="utf-8")
    result = run_main("validate", str(tmp_path / "p.json"))
    assert result.returncode == 1
    assert "component-busy:" in result.stdout


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    for args in (
        ("plan", "square3", "--algorithm", "multi", "--max-steps", "3"),
        ("plan", "nonesuch", "--algorithm", "multi"),
    ):
        result = run_main(*args, "--out", str(tmp_path / "p.json"))
        assert result.returncode == 2, args
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "error" in lines[0], result.stderr


def test_multi_plans_keep_the_binary_slide_rule() -> None:
    """Each docker slides in clear of its waiting part (the binary rule, per docker)."""
    plan = plan_multi(load_shape("bridge24"))
    cell = {m.id: m.cell for m in plan.modules}
    for step in plan.steps:
        for a in step.actions:
            assert isinstance(a, DockAction)
            docking = [cell[i] for i in a.docking]
            assert slides_clear(docking, {cell[i] for i in a.waiting}, a.direction)


def test_plot_counts_every_contact_and_colours_the_last_steps_parts() -> None:
    from planner.plot import colour_groups, connections_by_step

    plan = plan_multi(load_shape("square3"))
    counts, total = connections_by_step(plan)
    assert counts[-1] == total == 12  # docker-docker contacts counted too
    groups = colour_groups(plan)
    assert len(groups) == 1 + len(plan.steps[-1].actions)  # the waiting part and each docker
