"""The start of a new assembly: wait for the fleet, plan, assign vehicles to module ids.

1. Wait until enough vehicles are heard, each with a GPS position and an agent.
2. Read their positions, plan (`distance`: the positions are the starts), assign vehicles to
   module ids (`steps`: optimal assignment of vehicles to staging places, scipy
   linear_sum_assignment on the distance; the rest are spares, left on the ground).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from gcs.fleet import Vehicle
from gcs.mission_upload import AgentKey
from gcs.missions import MissionSet, build_missions
from gcs.run_context import POLL_S, AssemblyFailed, AssemblyOptions, RunContext
from gcs.run_log import record_start
from gcs.staging import staging_layout, starts_staging
from planner.api import make_plan
from planner.plan import Plan


class FleetAssignment:
    """The setup of `modquad-gcs assemble`: the fleet heard, a plan, an assignment."""

    def prepare(self, ctx: RunContext) -> MissionSet:
        vehicles = wait_for_fleet(ctx)
        return plan_and_assign(ctx, vehicles)

    def on_success(self, ctx: RunContext) -> None:
        pass


def wait_for_fleet(ctx: RunContext) -> list[Vehicle]:
    """The shape's vehicles and the spares, once heard with GPS and agents (lowest keys)."""
    opts = ctx.options
    need = len(opts.shape) + opts.spares
    ctx.state.phase = f"waiting for {need} vehicles with agents"
    ctx.log("decision", what="wait_for_fleet", need=need)
    deadline = time.monotonic() + opts.wait_timeout_s
    while True:
        ready = [v for v in ctx.session.fleet if ctx.ready(v)]
        if len(ready) >= need:
            break
        if time.monotonic() > deadline:
            raise AssemblyFailed(
                f"only {len(ready)} of {need} vehicles with GPS and an onboard agent heard "
                f"within {opts.wait_timeout_s:g} s; start more vehicles/agents, or "
                "check their --gcs URL points at this ground station's --link"
            )
        ctx.sleep(POLL_S)
    ready.sort(key=lambda v: v.key)
    ids = [v.system_id for v in ready]
    if len(set(ids)) != len(ids):
        # Phases name partners by module id = system id: one assembly, one id space.
        raise AssemblyFailed(f"system ids heard twice on different links: {sorted(ids)}")
    return ready[:need]


def wait_for_vehicles(
    ctx: RunContext, vehicles: list[int], optional: list[int]
) -> dict[int, AgentKey]:
    """The fleet keys of these system ids (any link), once each is heard with its agent."""
    ctx.state.phase = f"waiting for vehicles {vehicles}"
    deadline = time.monotonic() + ctx.options.wait_timeout_s
    while True:
        keys = {v.system_id: v.key for v in ctx.session.fleet if ctx.ready(v)}
        missing = sorted(set(vehicles) - set(keys))
        if not missing:
            return {vid: key for vid, key in keys.items() if vid in {*vehicles, *optional}}
        if time.monotonic() > deadline:
            raise AssemblyFailed(
                f"vehicles {missing} of the logged run not heard with their agents within "
                f"{ctx.options.wait_timeout_s:g} s; start them (same --link as before)"
            )
        ctx.sleep(POLL_S)


def plan_and_assign(ctx: RunContext, vehicles: list[Vehicle]) -> MissionSet:
    """Plan from the vehicles' positions, assign them, log the start (fsync'ed): the missions."""
    s = ctx.state
    opts = ctx.options
    n = len(opts.shape)
    first = vehicles[0]
    assert first.lat is not None and first.lon is not None
    ctx.origin = (first.lat, first.lon)
    pos = {v.system_id: ctx.east_north(v) for v in vehicles}
    s.keys = {v.system_id: v.key for v in vehicles}
    centre = tuple(float(c) for c in np.mean(list(pos.values()), axis=0))
    s.phase = "planning"
    if opts.algorithm == "distance":
        # The distance planner gives module i the cell it assigns it: choose the n
        # vehicles nearest the centre, module i = the i-th of them.
        chosen = sorted(pos, key=lambda vid: math.dist(pos[vid], centre))[:n]
        chosen.sort()
        starts = {i + 1: (*pos[vid], 0.0) for i, vid in enumerate(chosen)}
        plan = make_plan(opts.shape, "distance", starts=starts, trade=opts.trade)
        assignment = {i + 1: vid for i, vid in enumerate(chosen)}
        # Fly it from the starts (the distance it was planned for) when that is safe.
        staging, why = starts_staging(plan, {m: pos[v] for m, v in assignment.items()}, opts.config)
        at = "starts" if staging is not None else "expanded configuration"
        ctx.log("decision", what="staging", at=at, why=why or None)
    else:
        plan = make_plan(opts.shape, opts.algorithm)
        assignment = assign(opts, plan, pos, centre)
        staging = None
    s.plan = plan
    s.assignment = assignment
    s.spares = sorted(set(pos) - set(assignment.values()))
    missions = build_missions(plan, assignment, ctx.origin, centre, opts.config, staging)
    ctx.log(
        "decision",
        what="plan",
        algorithm=plan.algorithm,
        docking_steps=plan.docking_steps,
        assignment={str(k): v for k, v in assignment.items()},
        spares=s.spares,
    )
    record_start(ctx, missions)
    return missions


def assign(
    options: AssemblyOptions, plan: Plan, pos: dict[int, tuple[float, float]], centre: Any
) -> dict[int, int]:
    """Vehicles to module ids: least total distance to the staging places."""
    pitch = options.config.pitch_m(plan.module_width_m)
    staging = staging_layout(plan, centre, pitch)
    modules = sorted(staging)
    vids = sorted(pos)
    cost = np.array([[math.dist(pos[v], staging[m]) for m in modules] for v in vids])
    rows, cols = linear_sum_assignment(cost)
    return {modules[c]: vids[r] for r, c in zip(rows, cols, strict=True)}
