"""The world publisher over real Zenoh: snapshots at >= 50 Hz, events, latch states, calibration."""

from __future__ import annotations

import json
import queue
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from onboard.interfaces.calibration import CalibrationError, default_calibration, fetch_calibration
from onboard.interfaces.enums import (
    LATCH_KEY_FORMAT,
    SIM_KEY_PREFIX,
    WORLD_EVENTS_KEY,
    WORLD_KEY,
    latch_key,
)
from onboard.interfaces.zenoh_session import open_session
from sitl_mock.bodies import WorldSnapshot
from sitl_mock.world import MotionTarget, World
from sitl_mock.world_publisher import WorldPublisher
from tests.support.ports import free_tcp_port
from tests.support.waiting import wait_for

TIMEOUT_S = 10.0


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(simulator side listening on a free port, subscriber side connected to it)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    sim = open_session(listen=[endpoint])
    viewer = open_session(connect=[endpoint])
    try:
        yield sim, viewer
    finally:
        viewer.close()
        sim.close()


def collect(session: zenoh.Session, key: str) -> tuple[Any, queue.Queue]:
    received: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(
        key, lambda s: received.put((time.monotonic(), str(s.key_expr), s.payload.to_bytes()))
    )
    return sub, received


def drain(q: queue.Queue) -> list[tuple[float, str, bytes]]:
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


def wait_until_matched(publisher: WorldPublisher, world: World, q: queue.Queue) -> None:
    """Publish until the first snapshot arrives: the subscriber is declared on both sides."""

    def arrived() -> bool:
        publisher.publish(world.snapshot())
        return not q.empty()

    wait_for(arrived, "the subscriber to receive a first snapshot", timeout_s=TIMEOUT_S)


def test_every_snapshot_published_while_the_world_steps_arrives_rate_limited(sessions) -> None:
    """Every snapshot the sim loop publishes arrives, in order, at most 60 Hz wall. The rate
    the loop reaches depends on the machine's load: benchmarks/results/world_step.md has it."""
    sim, viewer = sessions
    world = World(10, gps_noise_m=0.0, wind=False)
    for v in world.module_ids():
        world.set_armed(v, True)
        world.command(v, MotionTarget(position=(*world.home(v)[:2], 2.0)))
    publisher = WorldPublisher(sim)
    sub, q = collect(viewer, WORLD_KEY)
    try:
        wait_until_matched(publisher, world, q)
        drain(q)
        already = publisher.published
        physics_dt = 0.005
        start = time.monotonic()
        sim_start = world.t
        while time.monotonic() - start < 2.0:  # the sim loop: 200 Hz physics, real time
            world.step(physics_dt)
            if publisher.due():
                publisher.publish(world.snapshot())
            lag = sim_start + (time.monotonic() - start) - world.t
            if lag < 0:
                time.sleep(-lag)
        sent = publisher.published - already
        assert sent > 0
        snaps: list[WorldSnapshot] = []

        def all_arrived() -> bool:  # a snapshot sent before the loop may still land first
            fresh = (WorldSnapshot.from_bytes(p) for _, _, p in drain(q))
            snaps.extend(s for s in fresh if s.t > sim_start)
            return len(snaps) >= sent

        wait_for(all_arrived, "every snapshot sent in the loop")
    finally:
        sub.undeclare()
        publisher.close()
    assert len(snaps) == sent, f"{len(snaps)} of {sent} arrived"
    assert len(snaps) <= 2.0 * 60 + 2  # rate-limited to 60 Hz wall
    sim_times = [s.t for s in snaps]
    assert sim_times == sorted(sim_times)
    assert len(snaps[-1].modules) == 10
    assert snaps[-1].pose(3).z > 0.5  # they are taking off


def test_dock_events_and_latch_states_reach_a_subscriber(sessions) -> None:
    sim, viewer = sessions
    # Two modules laid out 5 mm apart face to face: the magnets snap on the first step.
    world = World(2, layout=[(0.0, 0.0), (0.505, 0.0)], gps_noise_m=0.0, wind=False)
    now = [0.0]  # the publisher's clock, advanced one 60 Hz period per publish

    def publish() -> bool:
        now[0] += 1 / 60
        return publisher.publish(world.snapshot())

    publisher = WorldPublisher(sim, clock=lambda: now[0])
    sub_events, events_q = collect(viewer, WORLD_EVENTS_KEY)
    sub_latch, latch_q = collect(viewer, LATCH_KEY_FORMAT.format(id="*"))
    sub_world, world_q = collect(viewer, WORLD_KEY)
    try:
        wait_for(lambda: publish() and not world_q.empty(), "a first snapshot", timeout_s=TIMEOUT_S)
        # Every module's state is re-sent each (publisher clock) second: a late joiner learns it.
        wait_for(
            lambda: publish() and latch_q.qsize() >= 2,
            "the periodic latch states",
            timeout_s=TIMEOUT_S,
        )
        initial = {json.loads(p)["id"]: json.loads(p) for _, _, p in drain(latch_q)}
        assert initial[1]["faces"] == {"front": None, "left": None, "back": None, "right": None}
        events = world.step(0.005)
        assert [e["type"] for e in events] == ["dock"]
        assert publisher.publish_events(events) == 1
        wait_for(lambda: not events_q.empty(), "the dock event", timeout_s=TIMEOUT_S)
        (_, key, payload) = events_q.get_nowait()
        assert key == WORLD_EVENTS_KEY
        dock = json.loads(payload)
        assert dock["type"] == "dock" and sorted(dock["ids"]) == [1, 2]
        assert dock["gap_mm"] == pytest.approx(5.0, abs=0.01)
        # A change goes out with the next snapshot, not a second later.
        publish()
        wait_for(lambda: latch_q.qsize() >= 2, "the changed latch states", timeout_s=TIMEOUT_S)
        states = {json.loads(p)["id"]: (k, json.loads(p)) for _, k, p in drain(latch_q)}
        key1, state1 = states[1]
        assert key1 == latch_key(1) == f"{SIM_KEY_PREFIX}/latch/1"
        assert state1["faces"]["front"] == 2 and state1["faces"]["back"] is None
        assert states[2][1]["faces"]["back"] == 1
        assert state1["structure"] == [1, 2] and state1["master"] == states[2][1]["master"]
        # Unchanged latches are not re-sent with every snapshot: 30 snapshots (half a second),
        # at most one periodic refresh of both modules.
        drain(world_q)
        for _ in range(30):
            assert publish()
        wait_for(lambda: world_q.qsize() >= 30, "30 more snapshots", timeout_s=TIMEOUT_S)
        assert latch_q.qsize() <= 2
    finally:
        for sub in (sub_events, sub_latch, sub_world):
            sub.undeclare()
        publisher.close()


def test_calibration_queryable_serves_the_camera_calibration(sessions) -> None:
    sim, viewer = sessions
    publisher = WorldPublisher(sim)
    try:
        calibration = None

        def answered() -> bool:
            nonlocal calibration
            try:
                calibration = fetch_calibration(viewer, timeout_s=1.0)
            except CalibrationError:
                return False
            return True

        wait_for(answered, "a calibration reply", timeout_s=TIMEOUT_S)
        assert calibration == default_calibration()
    finally:
        publisher.close()


def test_publisher_owning_its_session_publishes_its_world() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    world = World(3, gps_noise_m=0.0)
    publisher = WorldPublisher(world, listen=[endpoint])
    viewer = open_session(connect=[endpoint])
    sub, q = collect(viewer, WORLD_KEY)
    try:

        def arrived() -> bool:
            publisher.publish(extra={"rtf": 1.0})
            return not q.empty()

        wait_for(arrived, "a snapshot from the world-owning publisher", timeout_s=TIMEOUT_S)
        snap = WorldSnapshot.from_bytes(q.get_nowait()[2])
        assert [m.id for m in snap.modules] == [1, 2, 3]
        assert snap.extra["rtf"] == 1.0
    finally:
        sub.undeclare()
        viewer.close()
        publisher.close()


def test_rate_limit_and_bad_arguments() -> None:
    now = [0.0]
    session = open_session()
    try:
        publisher = WorldPublisher(session, max_rate_hz=50.0, clock=lambda: now[0])
        world = World(1, gps_noise_m=0.0)
        sent = 0
        for _ in range(1000):  # 1 s of 1 ms ticks
            sent += publisher.publish(world.snapshot())
            now[0] += 0.001
        assert sent == 50
        now[0] += 1.0
        with pytest.raises(ValueError, match="needs a snapshot"):
            publisher.publish()
        publisher.close()
        with pytest.raises(ValueError, match="max_rate_hz"):
            WorldPublisher(session, max_rate_hz=0.0)
    finally:
        session.close()
