"""A GLOBAL_POSITION_INT as MAVSDK's MavlinkDirect hands it to the agent (onboard/autopilot.py
`Autopilot._on_position`), for tests that feed an unconnected autopilot."""

from __future__ import annotations

import json
from types import SimpleNamespace

from onboard.autopilot import Autopilot


def feed_position(
    autopilot: Autopilot,
    time_boot_s: float,
    latitude_deg: float = 47.3977,
    longitude_deg: float = 8.5456,
    relative_altitude_m: float = 3.0,
    heading_deg: float = 90.0,
    velocity_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
    component: int = 1,
) -> None:
    """One sample in MAVLink's units (degE7, mm, cdeg, cm/s, ms), from `component`."""
    fields = {
        "lat": round(latitude_deg * 1e7),
        "lon": round(longitude_deg * 1e7),
        "alt": round((488.0 + relative_altitude_m) * 1000),
        "relative_alt": round(relative_altitude_m * 1000),
        "hdg": round(heading_deg * 100),
        "vx": round(velocity_ned[0] * 100),
        "vy": round(velocity_ned[1] * 100),
        "vz": round(velocity_ned[2] * 100),
        "time_boot_ms": round(time_boot_s * 1000),
    }
    message = SimpleNamespace(component_id=component, fields_json=json.dumps(fields))
    autopilot._on_position(message)  # type: ignore[arg-type]
