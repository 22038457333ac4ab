"""The view's recording and the assembly's plain progress (gcs/view, gcs/progress.py).

A short flight with the real physics (`sitl_mock.world.World`) and the real world publisher on
Zenoh; a `Recorder` connects as a client, like `modquad-gcs view --record` or the demo's; the
recording is read back (`gcs.view.readback`): every module's track, every dock, camera frames.
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import time
import urllib.request
from types import SimpleNamespace

import pytest

pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install -e '.[test]')")

from gcs.cli import main
from gcs.view import Recorder
from gcs.view.readback import read_recording
from onboard.camera_publisher import CameraPublisher
from onboard.interfaces.calibration import default_calibration
from onboard.interfaces.zenoh_session import open_session
from onboard.vision import TagDetector
from planner.plan import plan_from_dict
from sitl_mock.renderer import Renderer
from sitl_mock.world import MotionTarget, World
from sitl_mock.world_publisher import WorldPublisher
from tests.support.plans import pair_plan
from tests.support.ports import free_tcp_port
from tests.support.sitl import running_sitl
from tests.support.waiting import wait_for

ALT = 2.0
NAN = math.nan
WAIT_S = 30.0


class PacedFlight:
    """Steps a quiet world about 5x faster than real time and publishes it, like modquad-sitl."""

    def __init__(self, world: World, publisher: WorldPublisher) -> None:
        self.world, self.publisher = world, publisher
        self.events: list[dict] = []

    def run_until(self, done, sim_timeout_s: float) -> None:
        end = self.world.t + sim_timeout_s
        while not done():
            if self.world.t > end:
                raise AssertionError(f"not reached in {sim_timeout_s} s sim time: {self.events}")
            for _ in range(5):
                events = self.world.step(0.01)
                self.events += events
                self.publisher.publish_events(events)
            self.publisher.publish()
            time.sleep(0.01)  # pacing: the world's clock, not a wait for anything


def test_recording_holds_every_track_every_dock_and_camera_frames(tmp_path, capsys) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    world = World(3, layout=[(0, 0, 0), (1.2, 0, 0), (0, 3, 0)], gps_noise_m=0.0, wind=False)
    publisher = WorldPublisher(world, listen=[endpoint])
    agent_session = open_session(connect=[endpoint], mode="client")
    path = tmp_path / "run.rrd"
    recorder = Recorder(path, endpoint, plan=plan_from_dict(pair_plan()))
    flight = PacedFlight(world, publisher)
    camera = CameraPublisher(agent_session, 1, max_hz=50.0)
    try:
        flight.run_until(lambda: recorder.status()["frames"] > 0, 20.0)  # subscribed
        for vid in (1, 2, 3):
            world.set_armed(vid, True)
            p = world.truth(vid)
            world.command(vid, MotionTarget(position=(p.x, p.y, ALT), yaw=0.0))
        flight.run_until(lambda: all(abs(world.truth(v).z - ALT) < 1e-3 for v in (1, 2, 3)), 20)
        # What module 1's camera sees of module 2's back, and the tag found in it: one frame.
        frame = Renderer().render(world.snapshot(), 1)
        seen = TagDetector(default_calibration()).detect(frame)
        assert seen and seen[0].module_id == 2
        tag = seen[0]
        wait_for(lambda: camera.publish_detection(frame, world.t, tag), "a camera frame", WAIT_S)
        # Module 1's front closes on module 2's back at 0.1 m/s: one dock.
        world.command(1, MotionTarget(position=(NAN, NAN, ALT), velocity=(0.1, 0, NAN), yaw=0.0))
        flight.run_until(lambda: any(e["type"] == "dock" for e in flight.events), 20.0)
        flight.run_until(lambda: recorder.status()["camera_frames"] > 0, 20.0)
        flight.run_until(lambda: recorder.status()["docks"] >= 1, 20.0)
        assert recorder.status()["docks_planned"] == 1  # the pair plan's one dock action
    finally:
        recorder.close()
        camera.close()
        agent_session.close()
        publisher.close()
    docks = [e for e in flight.events if e["type"] == "dock"]
    assert len(docks) == 1
    record = read_recording(tmp_path)  # the run's folder, as `modquad-gcs replay RUN` takes it
    assert sorted(record.tracks) == [1, 2, 3]
    assert "/world/target" in record.entities  # the plan's shape, ghosted
    for vid, track in record.tracks.items():
        assert len(track) >= 5, vid
        assert track[-1][3] == pytest.approx(ALT, abs=0.05), vid  # it took off
    assert record.tracks[1][-1][1] > record.tracks[1][0][1] + 0.1  # module 1 flew +x
    assert len(record.events["dock"]) == len(docks)
    assert "[1, 2]" in record.events["dock"][0]
    assert record.camera_frames == {1: 1}
    assert record.camera_detections == {1: 1}
    assert main(["replay", str(tmp_path), "--summary"]) == 0
    summary = capsys.readouterr().out
    assert "3 module tracks" in summary and "events/dock: 1" in summary
    assert "camera frames: 1 (1 with a tag)" in summary


def test_view_and_replay_refuse_bad_input_in_one_line(tmp_path, capsys) -> None:
    assert main(["replay", str(tmp_path)]) == 2  # a folder with no recording
    assert main(["view", "--zenoh", "tcp/127.0.0.1:1", "--duration", "1"]) == 2  # nobody there
    assert main(["view", "--zenoh", "tcp/127.0.0.1:1", "--duration", "0"]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 3 and all(e.startswith("modquad-gcs: error: ") for e in errors), errors


class FakeAssembly:
    def __init__(self) -> None:
        self.state = SimpleNamespace(phase="planning", message="", steps=[], failures=[])


def test_plain_progress_prints_one_line_per_step_start_end_dock_and_failure() -> None:
    from gcs.progress import PlainProgress

    assembly = FakeAssembly()
    plain = PlainProgress()
    assert plain.lines(assembly) == ["assembly: planning"]  # type: ignore[arg-type]
    s = assembly.state
    s.phase = "step 1"
    s.steps.append(SimpleNamespace(step=1, started=10.0, ended=None, done=0, total=2))
    assert plain.lines(assembly) == ["assembly: step 1 started (0/2 docks)"]  # type: ignore[arg-type]
    s.steps[0].done = 2
    s.steps[0].ended = 41.5
    s.failures.append(SimpleNamespace(module=5, vehicle=7, step=1, reason="no tag", replaced_by=9))
    assert plain.lines(assembly) == [  # type: ignore[arg-type]
        "assembly: step 1 dock 1/2",
        "assembly: step 1 dock 2/2",
        "assembly: step 1 ended 2/2 in 31.5 s",
        "assembly: FAILURE module 5 (vehicle 7) at step 1: no tag, replaced by vehicle 9",
    ]
    s.phase, s.message = "assembled", "2 docks"
    assert plain.lines(assembly) == ["assembly: assembled: 2 docks"]  # type: ignore[arg-type]
    assert plain.lines(assembly) == []  # type: ignore[arg-type]


def test_progress_view_off_a_terminal_writes_plain_lines_to_its_console() -> None:
    from rich.console import Console

    from gcs.progress import ProgressView

    assembly = FakeAssembly()
    out = io.StringIO()
    console = Console(file=out)  # a StringIO is not a terminal
    assert not console.is_terminal
    with ProgressView(assembly, console):  # type: ignore[arg-type]
        wait_for(lambda: "assembly: planning" in out.getvalue(), "the first plain line", 5.0)
        assembly.state.phase = "step 1"
        assembly.state.steps.append(
            SimpleNamespace(step=1, started=0.0, ended=None, done=1, total=1)
        )
    assert out.getvalue().splitlines() == [
        "assembly: planning",
        "assembly: step 1 started (0/1 docks)",
        "assembly: step 1 dock 1/1",
    ]


def test_without_a_simulator_modules_are_where_the_ground_station_estimates_them(tmp_path) -> None:
    import rerun as rr

    from gcs.view.scene import FleetScene

    stream = rr.RecordingStream("modquad-vi-test")
    stream.set_sinks(rr.FileSink(str(tmp_path / "run.rrd")))
    plan = plan_from_dict(pair_plan())
    scene = FleetScene(stream, plan=plan)
    vehicle = {"link": 0, "mode": "POSCTL", "lost": False, "heartbeat_age_s": 0.4, "loss": 0.0}
    scene.fleet(
        {
            "vehicles": [
                {**vehicle, "sysid": 1, "lat": 47.0, "lon": 8.0, "relative_alt_m": 1.0},
                {**vehicle, "sysid": 2, "lat": 47.00001, "lon": 8.0, "relative_alt_m": 1.0,
                 "agent": {"phase": "TAKEOFF", "code": 1}},
                {**vehicle, "sysid": 5, "link": 1, "lost": True, "lat": None, "lon": None},
            ]
        }
    )  # fmt: skip
    status = scene.snapshot()
    by_id = {m["id"]: m for m in status["modules"]}
    assert sorted(by_id) == [1, 2, 245]  # vehicle i = sysid + 240 x link (docs/PROTOCOL.md)
    assert by_id[1]["source"] == by_id[2]["source"] == "gps"
    assert (by_id[1]["x"], by_id[1]["y"]) == (0.0, 0.0)  # metres from the first vehicle seen
    assert by_id[2]["y"] == pytest.approx(1.11, abs=0.01) and by_id[2]["x"] == 0.0
    assert by_id[2]["phase"] == "TAKEOFF" and by_id[1]["link"] == "0.4s 0%"
    assert by_id[245]["link"] == "LOST" and by_id[245]["x"] is None
    stream.flush()  # still open, as a run that was killed leaves it: readable all the same
    entities = read_recording(tmp_path / "run.rrd").entities
    assert "/world/modules" in entities  # the estimates, drawn grey
    assert "/world/target" not in entities  # ghosted only once the world's truth places it


def test_camera_frames_are_rate_limited_and_carry_their_detection() -> None:
    import json

    import cv2
    import numpy as np

    sent: list[tuple[bytes, str]] = []

    class Publisher:
        def put(self, payload: bytes, attachment: str) -> None:
            sent.append((payload, attachment))

        def undeclare(self) -> None:
            pass

    session = SimpleNamespace(declare_publisher=lambda key, **_: Publisher())
    now = [0.0]
    camera = CameraPublisher(session, 4, max_hz=2.0, clock=lambda: now[0])
    frame = np.zeros((48, 64), np.uint8)
    assert camera.publish(frame, 1.0, tag_id=7, corners=[(1, 2), (3, 2), (3, 4), (1, 4)])
    now[0] = 0.4
    assert not camera.due() and not camera.publish(frame, 1.4)
    now[0] = 0.5
    assert camera.publish(frame, 1.5)
    assert camera.published == 2 and len(sent) == 2
    jpeg, meta = sent[0]
    assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE).shape == (48, 64)
    assert json.loads(meta) == {
        "id": 4, "t": 1.0, "width": 64, "height": 48, "tag_id": 7,
        "corners": [[1.0, 2.0], [3.0, 2.0], [3.0, 4.0], [1.0, 4.0]], "pose": None,
    }  # fmt: skip
    assert json.loads(sent[1][1])["corners"] is None
    # With nobody subscribed (no recorder, no view) a docking agent encodes nothing.
    Publisher.matching_status = SimpleNamespace(matching=False)
    now[0] = 5.0
    assert not camera.due()


def test_assemble_with_its_view_shows_the_fleet_by_gps_and_records_it(tmp_path) -> None:
    """`modquad-gcs assemble --view --record` beside a simulator (no agents, so the run fails
    once its wait runs out): the live page lists the vehicles at their GPS estimates, and the
    recording holds them."""
    recording = tmp_path / "run.rrd"
    output = tmp_path / "assemble.out"
    with running_sitl(2, offboard=False) as sitl, output.open("w") as out:
        assemble = subprocess.Popen(
            [sys.executable, "-m", "gcs.cli", "assemble", "line5", "--wait", "15", "--view",
             "--record", str(recording), "--link", f"udpin:127.0.0.1:{sitl.gcs_port}"],
            stdout=out, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            prefix = "live view at "

            def url() -> str | None:
                lines = output.read_text().splitlines()
                return next((x.removeprefix(prefix) for x in lines if x.startswith(prefix)), None)

            wait_for(lambda: url() or assemble.poll() is not None, "the live view", 120.0)
            assert url(), output.read_text()

            def modules() -> list[dict]:
                try:
                    with urllib.request.urlopen(f"{url()}status.json", timeout=5) as reply:
                        return json.load(reply)["modules"]
                except OSError:  # a slow answer on a busy machine: ask again
                    return []

            # Both listed at their GPS estimates (no simulator truth here); a vehicle is listed
            # on its first heartbeat, before its first position.
            wait_for(
                lambda: [m["source"] for m in modules()] == ["gps", "gps"],
                "both vehicles on the page at their GPS estimates",
                60.0,
            )
            assert assemble.wait(120) == 1, output.read_text()  # no agents: the wait runs out
        finally:
            if assemble.poll() is None:
                assemble.kill()
                assemble.wait(10)
    assert "/world/modules" in read_recording(recording).entities
