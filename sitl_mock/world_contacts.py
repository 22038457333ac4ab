"""The world's contacts: how two modules' faces meet, magnetic docking and collisions.

Part of :class:`sitl_mock.world.World` (which owns one :class:`Contacts` and runs its pass after
every internal step). Rows are vehicle id - 1.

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
    if the setpoints differ by < 1 cm/s, the one whose face is not the FRONT (a docker closes
    in with its one camera, on its front, on the other's tag face: by true velocities, a docker
    braking to a stop at the touch beside a waiting module drifting in the wind was now and then
    taken for the waiting one); then the true velocities decide; then the larger structure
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
    Two faces just undocked cannot re-snap until their gap has opened beyond ``RESNAP_GAP_M``
    30 mm.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from onboard.interfaces.faces import Face
from sitl_mock.world_motion import Motion, wrap_angle
from sitl_mock.world_structures import Structures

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


@dataclass(frozen=True, slots=True, eq=False)
class FacePair:
    """How module row a's face toward b and b's face toward a meet, at one instant.

    Lengths in metres, angles in radians, in the face pair's frame: ``normal`` is a's face's
    outward unit normal (world xy); ``gap`` is b's face centre ahead of a's along it (< 0: they
    overlap), ``lateral`` beside it (counter-clockwise positive), ``vertical`` above it;
    ``yaw_error`` how far the normals are from exactly opposite; ``closing_speed`` the speed
    at which b comes toward a along the normal. ``reasons``: the docking tolerances it fails
    (empty: it would snap).
    """

    a: int
    b: int
    face_a: Face
    face_b: Face
    normal: np.ndarray
    gap: float
    lateral: float
    vertical: float
    yaw_error: float
    closing_speed: float
    reasons: tuple[str, ...]

    def failing(self, reason: str) -> FacePair:
        """This pair with one more reason it does not snap."""
        return dataclasses.replace(self, reasons=(*self.reasons, reason))

    def about_to_touch(self) -> bool:
        """Close enough, and square enough, for its alignment to be the one a dock reports."""
        return (
            -MAX_SNAP_PENETRATION_M <= self.gap <= 2 * CAPTURE_GAP_M
            and abs(math.degrees(self.yaw_error)) <= YAW_TOL_DEG
        )


def face_pair(a: int, b: int, motion: Motion, structures: Structures, width: float) -> FacePair:
    """The faces of rows a and b that face each other, from the truth (see :class:`FacePair`)."""
    pa, pb = motion.tpos[a], motion.tpos[b]
    fa = _face_toward(motion.tyaw[a], pb[:2] - pa[:2])
    fb = _face_toward(motion.tyaw[b], pa[:2] - pb[:2])
    na = motion.tyaw[a] + fa.yaw_offset
    nb = motion.tyaw[b] + fb.yaw_offset
    normal = np.array([math.cos(na), math.sin(na)])
    centre_a = pa[:2] + normal * (width / 2)
    centre_b = pb[:2] + np.array([math.cos(nb), math.sin(nb)]) * (width / 2)
    d = centre_b - centre_a
    rel_v = motion.tvel[b] - motion.tvel[a]
    gap = float(d @ normal)
    lateral = float(d @ np.array([-normal[1], normal[0]]))
    vertical = float(pb[2] - pa[2])
    yaw_error = float(wrap_angle(float(nb - na - math.pi)))
    closing_speed = float(-(rel_v[:2] @ normal))
    latched = fa in structures.latch[a] or fb in structures.latch[b]
    return FacePair(
        a=a,
        b=b,
        face_a=fa,
        face_b=fb,
        normal=normal,
        gap=gap,
        lateral=lateral,
        vertical=vertical,
        yaw_error=yaw_error,
        closing_speed=closing_speed,
        reasons=_tolerance_failures(gap, lateral, vertical, yaw_error, closing_speed, latched),
    )


def _face_toward(yaw: float, d: np.ndarray) -> Face:
    angle = math.atan2(d[1], d[0]) - yaw
    return Face.from_quarter(round(angle / (math.pi / 2)))


def _tolerance_failures(
    gap: float,
    lateral: float,
    vertical: float,
    yaw_error: float,
    closing_speed: float,
    face_latched: bool,
) -> tuple[str, ...]:
    fails = []
    if not -MAX_SNAP_PENETRATION_M <= gap <= CAPTURE_GAP_M:
        fails.append(f"gap {gap * 1000:.1f} mm")
    if abs(lateral) > LATERAL_TOL_M:
        fails.append(f"lateral {abs(lateral) * 1000:.1f} mm > {LATERAL_TOL_M * 1000:.0f}")
    if abs(vertical) > VERTICAL_TOL_M:
        fails.append(f"vertical {abs(vertical) * 1000:.1f} mm > {VERTICAL_TOL_M * 1000:.0f}")
    if abs(math.degrees(yaw_error)) > YAW_TOL_DEG:
        fails.append(f"yaw {abs(math.degrees(yaw_error)):.1f} deg > {YAW_TOL_DEG:.0f}")
    if closing_speed > CLOSING_SPEED_TOL:
        fails.append(f"closing {closing_speed:.2f} m/s > {CLOSING_SPEED_TOL}")
    if face_latched:
        fails.append("face already latched")
    return tuple(fails)


def square_overlap(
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


def collision_event(pair: FacePair, t: float) -> dict:
    return {
        "type": "collision",
        "t": t,
        "ids": [pair.a + 1, pair.b + 1],
        "faces": [pair.face_a.value, pair.face_b.value],
        "lateral_mm": abs(pair.lateral) * 1000,
        "vertical_mm": abs(pair.vertical) * 1000,
        "yaw_error_deg": abs(math.degrees(pair.yaw_error)),
        "closing_speed_ms": pair.closing_speed,
        "gap_mm": pair.gap * 1000,
        "reasons": list(pair.reasons) or ["overlap"],
    }


class Contacts:
    """The contact pass over nearby module pairs of different structures (see module doc):
    snaps the ones that qualify, pushes the others apart, and says so in events."""

    def __init__(self, motion: Motion, structures: Structures, width: float, height: float) -> None:
        self._motion = motion
        self._structures = structures
        self._width = width
        self._height = height
        self._touching: set[tuple[int, int]] = set()  # row pairs in contact (hysteresis)
        self._pairs: list[FacePair] = []  # this step's candidate face pairs, before any snap

    def face_pair(self, a: int, b: int) -> FacePair:
        return face_pair(a, b, self._motion, self._structures, self._width)

    def resolve(self, t: float) -> list[dict]:
        """One contact pass at time ``t`` (after an internal step); return its events."""
        motion, structures = self._motion, self._structures
        master = structures.master
        events: list[dict] = []
        touching: set[tuple[int, int]] = set()
        still_parting: set[tuple[int, int]] = set()
        moved = False  # a snap or a bounce earlier in this step: the ranked geometry is stale
        for (a, b), ranked in self._best_aligned_first(self._candidate_pairs().tolist()):
            if master[a] == master[b]:
                continue  # merged earlier in this step
            key = (min(a, b), max(a, b))
            pair = self.face_pair(a, b) if moved else ranked
            if key in structures.no_resnap and pair.gap <= RESNAP_GAP_M:
                still_parting.add(key)
                pair = pair.failing("just undocked")
            if not pair.reasons:
                event = self._dock(pair, t)
                if event is not None:
                    events.append(event)
                    moved = True
                    continue
                pair = pair.failing("no room on the grid")
            depth, normal = square_overlap(
                motion.tpos[a, :2], motion.tyaw[a], motion.tpos[b, :2], motion.tyaw[b], self._width
            )
            if depth > -CONTACT_HYSTERESIS_M and key in self._touching:
                touching.add(key)  # still the same contact: no new event when it chatters
            if depth <= CONTACT_SLOP_M:
                continue
            touching.add(key)
            self._bounce(a, b, depth, normal)
            moved = True
            if key not in self._touching:
                events.append(collision_event(pair, t))
        self._touching = touching
        structures.no_resnap = still_parting
        return events

    def _candidate_pairs(self) -> np.ndarray:
        tpos, master = self._motion.tpos, self._structures.master
        reach = math.hypot(math.sqrt(2) * self._width + 2 * CAPTURE_GAP_M, self._height)
        pairs = cKDTree(tpos).query_pairs(reach, output_type="ndarray")
        if len(pairs) == 0:
            return pairs
        a, b = pairs[:, 0], pairs[:, 1]
        keep = (master[a] != master[b]) & (np.abs(tpos[a, 2] - tpos[b, 2]) < self._height)
        return pairs[keep]

    def _best_aligned_first(self, pairs: list[list[int]]) -> list[tuple[list[int], FacePair]]:
        """(pair, its geometry now), pairs that could snap first, the best aligned of them
        first: sliding into a corner, the side face beside us meets its neighbour within the
        capture window too, and the snap (and its reported errors) should be the face we are
        closing on."""
        self._pairs = [self.face_pair(a, b) for a, b in pairs]
        return sorted(
            zip(pairs, self._pairs, strict=True),
            key=lambda pg: (bool(pg[1].reasons), abs(pg[1].lateral)),
        )

    def _alignment_of(self, pair: FacePair) -> FacePair:
        """The geometry a dock reports: of the face pairs between the two structures that are
        about to touch, the best aligned. A side face that catches its neighbour while sliding
        in would report its sliding offset (the front face's gap) as "lateral"."""
        master = self._structures.master
        masters = {int(master[pair.a]), int(master[pair.b])}
        near = [
            p
            for p in self._pairs
            if {int(master[p.a]), int(master[p.b])} == masters and p.about_to_touch()
        ]
        return min(near, key=lambda p: abs(p.lateral), default=pair)

    def _bounce(self, a: int, b: int, depth: float, normal: np.ndarray) -> None:
        motion, structures = self._motion, self._structures
        ma, mb = structures.master_of(a), structures.master_of(b)
        inv_a = 0.0 if motion.landed[ma] else 1.0 / structures.size(ma)
        inv_b = 0.0 if motion.landed[mb] else 1.0 / structures.size(mb)
        if inv_a + inv_b == 0:
            return
        n3 = np.array([normal[0], normal[1], 0.0])
        push = (depth + SEPARATION_MARGIN_M) / (inv_a + inv_b)
        motion.pos[ma] -= n3 * push * inv_a
        motion.pos[mb] += n3 * push * inv_b
        vn = float((motion.vel[mb] - motion.vel[ma]) @ n3)
        if vn < 0:
            j = -(1 + RESTITUTION) * vn / (inv_a + inv_b)
            motion.vel[ma] -= n3 * j * inv_a
            motion.vel[mb] += n3 * j * inv_b
        motion.update_truth(structures, self._width)

    def _docking_side(self, pair: FacePair) -> tuple[int, int]:
        """(docking row, waiting row) for a snap between pair.a and pair.b; see module doc."""
        a, b, normal = pair.a, pair.b, pair.normal
        motion, structures = self._motion, self._structures
        ma, mb = structures.master_of(a), structures.master_of(b)
        n3 = np.array([normal[0], normal[1], 0.0])

        def closer(v: np.ndarray) -> tuple[int, int] | None:
            toward_a, toward_b = float(v[ma] @ n3), float(-(v[mb] @ n3))
            if abs(toward_a - toward_b) < 0.01:
                return None
            return (a, b) if toward_a > toward_b else (b, a)

        by_setpoint = closer(motion.vsp)
        if by_setpoint is not None:
            return by_setpoint
        if (pair.face_a is Face.FRONT) != (pair.face_b is Face.FRONT):
            return (a, b) if pair.face_a is Face.FRONT else (b, a)
        by_velocity = closer(motion.vel)
        if by_velocity is not None:
            return by_velocity
        size_a, size_b = structures.size(ma), structures.size(mb)
        if size_a != size_b:
            return (a, b) if size_a < size_b else (b, a)
        return (a, b) if ma > mb else (b, a)

    def _dock(self, pair: FacePair, t: float) -> dict | None:
        motion, structures = self._motion, self._structures
        shown = self._alignment_of(pair)  # before the snap moves anything
        a, b = self._docking_side(pair)
        fa, fb = (pair.face_a, pair.face_b) if a == pair.a else (pair.face_b, pair.face_a)
        mw, md = structures.master_of(b), structures.master_of(a)
        placed = structures.placement(a, fa, b, fb)
        if placed is None:
            return None
        size_w, size_d = structures.size(mw), structures.size(md)
        motion.vel[mw] = (size_w * motion.vel[mw] + size_d * motion.vel[md]) / (size_w + size_d)
        latched = structures.merge(mw, md, placed)
        motion.limit_yaw_rate(mw, structures.reach_m(mw))
        motion.update_truth(structures, self._width)
        return {
            "type": "dock",
            "t": t,
            "ids": [a + 1, b + 1],
            "faces": [fa.value, fb.value],
            "docking": a + 1,
            "waiting": b + 1,
            "docking_face": fa.value,
            "waiting_face": fb.value,
            "lateral_mm": abs(shown.lateral) * 1000,
            "vertical_mm": abs(shown.vertical) * 1000,
            "yaw_error_deg": abs(math.degrees(shown.yaw_error)),
            "closing_speed_ms": pair.closing_speed,
            "gap_mm": shown.gap * 1000,
            "master": mw + 1,
            "structure": structures.ids(mw),
            "latched": latched,
        }
