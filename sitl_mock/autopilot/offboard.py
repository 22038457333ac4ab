"""Offboard control: SET_POSITION_TARGET_LOCAL_NED decoded into World setpoints, and echoed.

The last setpoint is flown while the vehicle is armed in OFFBOARD; how long the stream has been
silent, on both the simulated and the wall clock (silence.py says why both), decides whether it
counts as live (switching to OFFBOARD, arming in it) and, in `Failsafe`, when the offboard-loss
failsafe fires.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.autopilot.frames import yaw_enu_to_ned, yaw_ned_to_enu
from sitl_mock.autopilot.silence import LastHeard
from sitl_mock.autopilot.wire import Mode
from sitl_mock.world import MotionTarget

if TYPE_CHECKING:
    from sitl_mock.autopilot.telemetry import LinkState
    from sitl_mock.autopilot.vehicle import Autopilot

Message = mavlink.MAVLink_message


class Offboard:
    """The offboard setpoint stream of one vehicle."""

    def __init__(self, vehicle: Autopilot) -> None:
        self.vehicle = vehicle
        self.setpoint: MotionTarget | None = None
        self.last_setpoint = LastHeard()

    def streaming(self, now: float) -> bool:
        """Setpoints arrived within max(COM_OF_LOSS_T, 0.5 s) on the sim or the wall clock."""
        timeout = max(self.vehicle.params["COM_OF_LOSS_T"], 0.5)
        return not self.last_setpoint.silent_for(timeout, now, self.vehicle.world.t)

    def lost(self, now: float) -> bool:
        """No setpoint for COM_OF_LOSS_T on both clocks: the offboard-loss failsafe's trigger."""
        timeout = self.vehicle.params["COM_OF_LOSS_T"]
        return self.last_setpoint.silent_for(timeout, now, self.vehicle.world.t)

    def on_position_target(self, state: LinkState, message: Message, now: float) -> None:
        target = self._decode(message)
        if target is None:
            return
        vehicle = self.vehicle
        self.setpoint = target
        self.last_setpoint.heard(now, vehicle.world.t)
        if vehicle.mode is Mode.OFFBOARD and vehicle.armed:
            vehicle.world.command(vehicle.vid, target)

    def _decode(self, m: Message) -> MotionTarget | None:
        mask = m.type_mask
        frame = m.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            return None  # PX4 ignores other frames
        position = None
        if mask & 0b111 != 0b111:
            # Unset axes are NaN: the world holds them (mixed position/velocity setpoints).
            n, e, d = (
                v if not mask & bit and math.isfinite(v) else math.nan
                for v, bit in ((m.x, 1), (m.y, 2), (m.z, 4))
            )
            position = self.vehicle.from_local_ned(n, e, d)
        velocity = None
        if mask & 0b111000 != 0b111000:
            vn, ve, vd = (
                v if not mask & bit and math.isfinite(v) else math.nan
                for v, bit in ((m.vx, 8), (m.vy, 16), (m.vz, 32))
            )
            if frame == mavlink.MAV_FRAME_BODY_NED:  # rotate by heading (PX4's BODY_NED)
                heading = yaw_enu_to_ned(self.vehicle.estimate().yaw)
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

    def position_target_message(self) -> Message | None:
        """POSITION_TARGET_LOCAL_NED: the setpoint being flown, back in the local NED frame."""
        sp = self.setpoint
        if sp is None:
            return None
        position = self.vehicle.to_local_ned(*sp.position) if sp.position else (0.0, 0.0, 0.0)
        velocity = (sp.velocity[1], sp.velocity[0], -sp.velocity[2]) if sp.velocity else (0.0, 0.0, 0.0)  # fmt: skip
        mask = (0 if sp.position else 0b111) | (0 if sp.velocity else 0b111000) | 0b111000000
        return mavlink.MAVLink_position_target_local_ned_message(
            self.vehicle.time_boot_ms, mavlink.MAV_FRAME_LOCAL_NED, mask, *position, *velocity, 0, 0, 0,
            yaw_enu_to_ned(sp.yaw) if sp.yaw is not None else 0.0,
            -(sp.yaw_rate or 0.0),
        )  # fmt: skip
