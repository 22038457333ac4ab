"""The mock autopilot's view of the wire: PX4's flight modes as the vehicle flies them.

The numbers themselves (custom commands, PX4 main and sub modes, the custom_mode layout) are
defined once, in onboard/interfaces/enums.py; this module only names the modes the mock flies
and the base_mode flags PX4 reports for each.
"""

from __future__ import annotations

from enum import Enum

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import (
    TAKE_COMMAND,
    UNDOCK_COMMAND,
    UNDOCK_PARTIAL,
    Px4AutoSubMode,
    Px4MainMode,
    px4_custom_mode,
)

__all__ = ["TAKE_COMMAND", "UNDOCK_COMMAND", "UNDOCK_PARTIAL", "Mode", "base_mode_flags"]

_AUTO = Px4MainMode.AUTO


class Mode(Enum):
    """PX4 flight modes as (main mode, sub mode) of custom_mode = main << 16 | sub << 24."""

    MANUAL = (Px4MainMode.MANUAL, 0)
    ALTCTL = (Px4MainMode.ALTCTL, 0)
    POSCTL = (Px4MainMode.POSCTL, 0)
    AUTO_TAKEOFF = (_AUTO, Px4AutoSubMode.TAKEOFF)
    AUTO_LOITER = (_AUTO, Px4AutoSubMode.LOITER)
    AUTO_MISSION = (_AUTO, Px4AutoSubMode.MISSION)
    AUTO_RTL = (_AUTO, Px4AutoSubMode.RTL)
    AUTO_LAND = (_AUTO, Px4AutoSubMode.LAND)
    OFFBOARD = (Px4MainMode.OFFBOARD, 0)

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(*self.value)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> Mode | None:
        if main == _AUTO and sub == 0:
            return None
        for mode in cls:
            if mode.value == (main, sub) or (mode.value[0] == main and main != _AUTO):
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
