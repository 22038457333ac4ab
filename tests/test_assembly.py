"""The step-minimal assembly planner: every plan passes the validator; step counts per shape."""

from __future__ import annotations

import functools
import itertools
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.api import make_plan
from planner.assembly import (
    HeadingConstraints,
    Split,
    assemble,
    candidate_splits,
    find_split,
    lower_bound_steps,
    plan_assembly,
)
from planner.distance_model import total_distance_m
from planner.errors import InputError
from planner.geometry import Direction, is_connected, slides_clear, step
from planner.master import orient_master, select_master
from planner.random_shapes import random_polyomino
from planner.shapes import Shape, bundled_shape_names, load_shape, parse_shape
from tests.support.plans import assert_valid

# Docking steps achieved per bundled shape. All equal the lower bound ceil(log2 n) except
# plus5: its 5 modules would need a 1 + 4 split whose 4-part is the T tetromino, and a T
# cannot be split 2 + 2 into connected parts, so 4 steps is the true minimum.
EXPECTED_STEPS = {
    "bridge24": 5,
    "hourglass41": 6,  # the paper's planner needed 7
    "l6": 3,
    "line5": 3,
    "plus5": 4,
    "ring12": 4,
    "square3": 4,
    "square10": 7,  # the 100-module demo (issue 19): ceil(log2 100)
    "t5": 3,
}


def rectangle(width: int, height: int) -> Shape:
    return Shape(frozenset((x, y) for x in range(width) for y in range(height)), "rect")


def test_the_shapes_with_expectations_are_bundled() -> None:
    assert set(EXPECTED_STEPS) <= set(bundled_shape_names())


@pytest.mark.parametrize("name", bundled_shape_names())
def test_bundled_shape_plans_validly_in_the_expected_steps(name: str) -> None:
    shape = load_shape(name)
    plan = plan_assembly(shape)
    assert_valid(plan, shape)
    if name in EXPECTED_STEPS:
        assert plan.docking_steps == EXPECTED_STEPS[name]
    else:  # a shape bundled later: at least as good as brute force finds, if small
        assert plan.docking_steps >= lower_bound_steps(len(shape))
        if len(shape) <= 16:
            master = plan.module(plan.master).cell
            assert plan.docking_steps == exact_minimum_steps(frozenset(shape.cells), master)
    assert plan.metrics["docking_steps"] == plan.docking_steps
    assert plan.metrics["lower_bound_steps"] == lower_bound_steps(len(shape))
    assert plan.metrics["planning_time_s"] >= 0
    assert plan.algorithm == "steps"


def test_plan_ids_follow_reading_order_and_master_is_the_selected_one() -> None:
    shape = load_shape("l6")
    plan = plan_assembly(shape)
    assert [m.cell for m in plan.modules] == shape.sorted_cells()
    assert [m.id for m in plan.modules] == list(range(1, len(shape) + 1))
    master_cell = select_master(shape.cells)
    assert plan.module(plan.master).cell == master_cell
    assert plan.module(plan.master).heading == orient_master(shape.cells, master_cell)


def test_every_module_is_docking_master_at_most_once() -> None:
    plan = plan_assembly(load_shape("hourglass41"))
    masters = [a.docking_master for s in plan.steps for a in s.actions]
    assert len(masters) == len(set(masters)) == len(plan.modules) - 1
    assert plan.master not in masters


@pytest.mark.parametrize(("width", "height"), [(2, 1), (7, 9), (16, 16), (30, 10), (33, 4)])
def test_rectangles_reach_the_lower_bound(width: int, height: int) -> None:
    shape = rectangle(width, height)
    plan = plan_assembly(shape)
    assert_valid(plan, shape)
    assert plan.docking_steps == lower_bound_steps(width * height)


def test_single_module_needs_no_steps() -> None:
    shape = parse_shape("#\n", "one")
    plan = plan_assembly(shape)
    assert_valid(plan, shape)
    assert plan.steps == [] and plan.master == 1


def test_without_backtracking_budget_the_fallback_still_gives_a_valid_plan() -> None:
    # No search slack at all: bounded tries give up at once and the budget-free search runs.
    for seed in range(5):
        shape = random_polyomino(40, seed)
        plan = plan_assembly(shape, max_expansions=0)
        assert_valid(plan, shape)
        assert plan.docking_steps >= lower_bound_steps(len(shape))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(min_value=1, max_value=70),
    seed=st.integers(min_value=0, max_value=10**6),
    style=st.sampled_from(["blob", "branchy"]),
)
def test_random_polyominoes_get_valid_plans(n: int, seed: int, style: str) -> None:
    shape = random_polyomino(n, seed, style)
    assert len(shape) == n and is_connected(shape.cells)
    plan = plan_assembly(shape)
    assert_valid(plan, shape)
    # The budget search tries the bound and two more before the budget-free fallback.
    assert lower_bound_steps(n) <= plan.docking_steps


def test_progress_is_reported_up_to_completion() -> None:
    reports: list[tuple[str, float]] = []
    make_plan(rectangle(12, 12), progress=lambda phase, done: reports.append((phase, done)))
    fractions = [done for phase, done in reports if phase == "splitting"]
    assert reports[0] == ("selecting master", 0.0)
    assert fractions == sorted(fractions) and fractions[-1] == 1.0


def test_random_polyomino_generator_is_reproducible() -> None:
    assert random_polyomino(50, 7) == random_polyomino(50, 7)
    assert random_polyomino(50, 7).cells != random_polyomino(50, 8).cells
    with pytest.raises(ValueError):
        random_polyomino(0, 1)


# ---------------------------------------------------------------- the reusable split API


def assert_split_is_valid(split: Split, cells: frozenset, master: tuple[int, int]) -> None:
    assert split.docking | split.waiting == cells
    assert not split.docking & split.waiting
    assert master in split.waiting
    assert is_connected(split.docking) and is_connected(split.waiting)
    assert slides_clear(split.docking, set(split.waiting), split.direction)
    assert split.docking_master in split.docking
    assert step(split.docking_master, split.direction) == split.tag
    assert split.tag in split.waiting


@settings(max_examples=40, deadline=None)
@given(n=st.integers(min_value=2, max_value=40), seed=st.integers(min_value=0, max_value=10**6))
def test_candidate_splits_are_all_valid_and_distinct(n: int, seed: int) -> None:
    cells = random_polyomino(n, seed).cells
    master = select_master(cells)
    splits = list(candidate_splits(cells, master))
    assert splits, "every connected shape of two or more modules has a valid split"
    for split in splits:
        assert_split_is_valid(split, cells, master)
    assert len({(s.docking, s.direction) for s in splits}) == len(splits)


def test_candidate_splits_respect_the_part_size_cap_and_put_balanced_first() -> None:
    cells = rectangle(8, 3).cells
    splits = list(candidate_splits(cells, (7, 1), max_part=16))
    assert splits and all(len(s.docking) <= 16 and len(s.waiting) <= 16 for s in splits)
    first = splits[0]
    assert len(first.docking) == 12  # the straight middle cut
    assert first.direction == Direction.PX  # the master is on the +x side


def test_contact_pair_is_in_the_middle_of_the_contact_line() -> None:
    split = next(candidate_splits(rectangle(6, 5).cells, (5, 2)))
    assert split.direction == Direction.PX and len(split.docking) == 15
    assert split.docking_master == (2, 2) and split.tag == (3, 2)


def test_heading_constraints_forbid_tracking_a_camera_face() -> None:
    cells = rectangle(2, 1).cells
    # The tag module (1, 0) looks at -x, towards the only module that could dock onto it.
    blocked = HeadingConstraints(fixed={(1, 0): Direction.NX})
    assert list(candidate_splits(cells, (1, 0), constraints=blocked)) == []
    free = HeadingConstraints(fixed={(1, 0): Direction.PX})
    (split,) = candidate_splits(cells, (1, 0), constraints=free)
    docking, waiting = free.after_split(split)
    assert docking.fixed == {(0, 0): Direction.PX}
    assert waiting.fixed == {(1, 0): Direction.PX}


def test_heading_constraints_forbid_a_docking_master_heading() -> None:
    cells = rectangle(3, 1).cells
    constraints = HeadingConstraints(forbidden={(1, 0): frozenset({Direction.PX})})
    for split in candidate_splits(cells, (2, 0), constraints=constraints):
        assert split.docking_master != (1, 0)
    assert list(candidate_splits(cells, (2, 0))) != list(
        candidate_splits(cells, (2, 0), constraints=constraints)
    )


def test_find_split_and_assemble_keep_the_budget() -> None:
    cells = load_shape("hourglass41").cells
    master = select_master(cells)
    heading = orient_master(cells, master)
    constraints = HeadingConstraints(fixed={master: heading})
    split = find_split(cells, master, 6, constraints)
    assert split is not None
    assert max(len(split.docking), len(split.waiting)) <= 32
    assert_split_is_valid(split, cells, master)
    tree = assemble(cells, master, heading, budget=6)
    assert tree is not None and tree.steps == 6
    assert find_split(rectangle(2, 2).cells, (0, 0), 1) is None  # 4 modules need 2 steps


# ---------------------------------------------------------------- the entry point


def test_make_plan_with_starts_reports_the_distance_model_total() -> None:
    shape = load_shape("square3")
    starts = {i: (float(i), -2.0 * i, 3.0) for i in range(1, 10)}
    plan = make_plan(shape, starts=starts)
    assert_valid(plan, shape)
    assert all(m.start == starts[m.id] for m in plan.modules)
    assert plan.metrics["total_distance_m"] == pytest.approx(total_distance_m(plan))
    assert plan.metrics["total_distance_m"] > 0


def test_make_plan_rejects_bad_starts_and_unknown_algorithms() -> None:
    shape = load_shape("line5")
    with pytest.raises(InputError, match="no start for modules 5"):
        make_plan(shape, starts={i: (0.0, 0.0, 1.0) for i in range(1, 5)})
    with pytest.raises(InputError, match="unknown algorithm 'fastest'"):
        make_plan(shape, algorithm="fastest")


def test_a_known_but_unregistered_algorithm_says_not_implemented_yet(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import planner.api

    monkeypatch.setattr(planner.api, "PLANNED_ALGORITHMS", ("reconfigure",))
    with pytest.raises(InputError, match=r"'reconfigure' is not implemented yet"):
        make_plan(load_shape("line5"), algorithm="reconfigure")


# ---------------------------------------------------------------- optimality on small shapes


def exact_minimum_steps(cells: frozenset, master: tuple[int, int]) -> int:
    """Brute force over every valid split (every per-line threshold, every docking master):
    the fewest docking steps any split tree with this final master needs."""

    @functools.cache
    def feasible(part: frozenset, part_master: tuple[int, int], budget: int) -> bool:
        if len(part) == 1:
            return True
        if len(part) > 2**budget:
            return False
        for docking, waiting, d in all_valid_splits(part, part_master):
            if max(len(docking), len(waiting)) > 2 ** (budget - 1):
                continue
            if not feasible(waiting, part_master, budget - 1):
                continue
            contacts = [c for c in docking if step(c, d) in waiting]
            if any(feasible(docking, vm, budget - 1) for vm in contacts):
                return True
        return False

    budget = lower_bound_steps(len(cells))
    while not feasible(cells, master, budget):
        budget += 1
    return budget


def all_valid_splits(
    part: frozenset, master: tuple[int, int]
) -> Iterator[tuple[frozenset, frozenset, Direction]]:
    for d in Direction:
        dx, dy = d.vector
        lines: dict[int, list] = {}
        for c in part:
            lines.setdefault(c[0] * -dy + c[1] * dx, []).append(c)
        ordered = [sorted(line, key=lambda c: c[0] * dx + c[1] * dy) for line in lines.values()]
        caps = [line.index(master) if master in line else len(line) for line in ordered]
        for cut in itertools.product(*(range(cap + 1) for cap in caps)):
            docking = frozenset(c for line, j in zip(ordered, cut, strict=True) for c in line[:j])
            waiting = part - docking
            if (
                docking
                and any(step(c, d) in waiting for c in docking)
                and is_connected(docking)
                and is_connected(waiting)
            ):
                yield docking, waiting, d


@pytest.mark.parametrize("seed", range(12))
def test_small_shapes_reach_the_exact_optimum_for_their_master(seed: int) -> None:
    # Sizes 8 and 16 are the tight ones (every split must halve exactly); most random shapes of
    # those sizes cannot reach ceil(log2 n), so this checks the search, not the bound.
    for n in (6, 8, 11, 16):
        shape = random_polyomino(n, seed)
        plan = plan_assembly(shape)
        master = plan.module(plan.master).cell
        assert plan.docking_steps == exact_minimum_steps(frozenset(shape.cells), master), (
            shape.to_ascii()
        )
