"""The single planning entry point used by the CLI and the ground station: `make_plan`.

Planners are looked up in PLANNERS by algorithm name. Each takes (shape, progress, starts,
trade) and returns a Plan over module ids 1..n (the steps planner numbers them in
`Shape.sorted_cells()` order; the distance planner gives module i the cell it assigns it,
so ids match the starts); `make_plan` then
attaches start positions (if given) and fills the metrics that do not depend on the algorithm
(total_distance_m through planner.distance_model). `trade` (docking steps against distance,
planner.distance.StepTrade) means something to the distance planner only.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from planner.assembly import ProgressFn, plan_assembly
from planner.distance import StepTrade, plan_distance
from planner.distance_model import total_distance_m
from planner.errors import InputError
from planner.multi import plan_multi
from planner.plan import Plan, Point
from planner.shapes import Shape
from planner.starts import check_starts

PlannerFn = Callable[[Shape, ProgressFn | None, Mapping[int, Point] | None, StepTrade | None], Plan]


def _no_step_budget(trade: StepTrade | None) -> None:
    if trade is not None:  # the steps and multi planners take the fewest steps they can find
        raise InputError(
            "a step budget (max steps, step trade, distance goal) needs algorithm 'distance'"
        )


def _plan_steps(
    shape: Shape,
    progress: ProgressFn | None,
    starts: Mapping[int, Point] | None,
    trade: StepTrade | None,
) -> Plan:
    _no_step_budget(trade)
    return plan_assembly(shape, progress=progress)


def _plan_distance(
    shape: Shape,
    progress: ProgressFn | None,
    starts: Mapping[int, Point] | None,
    trade: StepTrade | None,
) -> Plan:
    return plan_distance(shape, starts, progress, trade=trade or StepTrade())


def _plan_multi(
    shape: Shape,
    progress: ProgressFn | None,
    starts: Mapping[int, Point] | None,
    trade: StepTrade | None,
) -> Plan:
    _no_step_budget(trade)
    return plan_multi(shape, progress=progress)


# ---- Dispatch table: algorithm name -> planner. -----------------------------------------
PLANNERS: dict[str, PlannerFn] = {
    "steps": _plan_steps,
    "distance": _plan_distance,  # paper Sec. III-C (planner/distance.py)
    "multi": _plan_multi,  # several dockers per waiting part (planner/multi.py, issue 22)
}
PLANNED_ALGORITHMS: tuple[str, ...] = ()  # known, not implemented yet
# -------------------------------------------------------------------------------------------


def make_plan(
    shape: Shape,
    algorithm: str = "steps",
    starts: Mapping[int, Point] | None = None,
    progress: ProgressFn | None = None,
    trade: StepTrade | None = None,
) -> Plan:
    """Plan the assembly of `shape` with `algorithm`; starts (id -> metres) are optional."""
    planner = PLANNERS.get(algorithm)
    if planner is None:
        available = ", ".join(sorted(PLANNERS))
        if algorithm in PLANNED_ALGORITHMS:
            raise InputError(
                f"algorithm {algorithm!r} is not implemented yet (available: {available})"
            )
        raise InputError(f"unknown algorithm {algorithm!r} (available: {available})")
    if starts is not None:
        check_starts(starts, len(shape))
    plan = planner(shape, progress, starts, trade)
    if starts is not None:
        for module in plan.modules:
            module.start = tuple(float(v) for v in starts[module.id])  # type: ignore[assignment]
        distance = total_distance_m(plan)
        if distance is not None:
            plan.metrics["total_distance_m"] = distance
    return plan
