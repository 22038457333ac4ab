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
