"""The phases an onboard agent executes, and their encoding as MAVLink mission items.

This module is the single definition of the ground-station <-> agent exchange: the ground
station builds missions with `encode_phase`, the agent reads them with `decode_item`, and both
use the constants below. Full description in docs/PROTOCOL.md ("Onboard agent").

Every phase is one MISSION_ITEM_INT with command = PHASE_COMMAND (MAV_CMD_USER_2) and
param1 = the phase kind. `autocontinue` = 0 marks a barrier: the agent waits (hovering, or
passive when riding) until the ground station starts that item explicitly with
MAV_CMD_DO_SET_MISSION_CURRENT; autocontinue = 1 starts it as soon as the previous phase ends.
param4 is always the phase timeout in seconds (0 = the kind's default). STAGE is the only
positional phase (frame MAV_FRAME_GLOBAL_RELATIVE_ALT_INT); all others use MAV_FRAME_MISSION
with x = y = 0 unless stated.

| kind | name        | param2                 | param3               | x              | z          |
|-----:|-------------|------------------------|----------------------|----------------|------------|
| 1    | TAKEOFF     | -                      | -                    | 0              | altitude m |
| 2    | STAGE       | heading deg (0=N, cw)  | acceptance radius m  | lat deg * 1e7  | altitude m |
| 3    | HOLD        | duration s             | -                    | 0              | 0          |
| 4    | DOCK        | tag module id          | tag face code        | max attempts   | hold gap m |
| 5    | DOCKED_INTO | docking master id      | our face code        | 0              | 0          |
| 6    | RIDE        | structure master id    | -                    | 0              | 0          |
| 7    | UNDOCK      | our face code          | retreat distance m   | 0              | 0          |
| 8    | LAND        | -                      | -                    | 0              | 0          |
| 9    | LEAD        | slide bearing deg      | slide distance m     | 0              | rise m     |

For STAGE, y = longitude deg * 1e7. Face codes (FACE_CODES, derived from the tag-face order in
onboard/interfaces/faces.py): 1 left, 2 right, 3 back, 4 front (the camera face; only UNDOCK and
DOCKED_INTO accept it, since the front carries no tag).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import IntEnum
from typing import Any, ClassVar

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import PHASE_COMMAND
from onboard.interfaces.faces import FACE_ORDER, TAG_FACES, Face

MISSION_TYPE = mavlink.MAV_MISSION_TYPE_MISSION

FRAME_POSITION = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
FRAME_NONE = mavlink.MAV_FRAME_MISSION

# Face codes: the tag faces by tag index from 1 (1 left, 2 right, 3 back), then FRONT (4).
FACE_CODES: dict[Face, int] = {face: code for code, face in enumerate((*TAG_FACES, Face.FRONT), 1)}
FACE_BY_CODE: dict[int, Face] = {code: face for face, code in FACE_CODES.items()}

MAX_MODULE_ID = 255  # MAVLink system ids, and so module ids, stop here
MAX_TIMEOUT_S = 3600.0
# A timeout measured on the simulator's (or vehicles') clock still ends after this many times
# as much wall time: a simulator that stopped.
WALL_TIMEOUT_FACTOR = 5.0
MAX_ALTITUDE_M = 120.0
# How a failed DOCK / DOCKED_INTO's reason starts when its latch closed on another module than
# the plan's: the ground station cannot fix that with a spare.
UNPLANNED_DOCK = "unplanned dock"
MAX_SLIDE_M = 20.0
MAX_RISE_M = 5.0
MAX_HOLD_GAP_M = 3.0  # a DOCK's hold gap: the tag must still be big enough there


class PhaseKind(IntEnum):
    TAKEOFF = 1
    STAGE = 2
    HOLD = 3
    DOCK = 4
    DOCKED_INTO = 5
    RIDE = 6
    UNDOCK = 7
    LAND = 8
    LEAD = 9


class PhaseItemError(ValueError):
    """A mission item that is not a valid phase. `result` is the MAV_MISSION_RESULT to send back
    in MISSION_ACK; the message is the one line for STATUSTEXT."""

    def __init__(self, result: int, message: str) -> None:
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class MissionItemFields:
    """The fields of MISSION_ITEM_INT that carry a phase (targets and seq are per link)."""

    command: int
    frame: int
    param1: float
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: int = 1
    mission_type: int = MISSION_TYPE

    @classmethod
    def from_message(cls, msg: Any) -> MissionItemFields:
        """From a pymavlink MISSION_ITEM_INT message (or anything with those attributes)."""
        return cls(**{f.name: getattr(msg, f.name) for f in fields(cls)})

    def to_message(self, target_system: int, target_component: int, seq: int) -> Any:
        """The MISSION_ITEM_INT message carrying this item (current = 0)."""
        return mavlink.MAVLink_mission_item_int_message(
            target_system,
            target_component,
            seq,
            self.frame,
            self.command,
            0,
            self.autocontinue,
            self.param1,
            self.param2,
            self.param3,
            self.param4,
            self.x,
            self.y,
            self.z,
            self.mission_type,
        )


# ---------------------------------------------------------------- phases


@dataclass(frozen=True)
class Phase:
    """Common part of every phase. barrier=True: wait for the ground station's start."""

    kind: ClassVar[PhaseKind]
    default_timeout_s: ClassVar[float] = 60.0

    timeout_s: float = 0.0
    barrier: bool = True

    @property
    def effective_timeout_s(self) -> float:
        return self.timeout_s if self.timeout_s > 0 else self.default_timeout_s

    def _fields(self) -> dict[str, Any]:
        return {}

    @classmethod
    def _from_fields(cls, item: MissionItemFields, common: dict[str, Any]) -> Phase:
        return cls(**common)


@dataclass(frozen=True)
class Takeoff(Phase):
    kind: ClassVar[PhaseKind] = PhaseKind.TAKEOFF
    default_timeout_s: ClassVar[float] = 30.0
    altitude_m: float = 2.0

    def _fields(self) -> dict[str, Any]:
        return {"z": self.altitude_m}

    @classmethod
    def _from_fields(cls, item: MissionItemFields, common: dict[str, Any]) -> Phase:
        return cls(altitude_m=_altitude(item.z), **common)


@dataclass(frozen=True)
class Stage(Phase):
    """Fly to a staging pose by GPS: position, altitude above home, and a compass heading."""

    kind: ClassVar[PhaseKind] = PhaseKind.STAGE
    default_timeout_s: ClassVar[float] = 120.0
    latitude_deg: float = 0.0
    longitude_deg: float = 0.0
    altitude_m: float = 2.0
    heading_deg: float = 0.0
    acceptance_radius_m: float = 0.5

    def _fields(self) -> dict[str, Any]:
        return {
            "frame": FRAME_POSITION,
            "param2": self.heading_deg,
            "param3": self.acceptance_radius_m,
            "x": round(self.latitude_deg * 1e7),
            "y": round(self.longitude_deg * 1e7),
            "z": self.altitude_m,
        }

    @classmethod
    def _from_fields(cls, item: MissionItemFields, common: dict[str, Any]) -> Phase:
        heading = _finite(item.param2, 2)
        if not 0.0 <= heading < 360.0:
            raise PhaseItemError(_invalid(2), f"STAGE heading {heading:g} deg outside [0, 360)")
        radius = _finite(item.param3, 3)
        if not 0.05 <= radius <= 50.0:
            raise PhaseItemError(
                _invalid(3), f"STAGE acceptance radius {radius:g} m not in 0.05..50"
            )
        lat, lon = item.x / 1e7, item.y / 1e7
        if not -90.0 <= lat <= 90.0:
            raise PhaseItemError(_invalid(5), f"STAGE latitude {lat:g} deg outside -90..90")
        if not -180.0 <= lon <= 180.0:
            raise PhaseItemError(_invalid(6), f"STAGE longitude {lon:g} deg outside -180..180")
        return cls(
            latitude_deg=lat,
            longitude_deg=lon,
            altitude_m=_altitude(item.z),
            heading_deg=heading,
            acceptance_radius_m=radius,
            **common,
        )


@dataclass(frozen=True)
class Hold(Phase):
    """Hover in place for a while (0 s: just settle and complete)."""

    kind: ClassVar[PhaseKind] = PhaseKind.HOLD
    duration_s: float = 0.0

    @property
    def effective_timeout_s(self) -> float:
        return max(super().effective_timeout_s, self.duration_s + 5.0)

    def _fields(self) -> dict[str, Any]:
        return {"param2": self.duration_s}

    @classmethod
    def _from_fields(cls, item: MissionItemFields, common: dict[str, Any]) -> Phase:
        duration = _finite(item.param2, 2)
        if not 0.0 <= duration <= MAX_TIMEOUT_S:
            raise PhaseItemError(_invalid(2), f"HOLD duration {duration:g} s not in 0..3600")
        return cls(duration_s=duration, **common)


@dataclass(frozen=True)
class Dock(Phase):
    """Be the docking master: track the tag on `tag_face` of `tag_module`, fly our structure on."""

    kind: ClassVar[PhaseKind] = PhaseKind.DOCK
    default_timeout_s: ClassVar[float] = 240.0
    tag_module: int = 0
    tag_face: Face = Face.BACK
    max_attempts: int = 8
    # > 0: close in no nearer than this gap (m, face to face) until the ground station's
    # CLEAR_COMMAND for this phase: another docker of the waiting part must latch first.
    hold_gap_m: float = 0.0

    def _fields(self) -> dict[str, Any]:
        return {
            "param2": float(self.tag_module),
            "param3": float(FACE_CODES[self.tag_face]),
            "x": self.max_attempts,
            "z": self.hold_gap_m,
        }

    @classmethod
    def _from_fields(cls, item: MissionItemFields, common: dict[str, Any]) -> Phase:
        module = _module_id(item.param2, 2, "DOCK tag module")
        face = _face(item.param3, 3, "DOCK tag face")
        if face is Face.FRONT:
            raise PhaseItemError(_invalid(3), "DOCK tag face 4 (front) carries no tag")
        if not 1 <= item.x <= 20:
            raise PhaseItemError(_invalid(5), f"DOCK max attempts {item.x} not in 1..20")
        hold = _finite(item.z, 7)
        if not 0.0 <= hold <= MAX_HOLD_GAP_M:
            raise PhaseItemError(
                _invalid(7), f"DOCK hold gap {hold:g} m not in 0..{MAX_HOLD_GAP_M:g}"
            )
        return cls(tag_module=module, tag_face=face, max_attempts=item.x, hold_gap_m=hold, **common)


@dataclass(frozen=True)
class DockedInto(Phase):
    """Hover steady while `docking_master`'s structure docks onto our `face`."""

    kind: ClassVar[PhaseKind] = PhaseKind.DOCKED_INTO
    default_timeout_s: ClassVar[float] = 300.0  # longer than a DOCK with all its retries
    docking_master: int = 0
    face: Face = Face.BACK

    def _fields(self) -> dict[str, Any]:
        return {"param2": float(self.docking_master), "param3": float(FACE_CODES[self.face])}

    @classmethod
    def _from_fields(cls, item: MissionItemFields, common: dict[str, Any]) -> Phase:
        master = _module_id(item.param2, 2, "DOCKED_INTO docking master")
        face = _face(item.param3, 3, "DOCKED_INTO face")
        return cls(docking_master=master, face=face, **common)


@dataclass(frozen=True)
class Ride(Phase):
    """Become a passive member of `master`'s structure: stop commanding. Completes at once; the
    agent stays passive until its next phase starts."""

    kind: ClassVar[PhaseKind] = PhaseKind.RIDE
    master: int = 0

    def _fields(self) -> dict[str, Any]:
        return {"param2": float(self.master)}

    @classmethod
    def _from_fields(cls, item: MissionItemFields, common: dict[str, Any]) -> Phase:
        return cls(master=_module_id(item.param2, 2, "RIDE master"), **common)


@dataclass(frozen=True)
class Undock(Phase):
    """Release the latch on our `face`; then, if retreat_m > 0, fly back away from it."""

    kind: ClassVar[PhaseKind] = PhaseKind.UNDOCK
    default_timeout_s: ClassVar[float] = 30.0
    face: Face = Face.FRONT
    retreat_m: float = 1.0

    def _fields(self) -> dict[str, Any]:
        return {"param2": float(FACE_CODES[self.face]), "param3": self.retreat_m}

    @classmethod
    def _from_fields(cls, item: MissionItemFields, common: dict[str, Any]) -> Phase:
        face = _face(item.param2, 2, "UNDOCK face")
        retreat = _finite(item.param3, 3)
        if not 0.0 <= retreat <= 10.0:
            raise PhaseItemError(_invalid(3), f"UNDOCK retreat {retreat:g} m not in 0..10")
        return cls(face=face, retreat_m=retreat, **common)


@dataclass(frozen=True)
class Land(Phase):
    kind: ClassVar[PhaseKind] = PhaseKind.LAND
    default_timeout_s: ClassVar[float] = 60.0


@dataclass(frozen=True)
class Lead(Phase):
    """Take command of our structure (we become its master, the previous one rides); then climb
    rise_m metres (out of the magnets' reach of the part we left: its faces would snap again as
    ours slide past them) and, if slide_m > 0, fly it slide_m metres toward compass bearing
    `bearing_deg`, heading held (a part sliding clear after an undock); then hover."""

    kind: ClassVar[PhaseKind] = PhaseKind.LEAD
    default_timeout_s: ClassVar[float] = 60.0
    bearing_deg: float = 0.0
    slide_m: float = 0.0
    rise_m: float = 0.0

    def _fields(self) -> dict[str, Any]:
        return {"param2": self.bearing_deg, "param3": self.slide_m, "z": self.rise_m}

    @classmethod
    def _from_fields(cls, item: MissionItemFields, common: dict[str, Any]) -> Phase:
        bearing = _finite(item.param2, 2)
        if not 0.0 <= bearing < 360.0:
            raise PhaseItemError(_invalid(2), f"LEAD bearing {bearing:g} deg outside [0, 360)")
        slide = _finite(item.param3, 3)
        if not 0.0 <= slide <= MAX_SLIDE_M:
            raise PhaseItemError(_invalid(3), f"LEAD slide {slide:g} m not in 0..{MAX_SLIDE_M:g}")
        rise = _finite(item.z, 7)
        if not 0.0 <= rise <= MAX_RISE_M:
            raise PhaseItemError(_invalid(7), f"LEAD rise {rise:g} m not in 0..{MAX_RISE_M:g}")
        return cls(bearing_deg=bearing, slide_m=slide, rise_m=rise, **common)


PHASE_CLASSES: dict[PhaseKind, type[Phase]] = {
    cls.kind: cls for cls in (Takeoff, Stage, Hold, Dock, DockedInto, Ride, Undock, Land, Lead)
}


# ---------------------------------------------------------------- encode / decode


def encode_phase(phase: Phase) -> MissionItemFields:
    """The MISSION_ITEM_INT fields for one phase (validated: decode_item(encode_phase(p)) == p)."""
    values: dict[str, Any] = {
        "command": PHASE_COMMAND,
        "frame": FRAME_NONE,
        "param1": float(phase.kind),
        "param4": float(phase.timeout_s),
        "autocontinue": 0 if phase.barrier else 1,
    }
    values.update(phase._fields())
    item = MissionItemFields(**values)
    decode_item(item)  # a phase we could not read back is a bug at the sender: fail early
    return item


def decode_item(item: MissionItemFields) -> Phase:
    """The phase an item carries; PhaseItemError (with the MAV_MISSION_RESULT) if it is not one."""
    if item.mission_type != MISSION_TYPE:
        raise PhaseItemError(
            mavlink.MAV_MISSION_UNSUPPORTED, f"mission type {item.mission_type} not supported"
        )
    if item.command != PHASE_COMMAND:
        raise PhaseItemError(
            mavlink.MAV_MISSION_UNSUPPORTED,
            f"command {item.command} is not a phase (expected {PHASE_COMMAND} MAV_CMD_USER_2)",
        )
    kind_value = _finite(item.param1, 1)
    if kind_value != int(kind_value) or int(kind_value) not in PHASE_CLASSES:
        raise PhaseItemError(
            _invalid(1), f"unknown phase kind {kind_value:g} (expected 1..{max(PHASE_CLASSES)})"
        )
    cls = PHASE_CLASSES[PhaseKind(int(kind_value))]
    expected_frame = FRAME_POSITION if cls is Stage else FRAME_NONE
    if item.frame != expected_frame:
        raise PhaseItemError(
            mavlink.MAV_MISSION_UNSUPPORTED_FRAME,
            f"{cls.kind.name} needs frame {expected_frame}, got {item.frame}",
        )
    if cls is not Stage:
        if cls is not Dock and item.x != 0:
            raise PhaseItemError(_invalid(5), f"{cls.kind.name} takes x = 0")
        if item.y != 0:
            raise PhaseItemError(_invalid(6), f"{cls.kind.name} takes y = 0")
    if item.autocontinue not in (0, 1):
        raise PhaseItemError(mavlink.MAV_MISSION_INVALID, "autocontinue must be 0 or 1")
    timeout = _finite(item.param4, 4)
    if not 0.0 <= timeout <= MAX_TIMEOUT_S:
        raise PhaseItemError(_invalid(4), f"timeout {timeout:g} s not in 0..3600")
    common = {"timeout_s": timeout, "barrier": item.autocontinue == 0}
    return cls._from_fields(item, common)


def describe(phase: Phase) -> str:
    """One short line for logs and STATUSTEXT, e.g. "DOCK(tag_module=2, tag_face=back, ...)"."""
    parts = []
    for f in fields(phase):
        if f.name in ("timeout_s", "barrier"):
            continue
        value = getattr(phase, f.name)
        parts.append(f"{f.name}={value.value if isinstance(value, Face) else value}")
    return f"{phase.kind.name}({', '.join(parts)})" if parts else phase.kind.name


# ---------------------------------------------------------------- field checks

_PARAM_RESULTS = {
    1: mavlink.MAV_MISSION_INVALID_PARAM1,
    2: mavlink.MAV_MISSION_INVALID_PARAM2,
    3: mavlink.MAV_MISSION_INVALID_PARAM3,
    4: mavlink.MAV_MISSION_INVALID_PARAM4,
    5: mavlink.MAV_MISSION_INVALID_PARAM5_X,
    6: mavlink.MAV_MISSION_INVALID_PARAM6_Y,
    7: mavlink.MAV_MISSION_INVALID_PARAM7,
}


def _invalid(param: int) -> int:
    return _PARAM_RESULTS[param]


def _finite(value: float, param: int) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise PhaseItemError(_invalid(param), f"param{param} is not a finite number")
    return value


def _altitude(z: float) -> float:
    altitude = _finite(z, 7)
    if not 0.3 <= altitude <= MAX_ALTITUDE_M:
        raise PhaseItemError(_invalid(7), f"altitude {altitude:g} m not in 0.3..{MAX_ALTITUDE_M:g}")
    return altitude


def _integer(value: float, param: int, what: str) -> int:
    value = _finite(value, param)
    if value != int(value):
        raise PhaseItemError(_invalid(param), f"{what} {value:g} is not an integer")
    return int(value)


def _module_id(value: float, param: int, what: str) -> int:
    module = _integer(value, param, what)
    if not 1 <= module <= MAX_MODULE_ID:
        raise PhaseItemError(_invalid(param), f"{what} {module} not in 1..{MAX_MODULE_ID}")
    return module


def _face(value: float, param: int, what: str) -> Face:
    code = _integer(value, param, what)
    if code not in FACE_BY_CODE:
        raise PhaseItemError(
            _invalid(param), f"{what} code {code} unknown (1 left, 2 right, 3 back, 4 front)"
        )
    return FACE_BY_CODE[code]


# ---------------------------------------------------------------- status (HEARTBEAT, DOCK_ST)


class AgentStatus(IntEnum):
    """What the agent is doing; bits 16-23 of its HEARTBEAT custom_mode."""

    IDLE = 0  # no mission
    WAITING = 1  # phases before `seq` done; waiting (hovering) for the start of `seq`
    RUNNING = 2  # executing phase `seq`
    DONE = 3  # every phase done
    FAILED = 4  # phase `seq` failed (timeout, repeated docking failure): holding
    HELD = 5  # holding on the ground station's command; phase `seq` interrupted
    LANDING = 6  # landing (LAND command, abort, or fatal error)
    PASSIVE = 7  # like WAITING, but riding in a structure another master commands


class DockState(IntEnum):
    """The docking controller's state; NAMED_VALUE_INT "DOCK_ST", bits 24-31 of custom_mode."""

    IDLE = 0
    SEARCH = 1  # tag not in view: approaching/turning by GPS to bring it into view
    ALIGN = 2  # tag tracked: zeroing lateral, vertical and yaw errors at stand-off
    APPROACH = 3  # closing the gap, speed falling with distance
    FINAL = 4  # last centimetres, slower than the magnets' capture speed
    CONTACT = 5  # at the face, waiting for the latch to report
    BACKOFF = 6  # tag lost: backing off along the approach line to reacquire
    DOCKED = 7  # latch confirmed
    FAILED = 8  # gave up after max attempts / timeout
    HOLD = 9  # tag tracked, held at the DOCK's hold gap until the ground station clears us


NO_SEQ = 0xFF


@dataclass(frozen=True)
class ModeWord:
    """The agent HEARTBEAT's custom_mode: bits 0-7 seq (255 = none), 8-15 phase kind
    (0 = none), 16-23 AgentStatus, 24-31 DockState."""

    seq: int
    kind: int
    status: AgentStatus
    dock: DockState

    def encode(self) -> int:
        return (
            (self.seq & 0xFF)
            | (self.kind & 0xFF) << 8
            | (int(self.status) & 0xFF) << 16
            | (int(self.dock) & 0xFF) << 24
        )

    @classmethod
    def decode(cls, custom_mode: int) -> ModeWord:
        return cls(
            seq=custom_mode & 0xFF,
            kind=(custom_mode >> 8) & 0xFF,
            status=AgentStatus((custom_mode >> 16) & 0xFF),
            dock=DockState((custom_mode >> 24) & 0xFF),
        )

    def completed(self, seq: int) -> bool:
        """True if phase `seq` is known complete from this word (the barrier test)."""
        if self.seq == NO_SEQ:
            return False
        if self.status is AgentStatus.DONE:
            return seq <= self.seq
        return seq < self.seq


# Names of the docking telemetry (NAMED_VALUE_* / DEBUG_VECT, all printed by MAVProxy).
DOCK_STATE_NAME = "DOCK_ST"  # NAMED_VALUE_INT: DockState
DOCK_TRY_NAME = "DOCK_TRY"  # NAMED_VALUE_INT: attempts started in this DOCK phase
DOCK_ERR_NAME = "DOCK_ERR"  # DEBUG_VECT: x lateral (m, + = tag right of the axis), y vertical
#                             (m, + = tag above), z distance along the optical axis (m)
DOCK_YAW_NAME = "DOCK_YAW"  # NAMED_VALUE_FLOAT: relative yaw to the tag face (deg)
# The latch on each face (NAMED_VALUE_INT, 1 Hz): the module latched there, 0 = open. The
# ground station reads the structure flying now from these (gcs/flying_structure.py).
LATCH_NAMES: dict[Face, str] = {face: face.latch_name for face in FACE_ORDER}


# ---------------------------------------------------------------- position helpers

EARTH_RADIUS_M = 6_378_137.0


def offset_to_global(
    origin_lat_deg: float, origin_lon_deg: float, east_m: float, north_m: float
) -> tuple[float, float]:
    """Latitude/longitude of a point east/north of an origin (flat earth; fine over kilometres)."""
    lat = origin_lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = origin_lon_deg + math.degrees(
        east_m / (EARTH_RADIUS_M * math.cos(math.radians(origin_lat_deg)))
    )
    return lat, lon


def global_to_offset(
    origin_lat_deg: float, origin_lon_deg: float, lat_deg: float, lon_deg: float
) -> tuple[float, float]:
    """(east, north) metres of a point from an origin; the inverse of offset_to_global."""
    north = math.radians(lat_deg - origin_lat_deg) * EARTH_RADIUS_M
    east = (
        math.radians(lon_deg - origin_lon_deg)
        * EARTH_RADIUS_M
        * math.cos(math.radians(origin_lat_deg))
    )
    return east, north


def enu_yaw_to_heading_deg(yaw_rad: float) -> float:
    """World ENU yaw (0 = east, counter-clockwise) to a compass heading (0 = north, clockwise)."""
    return (90.0 - math.degrees(yaw_rad)) % 360.0


def heading_deg_to_enu_yaw(heading_deg: float) -> float:
    return math.radians(90.0 - heading_deg)
