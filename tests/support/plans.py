"""Planner checks the planner tests share."""

from __future__ import annotations

import numpy as np

from planner.api import make_plan
from planner.plan import Plan
from planner.shapes import Shape, Structure, StructureModule
from planner.validate import validate_plan


def assert_valid(plan: Plan, shape: Shape) -> None:
    """The plan passes the validator for `shape` (the first five violations otherwise)."""
    violations = validate_plan(plan, shape)
    assert violations == [], "\n".join(v.message for v in violations[:5])


def structure_of(shape: Shape) -> Structure:
    """The structure a steps plan of `shape` leaves behind (cells and headings)."""
    plan = make_plan(shape)
    return Structure(tuple(StructureModule(m.id, m.cell, m.heading) for m in plan.modules))


def random_starts(n: int, seed: int, box_m: float = 50.0) -> dict[int, tuple[float, float, float]]:
    """Seeded start positions of modules 1..n for a distance plan: x, y uniform over a
    `box_m` square, z 1-3 m."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, box_m, size=(n, 2))
    z = rng.uniform(1.0, 3.0, size=n)
    return {i + 1: (float(xy[i, 0]), float(xy[i, 1]), float(z[i])) for i in range(n)}


def pair_plan(start_gap_m: float = 3.0) -> dict:
    """A `modquad-plan/1` document: module 1 docks onto the back of module 2 along +x, from
    starts `start_gap_m` apart."""
    return {
        "format": "modquad-plan/1",
        "algorithm": "steps",
        "modules": [
            {"id": 1, "cell": [0, 0], "heading": "+x", "start": [0.0, 0.0, 1.0]},
            {"id": 2, "cell": [1, 0], "heading": "+x", "start": [start_gap_m, 0.0, 1.0]},
        ],
        "master": 2,
        "steps": [{"index": 1, "kind": "dock", "actions": [
            {"docking": [1], "waiting": [2], "docking_master": 1, "tag_module": 2,
             "direction": "+x"},
        ]}],
    }  # fmt: skip
