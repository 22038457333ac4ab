"""Heading conversions between the world's ENU frame and MAVLink's NED frame."""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]


def yaw_enu_to_ned(yaw: float) -> float:
    """ENU yaw (0 = east, counter-clockwise) to NED heading (0 = north, clockwise), in (-pi, pi]."""
    return math.atan2(math.cos(yaw), math.sin(yaw))


def yaw_ned_to_enu(heading: float) -> float:
    return math.atan2(math.cos(heading), math.sin(heading))
