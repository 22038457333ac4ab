"""The simulator's physical world: rigid-body structures of square modules, GPS, wind, magnets.

A pure library (no sockets, no threads): the ``modquad-sitl`` process creates a :class:`World`,
feeds each vehicle's latest autopilot setpoint with :meth:`World.command`, calls
:meth:`World.step` from its loop, and publishes :meth:`World.snapshot` and the returned events.

Frames and units: world ENU (x east, y north, z up), metres, seconds, radians; yaw 0 faces +x,
counter-clockwise positive (as in ``bodies.py``). A module's ``z`` is its cuboid's centre height
above its take-off point: z = 0 is "on the ground" (the ground plane is at z = -height/2).

Structures
    Every module belongs to exactly one structure (a singleton at start). A structure is one rigid
    body whose reference frame is its MASTER module's frame: each member sits at an integer grid
    cell (multiples of the module width) with a quarter-turn orientation relative to the master,
    so snapped modules are exactly on the grid. Only the master's commands move the structure;
    the members' commands are stored (``command`` always takes the latest) and ignored until an
    undock makes that module a master again. ``truth(vid)`` reports each member's own pose.

Dynamics (``world_motion.py``), docking and collisions (``world_contacts.py``)
    Each defined in its module's doc: the flight controller, wind and ground of a structure;
    the magnets' capture window, which side docks and which waits, the dock and collision
    events, the contact search. The structures' membership and latches, and the grid and
    latch-graph operations, are in ``world_structures.py``.

Undocking
    ``undock(vid, face)`` releases the latch on that face. If that disconnects the structure, it
    splits in two; if the latch graph is still connected (a loop), the structure is cut along the
    straight grid line behind that face instead, which must leave exactly two connected parts.
    Otherwise nothing changes and it returns False. The part holding the old master keeps it; the
    other part's master is the module on the cut at that face (``vid`` or its neighbour). A new
    master holds its current estimate until its autopilot's next command. The two faces cannot
    re-snap until their gap has opened beyond ``RESNAP_GAP_M`` 30 mm. An "undock" event is
    returned by the next ``step``.
    ``undock(vid, face, partial=True)`` is one module's share of a cut that crosses several
    latches (each module on the cut opens its own magnets): the latch opens even when the
    structure stays connected (a "release" event; the structure is unchanged and stays rigid),
    and the release that disconnects it splits it as above (no straight-line cut).

Taking command
    ``take_command(vid)`` makes ``vid`` its structure's master (the structure's command source):
    the structure is re-rooted in its frame, the previous master becomes a passive member (its
    commands stored and ignored), and the new master holds where the structure is until its
    autopilot's next command. Refused (False) for a disarmed module of an armed structure (the
    master's arming state counts, so it would drop the structure); True without change for the
    master itself. A "take_command" event (ids, master, previous, structure) is returned by the
    next ``step``.

Latch sensor stand-in
    ``latched(vid)`` gives {face name: other module id} for the latched faces of a module;
    ``snapshot().extra["latches"]`` holds it for every module with a latch (keys are module ids
    as strings), ``extra["masters"]`` maps each module id to its structure's master,
    ``extra["landed"]`` and ``extra["armed"]`` list module ids.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from onboard.interfaces.faces import MODULE_HEIGHT_M, MODULE_WIDTH_M, Face
from sitl_mock.bodies import ModulePose, WorldSnapshot
from sitl_mock.gps import DEFAULT_COMMON_FRACTION, GpsModel, enu_to_geodetic
from sitl_mock.world_contacts import (
    CAPTURE_GAP_M,
    CLOSING_SPEED_TOL,
    LATERAL_TOL_M,
    RESNAP_GAP_M,
    VERTICAL_TOL_M,
    YAW_TOL_DEG,
    Contacts,
    FacePair,
)
from sitl_mock.world_motion import (
    MAX_ACCEL_XY,
    MAX_ACCEL_Z,
    MAX_SPEED_XY,
    MAX_SPEED_Z,
    MAX_SUBSTEP_S,
    Motion,
    MotionTarget,
    wrap_angle,
)
from sitl_mock.world_structures import Structures

# The world's interface: its setpoint and estimate types and the limits and docking window
# its tests read, wherever in the world's modules they are defined.
__all__ = [
    "CAPTURE_GAP_M",
    "CLOSING_SPEED_TOL",
    "LATERAL_TOL_M",
    "MAX_ACCEL_XY",
    "MAX_ACCEL_Z",
    "MAX_SPEED_XY",
    "MAX_SPEED_Z",
    "RESNAP_GAP_M",
    "VERTICAL_TOL_M",
    "YAW_TOL_DEG",
    "Estimate",
    "FacePair",
    "MotionTarget",
    "World",
    "wrap_angle",
]


@dataclass
class Estimate:
    """What the vehicle's estimator believes: GPS position, compass heading."""

    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    yaw: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    fix_type: int
    satellites: int
    eph_m: float
    epv_m: float


class World:
    """N modules with GPS, wind, rigid docked structures and magnetic docking. See module doc.

    ``layout``: "grid" (rows of ``spacing`` metres, yaw 0), "random" (seeded positions in a box
    with at least ``spacing`` between modules, seeded yaw), or a sequence of (x, y) or
    (x, y, yaw) start positions, one per vehicle (an extension, handy for tests and demos).
    Extensions beyond the agreed interface: ``gps_common``, ``alt_noise_m``, ``compass_noise_deg`` (see gps.py),
    ``wind`` as a number (gust std, m/s^2), ``latched``, ``armed``, ``split``, ``module_ids``,
    and the attributes ``n``, ``width``, ``height``, ``origin``, ``gps`` (the ``GpsModel``).

    The state is in three parts, each in its module: the bodies' motion and flight controllers
    (``Motion``), the structures' membership and latches (``Structures``) and the contact pass
    (``Contacts``). ``World`` is the interface, and makes the structure changes that touch
    both the first two (take command, undock, split).
    """

    def __init__(
        self,
        n_vehicles: int,
        *,
        layout: str | Sequence[Sequence[float]] = "grid",
        spacing: float = 2.0,
        seed: int = 0,
        gps_noise_m: float = 1.0,
        gps_common: float = DEFAULT_COMMON_FRACTION,
        wind: bool | float = True,
        module_width_m: float = MODULE_WIDTH_M,
        origin: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
        alt_noise_m: float | None = None,
        compass_noise_deg: float | None = None,
    ) -> None:
        if n_vehicles < 1:
            raise ValueError(f"need at least one vehicle, got {n_vehicles}")
        if module_width_m <= 0:
            raise ValueError(f"module width must be > 0, got {module_width_m}")
        self.n = n_vehicles
        self.width = module_width_m
        self.height = MODULE_HEIGHT_M
        self.origin = origin
        self.t = 0.0
        n = n_vehicles
        start = _start_layout(n, layout, spacing, module_width_m, seed)
        self._home = start[:, :2].copy()
        self.gps = GpsModel(
            n,
            noise_m=gps_noise_m,
            seed=seed,
            common=gps_common,
            alt_noise_m=alt_noise_m,
            compass_noise_deg=compass_noise_deg,
        )
        self._structures = Structures(n, module_width_m)
        self._motion = Motion(start, self.gps, wind, seed)
        self._contacts = Contacts(self._motion, self._structures, self.width, self.height)
        self._pending: list[dict] = []  # events of structure changes, out with the next step

    # ----------------------------------------------------------------- interface
    def module_ids(self) -> list[int]:
        return list(range(1, self.n + 1))

    def set_armed(self, vid: int, armed: bool) -> None:
        self._motion.set_armed(self._row(vid), armed)

    def armed(self, vid: int) -> bool:
        return bool(self._motion.armed[self._row(vid)])

    def command(self, vid: int, target: MotionTarget) -> None:
        """Store this vehicle's autopilot's latest setpoint (acted on if it is a master)."""
        self._motion.command(self._row(vid), target)

    def truth(self, vid: int) -> ModulePose:
        i = self._row(vid)
        m = self._motion
        p, v = m.tpos[i], m.tvel[i]
        return ModulePose(
            vid, float(p[0]), float(p[1]), float(p[2]), float(m.tyaw[i]), *map(float, v)
        )

    def estimate(self, vid: int) -> Estimate:
        i = self._row(vid)
        m = self._motion
        p = m.tpos[i] + self.gps.error[i]
        v = m.tvel[i] + self.gps.error_rate[i]
        lat, lon, alt = enu_to_geodetic(float(p[0]), float(p[1]), float(p[2]), self.origin)
        return Estimate(
            x=float(p[0]),
            y=float(p[1]),
            z=float(p[2]),
            vx=float(v[0]),
            vy=float(v[1]),
            vz=float(v[2]),
            yaw=float(wrap_angle(float(m.tyaw[i] + self.gps.heading_bias[i]))),
            lat_deg=lat,
            lon_deg=lon,
            alt_m=alt,
            fix_type=self.gps.fix_type,
            satellites=int(self.gps.satellites[i]),
            eph_m=self.gps.eph_m,
            epv_m=self.gps.epv_m,
        )

    def home(self, vid: int) -> tuple[float, float, float]:
        h = self._home[self._row(vid)]
        return (float(h[0]), float(h[1]), 0.0)

    def landed(self, vid: int) -> bool:
        return bool(self._motion.landed[self._structures.master[self._row(vid)]])

    def structure_of(self, vid: int) -> list[int]:
        return self._structures.ids(self._structures.master_of(self._row(vid)))

    def structure_master(self, vid: int) -> int:
        return self._structures.master_of(self._row(vid)) + 1

    def latched(self, vid: int) -> dict[str, int]:
        return {f.value: other + 1 for f, other in self._structures.latch[self._row(vid)].items()}

    def undock(self, vid: int, face: str, partial: bool = False) -> bool:
        """Release the latch on ``face`` of ``vid`` and split its structure; see module doc."""
        i = self._row(vid)
        f = Face(face)
        structures = self._structures
        other = structures.latch[i].get(f)
        if other is None:
            return False
        members = structures.members[structures.master_of(i)]
        cut = structures.cut_single(i, other, members)
        if cut is None and partial:
            self._open_latch(i, f, other)
            return True
        cut = cut or structures.cut_line(i, f, members)
        if cut is None:
            return False
        side_i, side_other = cut
        old_master = structures.master_of(i)
        if old_master in side_i:
            return self._split(side_other, other, event_ids=(i, other))
        return self._split(side_i, i, event_ids=(i, other))

    def split(self, moving: Sequence[int], master: int | None = None) -> bool:
        """Split a structure into ``moving`` (ids) and the rest, cutting every latch between.

        Both parts must be connected through their remaining latches (else False, no change).
        The part holding the current master keeps it; the other part is commanded by ``master``
        (which must be in it) or else by its lowest-id module on the cut.
        """
        structures = self._structures
        rows = sorted({self._row(v) for v in moving})
        if not rows:
            return False
        owner = structures.master_of(rows[0])
        members = structures.members[owner]
        if any(structures.master_of(r) != owner for r in rows) or len(rows) >= len(members):
            return False
        rest = [m for m in members if m not in rows]
        if not (structures.connected(rows) and structures.connected(rest)):
            return False
        detached = rest if owner in rows else rows
        if master is not None:
            new_master = self._row(master)
            if new_master not in detached:
                return False
        else:
            new_master = min(
                r for r in detached if any(o not in detached for o in structures.latch[r].values())
            )
        across = [o for o in structures.latch[new_master].values() if o not in detached]
        return self._split(
            detached, new_master, event_ids=(new_master, (across or [new_master])[0])
        )

    def take_command(self, vid: int) -> bool:
        """Make ``vid`` the master of its structure; see module doc ("Taking command")."""
        new = self._row(vid)
        old = self._structures.master_of(new)
        if new == old:
            return True
        if self._motion.armed[old] and not self._motion.armed[new]:
            return False
        rows = self._structures.make_master(new)
        self._motion.hand_over(new, old)
        self._refresh_structure(new)
        self._update_truth()
        self._motion.hold_here(new)
        self._pending.append(
            {
                "type": "take_command",
                "t": self.t,
                "ids": [new + 1, old + 1],
                "master": new + 1,
                "previous": old + 1,
                "structure": sorted(r + 1 for r in rows),
            }
        )
        return True

    def snapshot(self) -> WorldSnapshot:
        m, structures = self._motion, self._structures
        pos, vel, yaw = m.tpos.tolist(), m.tvel.tolist(), m.tyaw.tolist()
        modules = [ModulePose(r + 1, *pos[r], yaw[r], *vel[r]) for r in range(self.n)]
        shapes = [sorted(r + 1 for r in rows) for rows in structures.members.values()]
        latches = {
            str(r + 1): {f.value: o + 1 for f, o in faces.items()}
            for r, faces in enumerate(structures.latch)
            if faces
        }
        master = structures.master
        extra = {
            "latches": latches,
            "masters": {str(r + 1): int(master[r]) + 1 for r in range(self.n)},
            "landed": [r + 1 for r in range(self.n) if m.landed[master[r]]],
            "armed": [r + 1 for r in range(self.n) if m.armed[r]],
        }
        return WorldSnapshot(
            t=self.t,
            modules=modules,
            structures=sorted(shapes),
            module_width_m=self.width,
            module_height_m=self.height,
            extra=extra,
        )

    def step(self, dt: float) -> list[dict]:
        """Advance by ``dt`` seconds (in internal steps <= MAX_SUBSTEP_S); return the events."""
        if not dt > 0:
            raise ValueError(f"step must be > 0 s, got {dt}")
        substeps = max(1, math.ceil(dt / MAX_SUBSTEP_S - 1e-9))
        h = dt / substeps
        events, self._pending = self._pending, []
        for _ in range(substeps):
            self.gps.step(h)
            self._motion.step(h)
            self._update_truth()
            self.t += h
            events.extend(self._contacts.resolve(self.t))
        return events

    def _facing(self, a: int, b: int) -> FacePair:
        """How rows a's and b's facing faces meet now (diagnostics)."""
        return self._contacts.face_pair(a, b)

    # ----------------------------------------------------------------- structure changes
    def _row(self, vid: int) -> int:
        if not 1 <= vid <= self.n:
            raise KeyError(f"no vehicle {vid} (ids are 1..{self.n})")
        return vid - 1

    def _update_truth(self) -> None:
        self._motion.update_truth(self._structures, self.width)

    def _refresh_structure(self, master: int) -> None:
        self._motion.limit_yaw_rate(master, self._structures.reach_m(master))

    def _split(self, part: list[int], new_master: int, event_ids: tuple[int, int]) -> bool:
        """Make ``part`` (rows, not holding the old master) a structure commanded by new_master."""
        old = self._structures.master_of(new_master)
        released = self._structures.detach(part, new_master)
        self._motion.hand_over(new_master, old)
        self._refresh_structure(old)
        self._refresh_structure(new_master)
        self._update_truth()
        self._motion.hold_here(new_master)
        self._pending.append(
            {
                "type": "undock",
                "t": self.t,
                "ids": [event_ids[0] + 1, event_ids[1] + 1],
                "released": released,
                "parts": [self._structures.ids(old), self._structures.ids(new_master)],
                "masters": [old + 1, new_master + 1],
            }
        )
        return True

    def _open_latch(self, i: int, face: Face, other: int) -> None:
        """Open one latch of a structure that stays connected without it (partial undock)."""
        other_face = self._structures.open_latch(i, face, other)
        self._pending.append(
            {
                "type": "release",
                "t": self.t,
                "ids": [i + 1, other + 1],
                "faces": [face.value, other_face.value],
                "structure": self.structure_of(i + 1),
            }
        )


def _start_layout(
    n: int, layout: str | Sequence[Sequence[float]], spacing: float, width: float, seed: int
) -> np.ndarray:
    """(n, 3) start x, y, yaw."""
    if not isinstance(layout, str):
        rows = [tuple(p) + (0.0,) * (3 - len(p)) for p in layout]
        if len(rows) != n or any(len(r) != 3 for r in rows):
            raise ValueError(f"layout needs {n} (x, y[, yaw]) entries")
        start = np.array(rows, dtype=float)
    elif layout == "grid":
        if spacing < width * math.sqrt(2):
            raise ValueError(f"spacing {spacing} m is too tight for {width} m modules")
        cols = math.ceil(math.sqrt(n))
        idx = np.arange(n)
        start = np.stack([(idx % cols) * spacing, (idx // cols) * spacing, np.zeros(n)], axis=1)
    elif layout == "random":
        start = _random_layout(n, spacing, width, seed)
    else:
        raise ValueError(f"unknown layout {layout!r} (expected 'grid', 'random' or positions)")
    return start


def _random_layout(n: int, spacing: float, width: float, seed: int) -> np.ndarray:
    min_gap = max(spacing, width * math.sqrt(2) + 0.05)
    side = min_gap * math.ceil(math.sqrt(n)) * 1.5
    rng = np.random.default_rng([seed, 301])
    points: list[tuple[float, float]] = []
    for _ in range(n):
        for _attempt in range(10_000):
            p = tuple(rng.uniform(0, side, 2))
            if all(math.dist(p, q) >= min_gap for q in points):
                points.append(p)
                break
        else:
            raise ValueError(f"cannot place {n} modules {min_gap} m apart in {side:.0f} m")
    yaw = rng.uniform(-math.pi, math.pi, n)
    return np.column_stack([np.array(points), yaw])
