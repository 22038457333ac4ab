"""The agent's autopilot wrapper (onboard/autopilot.py) against modquad-sitl through MAVSDK, and
what MAVSDK leaves behind of a `modquad-agent` process."""

from __future__ import annotations

import asyncio
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from onboard.autopilot import Autopilot, VelocitySetpoint
from tests.support.agents import AgentHarness, agent_without_vehicle
from tests.support.positions import feed_position
from tests.support.sitl import running_sitl
from tests.support.waiting import wait_for


async def _wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        await asyncio.sleep(0.02)
    return condition()


@pytest.mark.timeout(60)
def test_each_position_comes_with_the_vehicles_clock_which_in_sitl_is_the_simulators() -> None:
    """The agent reads GLOBAL_POSITION_INT itself: position, heading and velocity of one
    sample, stamped with the vehicle's time_boot_ms. At --speed 4 that clock runs ahead of the
    wall (the flight's time, which the phases and the staging loop run on)."""
    with running_sitl(1, "--speed", "4") as sitl:

        async def scenario() -> None:
            ap = Autopilot(f"udpin://127.0.0.1:{sitl.offboard_port(1)}")
            try:
                assert ap.vehicle_clock() is None  # no position yet
                await ap.connect(20.0)
                assert await ap.next_position(5.0)
                clock = ap.vehicle_clock()
                assert clock is not None
                t = ap.telemetry
                assert abs(t.north_m_s) < 0.2 and abs(t.east_m_s) < 0.2  # on the ground
                assert abs(t.relative_altitude_m) < 0.2 and not math.isnan(t.heading_deg)
                start, wall = clock(), time.monotonic()
                for _ in range(20):
                    assert await ap.next_position(2.0)
                assert clock() - start > 1.5 * (time.monotonic() - wall)
            finally:
                await ap.close()

        asyncio.run(scenario())


def test_the_vehicle_clock_goes_on_across_a_reboot_and_ignores_overtaken_samples() -> None:
    ap = Autopilot("udpin://127.0.0.1:9")
    feed_position(ap, 50.0, velocity_ned=(0.1, -0.2, 0.05))
    t = ap.telemetry
    assert (t.vehicle_time_s, t.heading_deg, t.relative_altitude_m) == (50.0, 90.0, 3.0)
    assert (t.north_m_s, t.east_m_s, t.down_m_s) == (0.1, -0.2, 0.05)
    feed_position(ap, 49.9)  # overtaken on the way: older than what we have
    assert t.vehicle_time_s == 50.0
    feed_position(ap, 51.0, component=191)  # not the autopilot's
    assert t.vehicle_time_s == 50.0
    feed_position(ap, 2.0)  # rebooted: its clock starts again, ours goes on
    assert t.vehicle_time_s == 50.0
    feed_position(ap, 2.5)
    assert t.vehicle_time_s == 50.5


def _heading_off(ap: Autopilot, heading_deg: float) -> float:
    return abs((ap.telemetry.heading_deg - heading_deg + 180.0) % 360.0 - 180.0)


@pytest.mark.timeout(60)
def test_position_comes_slowly_between_phases_and_at_full_rate_while_one_runs() -> None:
    """An agent between phases reads no position (issue 19: an idle agent should cost almost
    nothing): the vehicle is asked for GLOBAL_POSITION_INT at IDLE_HZ, and a phase gets
    the default rate (10 Hz on the offboard link) back before it starts."""
    with running_sitl(1) as sitl:

        async def scenario() -> None:
            ap = Autopilot(f"udpin://127.0.0.1:{sitl.offboard_port(1)}")
            positions = 0
            keep = ap._on_position

            def counting(p: object) -> None:
                nonlocal positions
                positions += 1
                keep(p)

            ap._on_position = counting  # type: ignore[method-assign]  # connect subscribes it
            try:
                await ap.connect(20.0)
                assert await _wait_until(lambda: positions > 0, 5.0)
                ap.set_active(False)
                await ap.rate_applied()
                start = positions
                # 1 Hz: not 5 more within 2 s (at 10 Hz they come within 0.5 s)
                assert not await _wait_until(lambda: positions - start >= 5, 2.0)
                ap.set_active(True)
                await ap.rate_applied()
                start = positions
                assert await _wait_until(lambda: positions - start >= 5, 2.0)
            finally:
                await ap.close()

        asyncio.run(scenario())


@pytest.mark.timeout(90)
def test_going_passive_stops_the_setpoint_stream_and_the_vehicle_holds() -> None:
    """MAVSDK re-sends the last setpoint at 20 Hz until offboard stops: a passive agent's
    vehicle must not keep flying its last command (the world would follow it the moment that
    vehicle commands its structure)."""
    with running_sitl(1, "--gps-noise", "0", "--no-wind") as sitl:

        async def scenario() -> None:
            from mavsdk.asyncio.plugins.offboard import VelocityNedYaw
            from mavsdk.asyncio.plugins.telemetry import FlightMode

            ap = Autopilot(f"udpin://127.0.0.1:{sitl.offboard_port(1)}")
            try:
                await ap.connect(20.0)
                await ap.wait_ready(20.0)
                await ap.arm()
                await ap.takeoff(2.0)
                assert await _wait_until(lambda: ap.telemetry.relative_altitude_m > 1.7, 20.0)
                ap.set_velocity(VelocitySetpoint(north=0.5, yaw_deg=0.0))
                await ap.start_offboard()
                assert await _wait_until(lambda: ap.telemetry.flight_mode == FlightMode.OFFBOARD, 5)
                assert await _wait_until(lambda: ap.telemetry.north_m_s > 0.3, 10.0)  # flying
                # A new command is handed to MAVSDK before setpoint_out returns (the docking
                # loop's frame-to-command order: the next frame only once it is out).
                sent = ap.setpoints_sent
                ap.set_velocity(VelocitySetpoint(north=0.4, yaw_deg=0.0))
                assert await ap.setpoint_out()
                assert ap.setpoints_sent >= sent + 1
                # ... and turned north: it took off facing east (the simulator's grid layout)
                assert await _wait_until(lambda: _heading_off(ap, 0.0) < 2.0, 10.0)
                await ap.go_passive()
                assert await _wait_until(lambda: ap.telemetry.flight_mode == FlightMode.HOLD, 5)
                assert await _wait_until(lambda: abs(ap.telemetry.north_m_s) < 0.05, 10.0)
                await asyncio.sleep(2.0)  # no stale setpoint takes it back into offboard
                assert ap.telemetry.flight_mode == FlightMode.HOLD
                assert abs(ap.telemetry.north_m_s) < 0.05
                # Hold keeps the heading it flew, not the one it took off with: a docked pair
                # whose new master went passive turned 90 degrees (hourglass41, step 2).
                assert _heading_off(ap, 0.0) < 3.0
                # Out of passive (an undock): offboard is kept even when the telemetry still
                # says OFFBOARD and the vehicle then leaves it (no stream as a member: HOLD).
                assert ap.offboard is not None
                await ap.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
                await ap.offboard.start()  # behind the wrapper's back
                assert await _wait_until(lambda: ap.telemetry.flight_mode == FlightMode.OFFBOARD, 5)
                await ap.ensure_offboard()
                await ap.offboard.stop()
                assert await _wait_until(lambda: ap.telemetry.flight_mode == FlightMode.HOLD, 5)
                assert await _wait_until(lambda: ap.telemetry.flight_mode == FlightMode.OFFBOARD, 5)
            finally:
                await ap.close()

        asyncio.run(scenario())


@pytest.mark.timeout(120)
def test_an_agent_leaves_nothing_of_mavsdk_in_the_temporary_directory(tmp_path: Path) -> None:
    """MAVSDK makes a `mavsdk-component-metadata-*` directory in TMPDIR for each vehicle it
    meets and never removes it; the agent gives it a directory of its own and removes that."""

    def made() -> list[Path]:
        return list(tmp_path.rglob("mavsdk-component-metadata-*"))

    with running_sitl(1) as sitl:
        harness = AgentHarness(1)
        with agent_without_vehicle(
            harness,
            autopilot=f"udpin://127.0.0.1:{sitl.offboard_port(1)}",
            env={**os.environ, "TMPDIR": str(tmp_path)},
        ) as agent:
            assert harness.wait_text("autopilot connected", 30.0) is not None
            wait_for(made, "MAVSDK's directory", timeout_s=10.0)
            assert all(d.parent.name.startswith("modquad-agent-") for d in made())
        assert agent.returncode == 0
    assert list(tmp_path.iterdir()) == []


# A COMMAND_LONG to a component that does not exist: MAVSDK retries it for seconds, in a thread
# of the loop's executor, and the caller is cancelled meanwhile.
_CLOSED_UNDER_A_CALL = """
import asyncio, sys
from onboard.autopilot import Autopilot

async def scenario() -> None:
    ap = Autopilot(sys.argv[1])
    await ap.connect(20.0)
    call = asyncio.create_task(ap.command_long(31999, [0.0], target_component=99))
    await asyncio.sleep(0.5)
    call.cancel()
    await ap.close()

asyncio.run(scenario())
print("exited")
"""


@pytest.mark.timeout(120)
def test_an_autopilot_closed_while_a_call_is_inside_mavsdk_still_lets_the_process_exit() -> None:
    """Ctrl-C during a take-off: the phase is cancelled in the middle of a MAVSDK call. MAVSDK
    destroyed under that call never returned it, and the process hung at exit waiting for the
    call's thread (examples/fly_one_module.py's Ctrl-C test, now and then in CI)."""
    with running_sitl(1) as sitl:
        url = f"udpin://127.0.0.1:{sitl.offboard_port(1)}"
        done = subprocess.run(
            [sys.executable, "-c", _CLOSED_UNDER_A_CALL, url],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
    assert done.returncode == 0 and done.stdout.strip() == "exited", done.stderr[-2000:]
