"""The agent's autopilot wrapper (onboard/autopilot.py) against modquad-sitl through MAVSDK."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from sitl_helpers import running_sitl

from onboard.autopilot import Autopilot


async def _wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        await asyncio.sleep(0.02)
    return condition()


@pytest.mark.timeout(60)
def test_the_velocity_estimate_is_followed_only_while_a_dock_asks_for_it() -> None:
    with running_sitl(1) as sitl:

        async def scenario() -> None:
            ap = Autopilot(f"udpin://127.0.0.1:{sitl.offboard_port(1)}")
            try:
                await ap.connect(20.0)
                t = ap.telemetry
                assert math.isnan(t.north_m_s)  # idle: not subscribed
                ap.follow_velocity(True)
                assert await _wait_until(lambda: not math.isnan(t.north_m_s), 5.0)
                assert abs(t.north_m_s) < 0.2 and abs(t.east_m_s) < 0.2  # on the ground
                ap.follow_velocity(False)
                assert math.isnan(t.north_m_s) and math.isnan(t.down_m_s)
            finally:
                await ap.close()

        asyncio.run(scenario())
