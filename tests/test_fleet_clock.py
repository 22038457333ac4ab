"""The ground station's vehicle clock (gcs/fleet.py `Fleet.vehicle_time`, `VehicleTimer`) and
the assembly's step timeout on it (gcs/step_runner.py), on tests/support/step_bench.py's fed
fleet and fake wall clock.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from gcs.fleet import REBOOT_BACKSTEP_S, Fleet, FleetSession
from gcs.link import LinkHub
from gcs.step_runner import START_RETRY_S
from onboard.interfaces.phases import WALL_TIMEOUT_FACTOR, AgentStatus
from tests.support.sitl import running_sitl
from tests.support.step_bench import STEP_TIMEOUT_S, FakeWall, Feed, StepBench


@pytest.fixture
def wall() -> FakeWall:
    return FakeWall()


@pytest.fixture
def feed(wall: FakeWall) -> Feed:
    return Feed(Fleet(clock=wall))


# ---------------------------------------------------------------- the clock


def test_the_vehicle_clock_runs_on_the_vehicles_boot_times(feed: Feed) -> None:
    fleet = feed.fleet
    for sysid in (1, 2):
        feed.heartbeat(sysid)
    assert fleet.vehicle_time is None  # no boot time heard yet
    feed.telemetry(1, 50.0)
    feed.telemetry(2, 900.0)  # booted long before the other: aligned at first sight
    assert fleet.vehicle_time == pytest.approx(50.0)
    feed.telemetry(1, 53.0)
    feed.telemetry(2, 902.0)
    assert fleet.vehicle_time == pytest.approx(53.0)  # the furthest any vehicle has got
    feed.telemetry(2, 910.0)  # vehicle 1 silent: the clock goes on with vehicle 2
    assert fleet.vehicle_time == pytest.approx(60.0)
    assert REBOOT_BACKSTEP_S > 0.1  # the late datagram below is 0.1 s back
    feed.telemetry(1, 52.9)  # a late datagram of vehicle 1: ignored
    feed.telemetry(2, 1.0)  # vehicle 2 rebooted: aligned again, the clock does not go back
    assert fleet.vehicle_time == pytest.approx(60.0)
    feed.telemetry(2, 3.0)
    feed.telemetry(1, 55.0)  # vehicle 1 again, still aligned as at first sight
    assert fleet.vehicle_time == pytest.approx(62.0)
    feed.telemetry(1, 63.0)
    assert fleet.vehicle_time == pytest.approx(63.0)


def test_a_timer_runs_on_the_vehicle_clock_with_a_wall_clock_floor(
    feed: Feed, wall: FakeWall
) -> None:
    fleet = feed.fleet
    feed.heartbeat(1)
    timer = fleet.timer()
    wall.now += 3.0
    assert timer.elapsed() == pytest.approx(3.0)  # no vehicle reports a boot time: wall time
    feed.telemetry(1, 10.0)
    held = fleet.timer()
    wall.now += 20.0  # the simulator holds its world: boot time stands still
    feed.telemetry(1, 10.0)
    assert held.elapsed() == pytest.approx(20.0 / WALL_TIMEOUT_FACTOR)
    fast = fleet.timer()
    wall.now += 1.0
    feed.telemetry(1, 40.0)  # --speed max: 30 s of flying in one wall second
    assert fast.elapsed() == pytest.approx(30.0)


# ---------------------------------------------------------------- the step timeout


def test_a_step_times_out_on_the_vehicle_clock_not_on_wall_time(tmp_path: Path) -> None:
    """The simulator runs ten times faster than real time (`--speed max`): the step ends after
    STEP_TIMEOUT_S of flying, not of wall time."""
    bench = StepBench(tmp_path, wall_per_poll=0.1, boot_per_poll=1.0)
    reason, wall_s, boot_s = bench.run_to_failure()
    assert "not done after 10 s of vehicle time" in reason
    assert STEP_TIMEOUT_S <= boot_s <= STEP_TIMEOUT_S + 2.0
    assert wall_s < STEP_TIMEOUT_S / 2


def test_a_held_simulator_stops_the_step_timeout_until_the_wall_clock_floor(
    tmp_path: Path,
) -> None:
    """The world is held (boot time stands still while the agents stay alive): no timeout on
    wall time alone until WALL_TIMEOUT_FACTOR times the timeout, so a simulator that stopped
    still ends the run."""
    bench = StepBench(tmp_path, wall_per_poll=1.0, boot_per_poll=0.0)
    reason, wall_s, boot_s = bench.run_to_failure()
    assert "not done after" in reason
    assert boot_s == 0.0
    floor = WALL_TIMEOUT_FACTOR * STEP_TIMEOUT_S
    assert floor <= wall_s <= floor + 2.0


def test_a_refused_start_is_retried_after_a_second_of_vehicle_time(tmp_path: Path) -> None:
    """Five times real time: retried after START_RETRY_S of flying, not of wall time. The
    agents wait at their first phase (they have not taken the start)."""
    bench = StepBench(tmp_path, wall_per_poll=0.1, boot_per_poll=0.5, status=AgentStatus.WAITING)
    bench.refuse_first_starts = True
    bench.run_step()
    for vehicle in bench.vehicles:
        first, second = [boot for v, boot in bench.starts if v == vehicle][:2]
        assert START_RETRY_S <= second - first <= START_RETRY_S + 1.0


def test_a_step_flies_once_every_agent_of_it_took_its_start(tmp_path: Path) -> None:
    """`on_step_running` (the demo's assembly time starts there) comes once, after the retry
    of every start refused as "not yet" (an agent still connecting to its vehicle, a vehicle not
    ready): that wait is the agents' wall time, not the assembly's."""
    bench = StepBench(tmp_path, wall_per_poll=0.1, boot_per_poll=0.1, status=AgentStatus.WAITING)
    bench.refuse_first_starts = True
    running: list[tuple[int, int]] = []
    bench.assembly.on_step_running = lambda k: running.append((k, len(bench.starts)))

    def script(b: StepBench) -> None:
        if b.polls == 30:
            for vehicle in b.vehicles:
                b.complete(vehicle)

    bench.on_poll = script
    assert bench.run_step() is None
    assert running == [(bench.step, 2 * len(bench.vehicles))]  # every start sent twice
    events = (tmp_path / "events.jsonl").read_text()
    assert events.count('"step_running"') == 1


def test_a_real_simulator_at_half_speed_runs_the_vehicle_clock_at_half_speed() -> None:
    """Through a FleetSession's links (the fast path), from `modquad-sitl --speed 0.5`."""
    with (
        running_sitl(1, "--speed", "0.5", offboard=False) as sitl,
        LinkHub.open([f"udpin:127.0.0.1:{sitl.gcs_port}"]) as hub,
        FleetSession(hub) as session,
    ):
        assert session.wait_for(lambda f: f.vehicle_time is not None, 20.0)
        start, wall_start = session.fleet.vehicle_time, time.monotonic()
        assert start is not None
        flown = 1.5
        assert session.wait_for(lambda f: f.vehicle_time >= start + flown, 15.0)
        wall = time.monotonic() - wall_start
        assert flown / 0.75 < wall < flown / 0.2, f"{flown} s of vehicle time took {wall:.2f} s"
