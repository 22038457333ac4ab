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

Dynamics (per structure, numpy-vectorised over the fleet; internal step <= ``MAX_SUBSTEP_S`` 10 ms)
    setpoint   ``MotionTarget`` per axis: a position (tracked by a P loop on the master's GPS
               ESTIMATE, velocity feed-forward added if given) or else a velocity (tracked on
               true velocity) or else hold (the estimate when that axis became unset; at start
               and on arming, where the module is). NaN (or inf) components mean "not set" on
               that axis, so mixed position/velocity setpoints (velocity horizontally, altitude
               held) work. Yaw likewise: yaw (P on the
               compass estimate) + yaw_rate feed-forward, or yaw_rate alone, or hold.
    position   ``KP_XY`` = ``KP_Z`` = 1.0 /s -> velocity setpoint, clipped to ``MAX_SPEED_XY``
               2.0 m/s horizontal (norm) and ``MAX_SPEED_Z`` 1.0 m/s vertical.
    velocity   PI on true velocity: ``KV`` 4.0 /s, ``KI`` 2.0 /s^2 (integrating velocity
               errors < 0.1 m/s, or < 0.5 m/s once the setpoint has stayed within 2 cm/s for
               1 s: wind, not a speed change; clipped to 1 m/s^2) -> acceleration clipped to
               ``MAX_ACCEL_XY`` 3.0 m/s^2 (norm) and ``MAX_ACCEL_Z`` 3.0 m/s^2. The same limits
               for any structure size (every module brings its own thrust).
    yaw        ``KYAW`` 2.0 /s -> yaw rate clipped to ``MAX_YAW_RATE`` 60 deg/s and to
               ``MAX_TIP_SPEED`` 1.0 m/s at the structure's outermost corner (big structures turn
               slower), reached with ``MAX_YAW_ACCEL`` 180 deg/s^2. Structures turn about their
               master.
    wind       per structure, an Ornstein-Uhlenbeck acceleration disturbance (``WIND_ACCEL_STD``
               0.2 m/s^2 horizontal per axis, a third of it vertically, correlation time
               ``WIND_TAU_S`` 2 s), seeded per vehicle; ``wind=`` a number sets the std instead,
               ``wind=False`` turns it off. Left alone it would push a module at ~0.4 m/s; the
               velocity loop holds a hovering module to ~3 cm/s and ~3 cm std (peaks ~0.1 m/s,
               ~0.1 m), measured with GPS noise 0. GPS drift on top moves the estimate-held
               position by ~2-3 cm/s (see gps.py).
    ground     armed and landed: stays on the ground until an explicit vertical setpoint
               (position or velocity on z) asks for more than ``LIFTOFF_SPEED`` 0.2 m/s up (so
               GPS drift under a hold never lifts a module).
               Touching z = 0 stops the structure: ``landed`` is true. Disarmed (the master's
               state counts for a structure): free fall under gravity, horizontal drag, stops on
               the ground.

Docking (magnets; checked each internal step for nearby module pairs of different structures)
    A module face and the face of another structure's module that faces it snap when ALL hold:
      gap between the face centres along the normal <= ``CAPTURE_GAP_M`` 10 mm (down to a
      ``MAX_SNAP_PENETRATION_M`` 25 mm overlap, for coarse steps);
      lateral offset of the face centres <= ``LATERAL_TOL_M`` 10 mm;
      vertical offset <= ``VERTICAL_TOL_M`` 10 mm;
      yaw error (normals not exactly opposite) <= ``YAW_TOL_DEG`` 2 deg;
      closing speed <= ``CLOSING_SPEED_TOL`` 0.3 m/s;
      both faces free and the docking side's cells free on the grid.
    Of the pairs that qualify in one step, the best aligned snaps: sliding into a corner, the
    side face meets its neighbour within the window too, but the dock is the face closed on.
    The errors a dock reports are those of the best aligned face pair about to touch (gap
    <= 20 mm), so a side face catching first reports the front face's alignment.
    The agent aims for < 5 mm and < 1 deg; the camera gives ~1 mm at 0.3 m (shared notes), so the
    10 mm / 2 deg window leaves room for wind jitter while still demanding millimetre work.
    At a snap the docking structure is placed exactly on the waiting structure's grid (residual
    corrected), all faces that now touch latch, velocities merge by momentum, and the WAITING
    structure's master becomes the master of the whole. Which side waits: the one whose velocity
    SETPOINT toward the other is smaller (the docker is the one commanded toward the other);
    if the setpoints differ by < 1 cm/s, the true velocities decide; then the larger structure
    waits; then the lower master id.
    A "dock" event reports ids, faces, lateral/vertical offset (mm), yaw error (deg), closing
    speed (m/s), gap (mm), the new master and members, and every latched face pair.

Collisions
    Footprints (squares, separating-axis test) overlapping while the heights overlap (|dz| < module
    height) is a contact. A contact that does not snap is a "collision" event (once per new
    contact: bodies pressed together or sliding along each other stay one contact until they
    have been ``CONTACT_HYSTERESIS_M`` 20 mm apart; its ``reasons`` say which tolerance failed);
    the two structures are pushed apart along the contact normal by the penetration (split by mass; landed structures do not move)
    and their normal relative velocity is reversed with restitution ``RESTITUTION`` 0.3.
    Candidates come from a k-d tree over module centres (scipy ``cKDTree.query_pairs``), so only
    nearby pairs are examined.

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
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from onboard.interfaces.faces import MODULE_HEIGHT_M, Face
from sitl_mock.bodies import ModulePose, WorldSnapshot
from sitl_mock.gps import DEFAULT_COMMON_FRACTION, GpsModel, PerVehicleNormals, enu_to_geodetic

KP_XY = 1.0
KP_Z = 1.0
MAX_SPEED_XY = 2.0
MAX_SPEED_Z = 1.0
KV = 4.0
KI = 2.0
MAX_INTEGRATOR = 1.0
INTEGRATE_BELOW = 0.1  # m/s velocity error
# Under a setpoint that has not moved (by more than STEADY_SETPOINT_TOL) for STEADY_SETPOINT_S,
# errors up to STEADY_INTEGRATE_BELOW are integrated too: that is wind, not a transient.
STEADY_SETPOINT_S = 1.0
STEADY_SETPOINT_TOL = 0.02
STEADY_INTEGRATE_BELOW = 0.5
MAX_ACCEL_XY = 3.0
MAX_ACCEL_Z = 3.0
KYAW = 2.0
MAX_YAW_RATE = math.radians(60.0)
MAX_YAW_ACCEL = math.radians(180.0)
MAX_TIP_SPEED = 1.0
LIFTOFF_SPEED = 0.2
GRAVITY = 9.81
DISARMED_DRAG = 0.5  # 1/s, horizontal damping of a falling body
WIND_ACCEL_STD = 0.2
WIND_VERTICAL_RATIO = 1.0 / 3.0
WIND_TAU_S = 2.0
MAX_SUBSTEP_S = 0.01

CAPTURE_GAP_M = 0.010
MAX_SNAP_PENETRATION_M = 0.025
LATERAL_TOL_M = 0.010
VERTICAL_TOL_M = 0.010
YAW_TOL_DEG = 2.0
CLOSING_SPEED_TOL = 0.3
RESTITUTION = 0.3
RESNAP_GAP_M = 0.030
CONTACT_SLOP_M = 1e-4  # overlaps smaller than this are touching, not colliding
SEPARATION_MARGIN_M = 0.001  # pushed apart this much beyond touching
CONTACT_HYSTERESIS_M = 0.02  # a contact ends (next touch is a new event) once 20 mm apart

_GAINS = np.array([KP_XY, KP_XY, KP_Z])
_FACE_BY_QUARTER = {0: Face.FRONT, 1: Face.LEFT, 2: Face.BACK, 3: Face.RIGHT}
_QUARTER_BY_FACE = {f: q for q, f in _FACE_BY_QUARTER.items()}
_QUARTER_VECTORS = {0: (1, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1)}
_QUARTER_OF_VECTOR = {v: q for q, v in _QUARTER_VECTORS.items()}


@dataclass
class MotionTarget:
    """One autopilot setpoint in ENU. ``None`` (or a NaN component) means "not set"."""

    position: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] | None = None
    yaw: float | None = None
    yaw_rate: float | None = None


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


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def _rot_quarter(v: tuple[int, int], quarters: int) -> tuple[int, int]:
    x, y = v
    for _ in range(quarters % 4):
        x, y = -y, x
    return (x, y)


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """Rows of an (n, 2) array scaled down to at most ``limit`` in Euclidean norm."""
    norm = np.hypot(v[:, 0], v[:, 1])
    scale = np.minimum(1.0, limit / np.maximum(norm, 1e-12))
    return v * scale[:, None]


def _square_overlap(
    pa: np.ndarray, ya: float, pb: np.ndarray, yb: float, width: float
) -> tuple[float, np.ndarray]:
    """Separating-axis test of two squares: (penetration depth, unit normal from a to b).

    Depth <= 0 means separated (then the normal is meaningless).
    """
    d = pb - pa
    half = width / 2
    best_depth, best_axis = math.inf, np.array([1.0, 0.0])
    for angle in (ya, ya + math.pi / 2, yb, yb + math.pi / 2):
        axis = np.array([math.cos(angle), math.sin(angle)])
        ra = half * (abs(math.cos(angle - ya)) + abs(math.sin(angle - ya)))
        rb = half * (abs(math.cos(angle - yb)) + abs(math.sin(angle - yb)))
        dist = float(d @ axis)
        depth = ra + rb - abs(dist)
        if depth <= 0:
            return depth, axis
        if depth < best_depth:
            best_depth, best_axis = depth, axis if dist >= 0 else -axis
    return best_depth, best_axis


class World:
    """N modules with GPS, wind, rigid docked structures and magnetic docking. See module doc.

    ``layout``: "grid" (rows of ``spacing`` metres, yaw 0), "random" (seeded positions in a box
    with at least ``spacing`` between modules, seeded yaw), or a sequence of (x, y) or
    (x, y, yaw) start positions, one per vehicle (an extension, handy for tests and demos).
    Extensions beyond the agreed interface: ``gps_common``, ``alt_noise_m``, ``compass_noise_deg`` (see gps.py),
    ``wind`` as a number (gust std, m/s^2), ``latched``, ``armed``, ``split``, ``module_ids``,
    and the attributes ``n``, ``width``, ``height``, ``origin``, ``gps`` (the ``GpsModel``).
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
        module_width_m: float = 0.5,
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
        # Structure state, meaningful on master rows (other rows mirror the truth).
        self._pos = np.zeros((n, 3))
        self._pos[:, :2] = start[:, :2]
        self._vel = np.zeros((n, 3))
        self._yaw = start[:, 2].copy()
        self._yaw_rate = np.zeros(n)
        self._integ = np.zeros((n, 3))
        self._vsp = np.zeros((n, 3))
        self._vsp_ref = np.zeros((n, 3))  # the setpoint the steadiness timer measures from
        self._vsp_steady_s = np.zeros((n, 3))
        self._landed = np.ones(n, dtype=bool)
        self._max_yaw_rate = np.full(n, MAX_YAW_RATE)
        # Membership: row -> master row, grid cell and quarter-turns relative to the master.
        self._master = np.arange(n)
        self._cell = np.zeros((n, 2), dtype=int)
        self._quarter = np.zeros(n, dtype=int)
        self._members: dict[int, list[int]] = {i: [i] for i in range(n)}
        self._latch: list[dict[Face, int]] = [{} for _ in range(n)]  # row -> face -> other row
        # Per-module autopilot state.
        self._armed = np.zeros(n, dtype=bool)
        self._pos_sp = np.full((n, 3), np.nan)
        self._vel_sp = np.full((n, 3), np.nan)
        self._hold = np.zeros((n, 3))
        self._yaw_sp = np.full(n, np.nan)
        self._yaw_rate_sp = np.full(n, np.nan)
        self._hold_yaw = np.zeros(n)
        # Derived from the above by _refresh_reference (per command, not per step).
        self._pos_ref = np.zeros((n, 3))
        self._pos_axis = np.ones((n, 3), dtype=bool)
        self._vel_ff = np.zeros((n, 3))
        self._explicit_z = np.zeros(n, dtype=bool)
        self._yaw_ref = np.zeros(n)
        self._yaw_axis = np.ones(n, dtype=bool)
        self._yaw_rate_ff = np.zeros(n)
        # Truth per module.
        self._tpos = self._pos.copy()
        self._tvel = np.zeros((n, 3))
        self._tyaw = self._yaw.copy()
        # Sensors and disturbances.
        self.gps = GpsModel(
            n,
            noise_m=gps_noise_m,
            seed=seed,
            common=gps_common,
            alt_noise_m=alt_noise_m,
            compass_noise_deg=compass_noise_deg,
        )
        strength = WIND_ACCEL_STD if wind is True else float(wind)
        if strength < 0:
            raise ValueError(f"wind strength must be >= 0 m/s^2, got {wind}")
        self._wind_on = strength > 0
        self._wind = np.zeros((n, 3))
        self._wind_std = strength * np.array([1.0, 1.0, WIND_VERTICAL_RATIO])
        self._wind_noise = PerVehicleNormals(n, 3, seed, stream=201)
        if self._wind_on:
            self._wind = PerVehicleNormals(n, 3, seed, stream=202, block=1).next() * self._wind_std
        self._contacts: set[tuple[int, int]] = set()
        self._no_resnap: set[tuple[int, int]] = set()
        self._pair_geoms: list[dict] = []  # this step's candidate face pairs, before any snap
        # Latches opened by partial undocks while their structure held together: (row, other
        # row, face, other face); they re-snap only after the split and the RESNAP gap.
        self._opened: set[tuple[int, int, Face, Face]] = set()
        self._pending: list[dict] = []
        for i in range(n):
            self._hold_here(i)

    # ----------------------------------------------------------------- interface
    def module_ids(self) -> list[int]:
        return list(range(1, self.n + 1))

    def set_armed(self, vid: int, armed: bool) -> None:
        i = self._row(vid)
        if armed and not self._armed[i] and self._is_hold(i):
            self._hold_here(i)
        self._armed[i] = armed

    def armed(self, vid: int) -> bool:
        return bool(self._armed[self._row(vid)])

    def command(self, vid: int, target: MotionTarget) -> None:
        """Store this vehicle's autopilot's latest setpoint (acted on if it is a master)."""
        i = self._row(vid)
        pos, vel = _vector_or_nan(target.position), _vector_or_nan(target.velocity)
        yaw = _finite_or_nan(target.yaw)
        yaw_rate = _finite_or_nan(target.yaw_rate)
        # An axis left unset holds where it was when it became unset (not re-captured each time).
        was_set = ~(np.isnan(self._pos_sp[i]) & np.isnan(self._vel_sp[i]))
        capture = was_set & np.isnan(pos) & np.isnan(vel)
        self._hold[i] = np.where(capture, self._tpos[i] + self.gps.error[i], self._hold[i])
        yaw_was_set = not (np.isnan(self._yaw_sp[i]) and np.isnan(self._yaw_rate_sp[i]))
        if yaw_was_set and np.isnan(yaw) and np.isnan(yaw_rate):
            self._hold_yaw[i] = self._tyaw[i] + self.gps.heading_bias[i]
        self._pos_sp[i], self._vel_sp[i] = pos, vel
        self._yaw_sp[i], self._yaw_rate_sp[i] = yaw, yaw_rate
        self._refresh_reference(i)

    def truth(self, vid: int) -> ModulePose:
        i = self._row(vid)
        p, v = self._tpos[i], self._tvel[i]
        return ModulePose(
            vid, float(p[0]), float(p[1]), float(p[2]), float(self._tyaw[i]), *map(float, v)
        )

    def estimate(self, vid: int) -> Estimate:
        i = self._row(vid)
        p = self._tpos[i] + self.gps.error[i]
        v = self._tvel[i] + self.gps.error_rate[i]
        lat, lon, alt = enu_to_geodetic(float(p[0]), float(p[1]), float(p[2]), self.origin)
        return Estimate(
            x=float(p[0]),
            y=float(p[1]),
            z=float(p[2]),
            vx=float(v[0]),
            vy=float(v[1]),
            vz=float(v[2]),
            yaw=float(wrap_angle(float(self._tyaw[i] + self.gps.heading_bias[i]))),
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
        return bool(self._landed[self._master[self._row(vid)]])

    def structure_of(self, vid: int) -> list[int]:
        return sorted(r + 1 for r in self._members[int(self._master[self._row(vid)])])

    def structure_master(self, vid: int) -> int:
        return int(self._master[self._row(vid)]) + 1

    def latched(self, vid: int) -> dict[str, int]:
        return {f.value: other + 1 for f, other in self._latch[self._row(vid)].items()}

    def undock(self, vid: int, face: str, partial: bool = False) -> bool:
        """Release the latch on ``face`` of ``vid`` and split its structure; see module doc."""
        i = self._row(vid)
        f = Face(face)
        other = self._latch[i].get(f)
        if other is None:
            return False
        members = self._members[int(self._master[i])]
        cut = self._cut_single(i, other, members)
        if cut is None and partial:
            self._open_latch(i, f, other)
            return True
        cut = cut or self._cut_line(i, f, members)
        if cut is None:
            return False
        side_i, side_other = cut
        old_master = int(self._master[i])
        if old_master in side_i:
            return self._split(side_other, other, event_ids=(i, other))
        return self._split(side_i, i, event_ids=(i, other))

    def split(self, moving: Sequence[int], master: int | None = None) -> bool:
        """Split a structure into ``moving`` (ids) and the rest, cutting every latch between.

        Both parts must be connected through their remaining latches (else False, no change).
        The part holding the current master keeps it; the other part is commanded by ``master``
        (which must be in it) or else by its lowest-id module on the cut.
        """
        rows = sorted({self._row(v) for v in moving})
        if not rows:
            return False
        owner = int(self._master[rows[0]])
        members = self._members[owner]
        if any(int(self._master[r]) != owner for r in rows) or len(rows) >= len(members):
            return False
        rest = [m for m in members if m not in rows]
        if not (_connected(rows, self._latch) and _connected(rest, self._latch)):
            return False
        detached = rest if owner in rows else rows
        if master is not None:
            new_master = self._row(master)
            if new_master not in detached:
                return False
        else:
            new_master = min(
                r for r in detached if any(o not in detached for o in self._latch[r].values())
            )
        across = [o for o in self._latch[new_master].values() if o not in detached]
        return self._split(
            detached, new_master, event_ids=(new_master, (across or [new_master])[0])
        )

    def take_command(self, vid: int) -> bool:
        """Make ``vid`` the master of its structure; see module doc ("Taking command")."""
        new = self._row(vid)
        old = int(self._master[new])
        if new == old:
            return True
        if self._armed[old] and not self._armed[new]:
            return False
        rows = self._members.pop(old)
        self._members[new] = rows
        self._reroot(rows, new)
        self._pos[new], self._vel[new] = self._tpos[new], self._tvel[new]
        self._yaw[new], self._yaw_rate[new] = self._tyaw[new], self._yaw_rate[old]
        self._integ[new], self._vsp[new] = self._integ[old], self._vsp[old]
        self._landed[new] = self._landed[old]
        self._wind[new] = self._wind[old]
        self._refresh_structure(new)
        self._update_truth()
        self._hold_here(new)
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
        pos, vel, yaw = self._tpos.tolist(), self._tvel.tolist(), self._tyaw.tolist()
        modules = [ModulePose(r + 1, *pos[r], yaw[r], *vel[r]) for r in range(self.n)]
        structures = [sorted(r + 1 for r in rows) for rows in self._members.values()]
        latches = {
            str(r + 1): {f.value: o + 1 for f, o in faces.items()}
            for r, faces in enumerate(self._latch)
            if faces
        }
        extra = {
            "latches": latches,
            "masters": {str(r + 1): int(self._master[r]) + 1 for r in range(self.n)},
            "landed": [r + 1 for r in range(self.n) if self._landed[self._master[r]]],
            "armed": [r + 1 for r in range(self.n) if self._armed[r]],
        }
        return WorldSnapshot(
            t=self.t,
            modules=modules,
            structures=sorted(structures),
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
            if self._wind_on:
                self._step_wind(h)
            self._step_dynamics(h)
            self._update_truth()
            self.t += h
            events.extend(self._resolve_contacts())
        return events

    # ----------------------------------------------------------------- dynamics
    def _row(self, vid: int) -> int:
        if not 1 <= vid <= self.n:
            raise KeyError(f"no vehicle {vid} (ids are 1..{self.n})")
        return vid - 1

    def _is_hold(self, i: int) -> bool:
        return bool(np.isnan(self._pos_sp[i]).all() and np.isnan(self._vel_sp[i]).all())

    def _hold_here(self, i: int) -> None:
        self._pos_sp[i] = np.nan
        self._vel_sp[i] = np.nan
        self._yaw_sp[i] = np.nan
        self._yaw_rate_sp[i] = np.nan
        self._hold[i] = self._tpos[i] + self.gps.error[i]
        self._hold_yaw[i] = self._tyaw[i] + self.gps.heading_bias[i]
        self._refresh_reference(i)

    def _refresh_reference(self, i: int) -> None:
        """Per axis: position reference (setpoint, else hold if no velocity) and feed-forward."""
        pos, vel = self._pos_sp[i], self._vel_sp[i]
        self._pos_ref[i] = np.where(
            np.isnan(pos), np.where(np.isnan(vel), self._hold[i], np.nan), pos
        )
        self._pos_axis[i] = ~np.isnan(self._pos_ref[i])
        self._vel_ff[i] = np.nan_to_num(vel)
        self._explicit_z[i] = not (np.isnan(pos[2]) and np.isnan(vel[2]))
        yaw, rate = self._yaw_sp[i], self._yaw_rate_sp[i]
        self._yaw_axis[i] = not (np.isnan(yaw) and not np.isnan(rate))
        self._yaw_ref[i] = self._hold_yaw[i] if np.isnan(yaw) else yaw
        self._yaw_rate_ff[i] = 0.0 if np.isnan(rate) else rate

    def _step_wind(self, h: float) -> None:
        decay = math.exp(-h / WIND_TAU_S)
        kick = self._wind_noise.next() * (self._wind_std * math.sqrt(1.0 - decay * decay))
        self._wind = self._wind * decay + kick

    def _velocity_setpoint(self) -> np.ndarray:
        est = self._pos + self.gps.error
        correction = _GAINS * (self._pos_ref - est)
        vsp = np.where(self._pos_axis, correction, 0.0) + self._vel_ff
        vsp[:, :2] = _clip_norm(vsp[:, :2], MAX_SPEED_XY)
        vsp[:, 2] = np.minimum(np.maximum(vsp[:, 2], -MAX_SPEED_Z), MAX_SPEED_Z)
        return vsp

    def _yaw_rate_setpoint(self) -> np.ndarray:
        est = self._yaw + self.gps.heading_bias
        correction = KYAW * wrap_angle(self._yaw_ref - est)
        rate = np.where(self._yaw_axis, correction, 0.0) + self._yaw_rate_ff
        return np.minimum(np.maximum(rate, -self._max_yaw_rate), self._max_yaw_rate)

    def _step_dynamics(self, h: float) -> None:
        armed = self._armed.copy()  # rows are masters' own flags
        vsp = self._velocity_setpoint()
        self._vsp = vsp
        err = vsp - self._vel
        acc = KV * err + self._integ
        # Conditional integration (anti-windup): the integrator only learns the steady errors
        # that wind leaves, not the transients of a speed change (that would overshoot).
        moved = np.abs(vsp - self._vsp_ref) > STEADY_SETPOINT_TOL
        self._vsp_ref = np.where(moved, vsp, self._vsp_ref)
        self._vsp_steady_s = np.where(moved, 0.0, self._vsp_steady_s + h)
        steady = self._vsp_steady_s >= STEADY_SETPOINT_S
        free = (np.abs(err) < INTEGRATE_BELOW) | (steady & (np.abs(err) < STEADY_INTEGRATE_BELOW))
        integ = self._integ + free * (KI * h) * err
        self._integ = np.minimum(np.maximum(integ, -MAX_INTEGRATOR), MAX_INTEGRATOR)
        acc[:, :2] = _clip_norm(acc[:, :2], MAX_ACCEL_XY)
        acc[:, 2] = np.minimum(np.maximum(acc[:, 2], -MAX_ACCEL_Z), MAX_ACCEL_Z)
        if self._wind_on:
            acc += self._wind
        falling = np.zeros((self.n, 3))
        falling[:, :2] = -DISARMED_DRAG * self._vel[:, :2]
        falling[:, 2] = -GRAVITY
        acc = np.where(armed[:, None], acc, falling)
        grounded = self._landed & ~(armed & self._explicit_z & (vsp[:, 2] > LIFTOFF_SPEED))
        acc[grounded] = 0.0
        self._vel[grounded] = 0.0
        self._integ[grounded] = 0.0
        self._vel += acc * h
        self._pos += self._vel * h
        touch = self._pos[:, 2] <= 0.0
        self._pos[touch, 2] = 0.0
        self._vel[touch] = 0.0
        self._landed = touch
        # Yaw: rate-limited and acceleration-limited, frozen on the ground or when disarmed.
        rate_sp = np.where(armed & ~touch, self._yaw_rate_setpoint(), 0.0)
        step = np.clip(rate_sp - self._yaw_rate, -MAX_YAW_ACCEL * h, MAX_YAW_ACCEL * h)
        self._yaw_rate = np.where(armed & ~touch, self._yaw_rate + step, 0.0)
        self._yaw = wrap_angle(self._yaw + self._yaw_rate * h)

    def _update_truth(self) -> None:
        m = self._master
        yaw = self._yaw[m]
        c, s = np.cos(yaw), np.sin(yaw)
        ox = self._cell[:, 0] * self.width
        oy = self._cell[:, 1] * self.width
        rx, ry = c * ox - s * oy, s * ox + c * oy
        self._tpos[:, 0] = self._pos[m, 0] + rx
        self._tpos[:, 1] = self._pos[m, 1] + ry
        self._tpos[:, 2] = self._pos[m, 2]
        w = self._yaw_rate[m]
        self._tvel[:, 0] = self._vel[m, 0] - w * ry
        self._tvel[:, 1] = self._vel[m, 1] + w * rx
        self._tvel[:, 2] = self._vel[m, 2]
        self._tyaw = wrap_angle(yaw + self._quarter * (np.pi / 2))
        # Member rows mirror their truth so a split can start from them.
        members = m != np.arange(self.n)
        self._pos[members] = self._tpos[members]
        self._vel[members] = self._tvel[members]
        self._yaw[members] = self._tyaw[members]

    # ----------------------------------------------------------------- contacts
    def _candidate_pairs(self) -> np.ndarray:
        reach = math.hypot(math.sqrt(2) * self.width + 2 * CAPTURE_GAP_M, self.height)
        pairs = cKDTree(self._tpos).query_pairs(reach, output_type="ndarray")
        if len(pairs) == 0:
            return pairs
        a, b = pairs[:, 0], pairs[:, 1]
        keep = (self._master[a] != self._master[b]) & (
            np.abs(self._tpos[a, 2] - self._tpos[b, 2]) < self.height
        )
        return pairs[keep]

    def _resolve_contacts(self) -> list[dict]:
        events: list[dict] = []
        touching: set[tuple[int, int]] = set()
        still_parting: set[tuple[int, int]] = set()
        moved = False  # a snap or a bounce earlier in this step: the ranked geometry is stale
        for (a, b), ranked in self._best_aligned_first(self._candidate_pairs().tolist()):
            if self._master[a] == self._master[b]:
                continue  # merged earlier in this step
            key = (min(a, b), max(a, b))
            geom = self._facing(a, b) if moved else ranked
            if key in self._no_resnap and geom["gap"] <= RESNAP_GAP_M:
                still_parting.add(key)
                geom["reasons"].append("just undocked")
            if not geom["reasons"]:
                event = self._dock(geom)
                if event is not None:
                    events.append(event)
                    moved = True
                    continue
                geom["reasons"].append("no room on the grid")
            depth, normal = _square_overlap(
                self._tpos[a, :2], self._tyaw[a], self._tpos[b, :2], self._tyaw[b], self.width
            )
            if depth > -CONTACT_HYSTERESIS_M and key in self._contacts:
                touching.add(key)  # still the same contact: no new event when it chatters
            if depth <= CONTACT_SLOP_M:
                continue
            touching.add(key)
            self._bounce(a, b, depth, normal)
            moved = True
            if key not in self._contacts:
                events.append(self._collision_event(geom))
        self._contacts = touching
        self._no_resnap = still_parting
        return events

    def _best_aligned_first(self, pairs: list[list[int]]) -> list[tuple[list[int], dict]]:
        """(pair, its geometry now), pairs that could snap first, the best aligned of them
        first: sliding into a corner, the side face beside us meets its neighbour within the
        capture window too, and the snap (and its reported errors) should be the face we are
        closing on."""
        self._pair_geoms = [self._facing(a, b) for a, b in pairs]
        return sorted(
            zip(pairs, self._pair_geoms, strict=True),
            key=lambda pg: (bool(pg[1]["reasons"]), abs(pg[1]["lateral"])),
        )

    def _alignment_of(self, g: dict) -> dict:
        """The geometry a dock reports: of the face pairs between the two structures that are
        about to touch, the best aligned. A side face that catches its neighbour while sliding
        in would report its sliding offset (the front face's gap) as "lateral"."""
        masters = {int(self._master[g["a"]]), int(self._master[g["b"]])}
        near = [
            h
            for h in self._pair_geoms
            if {int(self._master[h["a"]]), int(self._master[h["b"]])} == masters
            and -MAX_SNAP_PENETRATION_M <= h["gap"] <= 2 * CAPTURE_GAP_M
            and abs(math.degrees(h["yaw_error"])) <= YAW_TOL_DEG
        ]
        return min(near, key=lambda h: abs(h["lateral"]), default=g)

    def _facing(self, a: int, b: int) -> dict:
        """How module a's face toward b and b's face toward a meet (the dock/collision geometry)."""
        pa, pb = self._tpos[a], self._tpos[b]
        fa = self._face_toward(a, pb[:2] - pa[:2])
        fb = self._face_toward(b, pa[:2] - pb[:2])
        na = self._tyaw[a] + fa.yaw_offset
        nb = self._tyaw[b] + fb.yaw_offset
        normal = np.array([math.cos(na), math.sin(na)])
        centre_a = pa[:2] + normal * (self.width / 2)
        centre_b = pb[:2] + np.array([math.cos(nb), math.sin(nb)]) * (self.width / 2)
        d = centre_b - centre_a
        rel_v = self._tvel[b] - self._tvel[a]
        geom = {
            "a": a,
            "b": b,
            "face_a": fa,
            "face_b": fb,
            "normal": normal,
            "gap": float(d @ normal),
            "lateral": float(d @ np.array([-normal[1], normal[0]])),
            "vertical": float(pb[2] - pa[2]),
            "yaw_error": float(wrap_angle(float(nb - na - math.pi))),
            "closing_speed": float(-(rel_v[:2] @ normal)),
            "reasons": [],
        }
        geom["reasons"] = self._tolerance_failures(geom)
        return geom

    def _face_toward(self, i: int, d: np.ndarray) -> Face:
        angle = math.atan2(d[1], d[0]) - self._tyaw[i]
        return _FACE_BY_QUARTER[round(angle / (math.pi / 2)) % 4]

    def _tolerance_failures(self, g: dict) -> list[str]:
        fails = []
        if not -MAX_SNAP_PENETRATION_M <= g["gap"] <= CAPTURE_GAP_M:
            fails.append(f"gap {g['gap'] * 1000:.1f} mm")
        if abs(g["lateral"]) > LATERAL_TOL_M:
            fails.append(f"lateral {abs(g['lateral']) * 1000:.1f} mm > {LATERAL_TOL_M * 1000:.0f}")
        if abs(g["vertical"]) > VERTICAL_TOL_M:
            fails.append(
                f"vertical {abs(g['vertical']) * 1000:.1f} mm > {VERTICAL_TOL_M * 1000:.0f}"
            )
        if abs(math.degrees(g["yaw_error"])) > YAW_TOL_DEG:
            fails.append(f"yaw {abs(math.degrees(g['yaw_error'])):.1f} deg > {YAW_TOL_DEG:.0f}")
        if g["closing_speed"] > CLOSING_SPEED_TOL:
            fails.append(f"closing {g['closing_speed']:.2f} m/s > {CLOSING_SPEED_TOL}")
        if g["face_a"] in self._latch[g["a"]] or g["face_b"] in self._latch[g["b"]]:
            fails.append("face already latched")
        return fails

    def _bounce(self, a: int, b: int, depth: float, normal: np.ndarray) -> None:
        ma, mb = int(self._master[a]), int(self._master[b])
        inv_a = 0.0 if self._landed[ma] else 1.0 / len(self._members[ma])
        inv_b = 0.0 if self._landed[mb] else 1.0 / len(self._members[mb])
        if inv_a + inv_b == 0:
            return
        n3 = np.array([normal[0], normal[1], 0.0])
        push = (depth + SEPARATION_MARGIN_M) / (inv_a + inv_b)
        self._pos[ma] -= n3 * push * inv_a
        self._pos[mb] += n3 * push * inv_b
        vn = float((self._vel[mb] - self._vel[ma]) @ n3)
        if vn < 0:
            j = -(1 + RESTITUTION) * vn / (inv_a + inv_b)
            self._vel[ma] -= n3 * j * inv_a
            self._vel[mb] += n3 * j * inv_b
        self._update_truth()

    def _collision_event(self, g: dict) -> dict:
        return {
            "type": "collision",
            "t": self.t,
            "ids": [g["a"] + 1, g["b"] + 1],
            "faces": [g["face_a"].value, g["face_b"].value],
            "lateral_mm": abs(g["lateral"]) * 1000,
            "vertical_mm": abs(g["vertical"]) * 1000,
            "yaw_error_deg": abs(math.degrees(g["yaw_error"])),
            "closing_speed_ms": g["closing_speed"],
            "gap_mm": g["gap"] * 1000,
            "reasons": g["reasons"] or ["overlap"],
        }

    # ----------------------------------------------------------------- docking
    def _docking_side(self, a: int, b: int, normal: np.ndarray) -> tuple[int, int]:
        """(docking row, waiting row) for a snap between a and b; see module doc."""
        ma, mb = int(self._master[a]), int(self._master[b])
        n3 = np.array([normal[0], normal[1], 0.0])
        for v in (self._vsp, self._vel):
            toward_a, toward_b = float(v[ma] @ n3), float(-(v[mb] @ n3))
            if abs(toward_a - toward_b) >= 0.01:
                return (a, b) if toward_a > toward_b else (b, a)
        size_a, size_b = len(self._members[ma]), len(self._members[mb])
        if size_a != size_b:
            return (a, b) if size_a < size_b else (b, a)
        return (a, b) if ma > mb else (b, a)

    def _dock(self, g: dict) -> dict | None:
        shown = self._alignment_of(g)  # before the snap moves anything
        a, b = self._docking_side(g["a"], g["b"], g["normal"])
        fa, fb = (g["face_a"], g["face_b"]) if a == g["a"] else (g["face_b"], g["face_a"])
        mw, md = int(self._master[b]), int(self._master[a])
        direction = _QUARTER_VECTORS[(self._quarter[b] + _QUARTER_BY_FACE[fb]) % 4]
        cell_a = (int(self._cell[b, 0]) + direction[0], int(self._cell[b, 1]) + direction[1])
        # a's face fa must point back along -direction in the waiting frame.
        quarter_a = (_QUARTER_OF_VECTOR[direction] + 2 - _QUARTER_BY_FACE[fa]) % 4
        turn = (quarter_a - int(self._quarter[a])) % 4
        waiting_rows = self._members[mw]
        occupied = {(int(self._cell[r, 0]), int(self._cell[r, 1])) for r in waiting_rows}
        placed = {}
        for r in self._members[md]:
            rel = (
                int(self._cell[r, 0] - self._cell[a, 0]),
                int(self._cell[r, 1] - self._cell[a, 1]),
            )
            dx, dy = _rot_quarter(rel, turn)
            cell = (cell_a[0] + dx, cell_a[1] + dy)
            if cell in occupied:
                return None
            placed[r] = (cell, (int(self._quarter[r]) + turn) % 4)
        size_w, size_d = len(waiting_rows), len(self._members[md])
        self._vel[mw] = (size_w * self._vel[mw] + size_d * self._vel[md]) / (size_w + size_d)
        docking_rows = self._members.pop(md)
        for r, (cell, quarter) in placed.items():
            self._master[r] = mw
            self._cell[r] = cell
            self._quarter[r] = quarter
        waiting_rows.extend(docking_rows)
        latched = self._latch_touching(docking_rows, waiting_rows)
        self._refresh_structure(mw)
        self._update_truth()
        return {
            "type": "dock",
            "t": self.t,
            "ids": [a + 1, b + 1],
            "faces": [fa.value, fb.value],
            "docking": a + 1,
            "waiting": b + 1,
            "docking_face": fa.value,
            "waiting_face": fb.value,
            "lateral_mm": abs(shown["lateral"]) * 1000,
            "vertical_mm": abs(shown["vertical"]) * 1000,
            "yaw_error_deg": abs(math.degrees(shown["yaw_error"])),
            "closing_speed_ms": g["closing_speed"],
            "gap_mm": shown["gap"] * 1000,
            "master": mw + 1,
            "structure": sorted(r + 1 for r in waiting_rows),
            "latched": latched,
        }

    def _face_on(self, r: int, direction: tuple[int, int]) -> Face:
        """The face of member r whose outward normal points along a grid direction."""
        return _FACE_BY_QUARTER[(_QUARTER_OF_VECTOR[direction] - int(self._quarter[r])) % 4]

    def _latch_touching(self, docking_rows: list[int], all_rows: list[int]) -> list[list]:
        by_cell = {(int(self._cell[r, 0]), int(self._cell[r, 1])): r for r in all_rows}
        docking = set(docking_rows)
        latched = []
        for r in docking_rows:
            cx, cy = int(self._cell[r, 0]), int(self._cell[r, 1])
            for direction in _QUARTER_VECTORS.values():
                other = by_cell.get((cx + direction[0], cy + direction[1]))
                if other is None or other in docking:
                    continue
                fr, fo = (
                    self._face_on(r, direction),
                    self._face_on(other, (-direction[0], -direction[1])),
                )
                self._latch[r][fr] = other
                self._latch[other][fo] = r
                latched.append([r + 1, fr.value, other + 1, fo.value])
        return latched

    def _refresh_structure(self, master: int) -> None:
        rows = self._members[master]
        reach = max(math.hypot(*self._cell[r]) for r in rows) * self.width + self.width / math.sqrt(
            2
        )
        self._max_yaw_rate[master] = min(MAX_YAW_RATE, MAX_TIP_SPEED / reach)

    # ----------------------------------------------------------------- undocking
    def _cut_single(
        self, i: int, other: int, members: list[int]
    ) -> tuple[list[int], list[int]] | None:
        """Sides after releasing only the latch i-other, or None if still connected."""
        side = _reachable(i, self._latch, banned={(i, other), (other, i)}, allowed=set(members))
        if other in side:
            return None
        return sorted(side), [m for m in members if m not in side]

    def _cut_line(
        self, i: int, face: Face, members: list[int]
    ) -> tuple[list[int], list[int]] | None:
        """Sides of the straight grid line behind ``face`` of i, if both are connected."""
        direction = _QUARTER_VECTORS[(int(self._quarter[i]) + _QUARTER_BY_FACE[face]) % 4]
        ci = self._cell[i]

        def beyond(r: int) -> bool:
            return int((self._cell[r] - ci) @ np.array(direction)) >= 1

        near = [m for m in members if not beyond(m)]
        far = [m for m in members if beyond(m)]
        if not far or not _connected(near, self._latch) or not _connected(far, self._latch):
            return None
        return near, far

    def _split(self, part: list[int], new_master: int, event_ids: tuple[int, int]) -> bool:
        """Make ``part`` (rows, not holding the old master) a structure commanded by new_master."""
        old = int(self._master[new_master])
        part_set = set(part)
        released = []
        for r in part:
            for f, o in list(self._latch[r].items()):
                if o not in part_set:
                    of = next(k for k, v in self._latch[o].items() if v == r)
                    del self._latch[r][f], self._latch[o][of]
                    released.append([r + 1, f.value, o + 1, of.value])
                    self._no_resnap.add((min(r, o), max(r, o)))
        for pair in [p for p in self._opened if (p[0] in part_set) != (p[1] in part_set)]:
            self._opened.discard(pair)
            self._no_resnap.add((min(pair[0], pair[1]), max(pair[0], pair[1])))
            released.append([pair[0] + 1, pair[2].value, pair[1] + 1, pair[3].value])
        self._members[old] = [m for m in self._members[old] if m not in part_set]
        self._members[new_master] = sorted(part)
        self._reroot(part, new_master)
        nm = new_master
        self._pos[nm], self._vel[nm] = self._tpos[nm], self._tvel[nm]
        self._yaw[nm], self._yaw_rate[nm] = self._tyaw[nm], self._yaw_rate[old]
        self._integ[nm] = self._integ[old]
        self._landed[nm] = self._landed[old]
        self._wind[nm] = self._wind[old]
        self._refresh_structure(old)
        self._refresh_structure(nm)
        self._update_truth()
        self._hold_here(nm)
        self._pending.append(
            {
                "type": "undock",
                "t": self.t,
                "ids": [event_ids[0] + 1, event_ids[1] + 1],
                "released": released,
                "parts": [
                    sorted(r + 1 for r in self._members[old]),
                    sorted(r + 1 for r in self._members[nm]),
                ],
                "masters": [old + 1, nm + 1],
            }
        )
        return True

    def _reroot(self, rows: Sequence[int], master: int) -> None:
        """Cells and quarter-turns of ``rows`` relative to ``master``, which commands them."""
        base_cell, base_q = self._cell[master].copy(), int(self._quarter[master])
        for r in rows:
            rel = (int(self._cell[r, 0] - base_cell[0]), int(self._cell[r, 1] - base_cell[1]))
            self._cell[r] = _rot_quarter(rel, -base_q)
            self._quarter[r] = (int(self._quarter[r]) - base_q) % 4
            self._master[r] = master

    def _open_latch(self, i: int, face: Face, other: int) -> None:
        """Open one latch of a structure that stays connected without it (partial undock)."""
        other_face = next(k for k, v in self._latch[other].items() if v == i)
        del self._latch[i][face], self._latch[other][other_face]
        self._opened.add((i, other, face, other_face))
        self._pending.append(
            {
                "type": "release",
                "t": self.t,
                "ids": [i + 1, other + 1],
                "faces": [face.value, other_face.value],
                "structure": self.structure_of(i + 1),
            }
        )


def _vector_or_nan(v: Sequence[float] | None) -> np.ndarray:
    if v is None:
        return np.full(3, np.nan)
    arr = np.array(v, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"expected an (x, y, z) triple, got {v!r}")
    arr[~np.isfinite(arr)] = np.nan  # inf is as unusable as NaN: that axis is unset
    return arr


def _finite_or_nan(value: float | None) -> float:
    return float(value) if value is not None and math.isfinite(value) else math.nan


def _reachable(
    start: int,
    latch: list[dict[Face, int]],
    banned: Collection[tuple[int, int]] = frozenset(),
    allowed: Collection[int] | None = None,
) -> set[int]:
    seen, todo = {start}, [start]
    while todo:
        r = todo.pop()
        for o in latch[r].values():
            if o in seen or (r, o) in banned or (allowed is not None and o not in allowed):
                continue
            seen.add(o)
            todo.append(o)
    return seen


def _connected(rows: Sequence[int], latch: list[dict[Face, int]]) -> bool:
    """Whether ``rows`` are connected through latches among themselves."""
    if not rows:
        return False
    allowed = set(rows)
    return _reachable(rows[0], latch, allowed=allowed) == allowed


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
