"""Failsafes: offboard setpoints lost (COM_OF_LOSS_T, COM_OBL_RC_ACT) and the ground-station
data link lost (heartbeats older than COM_DL_LOSS_T, NAV_DLL_ACT). Both fire only when the
stream has been silent for the timeout on both the simulated and the wall clock (silence.py).

The battery never triggers one here: it stops at a floor (sensors.py); a low battery only
refuses arming (BAT_LOW_THR, `Commander.prearm_failure`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.autopilot.silence import LastHeard
from sitl_mock.autopilot.wire import Mode

if TYPE_CHECKING:
    from sitl_mock.autopilot.telemetry import LinkState
    from sitl_mock.autopilot.vehicle import Autopilot

Message = mavlink.MAVLink_message


def action_to_mode(action: int) -> Mode:
    """COM_OBL_RC_ACT -> mode. Without RC, PX4 falls back from Position/Altitude/Manual to Hold."""
    return {3: Mode.AUTO_RTL, 4: Mode.AUTO_LAND, 6: Mode.AUTO_LAND, 7: Mode.AUTO_LAND}.get(
        action, Mode.AUTO_LOITER
    )


class Failsafe:
    """Watches the offboard stream and the ground station's heartbeats of one vehicle."""

    def __init__(self, vehicle: Autopilot) -> None:
        self.vehicle = vehicle
        self.gcs_last_heartbeat: LastHeard | None = None  # None: no GCS heard yet
        self._datalink_lost = False

    def on_heartbeat(self, state: LinkState, message: Message, now: float) -> None:
        if message.type == mavlink.MAV_TYPE_GCS:
            if self.gcs_last_heartbeat is None:
                self.gcs_last_heartbeat = LastHeard()
            self.gcs_last_heartbeat.heard(now, self.vehicle.world.t)
            if self._datalink_lost:
                self._datalink_lost = False
                self.vehicle.notify("Data link regained")

    def update_offboard_loss(self, now: float) -> None:
        vehicle = self.vehicle
        if vehicle.mode is not Mode.OFFBOARD or not vehicle.armed:
            return
        if not vehicle.offboard.lost(now):
            return
        action = int(vehicle.params["COM_OBL_RC_ACT"])
        vehicle.notify("Failsafe activated: offboard signal lost", mavlink.MAV_SEVERITY_WARNING)
        self._switch_to(action_to_mode(action))

    def update_datalink_loss(self, now: float) -> None:
        vehicle = self.vehicle
        action = int(vehicle.params["NAV_DLL_ACT"])
        heard = self.gcs_last_heartbeat
        if action == 0 or heard is None or self._datalink_lost:
            return
        if not heard.silent_for(vehicle.params["COM_DL_LOSS_T"], now, vehicle.world.t):
            return
        self._datalink_lost = True
        if vehicle.armed and not vehicle.landed():
            vehicle.notify("Failsafe activated: no connection to ground station", mavlink.MAV_SEVERITY_WARNING)  # fmt: skip
            mode = {1: Mode.AUTO_LOITER, 2: Mode.AUTO_RTL, 3: Mode.AUTO_LAND}.get(action, Mode.AUTO_RTL)  # fmt: skip
            self._switch_to(mode)

    def _switch_to(self, mode: Mode) -> None:
        if mode in (Mode.AUTO_LAND, Mode.AUTO_RTL) and self.vehicle.landed():
            mode = Mode.AUTO_LOITER
        self.vehicle.navigator.set_mode(mode)
