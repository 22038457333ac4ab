"""The agent's docking loop takes each simulated frame once: a world snapshot it has already
seen (a starved simulator publishes one for up to a second) is not rendered and searched
again, and the loop's time does not move."""

from __future__ import annotations

import asyncio
import math

from onboard.agent import Agent
from sitl_mock.bodies import ModulePose, WorldSnapshot
from sitl_mock.camera import SimCamera


def _snapshot(t: float) -> WorldSnapshot:
    modules = [ModulePose(1, 0.0, 0.0, 1.5, 0.0), ModulePose(2, 1.5, 0.0, 1.5, math.pi)]
    return WorldSnapshot(t=t, modules=modules, structures=[[1], [2]])


def test_a_snapshot_already_seen_gives_no_frame_and_is_not_rendered_again() -> None:
    world = {"now": _snapshot(10.0)}
    camera = SimCamera(1, lambda: world["now"], paced=False)
    renders: list[float] = []
    render = camera.renderer.render

    def counted(snapshot: WorldSnapshot, viewer: int) -> object:
        renders.append(snapshot.t)
        return render(snapshot, viewer)

    camera.renderer.render = counted  # type: ignore[method-assign]
    agent = Agent.__new__(Agent)  # only the frame clock is used
    agent._last_frame_time = 0.0

    def take() -> tuple[bool, object, float]:
        return asyncio.run(agent._next_frame(camera))

    ok, frame, now = take()
    assert ok and frame is not None and now == 10.0
    ok, frame, now = take()  # the simulator has not moved
    assert (ok, frame, now) == (False, None, 10.0)
    world["now"] = _snapshot(10.1)
    ok, frame, now = take()
    assert ok and frame is not None and now == 10.1
    assert renders == [10.0, 10.1]
