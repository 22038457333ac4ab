"""From a plan to one phased mission per agent (onboard/interfaces/phases.py), and where everyone stages.

Geometry (ENU metres around a local origin; the plan's grid x = east, y = north):

- Expanded configuration. Module m stages at ``centre + (cell(m) - mid) * pitch``, heading its
  final heading: the final structure blown up so that neighbours hover ``pitch`` apart. The
  pitch leaves the docking stand-off plus a module between neighbours, so a docker never
  starts inside its partner's GPS error ellipse.
- A component hovers where its anchor staged: the anchor is the module that never moved (it
  waited in every dock of the component), and in the simulator, as in the plan, the waiting
  side's master commands the merged structure. Every other member sits at its cell offset
  from the anchor, one module width per cell.
- Docking. Before each dock the docking master re-stages (a barrier STAGE) by GPS to the
  stand-off pose: its docked place moved back ``standoff`` metres against the docking
  direction, camera along it, so the tag is ahead in the camera's view; then DOCK follows at
  once (autocontinue) and the camera closes the gap. The stand-off covers the two vehicles'
  GPS errors: > 2 x sqrt(2) x sigma (the relative error of two independent fixes) + margin.

Per step each module gets exactly one barrier phase (the docking master's barrier phase is
its STAGE, followed by DOCK): DOCK for docking masters, DOCKED_INTO for tag modules, HOLD for
the master of a component that is otherwise idle (it keeps its structure hovering), RIDE for
everyone else (passive members of a structure another module commands).

Seq 0 is TAKEOFF (a barrier: nobody lifts before the ground station says so), seq 1 the
initial STAGE (autocontinue). An optional LAND closes every mission.

Reconfiguration (`build_reconfiguration_missions`, from a structure already flying): mission
step 0 LEAD: the leader of each piece takes command of it (the simulator moves a structure by
its master only, and which member that is after an assembly is the simulator's business); per
undock step two mission steps: "release" (each module on the moving side of a cut but one, its
closer, opens each of its latches across it: UNDOCK, partial, the structure stays rigid) and
"lead": the closer opens the cut's last latch, the part splits off, and with no barrier between
it takes command of the part, climbs it RISE_M, out of reach of the faces it would slide past
(they would snap), and slides it SLIDE_M clear along the undock direction (parts left hovering
side by side until a barrier drift back into the magnets' reach and snap again); the staying
part's leader takes command of it. The closer leads the moving part from then on: its next
docking master if that one is on the cut, else the cut's module with the fewest latches across
it. Then "climb" (each part's leader climbs it in place to a transit layer of its
own, above every part), "regroup" (at that layer to its leader's place in the target's expanded
configuration) and "settle" (down to the staging altitude); then the dock steps as
in an assembly, a docking master that does not command its structure taking command first
(LEAD before its STAGE). A staying part's leader is its next docking master, else its
lowest id.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Set
from dataclasses import dataclass, field, replace

from onboard.interfaces.enums import SLIDE_SPEED_MS
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import (
    MAX_RISE_M,
    Dock,
    DockedInto,
    Hold,
    Land,
    Lead,
    Phase,
    Ride,
    Stage,
    Takeoff,
    Undock,
    offset_to_global,
)
from planner.errors import InputError
from planner.geometry import Cell, Direction, components
from planner.plan import DockAction, Plan, Step, UndockAction

EN = tuple[float, float]

MIN_STANDOFF_M = 2.5
STANDOFF_MARGIN_M = 0.5
STAGE_TIMEOUT_S = 120.0
DOCK_TIMEOUT_S = 180.0
DOCK_ATTEMPTS = 8
TRANSIT_LAYER_M = 0.5  # two module heights: crossing paths pass above/below each other
TRANSIT_LAYERS = 5
TRANSIT_RADIUS_M = 1.0
SLIDE_M = 1.5  # an undocked part slides this far clear before it regroups
RISE_M = 0.4  # ...after climbing above the part it left (module height 0.25 m + margin)
LEAD_TIMEOUT_S = 30.0
# Docking into a corner, the neighbour beside the face hides the tag's far marker from that
# side of the line: stage this far off the line toward the open side (GPS puts the docker
# +-1.4 m (1 sigma) off the line anyway; the camera loop brings it onto it).
OPEN_SIDE_SHIFT_M = 1.5
# A docking part whose straight flight to its stand-off pose passes closer than this (between
# module edges) to another part flies it at a transit layer instead: distance plans pair parts
# that hover far apart, and a part flying through another one at staging altitude bumps it
# (it can then latch onto a face nobody planned).
PATH_CLEARANCE_M = 1.0


@dataclass(frozen=True)
class StagingConfig:
    """Where and how the modules stage."""

    altitude_m: float = 2.5
    gps_sigma_m: float = 1.0  # per-axis GPS error of one vehicle
    acceptance_radius_m: float = 0.3
    land_at_end: bool = False
    takeoff: bool = True
    # Wall seconds per simulated second (1 / the simulator's --speed): the agents time their
    # phases on the wall clock, so a slowed simulation needs proportionally longer timeouts.
    time_scale: float = 1.0

    @property
    def stage_timeout_s(self) -> float:
        return STAGE_TIMEOUT_S * self.time_scale

    @property
    def dock_timeout_s(self) -> float:
        return DOCK_TIMEOUT_S * self.time_scale

    @property
    def standoff_m(self) -> float:
        """Gap between the docking master's camera and the tag face when it starts DOCK."""
        return max(MIN_STANDOFF_M, 2 * math.sqrt(2) * self.gps_sigma_m + STANDOFF_MARGIN_M)

    def pitch_m(self, module_width_m: float) -> float:
        """Distance between neighbouring modules in the expanded configuration."""
        return self.standoff_m + 2 * module_width_m + STANDOFF_MARGIN_M


@dataclass
class AgentMission:
    """One agent's phases and which seqs belong to which step (0 = takeoff + staging)."""

    vehicle: int  # the agent's module id = MAVLink system id
    module: int  # the plan's module id
    phases: list[Phase] = field(default_factory=list)
    steps: dict[int, tuple[int, int]] = field(default_factory=dict)  # step -> (first, last) seq
    roles: dict[int, str] = field(default_factory=dict)  # step -> role name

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


# ---------------------------------------------------------------- geometry


def face_towards(heading: Direction, world: Direction) -> Face:
    """The face of a module with camera `heading` whose outward normal points along `world`."""
    return Face.from_quarter(round((world.yaw_deg - heading.yaw_deg) % 360.0) // 90)


def face_direction(heading: Direction, face: Face) -> Direction:
    """The world direction a face of a module with camera `heading` looks in (face_towards'
    inverse)."""
    return (Direction.PX, Direction.PY, Direction.NX, Direction.NY)[
        (round(heading.yaw_deg / 90.0) + face.quarter) % 4
    ]


def heading_deg(direction: Direction) -> float:
    """Compass heading (0 = north, clockwise) of a grid direction (x east, y north)."""
    return (90.0 - direction.yaw_deg) % 360.0


def staging_layout(plan: Plan, centre: EN, pitch_m: float) -> dict[int, EN]:
    """Expanded configuration centred on `centre`."""
    cells = [m.cell for m in plan.modules]
    mid_x = (min(c[0] for c in cells) + max(c[0] for c in cells)) / 2
    mid_y = (min(c[1] for c in cells) + max(c[1] for c in cells)) / 2
    return {
        m.id: (centre[0] + (m.cell[0] - mid_x) * pitch_m, centre[1] + (m.cell[1] - mid_y) * pitch_m)
        for m in plan.modules
    }


@dataclass
class _Components:
    """Components during the plan: members, the commanding master, and the anchor position."""

    of: dict[int, int]  # module -> component key (its master)
    members: dict[int, set[int]]
    anchor: dict[int, int]  # component key -> module that never moved
    position: dict[int, EN]  # anchor -> where it hovers

    @classmethod
    def singletons(cls, staging: Mapping[int, EN]) -> _Components:
        ids = list(staging)
        return cls({i: i for i in ids}, {i: {i} for i in ids}, {i: i for i in ids}, dict(staging))

    def master(self, module: int) -> int:
        return self.of[module]

    def where(self, module: int, cell: Mapping[int, Cell], width: float) -> EN:
        anchor = self.anchor[self.of[module]]
        ax, ay = self.position[anchor]
        dx, dy = cell[module][0] - cell[anchor][0], cell[module][1] - cell[anchor][1]
        return ax + dx * width, ay + dy * width

    def dock(self, docking_master: int, tag_module: int) -> None:
        moving, staying = self.of[docking_master], self.of[tag_module]
        for m in self.members.pop(moving):
            self.of[m] = staying
            self.members[staying].add(m)
        self.anchor.pop(moving)

    def lead(self, module: int) -> None:
        """`module` takes command of its component (same anchor, new key)."""
        old = self.of[module]
        if old == module:
            return
        self.members[module] = self.members.pop(old)
        self.anchor[module] = self.anchor.pop(old)
        for m in self.members[module]:
            self.of[m] = module

    def split(self, parts: list[tuple[set[int], int, EN]]) -> None:
        """One component becomes `parts`: (members, leader = master and anchor, its place)."""
        old = self.of[next(iter(parts[0][0]))]
        self.members.pop(old)
        self.anchor.pop(old)
        for members, leader, where in parts:
            self.members[leader] = set(members)
            self.anchor[leader] = leader
            self.position[leader] = where
            for m in members:
                self.of[m] = leader


# ---------------------------------------------------------------- missions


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
    _check_assignment(plan, assignment)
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
    components = _Components.singletons(staging)
    add_dock_steps(plan, missions, components, assignment, origin, config, 1, set())
    if config.land_at_end:
        for mission in missions.values():
            mission.add(len(plan.steps) + 1, "land", Land(barrier=True))
    return MissionSet(missions, staging, origin, config, 1)


def add_dock_steps(
    plan: Plan,
    missions: Mapping[int, AgentMission],
    components: _Components,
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
            standoff = _standoff_pose(components, action, cell, width, config)
            transit = _transit_altitude(components, a, standoff, cell, width, config, rank)
            legs = [(config.altitude_m, config.acceptance_radius_m)]
            if transit is not None:
                legs.insert(0, (transit, TRANSIT_RADIUS_M))
            lat, lon = _to_global(origin, *standoff)
            if a in resumed:
                legs = []
            stages = [
                Stage(
                    latitude_deg=lat,
                    longitude_deg=lon,
                    altitude_m=altitude,
                    heading_deg=heading_deg(heading[a]),
                    acceptance_radius_m=radius,
                    timeout_s=config.stage_timeout_s,
                    barrier=not lead and n == 0,
                )
                for n, (altitude, radius) in enumerate(legs)
            ]
            dock = Dock(
                tag_module=assignment[b],
                tag_face=face_towards(heading[b], d.opposite),
                max_attempts=DOCK_ATTEMPTS,
                timeout_s=config.dock_timeout_s,
                barrier=not lead and not stages,
            )
            missions[a].add(key, "dock", *lead, *stages, dock)
            missions[b].add(
                key,
                "docked_into",
                DockedInto(
                    docking_master=assignment[a],
                    face=face_towards(heading[b], d.opposite),
                    timeout_s=config.dock_timeout_s + config.stage_timeout_s,
                ),
            )
            busy.update((a, b))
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


def _standoff_pose(
    components: _Components,
    action: DockAction,
    cell: Mapping[int, Cell],
    width: float,
    config: StagingConfig,
) -> EN:
    """Where the docking master stages before DOCK: its docked place moved back `standoff`
    against the docking direction (and off the line toward the open side at a corner)."""
    a, b, d = action.docking_master, action.tag_module, action.direction
    bx, by = components.where(b, cell, width)
    dx, dy = d.vector
    back = width + config.standoff_m
    sx, sy = _open_side_shift(cell, components.members[components.master(b)], a, d)
    return (bx - dx * back + sx, by - dy * back + sy)


def starts_staging(
    plan: Plan, starts: Mapping[int, EN], config: StagingConfig
) -> tuple[dict[int, EN] | None, str]:
    """Stage a distance plan where its modules start, so that it flies the distance it was
    planned for, when that is safe: (the starts, "") if they are at least a pitch apart (the
    expanded configuration's spacing, which keeps a docker out of its partner's GPS error) and
    no dock's stand-off pose, approach or docked place comes within PATH_CLEARANCE_M of a part
    not in that dock; else (None, why not)."""
    pitch = config.pitch_m(plan.module_width_m)
    ids = sorted(starts)
    for i, m in enumerate(ids):
        for n in ids[i + 1 :]:
            if math.dist(starts[m], starts[n]) < pitch:
                return None, (
                    f"modules {m} and {n} start {math.dist(starts[m], starts[n]):.1f} m apart, "
                    f"less than the {pitch:.1f} m staging pitch"
                )
    conflict = _first_dock_conflict(plan, starts, config)
    return (None, conflict) if conflict else (dict(starts), "")


def _first_dock_conflict(
    plan: Plan, staging: Mapping[int, EN], config: StagingConfig
) -> str | None:
    """The first dock of `plan` (staged at `staging`) whose docking part, from its stand-off
    pose to its docked place, passes within PATH_CLEARANCE_M of a module outside the dock
    (where it hovers, or where a parallel dock puts it)."""
    cell = {m.id: m.cell for m in plan.modules}
    width = plan.module_width_m
    reach = width + PATH_CLEARANCE_M  # centre to centre
    comps = _Components.singletons(staging)
    for step in plan.steps:
        actions = [a for a in step.actions if isinstance(a, DockAction)]
        sweeps = {}  # docking master -> (member, at the stand-off, move to its docked place)
        for action in actions:
            a, b = action.docking_master, action.tag_module
            here = comps.where(a, cell, width)
            standoff = _standoff_pose(comps, action, cell, width, config)
            bx, by = comps.where(b, cell, width)
            move = (
                bx + (cell[a][0] - cell[b][0]) * width - standoff[0],
                by + (cell[a][1] - cell[b][1]) * width - standoff[1],
            )
            sweeps[a] = [
                (m, (p[0] + standoff[0] - here[0], p[1] + standoff[1] - here[1]), move)
                for m in comps.members[comps.master(a)]
                for p in [comps.where(m, cell, width)]
            ]
        for action in actions:
            a, b = action.docking_master, action.tag_module
            inside = comps.members[comps.master(a)] | comps.members[comps.master(b)]
            obstacles = [(m, comps.where(m, cell, width)) for m in comps.of if m not in inside]
            obstacles += [
                (m, (p[0] + v[0], p[1] + v[1]))
                for o, sweep in sweeps.items()
                if o != a
                for m, p, v in sweep
            ]
            closest = _closest_pass(sweeps[a], obstacles)
            if closest is not None and closest[0] < reach:
                gap, m, o = closest
                return (
                    f"step {step.index}: module {m} docking would pass {gap:.1f} m from module {o}"
                )
        for action in actions:
            comps.dock(action.docking_master, action.tag_module)
    return None


def _transit_altitude(
    components: _Components,
    docker: int,
    standoff: EN,
    cell: Mapping[int, Cell],
    width: float,
    config: StagingConfig,
    rank: int,
) -> float | None:
    """The altitude at which the docking part flies to its stand-off pose: None (staging
    altitude, straight) when its path is clear of every other module by PATH_CLEARANCE_M, else
    a transit layer of its own among this step's docks (`rank`), as in the initial staging."""
    start = components.where(docker, cell, width)
    move = (standoff[0] - start[0], standoff[1] - start[1])
    mine = components.members[components.master(docker)]
    sweep = [(m, components.where(m, cell, width), move) for m in mine]
    others = [(m, components.where(m, cell, width)) for m in components.of if m not in mine]
    closest = _closest_pass(sweep, others)
    reach = width + PATH_CLEARANCE_M  # centre to centre: two half-widths plus the clearance
    if closest is not None and closest[0] < reach:
        return config.altitude_m + TRANSIT_LAYER_M * (1 + rank % TRANSIT_LAYERS)
    return None


def _closest_pass(
    sweep: list[tuple[int, EN, EN]], obstacles: list[tuple[int, EN]]
) -> tuple[float, int, int] | None:
    """How close a moving part comes to other modules: (distance, member, obstacle) of the
    nearest approach, `sweep` holding each member's (id, start, move); None with no obstacle."""
    passes = [(_segment_distance(p, move, q), m, o) for m, p, move in sweep for o, q in obstacles]
    return min(passes, default=None)


def _segment_distance(start: EN, move: EN, point: EN) -> float:
    """Distance from `point` to the segment from `start` along `move`."""
    length2 = move[0] ** 2 + move[1] ** 2
    rx, ry = point[0] - start[0], point[1] - start[1]
    t = 0.0 if length2 == 0 else min(1.0, max(0.0, (rx * move[0] + ry * move[1]) / length2))
    return math.hypot(rx - t * move[0], ry - t * move[1])


def _open_side_shift(
    cell: Mapping[int, Cell], waiting: set[int], docker: int, direction: Direction
) -> EN:
    """Where to stage off the docking line (m): toward the open side when exactly one of the
    cells beside the docker's final cell is the waiting structure's (a corner); else none."""
    dx, dy = direction.vector
    side = (-dy, dx)
    x, y = cell[docker]
    taken = {cell[m] for m in waiting}
    walls = [s for s in (1, -1) if (x + s * side[0], y + s * side[1]) in taken]
    if len(walls) != 1:
        return (0.0, 0.0)
    away = -walls[0] * OPEN_SIDE_SHIFT_M
    return (away * side[0], away * side[1])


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
    components = _Components.singletons(previous.staging)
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
    lat, lon = _to_global(origin, *where)
    phases: list[Phase] = []
    if takeoff:
        phases.append(
            Takeoff(
                altitude_m=transit,
                timeout_s=Takeoff.default_timeout_s * config.time_scale,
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
                timeout_s=config.stage_timeout_s,
                barrier=not takeoff and n == 0,
            )
        )
    return phases


def _to_global(origin: tuple[float, float], east: float, north: float) -> tuple[float, float]:
    """Latitude/longitude at the 1e-7 degree grain of MISSION_ITEM_INT (what the agent gets)."""
    lat, lon = offset_to_global(origin[0], origin[1], east, north)
    return round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7


def _check_assignment(plan: Plan, assignment: Mapping[int, int]) -> None:
    ids = {m.id for m in plan.modules}
    if set(assignment) != ids:
        raise InputError(f"assignment covers modules {sorted(assignment)}, plan has {sorted(ids)}")
    vehicles = list(assignment.values())
    if len(set(vehicles)) != len(vehicles):
        raise InputError("two modules assigned to one vehicle")
    if any(not 1 <= v <= 255 for v in vehicles):
        raise InputError("vehicle ids must be 1..255")


# ---------------------------------------------------------------- reconfiguration


def build_reconfiguration_missions(
    plan: Plan,
    assignment: Mapping[int, int],
    origin: tuple[float, float],
    positions: Mapping[int, EN],
    centre: EN,
    config: StagingConfig = StagingConfig(),
    altitudes: Mapping[int, float] | None = None,
) -> MissionSet:
    """Missions that fly a reconfiguration plan (see the module doc) from the structure flying
    now: `positions` are the modules' measured east/north (m, around `origin`), `altitudes`
    their measured heights above home (default: the staging altitude), each in its own GPS's
    frame, in which its transit layer is given; the target's expanded configuration is
    centred on `centre`."""
    if plan.initial is None:
        raise InputError("a reconfiguration needs a plan with `initial` (the structure now)")
    _check_assignment(plan, assignment)
    cell0 = {m.id: m.cell for m in plan.initial}
    heading0 = {m.id: m.heading for m in plan.initial}
    missing = sorted(set(cell0) - set(positions))
    if missing:
        raise InputError(f"no position for modules {missing}")
    undocks = [s for s in plan.steps if s.kind == "undock"]
    docks = [s for s in plan.steps if s.kind == "dock"]
    if plan.steps != undocks + docks:
        raise InputError("a reconfiguration plan has its undock steps first, then its docks")
    leaders = _Leaders(docks)
    width = plan.module_width_m
    comps = _initial_components(cell0, positions, width, leaders)
    missions = {m.id: AgentMission(vehicle=assignment[m.id], module=m.id) for m in plan.modules}
    # Heights are kept as each module's own reading (its GPS altitude above its home: the
    # vehicles' biases differ by up to a metre): the structure's altitude now + the rises since.
    rises = dict.fromkeys(cell0, 0.0)
    key = 0
    _add_roles(missions, comps, assignment, key, "lead", {k: [_lead()] for k in comps.members})
    for step in undocks:
        cuts = []  # (action, its faces across per moving module, its closer)
        for action in step.actions:
            assert isinstance(action, UndockAction)
            faces = _faces_across(action, cell0, heading0)
            cuts.append((action, faces, _closer(faces, leaders.of(set(action.moving)))))
        early = {m: _undock_phases(f) for _, fs, c in cuts for m, f in fs.items() if m != c}
        _add_roles(missions, comps, assignment, key + 1, "release", early)
        parts: dict[int, list[Phase]] = {}
        for action, fs, closer in cuts:
            parts.update(_undock_action(action, comps, cell0, width, closer, leaders))
            # The closer opens the cut's last latch and leads its part clear at once: parts
            # left hovering side by side until the next barrier drift back into the magnets.
            parts[closer] = [*_undock_phases(fs[closer]), replace(parts[closer][0], barrier=False)]
            for m in action.moving:
                rises[m] += RISE_M
        _add_roles(missions, comps, assignment, key + 2, "lead", parts)
        key += 2
    staging = staging_layout(plan, centre, config.pitch_m(width))
    final_heading = {m.id: m.heading for m in plan.modules}
    climb, regroup, settle = {}, {}, {}
    top = max(rises.values())
    for rank, leader in enumerate(sorted(comps.members)):
        # Own layer (as in staging, 5 of them): paths that cross pass two module heights apart.
        layer = top + TRANSIT_LAYER_M * (1 + rank % TRANSIT_LAYERS)  # above the structure's
        own = config.altitude_m if altitudes is None else altitudes.get(leader, config.altitude_m)
        lat, lon = _to_global(origin, *staging[leader])
        heading = heading_deg(final_heading[leader])
        # Everyone is on its layer before anyone flies: no part climbs through a crossing one.
        climb[leader] = [_lead(rise_m=min(layer - rises[leader], MAX_RISE_M))]
        regroup[leader] = [
            Stage(latitude_deg=lat, longitude_deg=lon, altitude_m=own + layer, heading_deg=heading,
                  acceptance_radius_m=TRANSIT_RADIUS_M, timeout_s=STAGE_TIMEOUT_S,
                  barrier=True),
        ]  # fmt: skip
        settle[leader] = [
            Stage(latitude_deg=lat, longitude_deg=lon, altitude_m=config.altitude_m,
                  heading_deg=heading, acceptance_radius_m=config.acceptance_radius_m,
                  timeout_s=STAGE_TIMEOUT_S, barrier=True),
        ]  # fmt: skip
        comps.anchor[leader] = leader
        comps.position[leader] = staging[leader]
    _add_roles(missions, comps, assignment, key + 1, "climb", climb)
    _add_roles(missions, comps, assignment, key + 2, "regroup", regroup)
    _add_roles(missions, comps, assignment, key + 3, "settle", settle)
    key += 3
    docking_plan = Plan(plan.algorithm, plan.modules, plan.master, docks, width)
    add_dock_steps(docking_plan, missions, comps, assignment, origin, config, 1, set(), key, True)
    if config.land_at_end:
        for mission in missions.values():
            mission.add(key + len(docks) + 1, "land", Land(barrier=True))
    return MissionSet(missions, staging, origin, config, 1)


@dataclass
class _Leaders:
    """Who leads a part: its next docking master, else its lowest id."""

    docks: list[Step]

    def of(self, part: set[int]) -> int:
        for step in self.docks:
            for action in step.actions:
                assert isinstance(action, DockAction)
                if action.docking_master in part:
                    return action.docking_master
        return min(part)


def _lead(bearing_deg: float = 0.0, slide_m: float = 0.0, rise_m: float = 0.0) -> Lead:
    timeout = LEAD_TIMEOUT_S + (slide_m + rise_m) / SLIDE_SPEED_MS
    return Lead(
        bearing_deg=bearing_deg, slide_m=slide_m, rise_m=rise_m, timeout_s=timeout, barrier=True
    )


def _initial_components(
    cell0: Mapping[int, Cell], positions: Mapping[int, EN], width: float, leaders: _Leaders
) -> _Components:
    """The pieces of the initial structure, each led (and anchored) by its leader, placed by
    the mean of its modules' measured positions (each one's GPS error averages out)."""
    by_cell = {c: m for m, c in cell0.items()}
    comps = _Components({}, {}, {}, {})
    for piece in components(cell0.values()):
        members = {by_cell[c] for c in piece}
        leader = leaders.of(members)
        ref = [
            sum(
                positions[m][axis] - (cell0[m][axis] - cell0[leader][axis]) * width for m in members
            )
            / len(members)
            for axis in (0, 1)
        ]
        comps.members[leader] = members
        comps.anchor[leader] = leader
        comps.position[leader] = (ref[0], ref[1])
        for m in members:
            comps.of[m] = leader
    return comps


def _faces_across(
    action: UndockAction, cell0: Mapping[int, Cell], heading0: Mapping[int, Direction]
) -> dict[int, list[Face]]:
    """Per module on the moving side of a cut: its faces latched across it."""
    out: dict[int, list[Face]] = {}
    for m in sorted(action.moving):
        for s in sorted(action.staying):
            dx, dy = cell0[s][0] - cell0[m][0], cell0[s][1] - cell0[m][1]
            if abs(dx) + abs(dy) == 1:
                out.setdefault(m, []).append(
                    face_towards(heading0[m], Direction.from_vector((dx, dy)))
                )
    return out


def _closer(faces: Mapping[int, list[Face]], leader: int) -> int:
    """Who opens a cut's last latch (and then leads the part away): the part's leader if it
    is on the cut, else the module with the fewest latches across it."""
    if leader in faces:
        return leader
    return min(faces, key=lambda m: (len(faces[m]), m))


def _undock_phases(faces: list[Face]) -> list[Phase]:
    return [Undock(face=f, retreat_m=0.0, barrier=i == 0) for i, f in enumerate(faces)]


def _undock_action(
    action: UndockAction,
    comps: _Components,
    cell0: Mapping[int, Cell],
    width: float,
    lead_moving: int,
    leaders: _Leaders,
) -> dict[int, list[Phase]]:
    """Split the component in the GCS's model; the LEAD phases of both parts' leaders (the
    moving part is led by `lead_moving`, who opened its last latch)."""
    moving, staying = set(action.moving), set(action.staying)
    lead_staying = leaders.of(staying)
    dx, dy = action.direction.vector
    mx, my = comps.where(lead_moving, cell0, width)
    comps.split(
        [
            (moving, lead_moving, (mx + dx * SLIDE_M, my + dy * SLIDE_M)),
            (staying, lead_staying, comps.where(lead_staying, cell0, width)),
        ]
    )
    return {
        lead_moving: [_lead(heading_deg(action.direction), SLIDE_M, RISE_M)],
        lead_staying: [_lead()],
    }


def _add_roles(
    missions: Mapping[int, AgentMission],
    comps: _Components,
    assignment: Mapping[int, int],
    key: int,
    role: str,
    phases: Mapping[int, list[Phase]],
) -> None:
    """Mission step `key`: the given phases; every other module holds its component (its
    master) or rides in it."""
    for module, mission in missions.items():
        if module in phases:
            mission.add(key, role, *phases[module])
        elif comps.master(module) == module:
            mission.add(key, "hold", Hold(duration_s=0.0))
        else:
            mission.add(key, "ride", Ride(master=assignment[comps.master(module)]))
