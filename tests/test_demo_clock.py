"""Phase timeouts on the simulator's clock: a demo on a busy machine runs the simulator below
real time, and a phase must get as much simulated time as at full speed (hourglass41 failed
a STAGE after 120 wall seconds and a DOCK after 360 at 0.1-0.4x real time). The clock is the
vehicle's (the time_boot_ms of its positions: the simulator's time in SITL), else the latch
sensor's sim-time stamp; without either (no sample yet) it is the monotonic clock; a phase ends only when both clocks had the timeout (a simulator at --speed max
does not rush the agent's wall-clock work); a simulator that stopped still times out, after 5x
the timeout in wall time.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from types import SimpleNamespace

import pytest

from onboard.agent import build_parser, hosted_args
from onboard.agent_sensors import Latches
from onboard.interfaces.phases import WALL_TIMEOUT_FACTOR
from onboard.interfaces.sensors import Clock, LatchState
from onboard.mission_agent import Agent


class _LatchSensor:
    """On the simulator's clock, nothing latched; `time_s` None: no sample has come yet."""

    clock = Clock.SIMULATED

    def __init__(self, time_s: float | None) -> None:
        self.time_s = time_s

    def state(self) -> LatchState | None:
        return None if self.time_s is None else LatchState({}, None, self.time_s)

    def close(self) -> None:
        pass


@pytest.fixture
def agent() -> Iterator[Agent]:
    args = build_parser().parse_args(
        ["--id", "9", "--autopilot", "udpin://127.0.0.1:9", "--gcs", "udpout:127.0.0.1:9"]
    )
    one = Agent(hosted_args(args)[0])
    yield one
    one.latch = None  # the tests' stand-in has nothing to close
    one.close()


def _timed(agent: Agent, seconds: float, timeout_s: float, tick: float = 0.0) -> tuple[bool, float]:
    """Run a phase of `seconds` (wall) under `timeout_s`, the sim clock advancing `tick` s every
    50 ms; (timed out, wall seconds taken)."""
    sensor = _LatchSensor(100.0)
    agent.latch = Latches(sensor)

    async def advance() -> None:
        while True:
            await asyncio.sleep(0.05)
            sensor.time_s = (sensor.time_s or 0.0) + tick

    async def run() -> bool:
        clock = asyncio.create_task(advance())
        try:
            await agent._within(asyncio.sleep(seconds), timeout_s)
            return False
        except TimeoutError:
            return True
        finally:
            clock.cancel()

    t0 = time.monotonic()
    timed_out = asyncio.run(run())
    return timed_out, time.monotonic() - t0


def test_a_slow_simulator_gives_the_phase_its_simulated_time(agent: Agent) -> None:
    # sim at 0.1x real time: 1 wall second is 0.1 simulated seconds, well inside 0.5 s
    timed_out, took = _timed(agent, seconds=1.0, timeout_s=0.5, tick=0.005)
    assert not timed_out and took >= 1.0


def test_a_fast_simulator_ends_the_phase_once_the_wall_clock_had_its_time_too(
    agent: Agent,
) -> None:
    # sim at 10x (--speed max): the simulated 0.5 s pass after ~0.05 wall seconds, but the
    # agent's own wall-clock work (MAVSDK's commands, its loops) gets the 0.5 s as well
    timed_out, took = _timed(agent, seconds=10.0, timeout_s=0.5, tick=0.5)
    assert timed_out and 0.5 <= took < 2.0


def test_a_stopped_simulator_still_times_out_on_the_wall_clock(agent: Agent) -> None:
    timed_out, took = _timed(agent, seconds=10.0, timeout_s=0.2, tick=0.0)
    assert timed_out and WALL_TIMEOUT_FACTOR * 0.2 <= took < 5.0


def test_without_a_sim_stamp_the_phase_runs_on_the_monotonic_clock(agent: Agent) -> None:
    agent.latch = Latches(_LatchSensor(None))

    async def run() -> bool:
        try:
            await agent._within(asyncio.sleep(10.0), 0.3)
        except TimeoutError:
            return True
        return False

    t0 = time.monotonic()
    assert asyncio.run(run()) and time.monotonic() - t0 < 1.2


def test_a_stage_that_times_out_says_how_far_it_still_is(agent: Agent) -> None:
    """The operator sees why a STAGE did not settle: distance, heading, altitude, mode."""
    from mavsdk.asyncio.plugins.telemetry import FlightMode

    from onboard.interfaces.phases import Stage, offset_to_global

    telemetry = SimpleNamespace(
        latitude_deg=47.0, longitude_deg=8.0, relative_altitude_m=2.4, heading_deg=92.0,
        flight_mode=FlightMode.OFFBOARD,
    )  # fmt: skip

    async def nothing() -> None:
        pass

    async def no_position(timeout_s: float) -> bool:
        await asyncio.sleep(timeout_s)
        return False

    agent.autopilot = SimpleNamespace(  # type: ignore[assignment]
        telemetry=telemetry, set_velocity=lambda setpoint: None, heading_or_zero=lambda: 92.0,
        rate_applied=nothing, ensure_offboard=nothing, set_active=lambda active: None,
        vehicle_clock=lambda: None, next_position=no_position,
    )  # fmt: skip
    agent.latch = Latches(_LatchSensor(None))  # alone: nothing to take command of
    lat, lon = offset_to_global(47.0, 8.0, 3.0, 4.0)  # 5 m away; the vehicle does not move
    agent.phases = [Stage(latitude_deg=lat, longitude_deg=lon, altitude_m=2.5, heading_deg=90.0,
                          timeout_s=0.3)]  # fmt: skip
    agent.seq = 0
    texts: list[str] = []
    agent.gcs.statustext = lambda text, *severity: texts.append(text)  # type: ignore[method-assign]
    asyncio.run(agent._execute())
    assert texts[-1].startswith("phase 0 STAGE timed out after 0.3 s (5.00 m from the place")
    assert "heading off 2.0 deg, altitude off +0.10 m, mode OFFBOARD" in texts[-1]


def test_a_take_off_waits_for_its_vehicle_to_be_ready_before_the_flight_starts(
    agent: Agent,
) -> None:
    """The agent takes a TAKEOFF start only once its vehicle reported position, home and
    armable: the wait for those (1-2 wall seconds after connecting) was inside the take-off,
    four simulated seconds and more of it at --speed 4. Refused as "not yet": the ground
    station asks again."""
    from pymavlink.dialects.v20 import common as mavlink

    from onboard.interfaces.phases import Stage, Takeoff

    agent.phases = [Takeoff(altitude_m=3.0), Stage(latitude_deg=47.0, longitude_deg=8.0)]
    agent.autopilot_connected = True
    result, text = agent.start_phase(0)
    assert result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert text == "start: vehicle not ready yet (position, home, armable)"
    started: list[int] = []
    agent._run_current = lambda: started.append(agent.seq)  # type: ignore[method-assign]
    agent.autopilot.telemetry.in_air = True  # a restarted agent of a flying vehicle
    assert agent.start_phase(0) == (mavlink.MAV_RESULT_ACCEPTED, None)
    agent.autopilot.telemetry.in_air = False
    agent.vehicle_ready = True
    assert agent.start_phase(0) == (mavlink.MAV_RESULT_ACCEPTED, None)
    assert started == [0, 0]
