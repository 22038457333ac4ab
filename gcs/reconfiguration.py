"""One reconfiguration run: the structure flying now becomes another shape.

The same runner as an assembly (gcs/assembly.py: upload, barriers, faults, abort); what differs
is where it starts (`ReconfigurationSetup`) and what a failure costs (`HoldOnFailure`). The structure is read from what the agents and telemetry report (their latch
sensors and headings, gcs/flying_structure.py), or given as the ground station knows it (the
plan of the assembly that built it, or a structure file: module ids = system ids, cells,
headings); either way it is checked against what the vehicles report: every module heard with
its agent, flying, and where the structure says it is (GPS, within the error the staging
allows for). Then the reconfiguration planner (planner/reconfigure.py) gives undock steps and
docks, and gcs/reconfiguration_missions.py `build_reconfiguration_missions` turns them into
phased missions (take command, release, slide clear, regroup at the target's expanded
configuration, dock).

No spares: a module that fails stops the run with every vehicle holding.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs.assembly import Assembly
from gcs.events import EventLog
from gcs.fleet import FleetSession, Vehicle
from gcs.flying_structure import (
    ModuleReport,
    StructureReportError,
    grid_direction,
    structure_from_reports,
)
from gcs.mission_upload import AgentLink
from gcs.missions import MissionSet
from gcs.reconfiguration_missions import build_reconfiguration_missions
from gcs.run_context import (
    POLL_S,
    AssemblyFailed,
    AssemblyOptions,
    AssemblyState,
    Failure,
    RunContext,
)
from planner.plan import DEFAULT_MODULE_WIDTH_M, Plan
from planner.reconfigure import plan_reconfiguration
from planner.shapes import Shape, Structure, StructureModule

PLACE_TOLERANCE_SIGMAS = 4.0  # a module further than this from its place is not that structure
MIN_PLACE_TOLERANCE_M = 2.0
# A docked member whose own takeoff has not "arrived" (its GPS altitude bias) still says TAKEOFF.
FLYING = (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF)
# The latch reports come at 1 Hz: unchanged for this long, the structure they give is read.
# Wall clock: the agents send them at 1 Hz of their wall clocks.
REPORTS_SETTLE_S = 3.0


class ReconfigurationSetup:
    """The setup of a reconfiguration: the structure flying now (read from the agents' latch
    reports when not given), its vehicles heard and flying where it says, and the
    reconfiguration plan's missions."""

    def __init__(
        self,
        structure: Structure | None,
        plan: Plan | None = None,
        on_plan: Callable[[Plan], None] | None = None,
        plan_only: bool = False,
    ) -> None:
        """`structure`: None to read it from the agents' latch reports. `plan`: fly this
        reconfiguration plan (its `initial` is `structure`) instead of planning one. `on_plan`
        is called with the plan before anything flies; `plan_only` stops there."""
        self.structure = structure
        self.given_plan = plan
        self.on_plan = on_plan
        self.plan_only = plan_only

    def prepare(self, ctx: RunContext) -> MissionSet | None:
        vehicles = self._wait_for_fleet(ctx)
        missions = self._plan_and_assign(ctx, vehicles)
        s = ctx.state
        assert s.plan is not None
        if self.on_plan is not None:
            self.on_plan(s.plan)
        if self.plan_only:
            s.success, s.phase = True, "planned"
            s.message = f"planned the reconfiguration into {ctx.options.shape.name}; nothing flown"
            ctx.log("mission_end", success=True, message=s.message)
            return None
        return missions

    def on_success(self, ctx: RunContext) -> None:
        if not self.plan_only:
            assert self.structure is not None
            ctx.state.message = (
                f"reconfigured {len(self.structure.modules)} modules into {ctx.options.shape.name}"
            )

    def _wait_for_fleet(self, ctx: RunContext) -> list[Vehicle]:
        if self.structure is None:
            self.structure = self._read_flying_structure(ctx)
        ids = sorted(m.id for m in self.structure.modules)
        ctx.state.phase = f"waiting for the structure's {len(ids)} vehicles"
        ctx.log("decision", what="wait_for_structure", modules=ids)
        deadline = time.monotonic() + ctx.options.wait_timeout_s
        while True:
            # Ready, and its landed state heard (EXTENDED_SYS_STATE comes at 1 Hz).
            ready = {
                v.system_id: v
                for v in ctx.session.fleet
                if ctx.ready(v) and v.landed_state != mavlink.MAV_LANDED_STATE_UNDEFINED
            }
            missing = [i for i in ids if i not in ready]
            if not missing:
                break
            if time.monotonic() > deadline:
                raise AssemblyFailed(
                    f"modules {missing} of the structure not heard with GPS and an onboard agent "
                    f"within {ctx.options.wait_timeout_s:g} s (module ids are system ids); "
                    "is this the structure flying now?"
                )
            ctx.sleep(POLL_S)
        vehicles = [ready[i] for i in ids]
        grounded = [v.system_id for v in vehicles if v.landed_state not in FLYING]
        if grounded:
            raise AssemblyFailed(f"modules {grounded} are not flying: take off first")
        return vehicles

    def _read_flying_structure(self, ctx: RunContext) -> Structure:
        """The structure the agents' latch reports and the vehicles' headings give, once the
        reports have stayed the same for REPORTS_SETTLE_S (and give one structure)."""
        ctx.state.phase = "reading the flying structure from the agents' latch reports"
        ctx.log("decision", what="read_flying_structure")
        deadline = time.monotonic() + ctx.options.wait_timeout_s
        seen: dict[int, ModuleReport] | None = None
        since = time.monotonic()
        problem = "no agent has reported its latches"
        while True:
            reports = _latch_reports(ctx)
            if reports != seen:
                seen, since = reports, time.monotonic()
            elif reports and time.monotonic() - since >= REPORTS_SETTLE_S:
                try:
                    structure = structure_from_reports(reports)
                except StructureReportError as exc:
                    problem = str(exc)
                else:
                    modules = {m.id: [*m.cell, m.heading.value] for m in structure.modules}
                    ctx.log("decision", what="flying_structure", modules=modules)
                    return structure
            if time.monotonic() > deadline:
                raise AssemblyFailed(
                    f"could not read the flying structure within {ctx.options.wait_timeout_s:g} "
                    f"s: {problem}; give it with --from PLAN_OR_STRUCTURE"
                )
            ctx.sleep(POLL_S)

    def _plan_and_assign(self, ctx: RunContext, vehicles: list[Vehicle]) -> MissionSet:
        s = ctx.state
        first = vehicles[0]
        assert first.lat is not None and first.lon is not None
        ctx.origin = (first.lat, first.lon)
        positions = {v.system_id: ctx.east_north(v) for v in vehicles}
        s.keys = {v.system_id: v.key for v in vehicles}
        self._check_places(ctx, positions)
        s.phase = "planning"
        assert self.structure is not None
        plan = self.given_plan or plan_reconfiguration(self.structure, ctx.options.shape)
        s.plan = plan
        s.assignment = {m.id: m.id for m in plan.modules}
        s.spares = []
        centre = tuple(np.mean(list(positions.values()), axis=0))
        altitudes = {v.system_id: v.relative_alt for v in vehicles if v.relative_alt is not None}
        missions = build_reconfiguration_missions(
            plan, s.assignment, ctx.origin, positions, centre, ctx.options.config, altitudes
        )
        undocks = sum(1 for step in plan.steps if step.kind == "undock")
        ctx.log(
            "decision",
            what="plan",
            algorithm=plan.algorithm,
            undock_steps=undocks,
            docking_steps=plan.docking_steps,
            mission_steps=len(next(iter(missions.missions.values())).steps),
        )
        return missions

    def _check_places(self, ctx: RunContext, positions: dict[int, tuple[float, float]]) -> None:
        """Each module near its place in the structure (as a rigid body fitted to the GPS)."""
        assert self.structure is not None
        width = DEFAULT_MODULE_WIDTH_M  # the planner plans structures at this cell size
        cells = {m.id: m.cell for m in self.structure.modules}
        offset = np.mean(
            [np.subtract(positions[i], np.multiply(c, width)) for i, c in cells.items()], axis=0
        )
        tolerance = max(
            MIN_PLACE_TOLERANCE_M, PLACE_TOLERANCE_SIGMAS * ctx.options.config.gps_sigma_m
        )
        for module, cell in sorted(cells.items()):
            off = math.dist(positions[module], tuple(offset + np.multiply(cell, width)))
            if off > tolerance:
                raise AssemblyFailed(
                    f"module {module} is {off:.1f} m from its place in the structure (GPS; "
                    f"tolerance {tolerance:g} m): the structure given is not the one flying now"
                )


def _latch_reports(ctx: RunContext) -> dict[int, ModuleReport]:
    """Every vehicle heard with its agent's latch report and a heading (system id keyed)."""
    reports = {}
    for v in ctx.session.fleet:
        agent = v.agent
        if agent is None or agent.latches_at is None or v.attitude is None:
            continue
        yaw_deg = 90.0 - math.degrees(v.attitude[2])  # NED yaw -> ENU
        # On the grid: a hovering module's yaw wanders by a degree, its cell does not.
        grid_yaw = grid_direction(yaw_deg).yaw_deg
        reports[v.system_id] = ModuleReport(grid_yaw, dict(agent.latches))
    return reports


class HoldOnFailure:
    """A reconfiguration has no spares: a module that fails stops the run, every vehicle
    holding."""

    def __init__(self, ctx: RunContext) -> None:
        self.ctx = ctx

    def replaces_at_once(self, module: int, plan_step: int) -> bool:
        return False

    def recover(self, failure: Failure) -> int:
        self.ctx.record_failure(failure)
        raise AssemblyFailed(
            f"module {failure.module} failed in mission step {failure.step}: {failure.reason}; "
            "every vehicle holds. To go on: `modquad-gcs abort` lands everything; or bring the "
            "agent back and run `modquad-gcs reconfigure` again from the structure as it is now"
        )


def reconfiguration(
    session: FleetSession,
    agents: AgentLink,
    options: AssemblyOptions,
    structure: Structure | None,
    events: EventLog | None = None,
    plan: Plan | None = None,
    on_plan: Callable[[Plan], None] | None = None,
    plan_only: bool = False,
) -> Assembly:
    """The run of a reconfiguration (ReconfigurationSetup's arguments): the assembly's runner
    with this setup, no spares and no check of the latches against the plan's parts (they
    come apart first; the undock steps are not modelled there)."""
    setup = ReconfigurationSetup(structure, plan, on_plan, plan_only)
    return Assembly(
        session,
        agents,
        options,
        events,
        setup=setup,
        recovery=lambda ctx, _uploader, _progress: HoldOnFailure(ctx),
        latches=None,
    )


def reconfigure_assembled(assembly: Assembly, target: Shape) -> AssemblyState:
    """Reconfigure the structure `assembly` has just built (its plan's final cells and headings,
    module ids turned into the vehicles' ids) into `target`, on the same links and logs."""
    s = assembly.state
    if s.plan is None or not s.success:
        raise AssemblyFailed("nothing assembled to reconfigure")
    structure = Structure(
        tuple(StructureModule(s.assignment[m.id], m.cell, m.heading) for m in s.plan.modules),
        name=assembly.options.shape.name,
    )
    options = dataclasses.replace(
        assembly.options,
        shape=target,
        spares=0,
        config=dataclasses.replace(assembly.options.config, takeoff=False),
    )
    again = reconfiguration(assembly.session, assembly.agents, options, structure, assembly.events)
    again.on_step = assembly.on_step
    return again.run()
