"""Where everyone stages, and the geometry the phased missions (gcs/missions.py,
gcs/reconfiguration_missions.py) are built on.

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
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from onboard.interfaces.faces import Face
from onboard.interfaces.phases import offset_to_global
from planner.geometry import Cell, Direction
from planner.plan import DockAction, Plan

EN = tuple[float, float]

MIN_STANDOFF_M = 2.5
STANDOFF_MARGIN_M = 0.5
# Phase timeouts. No stretch for a slow simulation: the agents time their phases on the
# simulator's clock when there is one (onboard/mission_agent.py `_phase_clock`), a real PX4's
# otherwise.
STAGE_TIMEOUT_S = 120.0
DOCK_TIMEOUT_S = 180.0
TRANSIT_LAYER_M = 0.5  # two module heights: crossing paths pass above/below each other
TRANSIT_LAYERS = 5
TRANSIT_RADIUS_M = 1.0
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

    @property
    def standoff_m(self) -> float:
        """Gap between the docking master's camera and the tag face when it starts DOCK."""
        return max(MIN_STANDOFF_M, 2 * math.sqrt(2) * self.gps_sigma_m + STANDOFF_MARGIN_M)

    def pitch_m(self, module_width_m: float) -> float:
        """Distance between neighbouring modules in the expanded configuration."""
        return self.standoff_m + 2 * module_width_m + STANDOFF_MARGIN_M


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
class Components:
    """Components during the plan: members, the commanding master, and the anchor position."""

    of: dict[int, int]  # module -> component key (its master)
    members: dict[int, set[int]]
    anchor: dict[int, int]  # component key -> module that never moved
    position: dict[int, EN]  # anchor -> where it hovers

    @classmethod
    def singletons(cls, staging: Mapping[int, EN]) -> Components:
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


def standoff_pose(
    components: Components,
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
    conflict = first_dock_conflict(plan, starts, config)
    return (None, conflict) if conflict else (dict(starts), "")


def first_dock_conflict(plan: Plan, staging: Mapping[int, EN], config: StagingConfig) -> str | None:
    """The first dock of `plan` (staged at `staging`) whose docking part, from its stand-off
    pose to its docked place, passes within PATH_CLEARANCE_M of a module outside the dock
    (where it hovers, or where a parallel dock puts it)."""
    cell = {m.id: m.cell for m in plan.modules}
    width = plan.module_width_m
    reach = width + PATH_CLEARANCE_M  # centre to centre
    comps = Components.singletons(staging)
    for step in plan.steps:
        actions = [a for a in step.actions if isinstance(a, DockAction)]
        sweeps = {}  # docking master -> (member, at the stand-off, move to its docked place)
        for action in actions:
            a, b = action.docking_master, action.tag_module
            here = comps.where(a, cell, width)
            standoff = standoff_pose(comps, action, cell, width, config)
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


def transit_altitude(
    components: Components,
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


def to_global(origin: tuple[float, float], east: float, north: float) -> tuple[float, float]:
    """Latitude/longitude at the 1e-7 degree grain of MISSION_ITEM_INT (what the agent gets)."""
    lat, lon = offset_to_global(origin[0], origin[1], east, north)
    return round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7
