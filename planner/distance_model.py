"""The plan format's distance model: how far modules fly when a plan is executed.

Waiting components hover. Each dock moves the docking component rigidly and straight from
where it is to its docked place (the docking master's cell next to the tag module's cell, at
the tag module's height); every module in it travels that distance. Undocking moves nobody in
this model (the moving part only slides clear). Positions start at each module's `start`.
"""

from __future__ import annotations

import math

from planner.plan import DockAction, Plan


def module_positions_after(plan: Plan) -> dict[int, tuple[float, float, float]] | None:
    """Where every module is when the plan ends, or None if some module has no start."""
    return _replay(plan)[0]


def total_distance_m(plan: Plan) -> float | None:
    """Sum over modules of the distance flown during docking; None without starts."""
    return _replay(plan)[1]


def _replay(plan: Plan) -> tuple[dict[int, tuple[float, float, float]] | None, float | None]:
    if not plan.modules or any(m.start is None for m in plan.modules):
        return None, None
    width = plan.module_width_m
    cells = {m.id: m.cell for m in plan.modules}
    position = {m.id: list(m.start) for m in plan.modules}  # type: ignore[arg-type]
    total = 0.0
    for step in plan.steps:
        for action in step.actions:
            if not isinstance(action, DockAction):
                continue
            dm, tag = action.docking_master, action.tag_module
            if dm not in position or tag not in position:
                return None, None
            target = (
                position[tag][0] - (cells[tag][0] - cells[dm][0]) * width,
                position[tag][1] - (cells[tag][1] - cells[dm][1]) * width,
                position[tag][2],
            )
            delta = [target[i] - position[dm][i] for i in range(3)]
            moved = math.sqrt(sum(d * d for d in delta))
            for module_id in action.docking:
                if module_id in position:
                    for i in range(3):
                        position[module_id][i] += delta[i]
            total += moved * len(action.docking)
    return {k: (v[0], v[1], v[2]) for k, v in position.items()}, total
