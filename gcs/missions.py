"""From an assembly plan to one phased mission per agent (onboard/interfaces/phases.py).

Where everyone stages, and the geometry the docks are flown with: gcs/staging.py; missions
from a structure already flying: gcs/reconfiguration_missions.py.

Per step each module gets exactly one barrier phase (the docking master's barrier phase is
its STAGE, followed by DOCK): DOCK for docking masters, DOCKED_INTO for tag modules, HOLD for
the master of a component that is otherwise idle (it keeps its structure hovering), RIDE for
everyone else (passive members of a structure another module commands).

Multi-dock steps (`multi` plans: several parts dock into one waiting part at once): each docker
stages at its own stand-off off the face it docks onto and docks as in a binary step; a tag
module gets one DOCKED_INTO per face docked onto in the step, the first the barrier, the rest
autocontinue (a face latched already completes its phase at once), so its step is done only
when every face it expects is latched to its planned docker (any other partner there fails the
phase: an unplanned dock), and the step's barrier waits for every dock of the step. Dockers whose
places touch do not close in together (planner/multi_geometry.py `close_in_after`): a later one's
DOCK holds back from the face until the ground station clears it (gcs/step_runner.py), once those
it waits for have latched: HEAD_ON_HOLD_M when it arrives head-on beside them, else a module's
width + HOLD_MARGIN_M (it would slide along them: its modules must be clear of their places).

Seq 0 is TAKEOFF (a barrier: nobody lifts before the ground station says so), seq 1 the
initial STAGE (autocontinue). An optional LAND closes every mission.
"""

from __future__ import annotations

from collections.abc import Mapping, Set
from dataclasses import dataclass, field

from gcs.staging import (
    DOCK_TIMEOUT_S,
    EN,
    STAGE_TIMEOUT_S,
    TRANSIT_LAYER_M,
    TRANSIT_LAYERS,
    TRANSIT_RADIUS_M,
    Components,
    StagingConfig,
    face_towards,
    heading_deg,
    staging_layout,
    standoff_pose,
    to_global,
    transit_altitude,
)
from onboard.interfaces.phases import (
    Dock,
    DockedInto,
    Hold,
    Land,
    Lead,
    Phase,
    Ride,
    Stage,
    Takeoff,
)
from planner.errors import InputError
from planner.geometry import Cell, Direction
from planner.multi_geometry import Approach, close_in_after, slides_along
from planner.plan import DockAction, Plan, UndockAction

DOCK_ATTEMPTS = 8
# A held docker that would slide along the places of those it waits for waits this much more
# than a module's width from the face: its modules clear their places, whatever the lateral
# error. One that arrives head-on beside them waits HEAD_ON_HOLD_M out: that is its clearance
# from their paths (its own path crosses no other's), and the near approach from there is short.
HOLD_MARGIN_M = 0.1
HEAD_ON_HOLD_M = 0.3
LEAD_TIMEOUT_S = 30.0


@dataclass
class AgentMission:
    """One agent's phases and which seqs belong to which step (0 = takeoff + staging)."""

    vehicle: int  # the agent's module id = MAVLink system id
    module: int  # the plan's module id
    phases: list[Phase] = field(default_factory=list)
    steps: dict[int, tuple[int, int]] = field(default_factory=dict)  # step -> (first, last) seq
    roles: dict[int, str] = field(default_factory=dict)  # step -> role name
    # step -> the plan modules (docking masters) that must latch before this docker's DOCK (the
    # step's last phase, held at its hold gap) is cleared to close in (CLEAR_COMMAND)
    waits_for: dict[int, frozenset[int]] = field(default_factory=dict)

    def add(self, step: int, role: str, *phases: Phase) -> None:
        first = len(self.phases)
        self.phases.extend(phases)
        self.steps[step] = (first, len(self.phases) - 1)
        self.roles[step] = role


@dataclass
class MissionSet:
    missions: dict[int, AgentMission]  # by plan module id
    staging: dict[int, EN]  # plan module id -> staging east/north (m)
    origin: tuple[float, float]  # lat, lon of the ENU origin
    config: StagingConfig
    first_step: int  # the plan step the missions start at (1 unless resumed)

    def by_vehicle(self) -> dict[int, AgentMission]:
        return {m.vehicle: m for m in self.missions.values()}


def build_missions(
    plan: Plan,
    assignment: Mapping[int, int],
    origin: tuple[float, float],
    centre: EN,
    config: StagingConfig = StagingConfig(),
    staging: Mapping[int, EN] | None = None,
) -> MissionSet:
    """Missions for an assembly plan. `assignment`: plan module id -> vehicle (system) id;
    `origin` is the (lat, lon) of the ENU frame `centre` is given in. `staging`: where each
    module stages (by default the expanded configuration around `centre`; a distance plan's
    starts, see `starts_staging`)."""
    if any(s.kind != "dock" for s in plan.steps):
        raise InputError("assembly missions take dock steps only (use reconfigure for undocks)")
    check_assignment(plan, assignment)
    if staging is None:
        staging = staging_layout(plan, centre, config.pitch_m(plan.module_width_m))
    staging = dict(staging)
    missions = {m.id: AgentMission(vehicle=assignment[m.id], module=m.id) for m in plan.modules}
    for rank, m in enumerate(plan.modules):
        missions[m.id].add(
            0,
            "stage",
            *_stage_phases(config, staging[m.id], m.heading, origin, rank, config.takeoff),
        )
    components = Components.singletons(staging)
    add_dock_steps(plan, missions, components, assignment, origin, config, 1, set())
    if config.land_at_end:
        for mission in missions.values():
            mission.add(len(plan.steps) + 1, "land", Land(barrier=True))
    return MissionSet(missions, staging, origin, config, 1)


def add_dock_steps(
    plan: Plan,
    missions: Mapping[int, AgentMission],
    components: Components,
    assignment: Mapping[int, int],
    origin: tuple[float, float],
    config: StagingConfig,
    first_step: int,
    done: set[tuple[int, int]],
    key_base: int = 0,
    take_command: bool = False,
    from_dock: Set[tuple[int, int]] = frozenset(),
) -> None:
    """Append one barrier phase per step (from `first_step`) to every module's mission; mission
    step k + key_base is plan step first_step + k - 1. `done`: (plan step, action index) of docks
    already made in `first_step` (they are left out; their modules hold or ride). `from_dock`:
    docks a hold stopped in their DOCK phase; they go on from the DOCK, not staged again (the
    camera had the tag, and staging by GPS near the face misses by the GPS error: a docker
    re-staged beside its partner searched 5-6 times of 8, the t5 spare test).
    `take_command`: a docking master that does not command its structure takes command (LEAD)
    before it stages, instead of the plan being refused."""
    cell = {m.id: m.cell for m in plan.modules}
    heading = {m.id: m.heading for m in plan.modules}
    width = plan.module_width_m
    for number, step in enumerate(plan.steps, start=1):
        if number < first_step:
            for action in step.actions:
                assert isinstance(action, DockAction)
                components.dock(action.docking_master, action.tag_module)
            continue
        key = number - first_step + 1 + key_base
        todo = []
        resumed = set()
        for index, action in enumerate(step.actions):
            assert isinstance(action, DockAction)
            if (number, index) in done:
                components.dock(action.docking_master, action.tag_module)
            else:
                todo.append(action)
                if (number, index) in from_dock:
                    resumed.add(action.docking_master)
        busy: set[int] = set()
        waits_for, hold_gap = _close_in_order(todo, components, cell, width)
        # tag module -> one DOCKED_INTO per face docked onto in this step (a multi plan's
        # waiting part may take several dockers, on one module or on several)
        expected: dict[int, list[DockedInto]] = {}
        for rank, action in enumerate(todo):  # rank: this dock's transit layer, if any
            if isinstance(action, UndockAction):  # pragma: no cover - refused above
                raise InputError("undock steps are not supported here")
            a, b, d = action.docking_master, action.tag_module, action.direction
            lead: list[Phase] = []
            if components.master(a) != a and take_command:
                lead = [Lead(timeout_s=LEAD_TIMEOUT_S, barrier=True)]
                components.lead(a)
            if components.master(a) != a:
                raise InputError(
                    f"step {number}: docking master {a} does not command its structure "
                    f"(its master is {components.master(a)}); the simulator moves a structure "
                    "by its master only"
                )
            standoff = standoff_pose(components, action, cell, width, config)
            transit = transit_altitude(components, a, standoff, cell, width, config, rank)
            legs = [(config.altitude_m, config.acceptance_radius_m)]
            if transit is not None:
                legs.insert(0, (transit, TRANSIT_RADIUS_M))
            lat, lon = to_global(origin, *standoff)
            if a in resumed:
                legs = []
            stages = [
                Stage(
                    latitude_deg=lat,
                    longitude_deg=lon,
                    altitude_m=altitude,
                    heading_deg=heading_deg(heading[a]),
                    acceptance_radius_m=radius,
                    timeout_s=STAGE_TIMEOUT_S,
                    barrier=not lead and n == 0,
                )
                for n, (altitude, radius) in enumerate(legs)
            ]
            dock = Dock(
                tag_module=assignment[b],
                tag_face=face_towards(heading[b], d.opposite),
                max_attempts=DOCK_ATTEMPTS,
                timeout_s=DOCK_TIMEOUT_S,
                barrier=not lead and not stages,
                hold_gap_m=hold_gap.get(a, 0.0),
            )
            missions[a].add(key, "dock", *lead, *stages, dock)
            if a in waits_for:
                missions[a].waits_for[key] = waits_for[a]
            into = DockedInto(
                docking_master=assignment[a],
                face=face_towards(heading[b], d.opposite),
                timeout_s=DOCK_TIMEOUT_S + STAGE_TIMEOUT_S,
                barrier=b not in expected,  # the step's first; the others autocontinue
            )
            expected.setdefault(b, []).append(into)
            busy.update((a, b))
        for b, faces in expected.items():
            missions[b].add(key, "docked_into", *faces)
        for module, mission in missions.items():
            if module in busy:
                continue
            master = components.master(module)
            if master == module:
                mission.add(key, "hold", Hold(duration_s=0.0))
            else:
                mission.add(key, "ride", Ride(master=assignment[master]))
        for action in todo:
            components.dock(action.docking_master, action.tag_module)


def _close_in_order(
    todo: list[DockAction], components: Components, cell: Mapping[int, Cell], width: float
) -> tuple[dict[int, frozenset[int]], dict[int, float]]:
    """Per waiting part of one step (planner/multi_geometry.py close_in_after), for each docker
    that waits (by docking master): the docking masters it waits for, and its hold gap (m)."""
    by_waiting: dict[int, list[DockAction]] = {}
    for action in todo:
        by_waiting.setdefault(components.master(action.tag_module), []).append(action)
    waits: dict[int, frozenset[int]] = {}
    gaps: dict[int, float] = {}
    for actions in by_waiting.values():
        if len(actions) < 2:
            continue
        approaches = [
            Approach(frozenset(cell[i] for i in a.docking), a.direction, cell[a.tag_module])
            for a in actions
        ]
        for k, after in enumerate(close_in_after(approaches)):
            if not after:
                continue
            master = actions[k].docking_master
            waits[master] = frozenset(actions[j].docking_master for j in after)
            slides = any(slides_along(approaches[k], approaches[j]) for j in after)
            gaps[master] = width + HOLD_MARGIN_M if slides else HEAD_ON_HOLD_M
    return waits, gaps


def resume_missions(
    plan: Plan,
    assignment: Mapping[int, int],
    origin: tuple[float, float],
    previous: MissionSet,
    first_step: int,
    done: set[tuple[int, int]],
    replaced: set[int],
    from_dock: Set[tuple[int, int]] = frozenset(),
) -> MissionSet:
    """Missions that go on from plan step `first_step` after a failure: modules in `replaced`
    have a new (spare) vehicle, which takes off and stages at the module's staging place in
    mission step 0 while everyone else holds; then the remaining docks, as planned (those in
    `from_dock` from their DOCK phase: add_dock_steps)."""
    config = previous.config
    missions = {m.id: AgentMission(vehicle=assignment[m.id], module=m.id) for m in plan.modules}
    for rank, m in enumerate(plan.modules):
        if m.id in replaced:
            missions[m.id].add(
                0,
                "stage",
                *_stage_phases(config, previous.staging[m.id], m.heading, origin, rank, True),
            )
        else:
            missions[m.id].add(0, "hold", Hold(duration_s=0.0))
    components = Components.singletons(previous.staging)
    add_dock_steps(
        plan,
        missions,
        components,
        assignment,
        origin,
        config,
        first_step,
        done,
        from_dock=from_dock,
    )
    if config.land_at_end:
        for mission in missions.values():
            mission.add(len(plan.steps) - first_step + 2, "land", Land(barrier=True))
    return MissionSet(missions, previous.staging, origin, config, first_step)


def _stage_phases(
    config: StagingConfig,
    where: EN,
    heading: Direction,
    origin: tuple[float, float],
    rank: int,
    takeoff: bool,
) -> list[Phase]:
    """Take off, fly to the staging place at a transit altitude of one's own layer (so paths
    that cross do not meet), then settle at the common staging altitude."""
    transit = config.altitude_m + TRANSIT_LAYER_M * (1 + rank % TRANSIT_LAYERS)
    lat, lon = to_global(origin, *where)
    phases: list[Phase] = []
    if takeoff:
        phases.append(
            Takeoff(
                altitude_m=transit,
                timeout_s=Takeoff.default_timeout_s,
                barrier=True,
            )
        )
    for n, altitude in enumerate((transit, config.altitude_m)):
        phases.append(
            Stage(
                latitude_deg=lat,
                longitude_deg=lon,
                altitude_m=altitude,
                heading_deg=heading_deg(heading),
                acceptance_radius_m=config.acceptance_radius_m if n else TRANSIT_RADIUS_M,
                timeout_s=STAGE_TIMEOUT_S,
                barrier=not takeoff and n == 0,
            )
        )
    return phases


def check_assignment(plan: Plan, assignment: Mapping[int, int]) -> None:
    ids = {m.id for m in plan.modules}
    if set(assignment) != ids:
        raise InputError(f"assignment covers modules {sorted(assignment)}, plan has {sorted(ids)}")
    vehicles = list(assignment.values())
    if len(set(vehicles)) != len(vehicles):
        raise InputError("two modules assigned to one vehicle")
    if any(not 1 <= v <= 255 for v in vehicles):
        raise InputError("vehicle ids must be 1..255")
