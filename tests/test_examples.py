"""The scripts in examples/ run as a user runs them, and print what they say they show.

Each example runs as its own process (its own session, so the processes it starts can be
checked gone when it exits) with a timeout; the tests read its output like a user would.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs.events import EventLog
from gcs.tlog import TlogWriter
from planner.api import make_plan
from planner.shapes import parse_shape
from tests.support.ports import free_tcp_port
from tests.support.sitl import running_sitl

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
RUN_HERE = ("plan_shape.py", "fly_one_module.py", "watch_fleet.py", "read_run_logs.py")


class Example:
    """One example script running in its own process group; its output read line by line."""

    def __init__(self, name: str, *args: str) -> None:
        self.process = subprocess.Popen(
            [sys.executable, str(EXAMPLES / name), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self._arrived: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self._arrived.put(line.rstrip("\n"))
        self._arrived.put(None)  # end of output

    def wait_line(self, needle: str, timeout: float) -> str:
        """The first line (from now on) containing `needle`; AssertionError after `timeout`."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            with contextlib.suppress(queue.Empty):
                line = self._arrived.get(timeout=left)
                assert line is not None, f"exited without {needle!r}: {self.lines[-10:]}"
                self.lines.append(line)
                if needle in line:
                    return line
        raise AssertionError(f"no {needle!r} within {timeout} s: {self.lines[-10:]}")

    def finish(self, timeout: float) -> str:
        """Its whole output once it exits (AssertionError if it does not in time)."""
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"still running after {timeout} s: {self.lines[-10:]}") from None
        deadline = time.monotonic() + 10
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self._arrived.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                return "\n".join(self.lines)
            self.lines.append(line)
        raise AssertionError(f"exited, but a child holds its output open: {self.lines[-10:]}")

    def group_gone(self, timeout: float) -> bool:
        """Whether every process the example started (its process group) has exited."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                os.killpg(self.process.pid, 0)
            except ProcessLookupError:
                return True
            time.sleep(0.1)
        return False

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait(10)


@contextlib.contextmanager
def example(name: str, *args: str) -> Iterator[Example]:
    running = Example(name, *args)
    try:
        yield running
    finally:
        running.kill()  # whatever is left of it, after a failed check


def test_every_example_is_run_here() -> None:
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(RUN_HERE)


def test_plan_shape_plans_the_ascii_shape_and_plots_it(tmp_path: Path) -> None:
    picture = tmp_path / "arch.png"
    with example("plan_shape.py", "--out", str(picture)) as run:
        out = run.finish(120)
    assert run.process.returncode == 0, out
    assert "shape arch: 9 modules" in out and "#...#" in out
    planned = re.search(r"plan: master \d+, (\d+) docking steps", out)
    assert planned is not None, out
    assert len(re.findall(r"^  step \d+: ", out, re.M)) == int(planned[1])
    assert "plan valid" in out and f"wrote {picture}" in out
    assert picture.read_bytes().startswith(b"\x89PNG")


def test_plan_shape_reads_a_shape_file(tmp_path: Path) -> None:
    (tmp_path / "pair.txt").write_text("##\n")
    with example(
        "plan_shape.py", str(tmp_path / "pair.txt"), "--out", str(tmp_path / "p.png")
    ) as run:
        out = run.finish(120)
    assert run.process.returncode == 0, out
    assert "shape pair: 2 modules" in out and "1 docking steps" in out and "plan valid" in out


@pytest.mark.slow(expected_s=25)
@pytest.mark.timeout(300)
def test_fly_one_module_takes_off_stages_and_lands_then_stops_the_simulator() -> None:
    with example("fly_one_module.py", "--speed", "2") as run:
        out = run.finish(240)
        assert run.process.returncode == 0, out
        assert run.group_gone(10), "the simulator (or another child) is still running"
    lines = out.splitlines()
    taken_off = next(line for line in lines if "WAITING at phase 1" in line)
    assert float(re.search(r"([-\d.]+) m up", taken_off)[1]) > 1.5  # hovering, before STAGE
    landed = next(line for line in lines if "DONE at phase 2" in line)
    north, up = map(float, re.search(r"([-\d.]+) m north, ([-\d.]+) m up", landed).groups())
    assert abs(north - 3.0) < 1.5 and up < 0.5  # staged 3 m north, then landed there
    assert "started phase 0: TAKEOFF" in out and "started phase 1: STAGE" in out
    assert "module 1: DONE" in lines


@pytest.mark.slow(expected_s=15)
@pytest.mark.timeout(300)
def test_fly_one_module_stops_the_simulator_on_ctrl_c() -> None:
    with example("fly_one_module.py") as run:
        run.wait_line("started phase 0", 120)
        # To the script alone (a terminal's Ctrl-C reaches its children too): it must stop them.
        run.process.send_signal(signal.SIGINT)
        run.finish(60)
        assert run.group_gone(10), "the simulator is still running after Ctrl-C"


@contextlib.contextmanager
def fleet_on_zenoh(gcs_port: int, endpoint: str) -> Iterator[None]:
    """`modquad-gcs fleet --zenoh`: it publishes the fleet it hears on the GCS port."""
    command = [sys.executable, "-m", "gcs.cli", "fleet", "--link", f"udpin:127.0.0.1:{gcs_port}"]
    command += ["--zenoh", endpoint, "--duration", "120"]
    fleet = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield
    finally:
        fleet.terminate()
        fleet.wait(10)


@pytest.mark.slow(expected_s=30)
@pytest.mark.timeout(300)
def test_watch_fleet_prints_world_latches_fleet_and_events() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with (
        running_sitl(2, "--zenoh", endpoint, offboard=False) as sitl,
        example("watch_fleet.py", "--zenoh", endpoint, "--seconds", "20") as run,
    ):
        run.wait_line("watching modquad/**", 60)  # subscribed: it sees the fleet from the start
        with fleet_on_zenoh(sitl.gcs_port, endpoint):
            out = run.finish(90)
    assert run.process.returncode == 0, out
    assert re.search(r"world t=[\d.]+ s, structures \[\[1\], \[2\]\]: 1 at", out), out
    assert "latch sensor 1: nothing latched, master 1" in out
    assert "gcs event: discovered vehicle 1" in out and "gcs event: discovered vehicle 2" in out
    assert re.search(r"fleet: vehicle 1 AUTO.LOITER disarmed agent -; vehicle 2 ", out), out
    received = out.splitlines()[-1]
    assert received.startswith("received: ") and "modquad/sim/world" in received


def _write_run_logs(events_path: Path, tlog_path: Path) -> None:
    """Logs as a demo of the shape '###' writes them (the product's own writers)."""
    plan = make_plan(parse_shape("###\n", "line3", name="line3"))
    with EventLog(events_path) as log:
        log.record("mission_start", shape="line3", plan=plan.to_dict())
        for step in range(plan.docking_steps + 1):
            log.record("phase_change", step=step, plan_step=step, modules=3)
            log.record("step_complete", step=step, plan_step=step, seconds=10.0 + step)
        log.record("mission_end", success=True, message="assembled line3 (3 modules)")
    with events_path.open("a") as torn:
        torn.write('{"t": 1, "kind": "pha')  # a crash mid-write: the reader skips it
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    ground = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    t0 = 1_700_000_000.0
    with TlogWriter(tlog_path) as tlog:
        for i in range(3):
            tlog.write(0, vehicle.heartbeat_encode(2, 12, 0, 0, 4).pack(vehicle), t=t0 + i)
        for i in range(2):
            fix = vehicle.global_position_int_encode(i, 473_977_420, 85_455_940, 0, 0, 0, 0, 0, 0)
            tlog.write(4, fix.pack(vehicle), t=t0 + 3 + i)  # heard on the fifth link
        land = ground.command_long_encode(1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        tlog.write(0, land.pack(ground), t=t0 + 6, sent=True)


def test_read_run_logs_summarises_steps_docks_and_messages(tmp_path: Path) -> None:
    events, tlog = tmp_path / "events.jsonl", tmp_path / "run.tlog"
    _write_run_logs(events, tlog)
    plan = make_plan(parse_shape("###\n", "line3"))
    with example("read_run_logs.py", str(events), str(tlog)) as run:
        out = run.finish(120)
    assert run.process.returncode == 0, out
    docks = sum(len(step.actions) for step in plan.steps if step.kind == "dock")
    assert "events, 1 unreadable" in out and "shape line3: 3 modules" in out
    assert "staging: 10.0 s" in out and f"step {plan.docking_steps}: " in out
    assert f"docks made: {docks}" in out and out.count("    docked ") == docks
    assert "mission end: success: assembled line3 (3 modules)" in out
    assert f"{tlog}: 6 messages over 6.0 s" in out
    assert "by sender: 1.1 5, 255.190 1" in out
    assert "by type: HEARTBEAT 3, GLOBAL_POSITION_INT 2, COMMAND_LONG 1" in out
    assert "by link: 0 in 3 out 1, 4 in 2 out 0" in out
