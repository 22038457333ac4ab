"""The wire facts the mock autopilot shares with the agent and the ground station.

The one place in `sitl_mock/autopilot/` that defines them: ModQuad's custom vehicle commands
and PX4's flight-mode table (custom_mode, and the base_mode flags PX4 reports per mode). Every
service of the package imports them from here, so pointing them at the stack's common
definitions is one edit of this file.
"""

from __future__ import annotations

from enum import Enum

from pymavlink.dialects.v20 import common as mavlink

UNDOCK_COMMAND = mavlink.MAV_CMD_USER_1  # param1: face 0 front, 1 left, 2 back, 3 right
UNDOCK_FACES = ("front", "left", "back", "right")  # param2 = 1: partial (one latch of a cut)
TAKE_COMMAND = mavlink.MAV_CMD_USER_4  # this vehicle becomes its structure's master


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


def base_mode_flags(mode: Mode, armed: bool) -> int:
    """HEARTBEAT.base_mode as PX4 reports it for `mode`."""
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
