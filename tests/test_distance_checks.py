"""Independent checks of the distance figures: the reference and the plan's total.

The 1.10 goal is a ratio of two computed numbers; these tests recompute both another way so
that a mistake in either (a reference too low, a total too high) cannot hide in the ratio.
"""

from __future__ import annotations

import math
from itertools import permutations

import numpy as np
import pytest

from planner.api import make_plan
from planner.assignment import best_translation, cell_positions, reference_placement
from planner.plan import DockAction, Plan
from planner.random_shapes import random_polyomino
from planner.shapes import load_shape
from tests.support.plans import random_starts


def brute_force_reference(points: np.ndarray, offsets: np.ndarray) -> float:
    """Min over every assignment of the best translation for it (a convex Weber problem)."""
    best = math.inf
    for order in permutations(range(len(points))):
        implied = points - offsets[list(order)]
        translation = best_translation(implied, implied.mean(axis=0))
        best = min(best, float(np.linalg.norm(implied - translation, axis=1).sum()))
    return best


@pytest.mark.parametrize("seed", range(6))
def test_reference_equals_the_brute_force_minimum_over_translations(seed: int) -> None:
    # A 6 m box: modules start close to the target, so the best assignment depends on the
    # translation and a placement search limited to a few candidates could miss it.
    n = 5
    cells = random_polyomino(n, seed).sorted_cells()
    offsets = cell_positions(cells, 0.5)
    rng = np.random.default_rng(seed)
    points = np.column_stack([rng.uniform(0, 6, (n, 2)), rng.uniform(1, 3, n)])
    found = reference_placement(points, cells, 0.5).cost_m
    assert found == pytest.approx(brute_force_reference(points, offsets), rel=1e-6)


def distance_from_anchors(plan: Plan) -> tuple[float, dict[int, np.ndarray]]:
    """The total as the sum over docks of |docking| x the distance between the places of the
    two components' never-moving modules, and where every module ends (no replay of poses)."""
    width = plan.module_width_m
    shift = {m.id: np.array(m.start) - width * np.array([*m.cell, 0.0]) for m in plan.modules}
    anchor = {m.id: m.id for m in plan.modules}  # module -> its component's unmoved module
    total = 0.0
    for step in plan.steps:
        for action in step.actions:
            assert isinstance(action, DockAction)
            mover, stayer = anchor[action.docking_master], anchor[action.tag_module]
            total += len(action.docking) * float(np.linalg.norm(shift[mover] - shift[stayer]))
            for module_id in action.docking:
                anchor[module_id] = stayer
    ends = {m.id: shift[anchor[m.id]] + width * np.array([*m.cell, 0.0]) for m in plan.modules}
    return total, ends


@pytest.mark.parametrize(("name", "seed"), [("ring12", 0), ("square3", 0), ("t5", 3)])
def test_plan_total_matches_a_recomputation_from_its_starts_and_cells(name: str, seed: int) -> None:
    shape = load_shape(name)
    starts = random_starts(len(shape), seed)
    plan = make_plan(shape, "distance", starts)
    total, ends = distance_from_anchors(plan)
    assert plan.metrics["total_distance_m"] == pytest.approx(total, rel=1e-9)
    # Everyone ends on its cell of one translated copy of the target, at the master's start.
    master = np.array(starts[plan.master])
    for m in plan.modules:
        cell = plan.module(plan.master).cell
        expected = master + plan.module_width_m * np.array(
            [m.cell[0] - cell[0], m.cell[1] - cell[1], 0.0]
        )
        assert ends[m.id] == pytest.approx(expected)
    # No module flies less than the straight line to where it ends; the ratio is the total
    # over the reference as documented.
    straight = sum(float(np.linalg.norm(ends[i] - np.array(starts[i]))) for i in starts)
    assert total >= straight - 1e-6
    m = plan.metrics
    assert m["distance_ratio"] == pytest.approx(total / m["reference_distance_m"], rel=1e-5)
    assert straight >= m["placement_reference_m"] - 1e-6
