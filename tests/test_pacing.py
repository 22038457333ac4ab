"""The paced clock (sitl_mock/pacing.py): the simulator waits for the docking cameras that report
to it, not for the ones that stopped, and `--speed` is a ceiling (`max`: none)."""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
from typing import Any

import pytest

from gcs.ports import free_tcp_port
from onboard.interfaces.enums import WORLD_KEY, pace_key
from onboard.interfaces.zenoh_session import open_session
from sitl_mock.bodies import WorldSnapshot
from sitl_mock.pacing import PACE_GRID_S, Pacer, PaceReporter, next_frame_time
from sitl_mock.sim import HELD_DEBT_S, CliError, Options, parse_options
from tests.support.sitl import running_sitl
from tests.support.waiting import wait_for, wait_until

PERIOD_S = 1.0 / 30.0


# --- the pacer on its own: a session that hands the test its subscriber's callback -----------


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key
        self.payload = self

        self._payload = payload

    def to_bytes(self) -> bytes:
        return self._payload


class _Session:
    def __init__(self) -> None:
        self.callback: Any = None

    def declare_subscriber(self, key: str, callback: Any) -> Any:
        self.callback = callback
        return self

    def undeclare(self) -> None:
        pass

    def send(self, module_id: int, report: dict[str, Any] | bytes) -> None:
        payload = report if isinstance(report, bytes) else json.dumps(report).encode()
        self.callback(_Sample(pace_key(module_id), payload))


class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def pacer() -> Any:
    session, clock, lines = _Session(), _Clock(), []
    pacer = Pacer(session, vehicles=4, grace_s=2.0, clock=clock, log=lines.append)
    yield pacer, session, clock, lines
    pacer.close()


def test_next_frames_fall_on_the_grid_one_period_on() -> None:
    assert next_frame_time(1.0, PERIOD_S) == pytest.approx(1.04)
    assert next_frame_time(1.04, PERIOD_S) == pytest.approx(1.08)
    assert next_frame_time(1.0, 0.02) == pytest.approx(1.02)  # a period on the grid stays
    for t in (0.0, 0.37, 12.345):
        later = next_frame_time(t, PERIOD_S)
        assert later >= t + PERIOD_S - 1e-6
        assert abs(later / PACE_GRID_S - round(later / PACE_GRID_S)) < 1e-6


def test_the_world_is_held_by_the_slowest_camera_until_it_releases(pacer: Any) -> None:
    pacer, session, _clock, _lines = pacer
    assert pacer.hold(world_t=5.0) == math.inf  # nobody docking: no limit
    session.send(1, {"t": 5.0, "period": PERIOD_S})
    session.send(2, {"t": 4.5, "period": PERIOD_S})
    assert pacer.hold(world_t=5.0) == pytest.approx(4.54)
    assert pacer.limiting() == 2
    session.send(2, {"t": 5.2, "period": PERIOD_S})
    assert pacer.hold(world_t=5.0) == pytest.approx(5.04)  # now module 1 is the slowest
    session.send(1, {"release": True})
    assert pacer.hold(world_t=5.0) == pytest.approx(5.24)
    session.send(2, {"release": True})
    assert pacer.hold(world_t=5.0) == math.inf


def test_a_camera_without_a_frame_holds_the_world_one_period_after_now(pacer: Any) -> None:
    pacer, session, _clock, _lines = pacer
    session.send(3, {"t": None, "period": PERIOD_S})
    assert pacer.hold(world_t=7.0) == pytest.approx(7.04)
    session.send(3, {"t": None, "period": PERIOD_S})  # still no frame: it keeps its place
    assert pacer.hold(world_t=7.04) == pytest.approx(7.04)


def test_a_silent_camera_stops_holding_after_the_grace_period_and_it_is_logged(
    pacer: Any,
) -> None:
    pacer, session, clock, lines = pacer
    session.send(1, {"t": 3.0, "period": PERIOD_S})
    assert pacer.hold(world_t=3.04) == pytest.approx(3.04)
    clock.now += 1.9
    assert pacer.hold(world_t=3.04) == pytest.approx(3.04)  # within the grace period
    clock.now += 0.2
    assert pacer.hold(world_t=3.04) == math.inf
    assert pacer.dropped == [1]
    assert any("module 1 has not reported for 2 s" in line for line in lines)
    session.send(1, {"t": 9.0, "period": PERIOD_S})  # back: held again, and that is said too
    assert pacer.hold(world_t=9.0) == pytest.approx(9.04)
    assert any("module 1 reports again" in line for line in lines)


def test_the_wait_is_counted_on_the_camera_that_held_the_world(pacer: Any) -> None:
    pacer, session, _clock, _lines = pacer
    session.send(1, {"t": 1.0, "period": PERIOD_S})
    session.send(2, {"t": 2.0, "period": PERIOD_S})
    pacer.hold(world_t=1.04)
    pacer.note_wait(0.5)
    assert pacer.waited_on == {1: 0.5}
    assert pacer.summary() == "waited 0.5 s for cameras (module 1 0.5 s)"


@pytest.mark.parametrize(
    ("module_id", "payload", "why"),
    [
        (9, b'{"t": 1.0, "period": 0.03}', "not a module of this simulator (1..4)"),
        (1, b"\xff\x00", "not JSON"),
        (1, b"[1, 2]", "not a JSON object"),
        (1, b'{"t": "soon", "period": 0.03}', "bad frame time 'soon'"),
        (1, b'{"t": -1, "period": 0.03}', "bad frame time -1"),
        (1, b'{"t": 1.0, "period": 0}', "bad frame period 0"),
        (1, b'{"t": 1.0, "period": 5}', "bad frame period 5"),
        (1, b'{"t": 1.0}', "bad frame period None"),
    ],
)
def test_a_bad_report_is_ignored_with_one_line_once(
    pacer: Any, module_id: int, payload: bytes, why: str
) -> None:
    pacer, session, _clock, lines = pacer
    session.send(module_id, payload)
    session.send(module_id, payload)
    assert pacer.hold(world_t=1.0) == math.inf
    assert len(lines) == 1 and why in lines[0] and "\n" not in lines[0]


# --- the command line ----------------------------------------------------------------------


def test_speed_max_parses_and_renders_back() -> None:
    options = parse_options(["--vehicles", "2", "--speed", "max"])
    assert math.isinf(options.speed)
    assert parse_options(options.argv()) == options
    assert "max" in options.argv()
    assert Options(speed=4.0).argv()[options.argv().index("--speed") + 1] != "max"


@pytest.mark.parametrize("bad", [["--speed", "0"], ["--speed", "fast"], ["--speed", "nan"],
                                 ["--pace-grace", "0"], ["--pace-grace", "inf"]])  # fmt: skip
def test_bad_pacing_arguments_are_one_line_errors(bad: list[str]) -> None:
    with pytest.raises(CliError) as error:
        parse_options(["--vehicles", "2", *bad])
    assert "\n" not in str(error.value)


# --- a real simulator process, held by a test's own slow camera ----------------------------


class _SlowCamera:
    """A camera client of the simulator's world stream that reports like `--camera sim`, and
    checks that the world never ran past the frame it is due."""

    def __init__(self, endpoint: str, module_id: int) -> None:
        self.session = open_session(connect=[endpoint], mode="client")
        self.reporter = PaceReporter(self.session, module_id)
        self.latest: WorldSnapshot | None = None
        self.newest_t = -math.inf
        self._lock = threading.Lock()
        self._subscriber = self.session.declare_subscriber(WORLD_KEY, self._on_snapshot)

    def _on_snapshot(self, sample: Any) -> None:
        snapshot = WorldSnapshot.from_bytes(sample.payload.to_bytes())
        with self._lock:
            self.latest = snapshot
            self.newest_t = max(self.newest_t, snapshot.t)

    def world_t(self) -> float:
        with self._lock:
            return self.newest_t

    def close(self) -> None:
        self._subscriber.undeclare()
        self.reporter.close()
        self.session.close()


def test_the_simulator_waits_for_a_slow_camera_then_goes_on_without_a_silent_one() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    args = ["--zenoh", endpoint, "--speed", "max", "--pace-grace", "1.5"]
    with running_sitl(2, *args, offboard=False) as sitl:
        camera = _SlowCamera(endpoint, module_id=1)
        try:
            wait_for(lambda: camera.world_t() > 0, "the first world snapshot", 10.0)
            seen: float | None = None
            frames = []
            for k in range(12):  # a camera far slower than the world could run at --speed max
                camera.reporter.acted(seen, PERIOD_S)
                due = next_frame_time(camera.world_t() if seen is None else seen, PERIOD_S)
                wait_for(lambda due=due: camera.world_t() >= due - 1e-6, f"the frame at {due}")
                seen = camera.world_t()
                frames.append(seen)
                if k > 0:  # (the first frame is whatever the world showed before it was held)
                    # No further than one frame ahead: the world stands at the frame it gave.
                    assert not wait_until(lambda s=seen: camera.world_t() > s + 1e-6, 0.1)
            steps = [b - a for a, b in itertools.pairwise(frames[1:])]
            assert steps and all(s == pytest.approx(0.04, abs=1e-6) for s in steps), frames
            # Silent now: after the grace period the world runs on at full speed, and says so.
            camera.reporter.acted(seen, PERIOD_S)
            wait_for(
                lambda: "module 1 has not reported for 1.5 s" in sitl.stderr_text(),
                "the pacing log line",
                10.0,
            )
            wait_for(lambda: camera.world_t() > frames[-1] + 5.0, "the world running on", 10.0)
            wait_for(lambda: "waited" in sitl.stderr_text(), "the wait in the rate line", 10.0)
        finally:
            camera.close()


def test_at_speed_1_a_world_released_after_a_long_stand_reaches_the_next_frame_at_once() -> None:
    """A camera slower than its period holds the world; released, the world catches up to the
    camera's next frame at once instead of stepping to it at 1x after the stand (the stand and
    the stepping would add up: the hourglass at 1x ran at 0.3x real time). It never runs ahead
    of real time: frames acted on at once come no faster than 1x."""
    period = 0.4  # long, so that the stand and the catch-up are far apart in wall time
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with running_sitl(2, "--zenoh", endpoint, "--speed", "1", offboard=False):
        camera = _SlowCamera(endpoint, module_id=1)
        try:
            wait_for(lambda: camera.world_t() > 0, "the first world snapshot", 10.0)
            seen = None  # the first frame is whatever the world showed before it was held
            for _ in range(2):
                camera.reporter.acted(seen, period)
                due = next_frame_time(camera.world_t() if seen is None else seen, period)
                wait_for(lambda d=due: camera.world_t() >= d - 1e-6, f"the frame at {due}", 10.0)
                seen = camera.world_t()
            # The camera works on that frame for a second: the world stands meanwhile.
            assert not wait_until(lambda: camera.world_t() > seen + 1e-6, 1.0)
            released = time.monotonic()
            camera.reporter.acted(seen, period)
            due = next_frame_time(seen, period)
            wait_for(lambda: camera.world_t() >= due - 1e-6, f"the frame at {due}", 10.0)
            assert time.monotonic() - released < period * 0.75  # stepped at 1x: 0.36-0.4 s
            # A camera that acts on each frame at once: never ahead of real time by more than
            # the debt a held world keeps (it owes the world each wait for a report, too).
            started, seen = time.monotonic(), camera.world_t()
            for _ in range(3):
                camera.reporter.acted(seen, period)
                due = next_frame_time(seen, period)
                wait_for(lambda d=due: camera.world_t() >= d - 1e-6, f"the frame at {due}", 10.0)
                seen = camera.world_t()
            assert time.monotonic() - started >= 3 * period - HELD_DEBT_S - 0.05
        finally:
            camera.close()
