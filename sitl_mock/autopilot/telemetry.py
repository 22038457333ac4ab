"""Telemetry: the message streams of each link, their rates, and the vehicle-state messages.

Each link streams PX4's default set at PX4's default rates for its kind (offboard API or ground
station); SET_MESSAGE_INTERVAL changes a rate per link. Streams run on wall time (a client
protocol: clients size their buffers and link-loss timeouts for wall-clock rates, and at
`--speed max` sim-time rates would flood them); the messages' timestamps are sim time.
Messages that belong to a service (MISSION_CURRENT, the echoed POSITION_TARGET_LOCAL_NED) are
built by that service; this module schedules them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.autopilot.frames import yaw_enu_to_ned
from sitl_mock.autopilot.navigator import Task
from sitl_mock.autopilot.sensors import Attitude
from sitl_mock.autopilot.wire import base_mode_flags
from sitl_mock.links import UdpLink

if TYPE_CHECKING:
    from sitl_mock.autopilot.vehicle import Autopilot

Message = mavlink.MAVLink_message

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # "v1.14.0 release"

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


@dataclass
class PendingSend:
    due: float
    link: UdpLink
    message: Message


class Telemetry:
    """Sends each link's due streams and the messages queued for later (`send_later`)."""

    def __init__(self, vehicle: Autopilot) -> None:
        self.vehicle = vehicle
        self.attitude = Attitude(vehicle.world, vehicle.vid)
        self._pending: list[PendingSend] = []
        # Every message a client may stream or request, by id.
        self.builders: dict[int, Callable[[], Message | None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: vehicle.mission.current_message,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: (
                vehicle.offboard.position_target_message
            ),
        }

    # --- scheduling --------------------------------------------------------------------------

    def send_later(self, due: float, link: UdpLink, message: Message) -> None:
        """Send `message` on `link` once wall time reaches `due`."""
        self._pending.append(PendingSend(due, link, message))

    def tick(self, now: float) -> None:
        """Queue what is due on every link (the vehicle flushes)."""
        if self._pending:
            self._send_pending(now)
        for state in self.vehicle.links:
            for msg_id in state.streams.due(now):
                quiet = state.lazy and not state.link.peer_heard
                if quiet and msg_id != mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                    continue
                message = self.builders[msg_id]()
                if message is not None:
                    state.link.send(message)

    def next_due(self) -> float:
        due = min((s.streams.next_due for s in self.vehicle.links), default=math.inf)
        if self._pending:
            due = min(due, min(p.due for p in self._pending))
        return due

    def _send_pending(self, now: float) -> None:
        still = []
        for pending in self._pending:
            if pending.due <= now:
                pending.link.send(pending.message)
            else:
                still.append(pending)
        self._pending = still

    # --- message builders --------------------------------------------------------------------

    def _heartbeat(self) -> Message:
        vehicle = self.vehicle
        status = mavlink.MAV_STATE_ACTIVE if vehicle.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            base_mode_flags(vehicle.mode, vehicle.armed),
            vehicle.mode.custom_mode,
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
        vehicle = self.vehicle
        health = sensors
        est = vehicle.estimate()
        if est.fix_type < 3:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if vehicle.commander.prearm_failure() is not None:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        millivolts, centiamps, percent = vehicle.battery.readings(vehicle.armed)
        return mavlink.MAVLink_sys_status_message(
            sensors, sensors, health, 200, millivolts, centiamps, percent, 0, 0, 0, 0, 0, 0
        )

    def _battery_status(self) -> Message:
        battery = self.vehicle.battery
        millivolts, centiamps, percent = battery.readings(self.vehicle.armed)
        cells = [millivolts // 4] * 4 + [65535] * 6
        return mavlink.MAVLink_battery_status_message(
            0,
            mavlink.MAV_BATTERY_FUNCTION_ALL,
            mavlink.MAV_BATTERY_TYPE_LIPO,
            32767,
            cells,
            centiamps,
            battery.consumed_mah(),
            -1,
            percent,
            0,
            mavlink.MAV_BATTERY_CHARGE_STATE_OK,
            [0, 0, 0, 0],
            0,
            0,
        )

    def landed_state(self) -> int:
        vehicle = self.vehicle
        if vehicle.landed():
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        task = vehicle.navigator.task
        if task is Task.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if task is Task.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _extended_sys_state(self) -> Message:
        return mavlink.MAVLink_extended_sys_state_message(
            mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state()
        )

    def _global_position_int(self) -> Message | None:
        vehicle = self.vehicle
        est = vehicle.estimate()
        if est.fix_type < 2:
            return None
        home_alt = vehicle.home.alt_m if vehicle.home else est.alt_m
        heading = math.degrees(yaw_enu_to_ned(est.yaw)) % 360.0
        return mavlink.MAVLink_global_position_int_message(
            vehicle.time_boot_ms,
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
        vehicle = self.vehicle
        if vehicle.home is None:
            return None
        est = vehicle.estimate()
        north, east, down = vehicle.to_local_ned(est.x, est.y, est.z)
        return mavlink.MAVLink_local_position_ned_message(
            vehicle.time_boot_ms, north, east, down, est.vy, est.vx, -est.vz
        )

    def _attitude(self) -> Message:
        vehicle = self.vehicle
        est = vehicle.estimate()
        self.attitude.update(vehicle.armed)
        roll, pitch = self.attitude.tilt
        return mavlink.MAVLink_attitude_message(
            vehicle.time_boot_ms,
            roll,
            pitch,
            yaw_enu_to_ned(est.yaw),
            0.0,
            0.0,
            -self.attitude.yaw_rate,
        )

    def _gps_raw_int(self) -> Message:
        vehicle = self.vehicle
        est = vehicle.estimate()
        speed = math.hypot(est.vx, est.vy)
        course = math.degrees(math.atan2(est.vx, est.vy)) % 360.0 if speed > 0.2 else 0.0
        return mavlink.MAVLink_gps_raw_int_message(
            int(vehicle.world.t * 1e6),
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
        home = self.vehicle.home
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
            int(self.vehicle.world.t * 1e6),
        )

    def autopilot_version(self) -> Message:
        uid = 0x4D51_0000_0000_0000 | self.vehicle.vid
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


def _clamp16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


def _clamp_u16(value: float) -> int:
    return max(0, min(65535, round(value)))
