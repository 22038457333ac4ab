"""The ground station's vehicle clock (gcs/fleet.py `Fleet.vehicle_time`, `VehicleTimer`) and
the assembly's step timeout on it (gcs/step_runner.py).

Telemetry goes through the parser with the fleet's fast paths, as a FleetSession's links hand it
over; the wall clock is a fake one the test advances.
"""

from __future__ import annotations

import time
from concurrent.futures import Future
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs.fleet import REBOOT_BACKSTEP_S, Fleet, FleetSession
from gcs.link import LinkHub
from gcs.step_runner import START_RETRY_S
from onboard.interfaces.datagram import DatagramParser
from onboard.interfaces.enums import AGENT_COMPONENT
from onboard.interfaces.phases import WALL_TIMEOUT_FACTOR, AgentStatus, DockState, ModeWord
from tests.support.run_logs import logged_run
from tests.support.sitl import running_sitl

PEER = ("127.0.0.1", 40000)
STEP_TIMEOUT_S = 10.0


class FakeWall:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class Feed:
    """Vehicles' MAVLink into a Fleet through a parser with the fleet's fast paths."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self.parser = DatagramParser()
        for message_type, handler in fleet.fast_paths().items():
            self.parser.add_fast_path(message_type, handler)
        self._encoders: dict[tuple[int, int], mavlink.MAVLink] = {}

    def send(self, sysid: int, message: mavlink.MAVLink_message, compid: int = 1) -> None:
        encoder = self._encoders.get((sysid, compid))
        if encoder is None:
            encoder = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            self._encoders[(sysid, compid)] = encoder
        self.parser.parse(message.pack(encoder), PEER, self.fleet.on_message)

    def heartbeat(self, sysid: int) -> None:
        self.send(
            sysid,
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4, 3
            ),
        )

    def agent_heartbeat(self, sysid: int, word: ModeWord) -> None:
        message = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0,
            word.encode(), 4, 3,
        )  # fmt: skip
        self.send(sysid, message, AGENT_COMPONENT)

    def telemetry(self, sysid: int, boot_s: float) -> None:
        """What the simulator streams with its world time in time_boot_ms."""
        ms = int(boot_s * 1000)
        self.send(sysid, mavlink.MAVLink_attitude_message(ms, 0, 0, 0, 0, 0, 0))
        self.send(sysid, mavlink.MAVLink_global_position_int_message(ms, 473977420, 85455940, 490000, 2000, 0, 0, 0, 0))  # fmt: skip
        self.send(sysid, mavlink.MAVLink_local_position_ned_message(ms, 0, 0, -2, 0, 0, 0))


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


class StepBench:
    """A two-module run at its first docking step (gcs/step_runner.py StepRunner), with a fleet
    fed through the parser. Every poll of the step's loop, `wall_per_poll` and `boot_per_poll`
    seconds pass; the agents stay at their first phase in `status` (alive, never done)."""

    def __init__(
        self,
        tmp_path: Path,
        wall_per_poll: float,
        boot_per_poll: float,
        status: AgentStatus = AgentStatus.RUNNING,
    ) -> None:
        self.wall = FakeWall()
        self.fleet = Fleet(clock=self.wall)
        self.feed = Feed(self.fleet)
        self.assembly, missions, _ = logged_run(tmp_path, "##")
        self.vehicles = sorted(m.vehicle for m in missions.missions.values())
        first = {m.vehicle: m.steps[1][0] for m in missions.missions.values()}
        self.words = {v: ModeWord(first[v], 0, status, DockState.IDLE) for v in self.vehicles}
        self.boot = 100.0
        self.wall_per_poll, self.boot_per_poll = wall_per_poll, boot_per_poll
        ctx = self.assembly.context
        ctx.options.step_timeout_s = STEP_TIMEOUT_S
        ctx.session = SimpleNamespace(clock=self.wall, fleet=self.fleet)  # type: ignore[assignment]
        ctx.agents = SimpleNamespace(start_phase=self._accept, last_heard=lambda key: None)  # type: ignore[assignment]
        ctx.sleep = self._poll  # type: ignore[method-assign]
        self._report()
        self.refuse_first_starts = False
        self.starts: list[tuple[int, float]] = []  # (vehicle, boot time) of each start sent
        self.started = (self.wall.now, self.boot)

    def _accept(self, key: Any, seq: int) -> Future:
        """The agent's answer: accepted; busy the first time if `refuse_first_starts`."""
        vehicle = key[1]
        first = all(v != vehicle for v, _ in self.starts)
        self.starts.append((vehicle, self.boot))
        future: Future = Future()
        if first and self.refuse_first_starts:
            busy = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            future.set_result(SimpleNamespace(accepted=False, name="TEMPORARILY_REJECTED", result=busy))  # fmt: skip
        else:
            future.set_result(SimpleNamespace(accepted=True, name="ACCEPTED", result=0))
        return future

    def _report(self) -> None:
        for v in self.vehicles:
            self.feed.heartbeat(v)
            self.feed.agent_heartbeat(v, self.words[v])
            self.feed.telemetry(v, self.boot)

    def _poll(self, seconds: float) -> None:
        self.wall.now += self.wall_per_poll
        self.boot += self.boot_per_poll
        self._report()

    def run_step(self) -> tuple[str, float, float]:
        """The step's failure and the wall and boot seconds that had passed at it."""
        failure = self.assembly.runner.run_step(1)
        assert failure is not None
        return failure.reason, self.wall.now - self.started[0], self.boot - self.started[1]


def test_a_step_times_out_on_the_vehicle_clock_not_on_wall_time(tmp_path: Path) -> None:
    """The simulator runs ten times faster than real time (`--speed max`): the step ends after
    STEP_TIMEOUT_S of flying, not of wall time."""
    bench = StepBench(tmp_path, wall_per_poll=0.1, boot_per_poll=1.0)
    reason, wall_s, boot_s = bench.run_step()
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
    reason, wall_s, boot_s = bench.run_step()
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
