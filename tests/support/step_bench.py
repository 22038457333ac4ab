"""A ground station's step loop (gcs/step_runner.py StepRunner) without a network: telemetry
goes through the parser with the fleet's fast paths, as a FleetSession's links hand it over; the
wall clock is a fake one the test advances, the agents are the test's heartbeats."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from gcs.fleet import Fleet
from gcs.missions import AgentMission
from gcs.run_context import Failure
from onboard.interfaces.datagram import DatagramParser
from onboard.interfaces.enums import AGENT_COMPONENT
from onboard.interfaces.phases import AgentStatus, DockState, ModeWord
from tests.support.run_logs import logged_run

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


class StepBench:
    """A run of shape `text` at its mission step `step` (gcs/step_runner.py StepRunner), with a
    fleet fed through the parser. Every poll of the step's loop, `wall_per_poll` and
    `boot_per_poll` seconds pass, then `on_poll(bench)` runs; the agents stay at their first
    phase of the step in `status` (alive, never done) unless a test changes `words`. Clears to
    close in are answered by `answer_clear` (accepted unless a test changes it) and kept in
    `clears` (vehicle, DOCK seq, poll)."""

    def __init__(
        self,
        tmp_path: Path,
        wall_per_poll: float,
        boot_per_poll: float,
        status: AgentStatus = AgentStatus.RUNNING,
        text: str = "##",
        algorithm: str = "steps",
        step: int = 1,
    ) -> None:
        self.wall = FakeWall()
        self.fleet = Fleet(clock=self.wall)
        self.feed = Feed(self.fleet)
        self.assembly, missions, _ = logged_run(tmp_path, text, algorithm=algorithm)
        self.missions = missions
        self.step = step
        on_step = [m for m in missions.missions.values() if step in m.steps]
        self.vehicles = sorted(m.vehicle for m in on_step)
        first = {m.vehicle: m.steps[step][0] for m in on_step}
        self.words = {v: ModeWord(first[v], 0, status, DockState.IDLE) for v in self.vehicles}
        self.polls = 0
        self.on_poll: Callable[[StepBench], None] = lambda bench: None
        self.answer_clear: Callable[[int], int | None] = lambda vehicle: mavlink.MAV_RESULT_ACCEPTED
        self.clears: list[tuple[int, int, int]] = []
        self.boot = 100.0
        self.wall_per_poll, self.boot_per_poll = wall_per_poll, boot_per_poll
        ctx = self.assembly.context
        ctx.options.step_timeout_s = STEP_TIMEOUT_S
        ctx.session = SimpleNamespace(clock=self.wall, fleet=self.fleet)  # type: ignore[assignment]
        ctx.agents = SimpleNamespace(
            start_phase=self._accept, last_heard=lambda key: None, clear_to_close=self._clear
        )  # type: ignore[assignment]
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

    def _clear(self, key: Any, seq: int) -> Future:
        vehicle = key[1]
        self.clears.append((vehicle, seq, self.polls))
        future: Future = Future()
        future.set_result(SimpleNamespace(result=self.answer_clear(vehicle)))
        return future

    def complete(self, vehicle: int) -> None:
        """`vehicle` has done its phases of the step (its heartbeats say so from now on)."""
        self.words[vehicle] = ModeWord(
            self.mission_of(vehicle).steps[self.step][1], 0, AgentStatus.DONE, DockState.IDLE
        )

    def mission_of(self, vehicle: int) -> AgentMission:
        return next(m for m in self.missions.missions.values() if m.vehicle == vehicle)

    def _report(self) -> None:
        for v in self.vehicles:
            self.feed.heartbeat(v)
            self.feed.agent_heartbeat(v, self.words[v])
            self.feed.telemetry(v, self.boot)

    def _poll(self, seconds: float) -> None:
        self.wall.now += self.wall_per_poll
        self.boot += self.boot_per_poll
        self.polls += 1
        self.on_poll(self)
        self._report()

    def run_step(self) -> Failure | None:
        return self.assembly.runner.run_step(self.step)

    def run_to_failure(self) -> tuple[str, float, float]:
        """The step's failure and the wall and boot seconds that had passed at it."""
        failure = self.run_step()
        assert failure is not None
        return failure.reason, self.wall.now - self.started[0], self.boot - self.started[1]
