"""Distance-minimal assembly: valid plans, the distance reference, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner import distance
from planner.api import make_plan
from planner.assembly import plan_assembly
from planner.assignment import (
    assign,
    assign_fixing,
    best_root_placements,
    cell_positions,
    reference_placement,
)
from planner.distance import (
    StepTrade,
    choose_steps,
    hamiltonian_path,
    path_length,
    plan_distance,
)
from planner.distance_model import module_positions_after, total_distance_m
from planner.errors import InputError
from planner.master import select_master
from planner.plan import load_plan
from planner.random_shapes import random_polyomino
from planner.shapes import Shape, load_shape
from tests.support.cli import run_gcs, run_main
from tests.support.plans import assert_valid, random_starts

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Not a theorem: the largest ratio seen over many random instances was well below this;
# the benchmark (benchmarks/distance.py) tracks the real figures and the 1.10 goal.
RATIO_BOUND = 1.6


@pytest.mark.slow(expected_s=48)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(2, 10), shape_seed=st.integers(0, 10_000), start_seed=st.integers(0, 10_000))
def test_random_instances_give_valid_plans_near_the_reference(
    n: int, shape_seed: int, start_seed: int
) -> None:
    shape = random_polyomino(n, shape_seed)
    starts = random_starts(n, start_seed)
    plan = make_plan(shape, "distance", starts)
    assert_valid(plan, shape)
    metrics = plan.metrics
    assert metrics["total_distance_m"] == pytest.approx(total_distance_m(plan))
    # Every module keeps its own start (ids are the starts' ids).
    assert all(m.start == pytest.approx(starts[m.id]) for m in plan.modules)
    # The reference is attained by straight flights to some placement: no plan beats it.
    assert metrics["distance_ratio"] >= 1.0 - 1e-9
    assert metrics["distance_ratio"] <= RATIO_BOUND
    # The attainable-placement bound is tighter than the continuous one and still no plan
    # beats it.
    assert metrics["placement_reference_m"] >= metrics["reference_distance_m"] - 1e-6
    assert metrics["placement_ratio"] >= 1.0 - 1e-9


def test_the_final_master_never_moves_and_the_structure_ends_at_its_start() -> None:
    shape = load_shape("square3")
    starts = random_starts(9, 3)
    plan = make_plan(shape, "distance", starts)
    final = module_positions_after(plan)
    assert final is not None
    master = plan.module(plan.master)
    assert final[master.id] == pytest.approx(starts[master.id])
    for m in plan.modules:
        expected_x = starts[master.id][0] + (m.cell[0] - master.cell[0]) * plan.module_width_m
        assert final[m.id][0] == pytest.approx(expected_x)


def test_modules_already_in_place_fly_nowhere() -> None:
    shape = load_shape("t5")
    cells = shape.sorted_cells()
    # Module i starts on cell i of the target (shuffled ids would still be assigned back).
    starts = {i + 1: (c[0] * 0.5 + 10.0, c[1] * 0.5, 2.0) for i, c in enumerate(cells)}
    plan = make_plan(shape, "distance", starts)
    assert_valid(plan, shape)
    assert plan.metrics["total_distance_m"] == pytest.approx(0.0, abs=1e-9)


def test_distance_plan_beats_the_step_plan_on_spread_starts() -> None:
    shape = load_shape("ring12")
    starts = random_starts(12, 0)
    steps_plan = make_plan(shape, "steps", starts)
    distance_plan = make_plan(shape, "distance", starts)
    assert distance_plan.metrics["total_distance_m"] < 0.8 * steps_plan.metrics["total_distance_m"]
    assert distance_plan.docking_steps <= steps_plan.docking_steps + distance.EXTRA_STEPS_SMALL


def _tree_instance(n: int, shape_seed: int, start_seed: int) -> tuple:
    """A random shape and starts, as the tree builders take them: shape, cells, start points,
    cell offsets, the steps planner's master cell and a split cache."""
    shape = random_polyomino(n, shape_seed)
    cells = shape.sorted_cells()
    points = np.array(list(random_starts(n, start_seed).values()))
    root_cell = cells.index(select_master(cells))
    return (
        shape,
        cells,
        points,
        cell_positions(cells, 0.5),
        root_cell,
        distance._SplitCache(0.5, 24),
    )


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(4, 16), shape_seed=st.integers(0, 10_000), start_seed=st.integers(0, 10_000))
def test_pilot_trees_never_fly_more_than_greedy_trees(
    n: int, shape_seed: int, start_seed: int
) -> None:
    shape, cells, points, offsets, root_cell, cache = _tree_instance(n, shape_seed, start_seed)
    budget = plan_assembly(shape).docking_steps + 1
    greedy = distance._build_for_root(
        distance._GroupBuilder(cells, points, 0.5, 24, cache), offsets, 0, root_cell, budget
    )
    pilot = distance._build_for_root(
        distance._PilotBuilder(cells, points, 0.5, 24, cache), offsets, 0, root_cell, budget
    )
    assert greedy is not None and pilot is not None
    assert pilot.cost <= greedy.cost + 1e-6
    assert pilot.root.steps <= budget
    # Each module on exactly one cell, the root module where it was put.
    assert sorted(pilot.assignment.module_at.tolist()) == list(range(n))
    assert pilot.assignment.module_at[root_cell] == 0


@pytest.mark.slow(expected_s=23)
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(6, 14), shape_seed=st.integers(0, 10_000), start_seed=st.integers(0, 10_000))
def test_nested_pilot_trees_never_fly_more_than_pilot_trees(
    n: int, shape_seed: int, start_seed: int
) -> None:
    shape, cells, points, offsets, root_cell, cache = _tree_instance(n, shape_seed, start_seed)
    budget = plan_assembly(shape).docking_steps + 2

    def build(options: tuple[int, ...]) -> distance._Built:
        builder = distance._PilotBuilder(cells, points, 0.5, 24, cache, options)
        found = distance._build_for_root(builder, offsets, 0, root_cell, budget)
        assert found is not None and found.root.steps <= budget
        return found

    pilot, nested = build((8,)), build((16, 8))
    assert nested.cost <= pilot.cost + 1e-6
    assert sorted(nested.assignment.module_at.tolist()) == list(range(n))


def test_each_step_above_the_fewest_must_save_its_share_of_the_distance() -> None:
    def choose(totals: dict[int, float], per_step: float) -> int:
        return choose_steps(totals, StepTrade(per_step=per_step, goal=10.0), 100.0)

    # At 1 %: 8 steps save 1.5 % over 7 and 9 save only 0.5 % more: 8 (the old rule,
    # comparing everything with the least distance, took 7: within 2 % of 9 steps).
    assert choose({7: 814.21, 8: 802.13, 9: 798.5}, 0.01) == 8
    assert choose({7: 100.0, 8: 99.5, 9: 99.2}, 0.01) == 7  # under 1 % per step: fewest
    assert choose({7: 100.0, 8: 98.0, 9: 96.0}, 0.01) == 9  # 2 % per step: the least distance
    assert choose({7: 100.0, 8: 98.0, 9: 96.0}, 0.03) == 7  # the default asks 3 %
    assert choose({7: 100.0, 8: 98.0, 9: 96.0}, 0.0) == 9


def test_step_counts_that_miss_the_distance_goal_are_passed_over() -> None:
    def choose(totals: dict[int, float], goal: float) -> int:
        return choose_steps(totals, StepTrade(per_step=0.03, goal=goal), 100.0)

    totals = {5: 112.0, 6: 109.5, 7: 109.0}  # 6 saves 2.2 %, 7 only 0.5 % more
    assert choose(totals, 1.10) == 6  # 5 misses the goal
    assert choose(totals, 1.12) == 5  # 5 meets it and 6 does not save 3 %
    assert choose(totals, 1.05) == 5  # nothing meets it: the trade alone decides


def test_reference_search_finds_the_exact_optimum_of_a_translated_copy() -> None:
    cells = load_shape("l6").sorted_cells()
    offsets = cell_positions(cells, 0.5)
    shift = np.array([12.3, -4.0, 1.5])
    starts = offsets[::-1] + shift  # a permutation of the target, translated
    reference = reference_placement(starts, cells, 0.5)
    assert reference.cost_m == pytest.approx(0.0, abs=1e-6)
    # And for a fixed translation the assignment is the optimal one (by brute force on 4).
    few = cells[:4]
    pts = np.random.default_rng(1).uniform(0, 5, (4, 3))
    best = assign(pts, cell_positions(few, 0.5), np.zeros(3))
    from itertools import permutations

    brute = min(
        sum(np.linalg.norm(pts[i] - cell_positions(few, 0.5)[p[i]]) for i in range(4))
        for p in permutations(range(4))
    )
    assert best.cost_m == pytest.approx(brute)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_attainable_placement_bound_is_the_minimum_over_every_module_and_cell(seed: int) -> None:
    cells = random_polyomino(12, seed).sorted_cells()
    offsets = cell_positions(cells, 0.5)
    starts = np.array(list(random_starts(12, seed).values()))
    brute = min(
        assign_fixing(starts, offsets, starts[i] - offsets[c], i, c).cost_m
        for i in range(12)
        for c in range(12)
    )
    found = best_root_placements(starts, offsets, 3)
    assert found[0].placement.cost_m == pytest.approx(brute)
    assert [p.placement.cost_m for p in found] == sorted(p.placement.cost_m for p in found)
    # The module left unmoved really sits on its cell at that translation.
    best = found[0]
    assert best.placement.cell_of_module[best.module] == best.cell


def test_an_instance_beyond_the_exact_placement_search_is_valid_and_near_the_reference() -> None:
    # 130 modules: the attainable-placement bound is estimated (above 128), hub candidates
    # are a subset of the members and the swap search uses neighbours only.
    shape = random_polyomino(130, 4, "blob")
    starts = random_starts(130, 4)
    plan = make_plan(shape, "distance", starts)
    assert_valid(plan, shape)
    assert 1.0 - 1e-9 <= plan.metrics["distance_ratio"] <= 1.2
    assert plan.metrics["placement_reference_m"] >= plan.metrics["reference_distance_m"] - 1e-6


@pytest.mark.parametrize("n", [4, 7, 8])
def test_modules_strung_along_one_line_fly_straight(n: int) -> None:
    # Starts on a line through the target row: a planner that gathers parts at hubs lying
    # between their members and the master flies nobody off the line.
    shape = Shape(frozenset((i, 0) for i in range(n)))
    starts = {i + 1: (10.5 * i, 3.0, 2.0) for i in range(n)}
    plan = make_plan(shape, "distance", starts)
    assert_valid(plan, shape)
    assert plan.metrics["placement_ratio"] == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("name", ["square3", "bridge24", "plus5"])
def test_paper_path_strategy_gives_valid_plans(name: str) -> None:
    shape = load_shape(name)
    starts = random_starts(len(shape), 7)
    plan = plan_distance(shape, starts, strategy="path")
    assert_valid(plan, shape)
    assert plan.metrics["distance_ratio"] >= 1.0 - 1e-9


def test_hamiltonian_path_visits_every_start_once() -> None:
    points = np.random.default_rng(5).uniform(0, 50, (15, 3))
    path = hamiltonian_path(points)
    assert sorted(path) == list(range(15))
    # No worse than visiting them in index order (a weak but failing-capable sanity bound).
    assert path_length(points, path) < path_length(points, list(range(15)))


def test_make_plan_distance_needs_starts() -> None:
    with pytest.raises(InputError, match="needs start positions"):
        make_plan(load_shape("t5"), "distance")


# ---------------------------------------------------------------- CLI


def write_starts(path: Path, starts: dict[int, tuple[float, float, float]]) -> None:
    path.write_text(json.dumps({"starts": {str(k): list(v) for k, v in starts.items()}}))


def test_cli_distance_plan_with_plot(tmp_path: Path) -> None:
    write_starts(tmp_path / "starts.json", random_starts(9, 2))
    result = run_gcs(
        "plan", "square3", "--algorithm", "distance", "--starts", "starts.json",
        "--out", "plan.json", "--plot", "plan.png", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    plan = load_plan(tmp_path / "plan.json")
    assert plan.algorithm == "distance"
    assert_valid(plan, load_shape("square3"))
    assert f"total distance {plan.metrics['total_distance_m']:.2f} m" in result.stdout
    assert f"distance ratio {plan.metrics['distance_ratio']:.3f} x reference" in result.stdout
    placement = plan.metrics["placement_ratio"]
    assert f"placement ratio {placement:.3f} x attainable" in result.stdout
    assert plan.metrics["placement_reference_m"] >= plan.metrics["reference_distance_m"] - 1e-6
    assert f"docking steps {plan.docking_steps}" in result.stdout
    png = (tmp_path / "plan.png").read_bytes()
    assert png.startswith(PNG_MAGIC) and len(png) > 10_000


@pytest.mark.parametrize(
    ("starts", "expected"),
    [
        ({i: (float(i), 0.0, 1.0) for i in range(1, 5)}, "no start for module 5"),
        ({i: (float(i), 0.0, 1.0) for i in range(1, 7)}, "unknown module"),
    ],
)
def test_cli_starts_not_matching_the_shape_is_one_line_exit_2(
    tmp_path: Path, starts: dict[int, tuple[float, float, float]], expected: str
) -> None:
    write_starts(tmp_path / "starts.json", starts)
    result = run_gcs(
        "plan", "t5", "--algorithm", "distance", "--starts", "starts.json", cwd=tmp_path
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0]
    assert not (tmp_path / "plan.json").exists()


def test_cli_distance_without_starts_or_with_bad_json_is_exit_2(tmp_path: Path) -> None:
    result = run_gcs("plan", "t5", "--algorithm", "distance", cwd=tmp_path)
    assert result.returncode == 2 and "--starts" in result.stderr
    (tmp_path / "bad.json").write_text("{not json")
    result = run_gcs("plan", "t5", "--algorithm", "distance", "--starts", "bad.json", cwd=tmp_path)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and "invalid JSON" in result.stderr


# ---------------------------------------------------------------- the step trade


def test_a_step_cap_bounds_the_plan_and_every_alternative_it_reports() -> None:
    shape, starts = load_shape("square3"), random_starts(9, 1)
    free = plan_distance(shape, starts, trade=StepTrade(per_step=0.0))  # least distance
    fewest = plan_assembly(shape).docking_steps
    assert free.docking_steps > fewest  # else the cap below would not be tested
    capped = plan_distance(shape, starts, trade=StepTrade(max_steps=fewest, per_step=0.0))
    assert_valid(capped, shape)
    assert capped.docking_steps == fewest
    assert list(capped.metrics["distance_by_steps"]) == [str(fewest)]
    found = free.metrics["distance_by_steps"]
    assert capped.metrics["total_distance_m"] == pytest.approx(found[str(fewest)])
    assert free.metrics["total_distance_m"] == pytest.approx(found[str(free.docking_steps)])


def test_the_step_trade_sets_what_one_more_step_must_save() -> None:
    shape, starts = load_shape("square3"), random_starts(9, 1)
    least = plan_distance(shape, starts, trade=StepTrade(per_step=0.0))
    found = {int(k): v for k, v in least.metrics["distance_by_steps"].items()}
    assert least.metrics["total_distance_m"] == pytest.approx(min(found.values()))
    fewest = plan_distance(shape, starts, trade=StepTrade(per_step=1.0))  # a step: 2x
    assert fewest.docking_steps == min(found)


def test_cli_summary_lists_the_distance_per_step_count(tmp_path: Path) -> None:
    write_starts(tmp_path / "starts.json", random_starts(9, 1))
    result = run_main(
        "plan", "square3", "--algorithm", "distance", "--starts", str(tmp_path / "starts.json"),
        "--out", str(tmp_path / "plan.json"), "--max-steps", "5", "--step-trade", "0",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    plan = load_plan(tmp_path / "plan.json")
    assert plan.docking_steps <= 5
    line = next(x for x in result.stdout.splitlines() if "by docking steps" in x)
    total = plan.metrics["total_distance_m"]
    assert f"{plan.docking_steps}: {total:.2f} m (" in line and "chosen" in line
    assert line.count("chosen") == 1 and " 6: " not in line


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("--max-steps", "3"), "needs 4 docking steps"),
        (("--max-steps", "0"), "max steps 0: must be at least 1"),
        (("--step-trade", "-1"), "step trade -1 %: must be from 0 to 100 %"),
        (("--step-trade", "nan"), "step trade nan %: must be from 0 to 100 %"),
        (("--step-trade", "101"), "step trade 101 %: must be from 0 to 100 %"),
        (("--max-steps", "five"), "invalid int value"),
        (("--distance-goal", "0.9"), "distance goal 0.9: must be a ratio of 1 or more"),
        (("--distance-goal", "inf"), "must be a ratio of 1 or more"),
    ],
)
def test_cli_bad_step_budget_is_one_line_exit_2(
    tmp_path: Path, args: tuple[str, ...], expected: str
) -> None:
    write_starts(tmp_path / "starts.json", random_starts(9, 1))
    out = tmp_path / "plan.json"
    result = run_main(
        "plan", "square3", "--algorithm", "distance", "--starts", str(tmp_path / "starts.json"),
        "--out", str(out), *args,
    )  # fmt: skip
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], result.stderr
    assert not out.exists()


def test_cli_step_budget_without_the_distance_algorithm_is_exit_2(tmp_path: Path) -> None:
    result = run_main("plan", "square3", "--max-steps", "5", "--out", str(tmp_path / "p.json"))
    assert result.returncode == 2
    assert "need --algorithm distance" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "p.json").exists()


def test_a_step_budget_is_refused_where_it_means_nothing() -> None:
    with pytest.raises(InputError, match="needs algorithm 'distance'"):
        make_plan(load_shape("t5"), "steps", trade=StepTrade(max_steps=3))
    starts = random_starts(5, 0)
    with pytest.raises(InputError, match="path strategy has no step budget"):
        plan_distance(load_shape("t5"), starts, strategy="path", trade=StepTrade(max_steps=3))
    for bad in ({"max_steps": 0}, {"per_step": 1.5}, {"per_step": float("nan")}, {"goal": 0.5}):
        with pytest.raises(InputError, match="must be"):
            StepTrade(**bad)  # type: ignore[arg-type]
