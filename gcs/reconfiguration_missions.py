"""Missions that fly a reconfiguration plan from a structure already flying.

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

from collections.abc import Mapping
from dataclasses import dataclass, replace

from gcs.missions import LEAD_TIMEOUT_S, AgentMission, MissionSet, add_dock_steps, check_assignment
from gcs.staging import (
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
    to_global,
)
from onboard.interfaces.enums import SLIDE_SPEED_MS
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import MAX_RISE_M, Hold, Land, Lead, Phase, Ride, Stage, Undock
from planner.errors import InputError
from planner.geometry import Cell, Direction, components
from planner.plan import DockAction, Plan, Step, UndockAction

SLIDE_M = 1.5  # an undocked part slides this far clear before it regroups
RISE_M = 0.4  # ...after climbing above the part it left (module height 0.25 m + margin)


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
    check_assignment(plan, assignment)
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
        lat, lon = to_global(origin, *staging[leader])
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
) -> Components:
    """The pieces of the initial structure, each led (and anchored) by its leader, placed by
    the mean of its modules' measured positions (each one's GPS error averages out)."""
    by_cell = {c: m for m, c in cell0.items()}
    comps = Components({}, {}, {}, {})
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
    comps: Components,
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
    comps: Components,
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
