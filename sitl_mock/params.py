"""A small, real subset of PX4's parameters, served over the MAVLink parameter protocol.

Names, types and units follow PX4 (v1.14+); defaults are PX4's except the speed limits, which are
the ModQuad module's airframe values (the World caps speeds at 2 m/s horizontal, 1 m/s vertical,
so PX4's 12 m/s defaults would only be promises the airframe cannot keep). INT32 parameters travel "bytewise" like
PX4 does (the int's four bytes reinterpreted as the float field of PARAM_VALUE / PARAM_SET);
MAVSDK and QGroundControl decode them that way for a PX4 autopilot.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32


@dataclass(frozen=True)
class ParamDef:
    name: str
    default: float
    kind: int  # REAL32 or INT32
    minimum: float
    maximum: float
    doc: str


PX4_PARAMS: tuple[ParamDef, ...] = (
    ParamDef("MAV_SYS_ID", 1, INT32, 1, 250, "MAVLink system id (set per vehicle at start)"),
    ParamDef("MAV_COMP_ID", 1, INT32, 1, 250, "MAVLink component id of the autopilot"),
    ParamDef("MIS_TAKEOFF_ALT", 2.5, REAL32, 0.0, 80.0, "Takeoff altitude above home, m"),
    ParamDef("MPC_XY_VEL_MAX", 2.0, REAL32, 0.0, 20.0, "Max horizontal speed, m/s"),
    ParamDef("MPC_XY_CRUISE", 2.0, REAL32, 0.5, 20.0, "Default horizontal speed in AUTO, m/s"),
    ParamDef("MPC_Z_VEL_MAX_UP", 1.0, REAL32, 0.5, 8.0, "Max climb rate, m/s"),
    ParamDef("MPC_Z_VEL_MAX_DN", 1.0, REAL32, 0.5, 4.0, "Max descent rate, m/s"),
    ParamDef("MPC_TKO_SPEED", 1.0, REAL32, 0.5, 5.0, "Takeoff climb rate, m/s"),
    ParamDef("MPC_LAND_SPEED", 0.7, REAL32, 0.6, 4.0, "Landing descent rate, m/s"),
    ParamDef("NAV_ACC_RAD", 2.0, REAL32, 0.05, 200.0, "Default waypoint acceptance radius, m"),
    ParamDef("COM_OF_LOSS_T", 1.0, REAL32, 0.0, 60.0, "Offboard setpoint timeout, s"),
    ParamDef(
        "COM_OBL_RC_ACT",
        0,
        INT32,
        0,
        7,
        "Offboard loss action: 0 Position, 1 Altitude, 2 Manual (no RC here: all three Hold), "
        "3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm (6 and 7: Land in this simulator)",
    ),
    ParamDef(
        "NAV_DLL_ACT", 0, INT32, 0, 6, "GCS link loss action: 0 off, 1 Hold, 2 Return, 3 Land"
    ),
    ParamDef("COM_DL_LOSS_T", 10, INT32, 5, 300, "GCS link loss timeout, s"),
    ParamDef("COM_DISARM_LAND", 2.0, REAL32, -1.0, 20.0, "Auto-disarm after landing, s (<0 off)"),
    ParamDef("COM_DISARM_PRFLT", 10.0, REAL32, -1.0, 20.0, "Auto-disarm if no takeoff, s (<0 off)"),
    ParamDef("RTL_RETURN_ALT", 60.0, REAL32, 0.0, 150.0, "Return altitude above home, m"),
    ParamDef("COM_ARM_WO_GPS", 0, INT32, 0, 1, "Allow arming without a 3D GPS fix"),
    ParamDef("BAT_LOW_THR", 0.15, REAL32, 0.12, 0.5, "Low battery threshold (fraction)"),
)


def float_bytes_to_int(value: float) -> int:
    """Decode a bytewise-encoded INT32 parameter value."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


def int_to_float_bytes(value: int) -> float:
    """Encode an INT32 parameter value bytewise into the float field."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


class ParamStore:
    """One vehicle's parameters: typed values in PX4 order, with range checks."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._defs = {d.name: d for d in PX4_PARAMS}
        self._order = [d.name for d in PX4_PARAMS]
        self._values: dict[str, float] = {d.name: d.default for d in PX4_PARAMS}
        for name, value in (overrides or {}).items():
            self._values[name] = value

    def __len__(self) -> int:
        return len(self._order)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def names(self) -> list[str]:
        return list(self._order)

    def index_of(self, name: str) -> int:
        return self._order.index(name)

    def name_at(self, index: int) -> str | None:
        return self._order[index] if 0 <= index < len(self._order) else None

    def kind(self, name: str) -> int:
        return self._defs[name].kind

    def wire_value(self, name: str) -> float:
        """The float that goes into PARAM_VALUE.param_value."""
        value = self._values[name]
        return int_to_float_bytes(int(value)) if self.kind(name) == INT32 else float(value)

    def set_from_wire(self, name: str, wire_value: float, wire_type: int) -> str | None:
        """Apply a PARAM_SET; return None on success or a one-line reason it was refused."""
        definition = self._defs.get(name)
        if definition is None:
            return f"unknown parameter {name}"
        if definition.kind == INT32:
            if wire_type == INT32:
                value: float = float_bytes_to_int(wire_value)
            elif math.isfinite(wire_value) and wire_value == int(wire_value):
                value = int(wire_value)  # a plain float from a lenient client
            else:
                return f"{name} is an INT32 parameter"
        else:
            if not math.isfinite(wire_value):
                return f"{name}: value must be finite"
            value = float(wire_value)
        if not definition.minimum <= value <= definition.maximum:
            return f"{name}: {value:g} outside [{definition.minimum:g}, {definition.maximum:g}]"
        self._values[name] = value
        return None
