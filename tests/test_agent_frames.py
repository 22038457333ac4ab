"""The agent's docking loop takes each simulated frame once: a world snapshot it has already
seen (a starved simulator publishes one for up to a second) is not rendered and searched
again, and the loop's time does not move. On the monotonic clock (a real camera) the loop's
time is the computer's."""

from __future__ import annotations

import asyncio
import math
import time

from onboard.interfaces.sensors import Clock, Frame
from onboard.mission_agent import Agent
from sitl_mock.bodies import ModulePose, WorldSnapshot
from sitl_mock.camera import SimCamera
from sitl_mock.sensors import SimFrameSource


def _snapshot(t: float) -> WorldSnapshot:
    modules = [ModulePose(1, 0.0, 0.0, 1.5, 0.0), ModulePose(2, 1.5, 0.0, 1.5, math.pi)]
    return WorldSnapshot(t=t, modules=modules, structures=[[1], [2]])


def _frame_clock_only_agent() -> Agent:
    agent = Agent.__new__(Agent)  # only the frame clock is used
    agent._last_frame_time = 0.0
    return agent


def test_a_snapshot_already_seen_gives_no_frame_and_is_not_rendered_again() -> None:
    world = {"now": _snapshot(10.0)}
    renders: list[float] = []
    source = SimFrameSource(1, lambda: lambda: world["now"], paced=False)
    source.start()
    camera = source._camera
    assert isinstance(camera, SimCamera)
    render = camera.renderer.render

    def counted(snapshot: WorldSnapshot, viewer: int) -> object:
        renders.append(snapshot.t)
        return render(snapshot, viewer)

    camera.renderer.render = counted  # type: ignore[method-assign]
    agent = _frame_clock_only_agent()

    def take() -> tuple[Frame | None, float]:
        return asyncio.run(agent._next_frame(source))

    frame, now = take()
    assert frame is not None and frame.time_s == now == 10.0
    assert take() == (None, 10.0)  # the simulator has not moved
    world["now"] = _snapshot(10.1)
    frame, now = take()
    assert frame is not None and now == 10.1
    assert renders == [10.0, 10.1]
    source.stop()
    assert take() == (None, 10.1)  # between DOCK phases: no frames, the time stands


class _NoFrames:
    clock = Clock.MONOTONIC

    def read(self) -> Frame | None:
        return None


def test_on_the_monotonic_clock_the_loop_runs_on_the_computers_time() -> None:
    agent = _frame_clock_only_agent()
    before = time.monotonic()
    frame, now = asyncio.run(agent._next_frame(_NoFrames()))  # type: ignore[arg-type]
    assert frame is None and before <= now <= time.monotonic()
