"""The event log as the run's write-ahead record, its one owner, and `modquad-gcs resume` on
damaged logs (gcs/events.py, gcs/run_log.py, gcs/commands/resume.py).

Write-ahead: a record a command depends on (the run's start and mission set before the upload,
the step completed before the next step's starts) is on disk before that command is sent,
observed from the agent's side of the link with a disk whose fsync is slow; a failed fsync
stops the run with one line and every vehicle holding. One owner: a second ground station on
the log (a `resume` beside a hung one) is refused, naming the holder. Damaged logs: every
damaged record and every damaged line is one line and exit 2 (lines: unless --force); a
partial last line is left out with a warning.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import stat
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

import gcs.events
from gcs.assembly import Assembly
from gcs.events import EventLog, EventLogFailed, read_events
from gcs.fleet import FleetSession
from gcs.mission_upload import AgentLink
from gcs.missions import MissionSet, resume_missions
from gcs.run_context import AssemblyFailed, RunContext
from gcs.run_log import SavedRun, record_start
from gcs.staging import StagingConfig
from onboard.interfaces.enums import AGENT_COMPONENT
from planner.errors import InputError
from tests.support.cli import gcs_command, run_gcs, run_main
from tests.support.ports import free_udp_port
from tests.support.processes import stop_process, wait_for_line
from tests.support.run_logs import FIRST_VEHICLE, logged_run
from tests.support.waiting import wait_for

SLOW_FSYNC_S = 0.4  # a slow disk: 100 times this machine's ~4 ms


# ---------------------------------------------------------------- a disk to fault


@dataclass
class Disk:
    """os.fsync for one log: slow (`delay_s`), or failing (`fail`), for that file; every other
    fd passes through. Remembers when each of the log's fsyncs ended and how many bytes of it
    that covered, and which folders were synced."""

    log: Path
    delay_s: float = 0.0
    fail: bool = False
    synced: list[tuple[float, int]] = field(default_factory=list)  # (ended, bytes covered)
    folders: list[int] = field(default_factory=list)  # inodes
    _real: Callable[[int], None] = os.fsync

    def __call__(self, fd: int) -> None:
        info = os.fstat(fd)
        if stat.S_ISDIR(info.st_mode):
            self.folders.append(info.st_ino)
        mine = self.log.exists() and info.st_ino == self.log.stat().st_ino
        if not mine:
            return self._real(fd)
        if self.fail:
            raise OSError(5, "Input/output error")
        threading.Event().wait(self.delay_s)  # the slow disk itself, not a test's wait
        self.synced.append((time.monotonic(), info.st_size))
        return self._real(fd)

    def durable_at(self, size: int) -> float | None:
        """When the first `size` bytes of the log were known to be on disk."""
        return next((ended for ended, covered in self.synced if covered >= size), None)


@pytest.fixture
def disk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Disk:
    fault = Disk(tmp_path / "events.jsonl")
    monkeypatch.setattr(gcs.events.os, "fsync", fault)
    return fault


def _end_of_record(path: Path, kind: str) -> int:
    """The byte offset just past the first `kind` record of the log."""
    offset = 0
    for line in path.read_bytes().splitlines(keepends=True):
        offset += len(line)
        if json.loads(line).get("kind") == kind:
            return offset
    raise AssertionError(f"no {kind} record in {path}")


# ---------------------------------------------------------------- an agent, as the link sees it


class FakeAgent:
    """An onboard agent's side of the link, on its own UDP socket: its heartbeat, and the time
    each message from the ground station arrived. It refuses every mission (NO_SPACE: the
    upload ends at once) and accepts every command."""

    def __init__(self, system_id: int, ground_station: tuple[str, int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.ground_station = ground_station
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=AGENT_COMPONENT)
        self.heard: list[tuple[float, Any]] = []  # (arrival, message)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def first(self, kind: str) -> float | None:
        return next((at for at, m in self.heard if m.get_type() == kind), None)

    def commands(self, command: int) -> int:
        return sum(
            1 for _, m in self.heard if m.get_type() == "COMMAND_LONG" and m.command == command
        )

    def _send(self, message: Any) -> None:
        self.sock.sendto(message.pack(self.mav), self.ground_station)

    def _run(self) -> None:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        next_beat = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_beat:
                next_beat = time.monotonic() + 0.2
                self._send(
                    mavlink.MAVLink_heartbeat_message(
                        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, mavlink.MAV_STATE_ACTIVE, 3,
                    )
                )  # fmt: skip
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            for message in parser.parse_buffer(data) or []:
                self.heard.append((time.monotonic(), message))
                if message.get_type() == "MISSION_COUNT":
                    self._send(
                        mavlink.MAVLink_mission_ack_message(
                            255, 0, mavlink.MAV_MISSION_NO_SPACE, message.mission_type
                        )
                    )
                elif message.get_type() == "COMMAND_LONG":
                    self._send(
                        mavlink.MAVLink_command_ack_message(
                            message.command, mavlink.MAV_RESULT_ACCEPTED
                        )
                    )

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


@contextlib.contextmanager
def one_module_run(tmp_path: Path) -> Iterator[tuple[Assembly, FakeAgent, MissionSet]]:
    """A one-module run's Assembly on a real ground-station session (its log
    tmp_path/events.jsonl) and the agent of its vehicle, heard; its missions built, not yet
    recorded."""
    session = FleetSession.open(["udpin:127.0.0.1:0"], None, str(tmp_path / "events.jsonl"))
    agents = AgentLink(session)
    agent = FakeAgent(FIRST_VEHICLE, session.hub.links[0].address)
    try:
        session.start()
        wait_for(lambda: agents.peer_of(0, FIRST_VEHICLE) is not None, "the agent's heartbeat")
        planned, missions, _ = logged_run(tmp_path / "plan", "#", EventLog(tmp_path / "plan.jsonl"))
        assert planned.events is not None
        planned.events.close()
        assembly = Assembly(session, agents, planned.options, session.events)
        s, p = assembly.state, planned.state
        s.plan, s.assignment, s.keys = p.plan, p.assignment, {FIRST_VEHICLE: (0, FIRST_VEHICLE)}
        yield assembly, agent, missions
    finally:
        agent.close()
        agents.close()
        session.close()


class _Setup:
    """The run's start as FleetAssignment ends it: the start recorded, the missions given."""

    def __init__(self, missions: MissionSet) -> None:
        self.missions = missions

    def prepare(self, ctx: RunContext) -> MissionSet:
        record_start(ctx, self.missions)
        return self.missions

    def on_success(self, ctx: RunContext) -> None:
        pass


# ---------------------------------------------------------------- write-ahead


def test_the_upload_waits_until_the_missions_record_is_on_disk(tmp_path: Path, disk: Disk) -> None:
    disk.delay_s = SLOW_FSYNC_S
    with one_module_run(tmp_path) as (assembly, agent, missions):
        record_start(assembly.context, missions)
        with pytest.raises(AssemblyFailed, match="NO_SPACE"):
            assembly.run_from(missions)
        arrived = agent.first("MISSION_COUNT")
    assert arrived is not None, "the upload never reached the agent"
    durable = disk.durable_at(_end_of_record(disk.log, "missions"))
    assert durable is not None and durable <= arrived, (
        f"the agent had the upload {durable and durable - arrived:.3f} s before its record "
        "was on disk"
    )


def test_a_step_starts_only_once_the_step_before_is_on_disk(tmp_path: Path, disk: Disk) -> None:
    disk.delay_s = SLOW_FSYNC_S
    planned, _missions, _ = logged_run(tmp_path, "##")
    log = planned.events
    assert log is not None and log.wait_durable(10.0)
    at_start: list[tuple[int, int]] = []

    class Stop(Exception):
        pass

    def start_phase(key: Any, seq: int) -> Any:
        at_start.append((log.synced, log.written))
        raise Stop

    context = planned.context
    context.session = SimpleNamespace(clock=time.monotonic)  # type: ignore[assignment]
    context.agents = SimpleNamespace(start_phase=start_phase)  # type: ignore[assignment]
    planned.log("step_complete", step=0, plan_step=0, seconds=1.0)
    with pytest.raises(Stop):
        planned.runner.run_step(1)
    log.close()
    ((synced, written),) = at_start
    assert synced == written, f"the start went out with {written - synced} records not on disk"
    kinds = [e["kind"] for e in read_events(disk.log).events]
    assert kinds[-2:] == ["step_complete", "phase_change"]


def test_a_failed_fsync_stops_the_run_with_one_line_and_every_vehicle_holding(
    tmp_path: Path, disk: Disk
) -> None:
    disk.fail = True
    with one_module_run(tmp_path) as (assembly, agent, missions):
        assembly.setup = _Setup(missions)
        state = assembly.run()
        log = assembly.events
        assert log is not None and log.failure is not None
    assert state.phase == "failed" and not state.success
    assert "fsync" in state.message and "Input/output error" in state.message
    assert "\n" not in state.message and "holding" in state.message
    assert agent.first("MISSION_COUNT") is None, "uploaded on a log that is not on disk"
    assert agent.commands(mavlink.MAV_CMD_DO_PAUSE_CONTINUE) >= 1  # it holds


def test_a_failed_fsync_is_raised_to_whoever_waits_for_the_disk(tmp_path: Path, disk: Disk) -> None:
    disk.fail = True
    log = EventLog(disk.log)
    try:
        log.record("missions", first_step=1)
        started = time.monotonic()
        with pytest.raises(EventLogFailed, match=r"fsync of .*events\.jsonl failed"):
            log.wait_durable(timeout=10.0)
        assert time.monotonic() - started < 5.0  # at once, not at the timeout
        log.record("phase", n=1)  # the intake's records go on without an exception
        with pytest.raises(EventLogFailed):  # and the failure sticks
            log.wait_durable(timeout=10.0)
    finally:
        log.close()


def test_a_write_the_disk_refuses_is_the_same_failure_not_an_exception(tmp_path: Path) -> None:
    """A full disk: the intake thread records too, so `record` must not raise; the run learns
    it at its next barrier."""

    class FullDisk:
        def write(self, text: str) -> int:
            raise OSError(28, "No space left on device")

        def __getattr__(self, name: str) -> Any:
            return getattr(real, name)

    log = EventLog(tmp_path / "events.jsonl")
    real = log._file
    log._file = FullDisk()  # type: ignore[assignment]
    try:
        log.record("step_complete", step=0)
        assert log.lost == 1 and log.failure is not None and "No space left" in log.failure
        with pytest.raises(EventLogFailed, match="No space left on device"):
            log.wait_durable(timeout=10.0)
    finally:
        log._file = real
        log.close()


def test_a_log_that_failed_stops_the_run_at_its_next_wait(tmp_path: Path, disk: Disk) -> None:
    disk.fail = True
    planned, _missions, _ = logged_run(tmp_path, "#")
    log = planned.events
    assert log is not None
    wait_for(lambda: log.failure is not None, "the syncer's failure")
    planned.state.keys = {}  # nobody to hold here
    with pytest.raises(AssemblyFailed, match="fsync") as failed:
        planned.context.sleep(0.0)
    assert "\n" not in str(failed.value)
    log.close()


def test_the_log_folder_is_synced_when_the_log_is_opened(tmp_path: Path, disk: Disk) -> None:
    with EventLog(disk.log):
        assert tmp_path.stat().st_ino in disk.folders


def test_a_log_folder_that_cannot_be_synced_is_one_line_exit_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = os.fsync

    def fsync(fd: int) -> None:
        if stat.S_ISDIR(os.fstat(fd).st_mode):
            raise OSError(5, "Input/output error")
        real(fd)

    monkeypatch.setattr(gcs.events.os, "fsync", fsync)
    events = str(tmp_path / "events.jsonl")
    link = f"udpin:127.0.0.1:{free_udp_port()}"
    done = run_main("assemble", "line5", "--events", events, "--link", link, "--wait", "0.1")
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
    assert "fsync of its folder: Input/output error" in done.stderr


# ---------------------------------------------------------------- one owner


def test_a_resume_beside_a_hung_ground_station_is_refused_naming_it(tmp_path: Path) -> None:
    """Two processes: `assemble` holds the log and hangs (SIGSTOP); `resume` of that log gets
    one line naming its pid, exit 2, and the log is not touched. Once the hung one is killed
    the lock is gone with it."""
    events = tmp_path / "events.jsonl"
    command = [*gcs_command(), "assemble", "line5", "--events", str(events)]
    holder = subprocess.Popen(
        [*command, "--link", f"udpin:127.0.0.1:{free_udp_port()}", "--wait", "300"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        wait_for_line(holder, "listening on", 120.0, "modquad-gcs assemble")
        os.kill(holder.pid, signal.SIGSTOP)
        before = events.read_bytes()
        done = run_gcs("resume", str(events), "--link", f"udpin:127.0.0.1:{free_udp_port()}")
        assert done.returncode == 2, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
        assert f"held by another ground station (pid {holder.pid} on " in done.stderr
        assert events.read_bytes() == before
    finally:
        holder.kill()
        stop_process(holder)
    # The kernel let go of the lock with the process: the next one gets as far as the log.
    done = run_main("resume", str(events))
    assert done.returncode == 2 and "no mission_start event" in done.stderr, done.stderr


def test_the_log_has_one_writer_and_abort_is_not_held_back(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path) as owner:
        assert json.loads((tmp_path / "events.jsonl.owner").read_text())["pid"] == os.getpid()
        with pytest.raises(InputError, match=f"pid {os.getpid()} on "):
            EventLog(path)
        # `modquad-gcs abort` appends without the lock: landing never waits for a hung owner.
        link = f"udpin:127.0.0.1:{free_udp_port()}"
        done = run_main("abort", "--events", str(path), "--listen", "0.1", "--link", link)
        assert done.returncode == 1 and "no agent heard" in done.stderr, done.stderr
        owner.record("note")
    assert not (tmp_path / "events.jsonl.owner").exists()
    with EventLog(path):  # free again
        pass


# ---------------------------------------------------------------- damaged logs


def _log_of_a_run(tmp_path: Path) -> Path:
    """A two-module run that staged and started its dock: mission_start (line 1), missions
    (line 2), then the steps' records."""
    planned, _missions, path = logged_run(tmp_path, "##")
    planned.log("phase_change", step=0, plan_step=0, modules=2)
    planned.log("step_done", step=0, plan_step=0, vehicle=FIRST_VEHICLE, module=1, role="stage")
    planned.log("step_complete", step=0, plan_step=0, seconds=1.0)
    planned.log("phase_change", step=1, plan_step=1, modules=2)
    assert planned.events is not None
    planned.events.close()
    return path


def _records(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _rewrite(path: Path, records: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def _first(records: list[dict[str, Any]], kind: str) -> dict[str, Any]:
    return next(r for r in records if r["kind"] == kind)


def _set(kind: str, name: str, value: Any) -> Callable[[list[dict[str, Any]]], None]:
    return lambda records: _first(records, kind).__setitem__(name, value)


def _in_missions(name: str, value: Any) -> Callable[[list[dict[str, Any]]], None]:
    def change(records: list[dict[str, Any]]) -> None:
        (mission, *_) = _first(records, "missions")["missions"].values()
        mission[name] = value

    return change


def _drop_a_plan_step(records: list[dict[str, Any]]) -> None:
    _first(records, "mission_start")["plan"]["steps"] = []


def _drop_a_staging_place(records: list[dict[str, Any]]) -> None:
    del _first(records, "mission_start")["staging"]["2"]


# (what is damaged, the change, the line it names, words of the error)
DAMAGED_RECORDS = [
    ("missions as a list", _set("missions", "missions", []), 2, "`missions` is a list"),
    ("missions without first_step", lambda r: _first(r, "missions").pop("first_step"), 2,
     "`first_step` is missing"),
    ("a mission's steps as a triple", _in_missions("steps", {"0": [0, 1, 2]}), 2,
     "expected a list of two"),
    ("a mission's role as a number", _in_missions("roles", {"0": 3}), 2, "expected a string"),
    ("a mission's module on another vehicle", _in_missions("module", 2), 2, "not assigned"),
    ("assignment as a list", _set("mission_start", "assignment", [11, 12]), 1,
     "`assignment` is a list"),
    ("assignment without a module", _set("mission_start", "assignment", {"1": 11}), 1,
     "`assignment` has modules [1]"),
    ("a vehicle id out of range", _set("mission_start", "assignment", {"1": 11, "2": 256}), 1,
     "expected 1..255"),
    ("origin as a string", _set("mission_start", "origin", "47,8"), 1, "`origin` is a string"),
    ("origin off the globe", _set("mission_start", "origin", [147.0, 8.0]), 1,
     "[latitude, longitude]"),
    ("staging without a module", _drop_a_staging_place, 1, "`staging` has modules [1]"),
    ("config with a text altitude", _set("mission_start", "config", {"altitude_m": "2.5"}), 1,
     "`config.altitude_m` is a string"),
    ("config with an unknown setting", _set("mission_start", "config", {"speed": 1}), 1,
     "not a staging setting"),
    ("a plan that breaks the rules", _drop_a_plan_step, 1, "breaks the plan rules"),
    ("a plan of another format", _set("mission_start", "plan", {"format": "x"}), 1,
     "mission_start plan"),
    ("a step as text", _set("step_complete", "step", "0"), 5, "`step` is a string"),
    ("a vehicle id 0", _set("step_done", "vehicle", 0), 4, "`vehicle` is 0"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("change", "line", "words"),
    [pytest.param(c, n, w, id=name) for name, c, n, w in DAMAGED_RECORDS],
)
def test_a_damaged_record_is_one_line_naming_it_exit_2(
    tmp_path: Path, change: Callable[[list[dict[str, Any]]], None], line: int, words: str
) -> None:
    path = _log_of_a_run(tmp_path)
    _on_records(change)(path)
    done = _resume_without_a_fleet(path, "--force")  # --force does not pass a damaged record
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
    assert f"events.jsonl: line {line}" in done.stderr and words in done.stderr, done.stderr


def _lines(path: Path) -> list[bytes]:
    return path.read_bytes().splitlines(keepends=True)


def _garbage_between(path: Path) -> None:
    lines = _lines(path)
    path.write_bytes(b"".join([*lines[:3], b"#### not an event\n", *lines[3:]]))


def _torn_middle(path: Path) -> None:
    """A record cut short and another glued onto it, with nothing that says a writer sealed
    it: two writers at once, or a disk that lost a piece."""
    lines = _lines(path)
    path.write_bytes(b"".join([*lines[:3], lines[3][:20] + lines[4], *lines[5:]]))


def _not_utf8(path: Path) -> None:
    lines = _lines(path)
    path.write_bytes(b"".join([*lines[:3], b'{"kind": "\xff\xfe"}\n', *lines[3:]]))


def _a_list_at_the_end(path: Path) -> None:
    path.write_bytes(path.read_bytes() + b"[1, 2]\n")


# (what is damaged, the change, the line it names)
DAMAGED_LINES = [
    ("a line that is not JSON", _garbage_between, 4),
    ("a torn middle", _torn_middle, 4),
    ("a line that is not UTF-8", _not_utf8, 4),
    ("a complete last line that is not an event", _a_list_at_the_end, 7),
]


@pytest.mark.parametrize(
    ("change", "line"), [pytest.param(c, n, id=name) for name, c, n in DAMAGED_LINES]
)
def test_a_damaged_line_is_refused_unless_forced(
    tmp_path: Path, change: Callable[[Path], None], line: int
) -> None:
    path = _log_of_a_run(tmp_path)
    change(path)
    done = run_main("resume", str(path))
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
    assert f"line {line} is damaged" in done.stderr and "--force" in done.stderr
    # Forced, it goes on without the line: as far as the fleet, which is not there.
    done = _resume_without_a_fleet(path, "--force")
    assert "Traceback" not in done.stderr
    assert f"warning: {path}: --force: damaged lines left out: {line}" in done.stderr
    assert done.returncode == 1 and "not heard" in done.stderr, done.stderr


def _resume_without_a_fleet(path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    link = f"udpin:127.0.0.1:{free_udp_port()}"
    return run_main("resume", str(path), "--link", link, "--wait", "0.1", *args)


def test_a_partial_last_line_is_left_out_with_a_warning(tmp_path: Path) -> None:
    """A crash mid-write: by write-ahead no command depended on that record, so the resume goes
    on (as a WAL does), saying what it left out."""
    path = _log_of_a_run(tmp_path)
    path.write_bytes(path.read_bytes() + b'{"t":1,"kind":"step_do')
    assert SavedRun.from_log(path).warnings == [
        f"{path}: the last line is cut short (22 bytes: a crash mid-write): left out"
    ]
    # `resume` locks the log before it reads it, and opening it seals the fragment: the
    # fragment is then line 7, followed by the record that says it was sealed.
    for _ in range(2):  # and the next resume of that log knows it too
        done = _resume_without_a_fleet(path)
        assert "Traceback" not in done.stderr
        assert f"warning: {path}: line 7: a write a crash cut short" in done.stderr
        assert done.returncode == 1 and "not heard" in done.stderr, done.stderr


def _on_records(change: Callable[[list[dict[str, Any]]], None]) -> Callable[[Path], None]:
    def on_path(path: Path) -> None:
        records = _records(path)
        change(records)
        _rewrite(path, records)

    return on_path


@pytest.mark.slow(expected_s=20)
@pytest.mark.parametrize(
    ("change", "words"),
    [
        pytest.param(_on_records(_set("missions", "missions", [])),
                     "line 2: damaged `missions` record", id="missions as a list"),
        pytest.param(_garbage_between, "line 4 is damaged", id="a line that is not JSON"),
    ],
)  # fmt: skip
def test_the_real_command_refuses_a_damaged_log_with_one_line(
    tmp_path: Path, change: Callable[[Path], None], words: str
) -> None:
    path = _log_of_a_run(tmp_path)
    change(path)
    done = run_gcs("resume", str(path), "--link", f"udpin:127.0.0.1:{free_udp_port()}")
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
    assert words in done.stderr


# ---------------------------------------------------------------- any damage, any field

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**40), 2**40) | st.floats() | st.text(max_size=4),
    lambda children: (
        st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=3), children, max_size=3)
    ),
    max_leaves=6,
)


@pytest.fixture(scope="module")
def run_log(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    return _records(_log_of_a_run(tmp_path_factory.mktemp("run")))


def _damage(data: st.DataObject, records: list[dict[str, Any]]) -> None:
    """One value anywhere in one record replaced (or removed)."""
    parent: Any = data.draw(st.sampled_from(records))
    while True:
        keys = list(parent) if isinstance(parent, dict) else list(range(len(parent)))
        if not keys:
            return
        key = data.draw(st.sampled_from(keys))
        child = parent[key]
        if isinstance(child, dict | list) and child and data.draw(st.booleans()):
            parent = child
            continue
        if isinstance(parent, dict) and data.draw(st.integers(0, 4)) == 0:
            del parent[key]
        else:
            parent[key] = data.draw(JSON)
        return


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_any_damaged_field_is_refused_or_resumable(
    data: st.DataObject, run_log: list[dict[str, Any]], tmp_path: Path
) -> None:
    """Whatever one field of the log becomes, the reader refuses it (InputError: one line) or
    the run it reads can be resumed: its resume point and missions are built without an
    exception (what ResumeFromLog.prepare does with them)."""
    records = json.loads(json.dumps(run_log))
    _damage(data, records)
    path = tmp_path / "damaged.jsonl"
    _rewrite(path, records)
    try:
        saved = SavedRun.from_log(path)
    except InputError as exc:
        assert "\n" not in str(exc)
        return
    point = saved.resume_point({})
    previous = MissionSet({}, saved.staging, saved.origin, saved.config, saved.first_step)
    resume_missions(
        saved.plan, saved.assignment, saved.origin, previous, point.first_step, point.done,
        point.restage, point.from_dock,
    )  # fmt: skip


def test_a_log_written_with_the_old_speed_stretch_still_resumes(tmp_path: Path) -> None:
    """Logs written before the assembly's timers ran on the vehicle clock have the staging
    config's `time_scale` (1 / --speed): it is no longer a setting, and is left out."""
    path = _log_of_a_run(tmp_path)
    _on_records(lambda r: _first(r, "mission_start")["config"].update(time_scale=2.0))(path)
    assert SavedRun.from_log(path).config == StagingConfig()  # what the run had


def test_a_resume_of_a_log_that_is_not_there_does_not_create_it(tmp_path: Path) -> None:
    """`resume` locks the log by opening it for appending: a mistyped path must not become an
    empty log."""
    path = tmp_path / "evnets.jsonl"
    done = run_main("resume", str(path))
    assert done.returncode == 2 and "no such event log" in done.stderr, done.stderr
    assert not path.exists()
    done = run_main("resume", str(tmp_path))
    assert done.returncode == 2 and "not a file" in done.stderr, done.stderr
