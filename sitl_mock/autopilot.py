"""One simulated vehicle's autopilot: a PX4-like commander, navigator and MAVLink interface.

Each `Autopilot` owns its MAVLink links (offboard API link and ground-station link), keeps PX4's
flight modes and arming state, executes commands, missions and offboard setpoints by sending
`MotionTarget`s to the shared `World`, and streams PX4's telemetry. Everything it reports about
position comes from `World.estimate()` (GPS-based, noisy), never from the truth.

Frames: the world is ENU; MAVLink local frames are NED with the origin at this vehicle's home
(its first GPS position), like PX4 multi-vehicle SITL. Client-protocol timers (offboard loss,
GCS link loss, mission retransmission) run on wall time because clients are wall-time programs;
vehicle behaviour (auto-disarm, waypoint hold times, telemetry timestamps) runs on sim time.
"""

from __future__ import annotations

import math
import random
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.gps import geodetic_to_enu
from sitl_mock.links import AUTOPILOT_COMPONENT, UdpLink
from sitl_mock.params import ParamStore
from sitl_mock.world import Estimate, MotionTarget

if TYPE_CHECKING:
    from sitl_mock.world import World

Message = mavlink.MAVLink_message
Vec3 = tuple[float, float, float]

UNDOCK_COMMAND = mavlink.MAV_CMD_USER_1  # param1: face 0 front, 1 left, 2 back, 3 right
UNDOCK_FACES = ("front", "left", "back", "right")  # param2 = 1: partial (one latch of a cut)
TAKE_COMMAND = mavlink.MAV_CMD_USER_4  # this vehicle becomes its structure's master

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # "v1.14.0 release"
MISSION_MAX_ITEMS = 1000
MISSION_REREQUEST_S = 0.25  # PX4's retransmission timeout
MISSION_MAX_RETRIES = 10
MISSION_FINAL_ACK_REPEATS = 3
MISSION_FINAL_ACK_SPACING_S = 0.1
SUPPORTED_MISSION_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_MISSION,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
}
GRAVITY = 9.81
ARRIVE_RADIUS_M = 0.3  # switch from velocity steering to a position setpoint inside this
STEER_GAIN = 1.0  # 1/s: commanded speed per metre of error, before saturation
ESTIMATE_MAX_AGE_S = 0.01  # GPS fixes come at 5 Hz: a 10 ms old estimate is as good as new
BATTERY_DRAIN_PER_S = 0.001  # armed; PX4 SITL's battery also stops at a floor
BATTERY_FLOOR = 0.5
MIN_SATELLITES = 6
STATUSTEXT_MAX_BYTES = 200


class Mode(Enum):
    """PX4 flight modes as (main mode, sub mode) of custom_mode = main << 16 | sub << 24."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> Mode | None:
        if main == 4 and sub == 0:
            return None
        for mode in cls:
            if mode.value == (main, sub) or (mode.value[0] == main and main != 4):
                return mode
        return None


_MANUAL_LIKE = {Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL}


def _base_mode_flags(mode: Mode, armed: bool) -> int:
    flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if mode in _MANUAL_LIKE:
        flags |= (
            mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        )
    else:
        flags |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if mode is not Mode.OFFBOARD:
            flags |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    if mode is Mode.POSCTL:
        flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    return flags


def yaw_enu_to_ned(yaw: float) -> float:
    """ENU yaw (0 = east, counter-clockwise) to NED heading (0 = north, clockwise), in (-pi, pi]."""
    return math.atan2(math.cos(yaw), math.sin(yaw))


def yaw_ned_to_enu(heading: float) -> float:
    return math.atan2(math.cos(heading), math.sin(heading))


# ---------------------------------------------------------------------------------------------
# Telemetry streams per link.

# Default rates (Hz) as PX4 configures its "onboard" (offboard API) and "normal" (GCS) links.
OFFBOARD_LINK_RATES: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 30.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
GCS_LINK_RATES: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 2.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
MAX_STREAM_RATE_HZ = 200.0


@dataclass
class Stream:
    interval: float  # wall seconds
    default_interval: float
    next_due: float


class StreamTable:
    """Which messages a link streams, and when each is due next (wall time)."""

    def __init__(self, rates: dict[int, float], now: float, phase: float) -> None:
        self.streams: dict[int, Stream] = {}
        for msg_id, hz in rates.items():
            interval = 1.0 / hz
            self.streams[msg_id] = Stream(interval, interval, now + phase * interval)
        self.next_due = min(s.next_due for s in self.streams.values())

    def set_interval(self, msg_id: int, interval_us: float, now: float) -> None:
        """interval_us: -1 stop, 0 default, else microseconds (clamped to MAX_STREAM_RATE_HZ)."""
        stream = self.streams.get(msg_id)
        if interval_us == -1:
            if stream is not None:
                stream.interval = math.inf
        else:
            default = stream.default_interval if stream else math.inf
            interval = (
                default if interval_us == 0 else max(interval_us / 1e6, 1 / MAX_STREAM_RATE_HZ)
            )
            if stream is None:
                self.streams[msg_id] = Stream(interval, math.inf, now)
            else:
                stream.interval = interval
                stream.next_due = min(stream.next_due, now + interval)
        self.next_due = min(s.next_due for s in self.streams.values())

    def interval_us(self, msg_id: int) -> int:
        stream = self.streams.get(msg_id)
        if stream is None or math.isinf(stream.interval):
            return -1
        return int(stream.interval * 1e6)

    def due(self, now: float) -> list[int]:
        if now < self.next_due:
            return []
        ready = []
        for msg_id, stream in self.streams.items():
            if now >= stream.next_due:
                ready.append(msg_id)
                stream.next_due += stream.interval
                if stream.next_due < now:  # fell behind (loaded CPU): skip, don't burst
                    stream.next_due = now + stream.interval
        self.next_due = min(s.next_due for s in self.streams.values())
        return ready


@dataclass
class LinkState:
    link: UdpLink
    streams: StreamTable
    lazy: bool = False  # stream only HEARTBEAT until the peer has spoken (light mode)


# ---------------------------------------------------------------------------------------------
# Mission storage and the upload transfer.


@dataclass
class MissionUpload:
    link: UdpLink
    partner: tuple[int, int]
    count: int
    items: list[dict[str, Any]] = field(default_factory=list)
    last_request: float = 0.0
    retries: int = 0


@dataclass
class PendingSend:
    due: float
    link: UdpLink
    message: Message


_ITEM_FIELDS = ("frame", "command", "current", "autocontinue", "param1", "param2", "param3")
_ITEM_FIELDS += ("param4", "x", "y", "z")


class Task(Enum):
    """What the navigator is doing inside the current mode."""

    IDLE = "idle"  # on the ground, motors at idle or off
    HOLD = "hold"
    TAKEOFF = "takeoff"
    GOTO = "goto"
    LAND = "land"
    RTL_CLIMB = "rtl_climb"
    RTL_RETURN = "rtl_return"
    OFFBOARD = "offboard"


# ---------------------------------------------------------------------------------------------


class Autopilot:
    """PX4-like autopilot of vehicle `vid` (world id) speaking as MAVLink system `system_id`."""

    def __init__(
        self,
        vid: int,
        system_id: int,
        world: World,
        offboard_link: UdpLink | None,
        gcs_link: UdpLink | None,
        *,
        now: float,
        light: bool = False,
        rng: random.Random | None = None,
    ) -> None:
        self.vid = vid
        self.system_id = system_id
        self.world = world
        self.params = ParamStore({"MAV_SYS_ID": system_id})
        rng = rng or random.Random(vid)
        self.links: list[LinkState] = []
        if offboard_link is not None:
            rates = OFFBOARD_LINK_RATES
            self.links.append(
                LinkState(offboard_link, StreamTable(rates, now, rng.random()), light)
            )
        if gcs_link is not None:
            self.links.append(LinkState(gcs_link, StreamTable(GCS_LINK_RATES, now, rng.random())))
        self.mode = Mode.AUTO_LOITER  # PX4 without RC boots in Hold
        self.armed = False
        self.task = Task.IDLE
        self.target: Vec3 = (0.0, 0.0, 0.0)  # ENU, estimate frame
        self.yaw_target: float | None = None
        self.speed_override: float | None = None  # DO_CHANGE_SPEED / reposition speed
        self.home: Estimate | None = None
        self.battery = 1.0
        self.mission: list[dict[str, Any]] = []
        self.mission_current = 0
        self.mission_done = False
        self._mission_hold_until: float | None = None
        self._mission_reached_sent = -1
        self._upload: MissionUpload | None = None
        self._pending: list[PendingSend] = []
        self._offboard_sp: MotionTarget | None = None
        self._offboard_last = -math.inf  # wall time of the last setpoint
        self._gcs_last_heartbeat: float | None = None
        self._dll_failsafe = False
        self._armed_at_sim = 0.0
        self._landed_since_sim: float | None = None
        self._has_flown = False
        self._estimate_cache: tuple[float, Estimate] | None = None
        self._last_truth_v: Vec3 = (0.0, 0.0, 0.0)
        self._tilt = (0.0, 0.0)
        self._yaw_rate = 0.0
        self._last_yaw = 0.0
        self._last_sim_t = world.t
        self.errors = 0
        self._statustext_id = 0
        self._handlers: dict[str, Callable[[LinkState, Message, float], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_ITEM_INT": self._on_mission_item_int,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_REQUEST_INT": self._on_mission_request_int,
            "MISSION_REQUEST": self._on_mission_request_int,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_SET_CURRENT": self._on_mission_set_current,
            "MISSION_ACK": self._on_mission_ack,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
        }
        self._builders: dict[int, Callable[[], Message | None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current_msg,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target_msg,
        }
        self._idle_on_ground()

    # --- state helpers --------------------------------------------------------------------

    @property
    def time_boot_ms(self) -> int:
        return int(self.world.t * 1000) & 0xFFFFFFFF

    def estimate(self) -> Estimate:
        """The world's estimate, re-read when older than ESTIMATE_MAX_AGE_S of sim time."""
        t = self.world.t
        cache = self._estimate_cache
        if cache is None or not 0 <= t - cache[0] < ESTIMATE_MAX_AGE_S:
            cache = self._estimate_cache = (t, self.world.estimate(self.vid))
        return cache[1]

    def landed(self) -> bool:
        return self.world.landed(self.vid)

    def to_local_ned(self, x: float, y: float, z: float) -> Vec3:
        home = self.home or self.estimate()
        return (y - home.y, x - home.x, -(z - home.z))

    def from_local_ned(self, north: float, east: float, down: float) -> Vec3:
        home = self.home or self.estimate()
        return (home.x + east, home.y + north, home.z - down)

    def notify(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """STATUSTEXT on every link (PX4 sends its messages to all links).

        Texts over 50 bytes go out in chunks sharing a nonzero id (MAVLink 2 chunking)."""
        data = text.encode()[:STATUSTEXT_MAX_BYTES]
        chunks = [data[i : i + 50] for i in range(0, len(data), 50)] or [b""]
        text_id = 0
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
            text_id = self._statustext_id
        for seq, chunk in enumerate(chunks):
            message = mavlink.MAVLink_statustext_message(severity, chunk, text_id, seq)
            for state in self.links:
                state.link.send(message)

    def close(self) -> None:
        for state in self.links:
            state.link.close()

    # --- periodic work ---------------------------------------------------------------------

    def update(self, now: float, dt: float) -> None:
        """Called after physics steps: vehicle behaviour (sim time) and protocol timers (wall)."""
        if self.home is None:
            est = self.estimate()
            if est.fix_type >= 3:
                self.home = est
        if not self.armed and self._gcs_last_heartbeat is None and self._upload is None:
            return  # the common idle case, kept cheap for big fleets
        if self.armed:  # a disarmed vehicle on the ground has nothing to steer
            self._update_battery(dt)
            self._update_offboard_loss(now)
            self._update_navigation(self.estimate())
            self._update_auto_disarm()
        if self._gcs_last_heartbeat is not None:
            self._update_datalink_loss(now)
        if self._upload is not None:
            self._update_mission_upload(now)
        self.flush()

    def flush(self) -> None:
        """Send what the links have batched (PX4 also packs several messages per datagram)."""
        for state in self.links:
            state.link.flush()

    def tick_telemetry(self, now: float) -> None:
        if self._pending:
            self._flush_pending(now)
        for state in self.links:
            for msg_id in state.streams.due(now):
                quiet = state.lazy and not state.link.peer_heard
                if quiet and msg_id != mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                    continue
                message = self._builders[msg_id]()
                if message is not None:
                    state.link.send(message)
        self.flush()

    def next_due(self) -> float:
        due = min((s.streams.next_due for s in self.links), default=math.inf)
        if self._pending:
            due = min(due, min(p.due for p in self._pending))
        return due

    def _flush_pending(self, now: float) -> None:
        still = []
        for pending in self._pending:
            if pending.due <= now:
                pending.link.send(pending.message)
            else:
                still.append(pending)
        self._pending = still

    # --- incoming --------------------------------------------------------------------------

    def handle(self, state: LinkState, messages: list[Message], now: float) -> None:
        for message in messages:
            if not self._addressed_to_me(message):
                continue
            handler = self._handlers.get(message.get_type())
            if handler is None:
                continue
            try:
                handler(state, message, now)
            except Exception as error:  # one bad message must never stop the fleet
                self.errors += 1
                print(
                    f"modquad-sitl: vehicle {self.vid}: {message.get_type()} ignored: {error!r}",
                    file=sys.stderr,
                    flush=True,
                )
        self.flush()

    def _addressed_to_me(self, message: Message) -> bool:
        target_system = getattr(message, "target_system", 0)
        if target_system not in (0, self.system_id):
            return False
        target_component = getattr(message, "target_component", 0)
        return target_component in (0, AUTOPILOT_COMPONENT)

    def _on_heartbeat(self, state: LinkState, message: Message, now: float) -> None:
        if message.type == mavlink.MAV_TYPE_GCS:
            self._gcs_last_heartbeat = now
            if self._dll_failsafe:
                self._dll_failsafe = False
                self.notify("Data link regained")

    def _on_timesync(self, state: LinkState, message: Message, now: float) -> None:
        if message.tc1 == 0:  # a request: answer with our clock, echo theirs
            reply = mavlink.MAVLink_timesync_message(int(self.world.t * 1e9), message.ts1)
            state.link.send(reply)

    def _on_ping(self, state: LinkState, message: Message, now: float) -> None:
        if message.target_system == 0:  # a request (PX4 answers pings addressed to all)
            src = (message.get_srcSystem(), message.get_srcComponent())
            state.link.send(mavlink.MAVLink_ping_message(message.time_usec, message.seq, *src))

    # --- commands --------------------------------------------------------------------------

    def _on_command_long(self, state: LinkState, message: Message, now: float) -> None:
        m = message
        params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._run_command(state, message, m.command, params, False, now)

    def _on_command_int(self, state: LinkState, message: Message, now: float) -> None:
        m = message
        relative = m.frame in (
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        )
        is_global = relative or m.frame in (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL)
        lat = m.x / 1e7 if is_global else float(m.x)
        lon = m.y / 1e7 if is_global else float(m.y)
        params = (m.param1, m.param2, m.param3, m.param4, lat, lon, m.z)
        self._run_command(state, message, m.command, params, relative, now)

    def _run_command(
        self,
        state: LinkState,
        message: Message,
        command: int,
        p: tuple[float, ...],
        relative_alt: bool,
        now: float,
    ) -> None:
        handler = _COMMANDS.get(command)
        after: Message | None = None
        if handler is None:
            result, reason = mavlink.MAV_RESULT_UNSUPPORTED, None
        else:
            result, reason, after = handler(self, state, p, relative_alt, now)
        if reason:
            severity = (
                mavlink.MAV_SEVERITY_INFO
                if result == mavlink.MAV_RESULT_ACCEPTED
                else mavlink.MAV_SEVERITY_CRITICAL
            )
            self.notify(reason, severity)
        ack = mavlink.MAVLink_command_ack_message(
            command, result, 0, 0, message.get_srcSystem(), message.get_srcComponent()
        )
        state.link.send(ack)
        if after is not None:
            state.link.send(after)

    def _cmd_arm(self, state: LinkState, p: tuple[float, ...], rel: bool, now: float) -> Any:
        force = p[1] == 21196.0  # PX4's magic number for forced arm/disarm
        if p[0] == 1.0:
            return self._arm(now, force)
        if p[0] == 0.0:
            return self._disarm(force)
        return mavlink.MAV_RESULT_DENIED, f"Arm/disarm: param1 {p[0]:g} is not 0 or 1", None

    def prearm_failure(self) -> str | None:
        est = self.estimate()
        if self.params["COM_ARM_WO_GPS"] == 0 and (
            est.fix_type < 3 or est.satellites < MIN_SATELLITES
        ):
            return "Preflight Fail: no 3D GPS fix"
        if self.home is None:
            return "Preflight Fail: home position not set"
        if self.battery < self.params["BAT_LOW_THR"]:
            return "Preflight Fail: low battery"
        return None

    def _arm(self, now: float, force: bool) -> Any:
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED, None, None
        if not force:
            reason = self.prearm_failure()
            if reason is None and self.mode is Mode.OFFBOARD and not self._offboard_streaming(now):
                reason = "Arming denied: no offboard setpoints"
            if reason is None and self.mode is Mode.AUTO_MISSION and not self.mission:
                reason = "Arming denied: no valid mission"
            if reason:
                return mavlink.MAV_RESULT_DENIED, reason, None
        self.armed = True
        self.world.set_armed(self.vid, True)
        self._armed_at_sim = self.world.t
        self._has_flown = not self.landed()
        self._landed_since_sim = None
        self.battery = max(self.battery, BATTERY_FLOOR)
        self._enter_mode(self.mode)  # re-plan the current mode with motors running
        return mavlink.MAV_RESULT_ACCEPTED, "Armed by external command", None

    def _disarm(self, force: bool) -> Any:
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED, None, None
        if not force and not self.landed():
            return mavlink.MAV_RESULT_DENIED, "Disarming denied: not landed", None
        self._do_disarm("Disarmed by external command")
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _do_disarm(self, reason: str) -> None:
        self.armed = False
        self.world.set_armed(self.vid, False)
        self._idle_on_ground()
        if self.mode in (Mode.AUTO_LAND, Mode.AUTO_TAKEOFF, Mode.AUTO_RTL):
            self.mode = Mode.AUTO_LOITER
        self.notify(reason)

    def _cmd_takeoff(self, state: LinkState, p: tuple[float, ...], rel: bool, now: float) -> Any:
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED, "Takeoff denied: vehicle not armed", None
        assert self.home is not None  # armed implies a home
        altitude = p[6]
        if math.isnan(altitude):
            relative = self.params["MIS_TAKEOFF_ALT"]
        else:
            relative = altitude if rel else altitude - self.home.alt_m
        if not 0.0 < relative <= 1000.0:
            amsl = self.home.alt_m + relative
            return (
                mavlink.MAV_RESULT_DENIED,
                f"Takeoff denied: {amsl:.1f} m AMSL is not above home",
                None,
            )
        self._set_mode(Mode.AUTO_TAKEOFF)
        est = self.estimate()
        self.target = (est.x, est.y, self.home.z + relative)
        if not math.isnan(p[3]):
            self.yaw_target = yaw_ned_to_enu(math.radians(p[3]))
        self.task = Task.TAKEOFF
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_land(self, state: LinkState, p: tuple[float, ...], rel: bool, now: float) -> Any:
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED, "Land denied: vehicle not armed", None
        self._set_mode(Mode.AUTO_LAND)
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_rtl(self, state: LinkState, p: tuple[float, ...], rel: bool, now: float) -> Any:
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED, "Return denied: vehicle not armed", None
        self._set_mode(Mode.AUTO_RTL)
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_set_mode(self, state: LinkState, p: tuple[float, ...], rel: bool, now: float) -> Any:
        base, main, sub = _as_int(p[0]), _as_int(p[1]), _as_int(p[2], 0)
        if base < 0 or not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED, "Mode change needs CUSTOM_MODE_ENABLED", None
        mode = Mode.from_px4(main, sub)
        if mode is None:
            return mavlink.MAV_RESULT_DENIED, f"Unknown PX4 mode {main}/{sub}", None
        return self._request_mode(mode, now)

    def _request_mode(self, mode: Mode, now: float) -> Any:
        if mode is Mode.OFFBOARD and not self._offboard_streaming(now):
            return mavlink.MAV_RESULT_DENIED, "Switching to Offboard: no setpoints", None
        if mode in (Mode.AUTO_LAND, Mode.AUTO_RTL, Mode.AUTO_TAKEOFF) and not self.armed:
            return mavlink.MAV_RESULT_DENIED, f"Switching to {mode.name}: not armed", None
        if mode is Mode.AUTO_MISSION and not self.mission:
            return mavlink.MAV_RESULT_DENIED, "Switching to Mission: no valid mission", None
        if mode is Mode.AUTO_TAKEOFF and self.armed:
            return self._cmd_takeoff(self.links[0], (math.nan,) * 7, False, now)
        self._set_mode(mode)
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_mission_start(
        self, state: LinkState, p: tuple[float, ...], rel: bool, now: float
    ) -> Any:
        if not self.mission:
            return mavlink.MAV_RESULT_DENIED, "Mission start: no valid mission", None
        first = _as_int(p[0], 0)
        if 0 < first < len(self.mission):
            self.mission_current = first
        return self._request_mode(Mode.AUTO_MISSION, now)

    def _cmd_set_mission_current(
        self, state: LinkState, p: tuple[float, ...], rel: bool, now: float
    ) -> Any:
        seq = _as_int(p[0])
        if not 0 <= seq < len(self.mission):
            return mavlink.MAV_RESULT_DENIED, f"Mission item {seq} does not exist", None
        self._jump_to_item(seq)
        return mavlink.MAV_RESULT_ACCEPTED, None, self._mission_current_msg()

    def _cmd_reposition(self, state: LinkState, p: tuple[float, ...], rel: bool, now: float) -> Any:
        if not self.armed or self.landed():
            return mavlink.MAV_RESULT_DENIED, "Reposition denied: not flying", None
        assert self.home is not None
        est = self.estimate()
        lat, lon, alt = p[4], p[5], p[6]
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
            x, y = est.x, est.y
        elif abs(lat) > 90 or abs(lon) > 180:
            return mavlink.MAV_RESULT_DENIED, "Reposition: invalid latitude/longitude", None
        else:
            x, y, _ = geodetic_to_enu(lat, lon, 0.0, self.world.origin)
        if not math.isfinite(alt):
            z = est.z
        else:
            z = self.home.z + alt if rel else alt - self.world.origin[2]
        self._set_mode(Mode.AUTO_LOITER)
        self.speed_override = p[0] if p[0] > 0 else None
        if math.isfinite(p[3]):
            self.yaw_target = yaw_ned_to_enu(p[3])  # DO_REPOSITION's yaw is in radians
        self.target = (x, y, z)
        self.task = Task.GOTO
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_change_speed(
        self, state: LinkState, p: tuple[float, ...], rel: bool, now: float
    ) -> Any:
        speed = p[1]
        if speed == -1:
            self.speed_override = None
        elif 0 < speed <= self.params["MPC_XY_VEL_MAX"]:
            self.speed_override = speed
        else:
            return mavlink.MAV_RESULT_DENIED, f"Speed {speed:g} m/s out of range", None
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_message_interval(
        self, state: LinkState, p: tuple[float, ...], rel: bool, now: float
    ) -> Any:
        msg_id, interval = _as_int(p[0]), p[1]
        if msg_id not in self._builders or msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAV_RESULT_DENIED, None, None
        if interval < -1 or not math.isfinite(interval):
            return mavlink.MAV_RESULT_DENIED, None, None
        state.streams.set_interval(msg_id, interval, now)
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_get_message_interval(
        self, state: LinkState, p: tuple[float, ...], rel: bool, now: float
    ) -> Any:
        msg_id = _as_int(p[0])
        if not 0 <= msg_id <= 0xFFFF:  # MESSAGE_INTERVAL carries a uint16 id: no reply fits
            return mavlink.MAV_RESULT_DENIED, None, None
        reply = mavlink.MAVLink_message_interval_message(msg_id, state.streams.interval_us(msg_id))
        return mavlink.MAV_RESULT_ACCEPTED, None, reply

    def _cmd_request_message(
        self, state: LinkState, p: tuple[float, ...], rel: bool, now: float
    ) -> Any:
        builder = self._builders.get(_as_int(p[0]))
        message = builder() if builder else None
        if message is None:
            return mavlink.MAV_RESULT_UNSUPPORTED if builder is None else mavlink.MAV_RESULT_FAILED, None, None  # fmt: skip
        return mavlink.MAV_RESULT_ACCEPTED, None, message

    def _cmd_capabilities(
        self, state: LinkState, p: tuple[float, ...], rel: bool, now: float
    ) -> Any:
        return mavlink.MAV_RESULT_ACCEPTED, None, self._autopilot_version()

    def _cmd_undock(self, state: LinkState, p: tuple[float, ...], rel: bool, now: float) -> Any:
        face_index = p[0]
        if face_index not in (0.0, 1.0, 2.0, 3.0):
            return mavlink.MAV_RESULT_DENIED, f"Undock: face {face_index:g} is not 0..3", None
        face = UNDOCK_FACES[int(face_index)]
        if not self.world.undock(self.vid, face, partial=p[1] == 1.0):
            return mavlink.MAV_RESULT_DENIED, f"Undock: nothing docked on the {face} face", None
        return mavlink.MAV_RESULT_ACCEPTED, f"Undocked {face} face", None

    def _cmd_take_command(
        self, state: LinkState, p: tuple[float, ...], rel: bool, now: float
    ) -> Any:
        if not self.world.take_command(self.vid):
            return mavlink.MAV_RESULT_DENIED, "Take command: arm first (the structure flies)", None
        if self.mode is Mode.OFFBOARD and self._offboard_sp is not None:
            self.world.command(self.vid, self._offboard_sp)  # our stream flies it from now on
        elif self.task is Task.HOLD:
            self.yaw_target = None  # hold the structure where it is, not an old hold point
            self._hold_here()
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    # --- modes and navigation ----------------------------------------------------------------

    def _set_mode(self, mode: Mode) -> None:
        if mode is not self.mode:
            self.speed_override = None
        if self.mode is Mode.OFFBOARD and mode is not Mode.OFFBOARD:
            # Offboard set the heading: what follows holds the one the vehicle has now (PX4),
            # not a yaw target left from before (a stale takeoff heading turned a docked pair
            # 90 degrees when its master's agent left offboard).
            self.yaw_target = None
        self.mode = mode
        self._enter_mode(mode)

    def _enter_mode(self, mode: Mode) -> None:
        """Choose the navigator task for `mode` given the current flight state."""
        if not self.armed:
            self._idle_on_ground()
            return
        if mode is Mode.OFFBOARD:
            self.task = Task.OFFBOARD
            if self._offboard_sp is not None:
                self.world.command(self.vid, self._offboard_sp)
        elif mode is Mode.AUTO_LAND:
            est = self.estimate()
            self.target = (est.x, est.y, est.z)
            self.task = Task.LAND
        elif mode is Mode.AUTO_RTL:
            self.task = Task.RTL_CLIMB
        elif mode is Mode.AUTO_MISSION:
            self.mission_done = False
            self._mission_hold_until = None
            self._start_mission_item()
        elif mode is Mode.AUTO_TAKEOFF:
            pass  # set up by the takeoff command
        elif self.landed():
            self._idle_on_ground()
        else:
            self._hold_here()

    def _idle_on_ground(self) -> None:
        self.task = Task.IDLE
        self.world.command(self.vid, MotionTarget(position=None, velocity=(0.0, 0.0, 0.0), yaw=None, yaw_rate=0.0))  # fmt: skip

    def _hold_here(self) -> None:
        est = self.estimate()
        self._hold_at((est.x, est.y, est.z))

    def _hold_at(self, point: Vec3) -> None:
        self.task = Task.HOLD
        self.target = point
        yaw = self.yaw_target if self.yaw_target is not None else self.estimate().yaw
        self.yaw_target = yaw
        self.world.command(self.vid, MotionTarget(position=point, velocity=None, yaw=yaw, yaw_rate=None))  # fmt: skip

    def _cruise_speed(self) -> float:
        speed = self.speed_override or self.params["MPC_XY_CRUISE"]
        return min(speed, self.params["MPC_XY_VEL_MAX"])

    def _steer(self, target: Vec3, v_xy: float, v_up: float, v_down: float) -> bool:
        """Fly toward `target` (estimate frame) at bounded speed; True once within reach."""
        est = self.estimate()
        ex, ey, ez = target[0] - est.x, target[1] - est.y, target[2] - est.z
        yaw = self.yaw_target
        if math.sqrt(ex * ex + ey * ey + ez * ez) < ARRIVE_RADIUS_M:
            self.world.command(self.vid, MotionTarget(position=target, velocity=None, yaw=yaw, yaw_rate=None))  # fmt: skip
            return True
        vx, vy = STEER_GAIN * ex, STEER_GAIN * ey
        horizontal = math.hypot(vx, vy)
        if horizontal > v_xy > 0:
            vx, vy = vx * v_xy / horizontal, vy * v_xy / horizontal
        vz = max(-v_down, min(v_up, STEER_GAIN * ez))
        self.world.command(self.vid, MotionTarget(position=None, velocity=(vx, vy, vz), yaw=yaw, yaw_rate=None))  # fmt: skip
        return False

    def _update_navigation(self, est: Estimate) -> None:
        if not self.armed:
            return
        if not self.landed():
            self._has_flown = True
        task = self.task
        if task is Task.TAKEOFF:
            v_up = self.params["MPC_TKO_SPEED"]
            if self._steer(self.target, 1.0, v_up, v_up) or est.z >= self.target[2] - 0.2:
                self._takeoff_complete()
        elif task is Task.GOTO:
            v_z = self.params["MPC_Z_VEL_MAX_UP"]
            v_dn = self.params["MPC_Z_VEL_MAX_DN"]
            if self._steer(self.target, self._cruise_speed(), v_z, v_dn):
                self.task = Task.HOLD
        elif task is Task.LAND:
            self._update_land(est)
        elif task in (Task.RTL_CLIMB, Task.RTL_RETURN):
            self._update_rtl(est)
        if self.mode is Mode.AUTO_MISSION:
            self._update_mission(est)

    def _takeoff_complete(self) -> None:
        if self.mode is Mode.AUTO_TAKEOFF:
            self.mode = Mode.AUTO_LOITER  # PX4 holds after a takeoff
            self._hold_at(self.target)
        elif self.mode is Mode.AUTO_MISSION:
            self.task = Task.HOLD
            self._start_mission_item()

    def _update_land(self, est: Estimate) -> None:
        if self.landed() and self._has_flown:
            self._idle_on_ground()
            return
        # Horizontal: hold the landing point; vertical: descend at the landing speed.
        position = (self.target[0], self.target[1], math.nan)
        velocity = (math.nan, math.nan, -self.params["MPC_LAND_SPEED"])
        self.world.command(self.vid, MotionTarget(position=position, velocity=velocity, yaw=self.yaw_target, yaw_rate=None))  # fmt: skip

    def _update_rtl(self, est: Estimate) -> None:
        assert self.home is not None
        return_z = max(est.z, self.home.z + self.params["RTL_RETURN_ALT"])
        if self.task is Task.RTL_CLIMB:
            v_up = self.params["MPC_Z_VEL_MAX_UP"]
            if self._steer((est.x, est.y, return_z), 0.0, v_up, v_up) or est.z >= return_z - 0.3:
                self.task = Task.RTL_RETURN
                self.target = (self.home.x, self.home.y, est.z)
        elif self._steer(self.target, self._cruise_speed(), 1.0, 1.0):
            self.task = Task.LAND
            self.target = (self.home.x, self.home.y, est.z)

    def _update_auto_disarm(self) -> None:
        if not self.armed:
            return
        if not self.landed():
            self._landed_since_sim = None
            return
        t = self.world.t
        if self._landed_since_sim is None:
            self._landed_since_sim = t
        if self._has_flown:
            delay = self.params["COM_DISARM_LAND"]
            if delay >= 0 and t - self._landed_since_sim >= delay:
                self._do_disarm("Disarmed by landing")
        elif self.task is not Task.TAKEOFF:
            delay = self.params["COM_DISARM_PRFLT"]
            if delay >= 0 and t - self._armed_at_sim >= delay:
                self._do_disarm("Disarmed by auto preflight disarming")

    # --- mission execution -----------------------------------------------------------------

    def _jump_to_item(self, seq: int) -> None:
        self.mission_current = seq
        self.mission_done = False
        self._mission_hold_until = None
        if self.mode is Mode.AUTO_MISSION and self.armed:
            self._start_mission_item()

    def _item_position(self, item: dict[str, Any]) -> Vec3:
        est = self.estimate()
        assert self.home is not None
        frame = item["frame"]
        if item["x"] == 0 and item["y"] == 0:
            x, y = est.x, est.y
        else:
            x, y, _ = geodetic_to_enu(item["x"] / 1e7, item["y"] / 1e7, 0.0, self.world.origin)
        alt = item["z"]
        if not math.isfinite(alt):
            z = est.z
        elif frame in (
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        ):
            z = self.home.z + alt
        else:
            z = alt - self.world.origin[2]
        return x, y, z

    def _start_mission_item(self) -> None:
        """Set the navigator task for the current mission item."""
        if not self.armed or self.mission_current >= len(self.mission):
            return
        item = self.mission[self.mission_current]
        command = item["command"]
        est = self.estimate()
        assert self.home is not None
        flying_item = command in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF)
        if flying_item and self.landed():
            # PX4 takes off first when a mission starts on the ground.
            z = self._item_position(item)[2]
            if command == mavlink.MAV_CMD_NAV_WAYPOINT:
                z = max(z, self.home.z + self.params["MIS_TAKEOFF_ALT"])
            self.target = (est.x, est.y, z)
            self.task = Task.TAKEOFF
        elif command == mavlink.MAV_CMD_NAV_WAYPOINT:
            if math.isfinite(item["param4"]):
                self.yaw_target = yaw_ned_to_enu(math.radians(item["param4"]))
            self.target = self._item_position(item)
            self.task = Task.GOTO
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            self.target = (est.x, est.y, self._item_position(item)[2])
            self.task = Task.GOTO
        elif command == mavlink.MAV_CMD_NAV_LAND:
            x, y, _ = self._item_position(item)
            self.target = (x, y, est.z)
            self.task = Task.LAND
        elif command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.task = Task.RTL_CLIMB
        elif command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if item["param2"] > 0:
                self.speed_override = min(item["param2"], self.params["MPC_XY_VEL_MAX"])
            self._advance_mission()
        else:
            self._advance_mission()  # other DO_/condition items: accepted, not acted on

    def _update_mission(self, est: Estimate) -> None:
        if self.mission_done or self.mission_current >= len(self.mission):
            return
        if self.task is Task.TAKEOFF:
            return  # the takeoff before the first item; _takeoff_complete resumes the item
        item = self.mission[self.mission_current]
        command = item["command"]
        if command in (mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            if self.landed():
                self._report_reached()
                self.mission_done = True
            return
        if command not in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF):
            return
        target = self.target
        radius = item["param2"] if item["param2"] > 0 else self.params["NAV_ACC_RAD"]
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            reached = est.z >= target[2] - 0.5
        else:
            horizontal = math.hypot(target[0] - est.x, target[1] - est.y)
            reached = horizontal <= radius and abs(target[2] - est.z) <= max(1.0, radius / 2)
        if not reached:
            return
        if self._mission_hold_until is None:
            self._report_reached()
            hold = item["param1"] if command == mavlink.MAV_CMD_NAV_WAYPOINT else 0.0
            self._mission_hold_until = self.world.t + max(0.0, hold)
        if self.world.t >= self._mission_hold_until:
            self._mission_hold_until = None
            self._advance_mission()

    def _report_reached(self) -> None:
        if self._mission_reached_sent != self.mission_current:
            self._mission_reached_sent = self.mission_current
            for state in self.links:
                state.link.send(mavlink.MAVLink_mission_item_reached_message(self.mission_current))

    def _advance_mission(self) -> None:
        if self.mission_current + 1 >= len(self.mission):
            self.mission_done = True
            self.notify("Mission finished, loitering")
            self._hold_here()
            return
        self.mission_current += 1
        self._start_mission_item()

    # --- mission protocol --------------------------------------------------------------------

    def _mission_ack(self, state: LinkState, partner: tuple[int, int], result: int) -> Message:
        return mavlink.MAVLink_mission_ack_message(partner[0], partner[1], result, 0)

    def _on_mission_count(self, state: LinkState, message: Message, now: float) -> None:
        partner = (message.get_srcSystem(), message.get_srcComponent())
        if message.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            state.link.send(self._mission_ack(state, partner, mavlink.MAV_MISSION_UNSUPPORTED))
            return
        count = message.count
        if count > MISSION_MAX_ITEMS:
            state.link.send(self._mission_ack(state, partner, mavlink.MAV_MISSION_NO_SPACE))
            return
        if count == 0:
            self._store_mission([])
            state.link.send(self._mission_ack(state, partner, mavlink.MAV_MISSION_ACCEPTED))
            return
        self._upload = MissionUpload(state.link, partner, count, last_request=now)
        self._request_item(now)

    def _request_item(self, now: float) -> None:
        upload = self._upload
        assert upload is not None
        seq = len(upload.items)
        upload.link.send(mavlink.MAVLink_mission_request_int_message(*upload.partner, seq, 0))
        upload.last_request = now

    def _on_mission_item_int(self, state: LinkState, message: Message, now: float) -> None:
        upload = self._upload
        partner = (message.get_srcSystem(), message.get_srcComponent())
        if upload is None or upload.partner != partner or message.mission_type != 0:
            return  # stray or duplicate (e.g. a late retransmission): PX4 ignores it too
        expected = len(upload.items)
        if message.seq >= upload.count:
            ack = mavlink.MAV_MISSION_INVALID_SEQUENCE
            state.link.send(self._mission_ack(state, partner, ack))
            return
        if message.seq != expected:
            return  # out of order: the re-request timer asks again for `expected`
        if message.frame not in SUPPORTED_MISSION_FRAMES:
            self._upload = None
            ack = mavlink.MAV_MISSION_UNSUPPORTED_FRAME
            state.link.send(self._mission_ack(state, partner, ack))
            return
        upload.items.append({name: getattr(message, name) for name in _ITEM_FIELDS})
        upload.retries = 0
        if len(upload.items) < upload.count:
            self._request_item(now)
            return
        self._upload = None
        self._store_mission(upload.items)
        ack_message = self._mission_ack(state, partner, mavlink.MAV_MISSION_ACCEPTED)
        state.link.send(ack_message)
        # A lost final ACK reads as a failed upload to MAVSDK: repeat it, as PX4 effectively does.
        for i in range(1, MISSION_FINAL_ACK_REPEATS):
            due = now + i * MISSION_FINAL_ACK_SPACING_S
            self._pending.append(PendingSend(due, state.link, ack_message))

    def _update_mission_upload(self, now: float) -> None:
        upload = self._upload
        if upload is None or now - upload.last_request < MISSION_REREQUEST_S:
            return
        upload.retries += 1
        if upload.retries > MISSION_MAX_RETRIES:
            self._upload = None
            ack = self._mission_ack(self.links[0], upload.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED)  # fmt: skip
            upload.link.send(ack)
            return
        self._request_item(now)

    def _store_mission(self, items: list[dict[str, Any]]) -> None:
        self.mission = list(items)
        self.mission_current = 0
        self.mission_done = False
        self._mission_reached_sent = -1
        if self.mode is Mode.AUTO_MISSION and self.armed:
            if items:
                self._start_mission_item()
            else:
                self._set_mode(Mode.AUTO_LOITER)

    def _on_mission_request_list(self, state: LinkState, message: Message, now: float) -> None:
        partner = (message.get_srcSystem(), message.get_srcComponent())
        count = len(self.mission) if message.mission_type == 0 else 0
        state.link.send(
            mavlink.MAVLink_mission_count_message(*partner, count, message.mission_type)
        )

    def _on_mission_request_int(self, state: LinkState, message: Message, now: float) -> None:
        partner = (message.get_srcSystem(), message.get_srcComponent())
        if message.mission_type != 0 or not 0 <= message.seq < len(self.mission):
            ack = mavlink.MAV_MISSION_INVALID_SEQUENCE
            state.link.send(self._mission_ack(state, partner, ack))
            return
        item = self.mission[message.seq]
        fields = [item[name] for name in _ITEM_FIELDS]
        reply = mavlink.MAVLink_mission_item_int_message(*partner, message.seq, *fields, 0)
        state.link.send(reply)

    def _on_mission_ack(self, state: LinkState, message: Message, now: float) -> None:
        return  # end of a download; nothing to release

    def _on_mission_clear_all(self, state: LinkState, message: Message, now: float) -> None:
        partner = (message.get_srcSystem(), message.get_srcComponent())
        if message.mission_type not in (0, mavlink.MAV_MISSION_TYPE_ALL):
            state.link.send(self._mission_ack(state, partner, mavlink.MAV_MISSION_UNSUPPORTED))
            return
        self._upload = None
        self._store_mission([])
        state.link.send(self._mission_ack(state, partner, mavlink.MAV_MISSION_ACCEPTED))

    def _on_mission_set_current(self, state: LinkState, message: Message, now: float) -> None:
        if 0 <= message.seq < len(self.mission):
            self._jump_to_item(message.seq)
        state.link.send(self._mission_current_msg())

    # --- parameters --------------------------------------------------------------------------

    def _param_value(self, name: str) -> Message:
        params = self.params
        return mavlink.MAVLink_param_value_message(
            name.encode(), params.wire_value(name), params.kind(name), len(params), params.index_of(name)
        )  # fmt: skip

    def _on_param_request_list(self, state: LinkState, message: Message, now: float) -> None:
        for name in self.params.names():
            state.link.send(self._param_value(name))

    def _on_param_request_read(self, state: LinkState, message: Message, now: float) -> None:
        name = self.params.name_at(message.param_index) if message.param_index >= 0 else None
        if name is None:
            name = _param_name(message.param_id)
        if name in self.params.names():
            state.link.send(self._param_value(name))

    def _on_param_set(self, state: LinkState, message: Message, now: float) -> None:
        name = _param_name(message.param_id)
        if name not in self.params.names():
            return  # PX4 ignores unknown names (the client's read times out)
        refusal = self.params.set_from_wire(name, message.param_value, message.param_type)
        if refusal:
            self.notify(f"Param rejected: {refusal}", mavlink.MAV_SEVERITY_WARNING)
        # PX4 echoes the (possibly unchanged) value on all links.
        for link_state in self.links:
            link_state.link.send(self._param_value(name))

    # --- offboard ----------------------------------------------------------------------------

    def _offboard_streaming(self, now: float) -> bool:
        return now - self._offboard_last <= max(self.params["COM_OF_LOSS_T"], 0.5)

    def _on_position_target(self, state: LinkState, message: Message, now: float) -> None:
        target = self._decode_setpoint(message)
        if target is None:
            return
        self._offboard_sp = target
        self._offboard_last = now
        if self.mode is Mode.OFFBOARD and self.armed:
            self.world.command(self.vid, target)

    def _decode_setpoint(self, m: Message) -> MotionTarget | None:
        mask = m.type_mask
        frame = m.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            return None  # PX4 ignores other frames
        est = self.estimate()
        position = None
        if mask & 0b111 != 0b111:
            # Unset axes are NaN: the world holds them (mixed position/velocity setpoints).
            n, e, d = (
                v if not mask & bit and math.isfinite(v) else math.nan
                for v, bit in ((m.x, 1), (m.y, 2), (m.z, 4))
            )
            position = self.from_local_ned(n, e, d)
        velocity = None
        if mask & 0b111000 != 0b111000:
            vn, ve, vd = (
                v if not mask & bit and math.isfinite(v) else math.nan
                for v, bit in ((m.vx, 8), (m.vy, 16), (m.vz, 32))
            )
            if frame == mavlink.MAV_FRAME_BODY_NED:  # rotate by heading (PX4's BODY_NED)
                heading = yaw_enu_to_ned(est.yaw)
                vn, ve = (
                    vn * math.cos(heading) - ve * math.sin(heading),
                    vn * math.sin(heading) + ve * math.cos(heading),
                )
            velocity = (ve, vn, -vd)
        if position is None and velocity is None:
            return None  # acceleration/force-only setpoints are not simulated
        yaw = None
        if not mask & 1024 and math.isfinite(m.yaw):
            yaw = yaw_ned_to_enu(m.yaw)
        yaw_rate = None
        if not mask & 2048 and math.isfinite(m.yaw_rate):
            yaw_rate = -m.yaw_rate
        return MotionTarget(position=position, velocity=velocity, yaw=yaw, yaw_rate=yaw_rate)

    def _update_offboard_loss(self, now: float) -> None:
        if self.mode is not Mode.OFFBOARD or not self.armed:
            return
        timeout = self.params["COM_OF_LOSS_T"]
        if now - self._offboard_last <= timeout:
            return
        action = int(self.params["COM_OBL_RC_ACT"])
        self.notify("Failsafe activated: offboard signal lost", mavlink.MAV_SEVERITY_WARNING)
        self._failsafe(action_to_mode(action))

    def _failsafe(self, mode: Mode) -> None:
        if mode in (Mode.AUTO_LAND, Mode.AUTO_RTL) and self.landed():
            mode = Mode.AUTO_LOITER
        self._set_mode(mode)

    def _update_datalink_loss(self, now: float) -> None:
        action = int(self.params["NAV_DLL_ACT"])
        if action == 0 or self._gcs_last_heartbeat is None or self._dll_failsafe:
            return
        if now - self._gcs_last_heartbeat <= self.params["COM_DL_LOSS_T"]:
            return
        self._dll_failsafe = True
        if self.armed and not self.landed():
            self.notify("Failsafe activated: no connection to ground station", mavlink.MAV_SEVERITY_WARNING)  # fmt: skip
            mode = {1: Mode.AUTO_LOITER, 2: Mode.AUTO_RTL, 3: Mode.AUTO_LAND}.get(action, Mode.AUTO_RTL)  # fmt: skip
            self._failsafe(mode)

    # --- sensors the world does not model ----------------------------------------------------

    def _update_attitude(self) -> None:
        """Roll/pitch from the acceleration (a multirotor tilts to accelerate), yaw rate."""
        t = self.world.t
        dt = t - self._last_sim_t
        if dt <= 0:
            return
        if not self.armed and self.landed():
            self._tilt, self._yaw_rate, self._last_sim_t = (0.0, 0.0), 0.0, t
            return
        truth = self.world.truth(self.vid)
        self._yaw_rate = math.remainder(truth.yaw - self._last_yaw, math.tau) / dt
        self._last_yaw = truth.yaw
        v = (truth.vx, truth.vy, truth.vz)
        ax = (v[0] - self._last_truth_v[0]) / dt
        ay = (v[1] - self._last_truth_v[1]) / dt
        self._last_truth_v = v
        self._last_sim_t = t
        forward = ax * math.cos(truth.yaw) + ay * math.sin(truth.yaw)
        left = -ax * math.sin(truth.yaw) + ay * math.cos(truth.yaw)
        pitch = -math.atan2(forward, GRAVITY)  # nose down to accelerate forward (FRD pitch)
        roll = -math.atan2(left, GRAVITY)  # right side down to accelerate right
        alpha = min(1.0, dt / 0.1)
        self._tilt = (
            self._tilt[0] + alpha * (roll - self._tilt[0]),
            self._tilt[1] + alpha * (pitch - self._tilt[1]),
        )

    def _update_battery(self, dt: float) -> None:
        if self.armed:
            self.battery = max(BATTERY_FLOOR, self.battery - BATTERY_DRAIN_PER_S * dt)

    # --- telemetry builders ------------------------------------------------------------------

    def _heartbeat(self) -> Message:
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            _base_mode_flags(self.mode, self.armed),
            self.mode.custom_mode,
            status,
            3,
        )

    def _sys_status(self) -> Message:
        sensors = (
            mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS
            | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | mavlink.MAV_SYS_STATUS_AHRS
            | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
            | mavlink.MAV_SYS_STATUS_PREARM_CHECK
        )
        health = sensors
        est = self.estimate()
        if est.fix_type < 3:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if self.prearm_failure() is not None:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        millivolts, centiamps, percent = self._battery_readings()
        return mavlink.MAVLink_sys_status_message(
            sensors, sensors, health, 200, millivolts, centiamps, percent, 0, 0, 0, 0, 0, 0
        )

    def _battery_readings(self) -> tuple[int, int, int]:
        cell = 3.5 + 0.7 * self.battery  # 4S LiPo, linear enough for a mock
        current = 1500 if self.armed else 50  # centiamps
        return int(cell * 4 * 1000), current, round(self.battery * 100)

    def _battery_status(self) -> Message:
        millivolts, centiamps, percent = self._battery_readings()
        cells = [millivolts // 4] * 4 + [65535] * 6
        consumed = int((1.0 - self.battery) * 5000)  # mAh of a 5000 mAh pack
        return mavlink.MAVLink_battery_status_message(
            0,
            mavlink.MAV_BATTERY_FUNCTION_ALL,
            mavlink.MAV_BATTERY_TYPE_LIPO,
            32767,
            cells,
            centiamps,
            consumed,
            -1,
            percent,
            0,
            mavlink.MAV_BATTERY_CHARGE_STATE_OK,
            [0, 0, 0, 0],
            0,
            0,
        )

    def landed_state(self) -> int:
        if self.landed():
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.task is Task.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.task is Task.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _extended_sys_state(self) -> Message:
        return mavlink.MAVLink_extended_sys_state_message(
            mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state()
        )

    def _global_position_int(self) -> Message | None:
        est = self.estimate()
        if est.fix_type < 2:
            return None
        home_alt = self.home.alt_m if self.home else est.alt_m
        heading = math.degrees(yaw_enu_to_ned(est.yaw)) % 360.0
        return mavlink.MAVLink_global_position_int_message(
            self.time_boot_ms,
            round(est.lat_deg * 1e7),
            round(est.lon_deg * 1e7),
            round(est.alt_m * 1000),
            round((est.alt_m - home_alt) * 1000),
            _clamp16(est.vy * 100),
            _clamp16(est.vx * 100),
            _clamp16(-est.vz * 100),
            int(heading * 100) % 36000,
        )

    def _local_position_ned(self) -> Message | None:
        if self.home is None:
            return None
        est = self.estimate()
        north, east, down = self.to_local_ned(est.x, est.y, est.z)
        return mavlink.MAVLink_local_position_ned_message(
            self.time_boot_ms, north, east, down, est.vy, est.vx, -est.vz
        )

    def _attitude(self) -> Message:
        est = self.estimate()
        self._update_attitude()
        roll, pitch = self._tilt
        return mavlink.MAVLink_attitude_message(
            self.time_boot_ms, roll, pitch, yaw_enu_to_ned(est.yaw), 0.0, 0.0, -self._yaw_rate
        )

    def _gps_raw_int(self) -> Message:
        est = self.estimate()
        speed = math.hypot(est.vx, est.vy)
        course = math.degrees(math.atan2(est.vx, est.vy)) % 360.0 if speed > 0.2 else 0.0
        return mavlink.MAVLink_gps_raw_int_message(
            int(self.world.t * 1e6),
            est.fix_type,
            round(est.lat_deg * 1e7),
            round(est.lon_deg * 1e7),
            round(est.alt_m * 1000),
            _clamp_u16(est.eph_m * 100),
            _clamp_u16(est.epv_m * 100),
            _clamp_u16(speed * 100),
            int(course * 100) % 36000,
            est.satellites,
            round(est.alt_m * 1000),
            int(est.eph_m * 1000),
            int(est.epv_m * 1000),
            100,
            0,
            0,
        )

    def _home_position(self) -> Message | None:
        home = self.home
        if home is None:
            return None
        return mavlink.MAVLink_home_position_message(
            round(home.lat_deg * 1e7),
            round(home.lon_deg * 1e7),
            round(home.alt_m * 1000),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(self.world.t * 1e6),
        )

    def _mission_current_msg(self) -> Message:
        if not self.mission:
            state = mavlink.MISSION_STATE_NO_MISSION
        elif self.mission_done:
            state = mavlink.MISSION_STATE_COMPLETE
        elif self.mode is Mode.AUTO_MISSION:
            state = mavlink.MISSION_STATE_ACTIVE
        elif self.mission_current > 0:
            state = mavlink.MISSION_STATE_PAUSED
        else:
            state = mavlink.MISSION_STATE_NOT_STARTED
        mode = 1 if self.mode is Mode.AUTO_MISSION else 0
        return mavlink.MAVLink_mission_current_message(
            self.mission_current, len(self.mission), state, mode
        )

    def _autopilot_version(self) -> Message:
        uid = 0x4D51_0000_0000_0000 | self.vid
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES,
            FLIGHT_SW_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0x26AC,  # vendor id (SITL)
            0x0011,
            uid,
            [0] * 18,
        )

    def _position_target_msg(self) -> Message | None:
        sp = self._offboard_sp
        if sp is None:
            return None
        position = self.to_local_ned(*sp.position) if sp.position else (0.0, 0.0, 0.0)
        velocity = (sp.velocity[1], sp.velocity[0], -sp.velocity[2]) if sp.velocity else (0.0, 0.0, 0.0)  # fmt: skip
        mask = (0 if sp.position else 0b111) | (0 if sp.velocity else 0b111000) | 0b111000000
        return mavlink.MAVLink_position_target_local_ned_message(
            self.time_boot_ms, mavlink.MAV_FRAME_LOCAL_NED, mask, *position, *velocity, 0, 0, 0,
            yaw_enu_to_ned(sp.yaw) if sp.yaw is not None else 0.0,
            -(sp.yaw_rate or 0.0),
        )  # fmt: skip


def action_to_mode(action: int) -> Mode:
    """COM_OBL_RC_ACT -> mode. Without RC, PX4 falls back from Position/Altitude/Manual to Hold."""
    return {3: Mode.AUTO_RTL, 4: Mode.AUTO_LAND, 6: Mode.AUTO_LAND, 7: Mode.AUTO_LAND}.get(
        action, Mode.AUTO_LOITER
    )


def _as_int(value: float, default: int = -1) -> int:
    """A command parameter as an int; NaN/inf (unset) give `default`."""
    return int(value) if math.isfinite(value) else default


def _param_name(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]


def _clamp16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


def _clamp_u16(value: float) -> int:
    return max(0, min(65535, round(value)))


_COMMANDS: dict[int, Callable[..., Any]] = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: Autopilot._cmd_arm,
    mavlink.MAV_CMD_NAV_TAKEOFF: Autopilot._cmd_takeoff,
    mavlink.MAV_CMD_NAV_LAND: Autopilot._cmd_land,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: Autopilot._cmd_rtl,
    mavlink.MAV_CMD_DO_SET_MODE: Autopilot._cmd_set_mode,
    mavlink.MAV_CMD_MISSION_START: Autopilot._cmd_mission_start,
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: Autopilot._cmd_set_mission_current,
    mavlink.MAV_CMD_DO_REPOSITION: Autopilot._cmd_reposition,
    mavlink.MAV_CMD_DO_CHANGE_SPEED: Autopilot._cmd_change_speed,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: Autopilot._cmd_message_interval,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: Autopilot._cmd_get_message_interval,
    mavlink.MAV_CMD_REQUEST_MESSAGE: Autopilot._cmd_request_message,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: Autopilot._cmd_capabilities,
    UNDOCK_COMMAND: Autopilot._cmd_undock,
    TAKE_COMMAND: Autopilot._cmd_take_command,
}
