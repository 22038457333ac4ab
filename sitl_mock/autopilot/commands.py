"""The commander: COMMAND_LONG / COMMAND_INT, arming, mode requests, TIMESYNC and PING.

Every command gets one COMMAND_ACK on the link it came from (MAV_RESULT_UNSUPPORTED when
unknown), a STATUSTEXT when PX4 would explain itself, and for some a reply message after the
ACK (MESSAGE_INTERVAL, a requested message, MISSION_CURRENT). A handler returns
(result, reason or None, reply or None).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.faces import Face
from sitl_mock.autopilot.frames import yaw_ned_to_enu
from sitl_mock.autopilot.navigator import Task
from sitl_mock.autopilot.wire import TAKE_COMMAND, UNDOCK_COMMAND, UNDOCK_PARTIAL, Mode
from sitl_mock.gps import geodetic_to_enu

if TYPE_CHECKING:
    from sitl_mock.autopilot.telemetry import LinkState
    from sitl_mock.autopilot.vehicle import Autopilot

Message = mavlink.MAVLink_message
Params = tuple[float, ...]

MIN_SATELLITES = 6
FORCE_MAGIC = 21196.0  # PX4's param2 for a forced arm/disarm


class Commander:
    """Runs the commands addressed to one vehicle; owns arming and the mode-change checks."""

    def __init__(self, vehicle: Autopilot) -> None:
        self.vehicle = vehicle

    # --- link-level requests -----------------------------------------------------------------

    def on_timesync(self, state: LinkState, message: Message, now: float) -> None:
        if message.tc1 == 0:  # a request: answer with our clock, echo theirs
            reply = mavlink.MAVLink_timesync_message(int(self.vehicle.world.t * 1e9), message.ts1)
            state.link.send(reply)

    def on_ping(self, state: LinkState, message: Message, now: float) -> None:
        if message.target_system == 0:  # a request (PX4 answers pings addressed to all)
            src = (message.get_srcSystem(), message.get_srcComponent())
            state.link.send(mavlink.MAVLink_ping_message(message.time_usec, message.seq, *src))

    # --- dispatch ----------------------------------------------------------------------------

    def on_command_long(self, state: LinkState, message: Message, now: float) -> None:
        m = message
        params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._run(state, message, m.command, params, False, now)

    def on_command_int(self, state: LinkState, message: Message, now: float) -> None:
        m = message
        relative = m.frame in (
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        )
        is_global = relative or m.frame in (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL)
        lat = m.x / 1e7 if is_global else float(m.x)
        lon = m.y / 1e7 if is_global else float(m.y)
        params = (m.param1, m.param2, m.param3, m.param4, lat, lon, m.z)
        self._run(state, message, m.command, params, relative, now)

    def _run(
        self,
        state: LinkState,
        message: Message,
        command: int,
        p: Params,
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
            self.vehicle.notify(reason, severity)
        ack = mavlink.MAVLink_command_ack_message(
            command, result, 0, 0, message.get_srcSystem(), message.get_srcComponent()
        )
        state.link.send(ack)
        if after is not None:
            state.link.send(after)

    # --- arming ------------------------------------------------------------------------------

    def _cmd_arm(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        force = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            return self._arm(now, force)
        if p[0] == 0.0:
            return self._disarm(force)
        return mavlink.MAV_RESULT_DENIED, f"Arm/disarm: param1 {p[0]:g} is not 0 or 1", None

    def prearm_failure(self) -> str | None:
        vehicle = self.vehicle
        est = vehicle.estimate()
        if vehicle.params["COM_ARM_WO_GPS"] == 0 and (
            est.fix_type < 3 or est.satellites < MIN_SATELLITES
        ):
            return "Preflight Fail: no 3D GPS fix"
        if vehicle.home is None:
            return "Preflight Fail: home position not set"
        if vehicle.battery.level < vehicle.params["BAT_LOW_THR"]:
            return "Preflight Fail: low battery"
        return None

    def _arm(self, now: float, force: bool) -> Any:
        vehicle = self.vehicle
        if vehicle.armed:
            return mavlink.MAV_RESULT_ACCEPTED, None, None
        if not force:
            reason = self.prearm_failure()
            mode = vehicle.mode
            if reason is None and mode is Mode.OFFBOARD and not vehicle.offboard.streaming(now):
                reason = "Arming denied: no offboard setpoints"
            if reason is None and mode is Mode.AUTO_MISSION and not vehicle.mission.items:
                reason = "Arming denied: no valid mission"
            if reason:
                return mavlink.MAV_RESULT_DENIED, reason, None
        vehicle.armed = True
        vehicle.world.set_armed(vehicle.vid, True)
        vehicle.navigator.on_armed()
        vehicle.battery.ensure_floor()
        vehicle.navigator.enter_mode(vehicle.mode)  # re-plan the current mode with motors running
        return mavlink.MAV_RESULT_ACCEPTED, "Armed by external command", None

    def _disarm(self, force: bool) -> Any:
        vehicle = self.vehicle
        if not vehicle.armed:
            return mavlink.MAV_RESULT_ACCEPTED, None, None
        if not force and not vehicle.landed():
            return mavlink.MAV_RESULT_DENIED, "Disarming denied: not landed", None
        self.disarm_now("Disarmed by external command")
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def disarm_now(self, reason: str) -> None:
        """Stop the motors and say why (a command or the navigator's auto-disarm)."""
        vehicle = self.vehicle
        vehicle.armed = False
        vehicle.world.set_armed(vehicle.vid, False)
        vehicle.navigator.idle_on_ground()
        if vehicle.mode in (Mode.AUTO_LAND, Mode.AUTO_TAKEOFF, Mode.AUTO_RTL):
            vehicle.mode = Mode.AUTO_LOITER
        vehicle.notify(reason)

    # --- navigation commands -----------------------------------------------------------------

    def _cmd_takeoff(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        vehicle = self.vehicle
        if not vehicle.armed:
            return mavlink.MAV_RESULT_DENIED, "Takeoff denied: vehicle not armed", None
        home = vehicle.home
        assert home is not None  # armed implies a home
        altitude = p[6]
        if math.isnan(altitude):
            relative = vehicle.params["MIS_TAKEOFF_ALT"]
        else:
            relative = altitude if rel else altitude - home.alt_m
        if not 0.0 < relative <= 1000.0:
            amsl = home.alt_m + relative
            return (
                mavlink.MAV_RESULT_DENIED,
                f"Takeoff denied: {amsl:.1f} m AMSL is not above home",
                None,
            )
        navigator = vehicle.navigator
        navigator.set_mode(Mode.AUTO_TAKEOFF)
        est = vehicle.estimate()
        if not math.isnan(p[3]):
            navigator.yaw_target = yaw_ned_to_enu(math.radians(p[3]))
        navigator.fly(Task.TAKEOFF, (est.x, est.y, home.z + relative))
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_land(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        if not self.vehicle.armed:
            return mavlink.MAV_RESULT_DENIED, "Land denied: vehicle not armed", None
        self.vehicle.navigator.set_mode(Mode.AUTO_LAND)
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_rtl(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        if not self.vehicle.armed:
            return mavlink.MAV_RESULT_DENIED, "Return denied: vehicle not armed", None
        self.vehicle.navigator.set_mode(Mode.AUTO_RTL)
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_set_mode(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        base, main, sub = _as_int(p[0]), _as_int(p[1]), _as_int(p[2], 0)
        if base < 0 or not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED, "Mode change needs CUSTOM_MODE_ENABLED", None
        mode = Mode.from_px4(main, sub)
        if mode is None:
            return mavlink.MAV_RESULT_DENIED, f"Unknown PX4 mode {main}/{sub}", None
        return self._request_mode(mode, now)

    def _request_mode(self, mode: Mode, now: float) -> Any:
        vehicle = self.vehicle
        if mode is Mode.OFFBOARD and not vehicle.offboard.streaming(now):
            return mavlink.MAV_RESULT_DENIED, "Switching to Offboard: no setpoints", None
        if mode in (Mode.AUTO_LAND, Mode.AUTO_RTL, Mode.AUTO_TAKEOFF) and not vehicle.armed:
            return mavlink.MAV_RESULT_DENIED, f"Switching to {mode.name}: not armed", None
        if mode is Mode.AUTO_MISSION and not vehicle.mission.items:
            return mavlink.MAV_RESULT_DENIED, "Switching to Mission: no valid mission", None
        if mode is Mode.AUTO_TAKEOFF and vehicle.armed:
            return self._cmd_takeoff(vehicle.links[0], (math.nan,) * 7, False, now)
        vehicle.navigator.set_mode(mode)
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_mission_start(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        mission = self.vehicle.mission
        if not mission.items:
            return mavlink.MAV_RESULT_DENIED, "Mission start: no valid mission", None
        first = _as_int(p[0], 0)
        if 0 < first < len(mission.items):
            mission.current = first
        return self._request_mode(Mode.AUTO_MISSION, now)

    def _cmd_set_mission_current(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        mission = self.vehicle.mission
        seq = _as_int(p[0])
        if not 0 <= seq < len(mission.items):
            return mavlink.MAV_RESULT_DENIED, f"Mission item {seq} does not exist", None
        mission.jump_to(seq)
        return mavlink.MAV_RESULT_ACCEPTED, None, mission.current_message()

    def _cmd_reposition(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        vehicle = self.vehicle
        if not vehicle.armed or vehicle.landed():
            return mavlink.MAV_RESULT_DENIED, "Reposition denied: not flying", None
        assert vehicle.home is not None
        est = vehicle.estimate()
        origin = vehicle.world.origin
        lat, lon, alt = p[4], p[5], p[6]
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
            x, y = est.x, est.y
        elif abs(lat) > 90 or abs(lon) > 180:
            return mavlink.MAV_RESULT_DENIED, "Reposition: invalid latitude/longitude", None
        else:
            x, y, _ = geodetic_to_enu(lat, lon, 0.0, origin)
        if not math.isfinite(alt):
            z = est.z
        elif rel:
            z = vehicle.home.z + alt
        else:
            z = alt - origin[2]
        navigator = vehicle.navigator
        navigator.set_mode(Mode.AUTO_LOITER)
        navigator.speed_override = p[0] if p[0] > 0 else None
        if math.isfinite(p[3]):
            navigator.yaw_target = yaw_ned_to_enu(p[3])  # DO_REPOSITION's yaw is in radians
        navigator.fly(Task.GOTO, (x, y, z))
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_change_speed(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        navigator = self.vehicle.navigator
        speed = p[1]
        if speed == -1:
            navigator.speed_override = None
        elif 0 < speed <= self.vehicle.params["MPC_XY_VEL_MAX"]:
            navigator.speed_override = speed
        else:
            return mavlink.MAV_RESULT_DENIED, f"Speed {speed:g} m/s out of range", None
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    # --- telemetry commands ------------------------------------------------------------------

    def _cmd_message_interval(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        msg_id, interval = _as_int(p[0]), p[1]
        builders = self.vehicle.telemetry.builders
        if msg_id not in builders or msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAV_RESULT_DENIED, None, None
        if interval < -1 or not math.isfinite(interval):
            return mavlink.MAV_RESULT_DENIED, None, None
        state.streams.set_interval(msg_id, interval, now)
        return mavlink.MAV_RESULT_ACCEPTED, None, None

    def _cmd_get_message_interval(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        msg_id = _as_int(p[0])
        if not 0 <= msg_id <= 0xFFFF:  # MESSAGE_INTERVAL carries a uint16 id: no reply fits
            return mavlink.MAV_RESULT_DENIED, None, None
        reply = mavlink.MAVLink_message_interval_message(msg_id, state.streams.interval_us(msg_id))
        return mavlink.MAV_RESULT_ACCEPTED, None, reply

    def _cmd_request_message(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        builder = self.vehicle.telemetry.builders.get(_as_int(p[0]))
        message = builder() if builder else None
        if message is None:
            return mavlink.MAV_RESULT_UNSUPPORTED if builder is None else mavlink.MAV_RESULT_FAILED, None, None  # fmt: skip
        return mavlink.MAV_RESULT_ACCEPTED, None, message

    def _cmd_capabilities(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        return mavlink.MAV_RESULT_ACCEPTED, None, self.vehicle.telemetry.autopilot_version()

    # --- ModQuad's custom commands -----------------------------------------------------------

    def _cmd_undock(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        vehicle = self.vehicle
        face_index = p[0]
        if face_index not in (0.0, 1.0, 2.0, 3.0):
            return mavlink.MAV_RESULT_DENIED, f"Undock: face {face_index:g} is not 0..3", None
        face = Face.from_quarter(int(face_index)).value
        if not vehicle.world.undock(vehicle.vid, face, partial=p[1] == UNDOCK_PARTIAL):
            return mavlink.MAV_RESULT_DENIED, f"Undock: nothing docked on the {face} face", None
        return mavlink.MAV_RESULT_ACCEPTED, f"Undocked {face} face", None

    def _cmd_take_command(self, state: LinkState, p: Params, rel: bool, now: float) -> Any:
        vehicle = self.vehicle
        if not vehicle.world.take_command(vehicle.vid):
            return mavlink.MAV_RESULT_DENIED, "Take command: arm first (the structure flies)", None
        navigator = vehicle.navigator
        setpoint = vehicle.offboard.setpoint
        if vehicle.mode is Mode.OFFBOARD and setpoint is not None:
            vehicle.world.command(vehicle.vid, setpoint)  # our stream flies it from now on
        elif navigator.task is Task.HOLD:
            navigator.yaw_target = None  # hold the structure where it is, not an old hold point
            navigator.hold_here()
        return mavlink.MAV_RESULT_ACCEPTED, None, None


def _as_int(value: float, default: int = -1) -> int:
    """A command parameter as an int; NaN/inf (unset) give `default`."""
    return int(value) if math.isfinite(value) else default


_COMMANDS: dict[int, Callable[..., Any]] = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: Commander._cmd_arm,
    mavlink.MAV_CMD_NAV_TAKEOFF: Commander._cmd_takeoff,
    mavlink.MAV_CMD_NAV_LAND: Commander._cmd_land,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: Commander._cmd_rtl,
    mavlink.MAV_CMD_DO_SET_MODE: Commander._cmd_set_mode,
    mavlink.MAV_CMD_MISSION_START: Commander._cmd_mission_start,
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: Commander._cmd_set_mission_current,
    mavlink.MAV_CMD_DO_REPOSITION: Commander._cmd_reposition,
    mavlink.MAV_CMD_DO_CHANGE_SPEED: Commander._cmd_change_speed,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: Commander._cmd_message_interval,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: Commander._cmd_get_message_interval,
    mavlink.MAV_CMD_REQUEST_MESSAGE: Commander._cmd_request_message,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: Commander._cmd_capabilities,
    UNDOCK_COMMAND: Commander._cmd_undock,
    TAKE_COMMAND: Commander._cmd_take_command,
}
