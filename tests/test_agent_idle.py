"""What an idle agent wakes up for (issue 19: the idle cost of a hovering agent): its
ground-station loop ticks fast only while the link has a timer pending, its autopilot's
telemetry is at full rate only while a phase runs (onboard/mission_agent.py), and the periodic
loops of the agents of one process wake together (onboard/ticks.py)."""

from __future__ import annotations

import asyncio
import socket
from itertools import pairwise
from types import SimpleNamespace

import pytest

from onboard import mission_agent
from onboard.interfaces.phases import AgentStatus
from onboard.mission_agent import Agent
from onboard.ticks import sleep_to_next_tick


class _CountingLink:
    """The part of GcsLink that gcs_loop uses, on a real socket, counting polls."""

    def __init__(self) -> None:
        self.sock, self.peer = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.polls = 0
        self.timers_pending = False
        self.start_upload_on_datagram = False

    def fileno(self) -> int:
        return self.sock.fileno()

    def poll(self) -> None:
        self.polls += 1
        try:
            self.sock.recv(100)
        except BlockingIOError:
            return
        if self.start_upload_on_datagram:
            self.timers_pending = True

    def close(self) -> None:
        self.sock.close()
        self.peer.close()


async def _polls_reach(link: _CountingLink, more: int, timeout_s: float) -> bool:
    """Whether `more` polls happen within `timeout_s` (polled for on the loop's own clock)."""
    target = link.polls + more
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while link.polls < target and loop.time() < deadline:
        await asyncio.sleep(0.01)
    return link.polls >= target


@pytest.mark.timeout(30)
def test_the_ground_station_loop_ticks_slowly_until_a_datagram_starts_an_upload() -> None:
    link = _CountingLink()

    async def scenario() -> None:
        agent = SimpleNamespace(_loop=asyncio.get_running_loop(), gcs=link)
        task = asyncio.create_task(Agent.gcs_loop(agent))  # type: ignore[arg-type]
        try:
            assert await _polls_reach(link, 1, 1.0)  # the loop's first poll
            # Nothing pending: about one tick a second (a 50 ms tick gave ~16 in 0.8 s).
            assert not await _polls_reach(link, 3, 0.8)
            # A mission COUNT arrives: the upload's re-requests need the fast tick at once.
            link.start_upload_on_datagram = True
            link.peer.send(b"x")
            assert await _polls_reach(link, 5, 0.5)
            link.timers_pending = False  # the upload ended: the fast sleep running ends
            assert await _polls_reach(link, 1, 2 * mission_agent.GCS_TICK_S)
            assert not await _polls_reach(link, 3, 0.8)
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

    try:
        asyncio.run(scenario())
    finally:
        link.close()


def test_the_autopilot_is_active_exactly_while_a_phase_or_the_landing_runs() -> None:
    told: list[bool] = []
    agent = SimpleNamespace(
        id=1,
        status=AgentStatus.IDLE,
        phases=[],
        seq=0,
        gcs=SimpleNamespace(statustext=lambda *_: None),
        autopilot=SimpleNamespace(set_active=told.append),
        send_heartbeat=lambda: None,
    )
    for status in (
        AgentStatus.WAITING,
        AgentStatus.RUNNING,
        AgentStatus.HELD,
        AgentStatus.LANDING,
        AgentStatus.DONE,
        AgentStatus.RUNNING,
        AgentStatus.FAILED,
        AgentStatus.PASSIVE,
    ):
        Agent._set_status(agent, status)  # type: ignore[arg-type]
    assert told == [False, True, False, True, False, True, False, False]


@pytest.mark.timeout(30)
def test_periodic_loops_started_apart_wake_together() -> None:
    """The report loop and failsafe tick of every agent in a process share one wake-up per
    period (onboard/ticks.py) instead of each waking the process on its own."""
    period = 0.1

    async def scenario() -> list[list[float]]:
        loop = asyncio.get_running_loop()
        woke: list[list[float]] = [[], []]

        async def periodic(times: list[float]) -> None:
            for _ in range(3):
                await sleep_to_next_tick(period)
                times.append(loop.time())

        first = asyncio.create_task(periodic(woke[0]))
        await asyncio.sleep(0.037)  # the second loop starts out of phase with the first
        second = asyncio.create_task(periodic(woke[1]))
        await asyncio.wait_for(asyncio.gather(first, second), 5.0)
        return woke

    woke = asyncio.run(scenario())
    # The same grid points: the second loop's wake-ups are the first's, one period later.
    for t in woke[1]:
        assert min(abs(t - u) for u in [*woke[0], woke[0][-1] + period]) < 0.02
    assert all(later - earlier > 0.5 * period for earlier, later in pairwise(woke[0]))
