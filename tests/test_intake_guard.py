"""A ground station never goes deaf in silence (issue 20, part 2).

An error of one handler of the intake (the tlog on a full disk, the event log, a message
handler) is counted and the intake goes on. If the intake stops anyway (an error outside the
guards, its thread killed, a handler stuck), the agents stop hearing the ground station's
heartbeats, seen here from a real agent-side socket, and the operator is told: a log line, an
`intake_stopped` event and the run's failure message. A Zenoh subscriber that stops reading
never stalls the intake.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import re
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from pymavlink.dialects.v20 import common as mavlink

import gcs.fleet
from gcs.assembly import Assembly
from gcs.events import EventLog, read_events
from gcs.fleet import Fleet, FleetSession
from gcs.link import LinkHub
from gcs.mission_upload import AgentLink
from gcs.run_context import AssemblyOptions, AssemblyState, RunContext
from gcs.state_publisher import FleetStatePublisher
from gcs.tlog import TlogWriter
from onboard.interfaces.enums import AGENT_COMPONENT, FLEET_EVENTS_KEY
from onboard.interfaces.phases import AgentStatus, DockState, ModeWord, PhaseKind
from planner.shapes import load_shape
from tests.support.cli import run_main
from tests.support.ports import free_tcp_port
from tests.support.waiting import wait_for, wait_until

SYSID = 7
# A run found deaf ends within the stall time, a heartbeat period and a loaded machine's delay.
STUCK_AFTER_S = 3.0  # INTAKE_STALL_S in the stuck-handler test, so it takes seconds
DEAF_RUN_ENDS_S = STUCK_AFTER_S + 12.0
SILENCE_S = 1.5  # > the session's 1 Hz heartbeat period and six of the run's 4 Hz ones


def disk_full() -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


class FullDiskTlog(TlogWriter):
    """A tlog on a file system with no space left: every record fails."""

    def write(self, link: int, packet: bytes | bytearray, t: float | None = None) -> None:
        raise disk_full()


class FullDiskEventLog(EventLog):
    """An event log on a full file system: fleet events fail; the session's own
    `intake_error` and `intake_stopped` records get through, for the test to read."""

    def record(self, kind: str, *, durable: bool = False, **fields: Any) -> dict[str, Any]:
        if not kind.startswith("intake_"):
            raise disk_full()
        return super().record(kind, durable=durable, **fields)


class Peer:
    """A vehicle or agent on a real UDP socket: sends MAVLink to the ground station and records
    the GCS HEARTBEATs that reach it."""

    def __init__(self, hub: LinkHub, component: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.target = hub.links[0].address
        self.mav = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=component)
        self._decoder = mavlink.MAVLink(None)
        self.gcs_heartbeats = 0

    def send(self, *messages: mavlink.MAVLink_message) -> None:
        self.sock.sendto(b"".join(m.pack(self.mav) for m in messages), self.target)

    def heard_gcs_heartbeat(self) -> bool:
        """Read what came in; True if a GCS HEARTBEAT was among it."""
        before = self.gcs_heartbeats
        try:
            while True:
                data = self.sock.recv(65536)
                for msg in self._decoder.parse_buffer(data) or ():
                    if msg.get_type() == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
                        self.gcs_heartbeats += 1
        except TimeoutError:
            pass
        return self.gcs_heartbeats > before

    def close(self) -> None:
        self.sock.close()


def autopilot_heartbeat() -> mavlink.MAVLink_message:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR,
        mavlink.MAV_AUTOPILOT_PX4,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        3 << 16,
        mavlink.MAV_STATE_STANDBY,
        3,
    )


def agent_heartbeat() -> mavlink.MAVLink_message:
    word = ModeWord(seq=0, kind=PhaseKind.HOLD, status=AgentStatus.IDLE, dock=DockState.IDLE)
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink.MAV_AUTOPILOT_INVALID,
        0,
        word.encode(),
        mavlink.MAV_STATE_ACTIVE,
        3,
    )


def sys_status(voltage_mv: int) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_sys_status_message(0, 0, 0, 0, voltage_mv, -1, 80, 0, 0, 0, 0, 0, 0)


def attitude(yaw: float) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_attitude_message(0, 0.0, 0.0, yaw, 0.0, 0.0, 0.0)


def gps_raw() -> mavlink.MAVLink_message:
    return mavlink.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 0xFFFF, 0xFFFF, 0xFFFF, 0xFFFF, 12)


@pytest.fixture
def hub() -> Iterator[LinkHub]:
    with LinkHub.open(["udpin:127.0.0.1:0"]) as opened:
        yield opened


@pytest.fixture
def vehicle(hub: LinkHub) -> Iterator[Peer]:
    peer = Peer(hub, component=1)
    yield peer
    peer.close()


def events_of(path: Path, kind: str) -> list[dict[str, Any]]:
    return [e for e in read_events(path).events if e["kind"] == kind]


# -------------------------------------------------------------- guarded handlers go on


def test_a_tlog_on_a_full_disk_costs_the_log_not_the_intake(
    hub: LinkHub, vehicle: Peer, tmp_path: Path
) -> None:
    events = tmp_path / "events.jsonl"
    session = FleetSession(hub, tlog=FullDiskTlog(tmp_path / "fleet.tlog"), events=EventLog(events))
    session.start()
    try:
        vehicle.send(autopilot_heartbeat())
        wait_for(lambda: session.fleet.get(0, SYSID) is not None, "the vehicle's discovery")
        vehicle.send(sys_status(12_300), attitude(0.5))  # one decoded, one on the fast path
        v = session.fleet.get(0, SYSID)
        wait_for(lambda: v.battery_voltage == 12.3 and v.attitude is not None, "its telemetry")
        # Its heartbeats go on too (logging each sent frame fails as well).
        wait_for(vehicle.heard_gcs_heartbeat, "a GCS heartbeat at the vehicle")
        assert session.intake_errors.counts["tlog"] >= 4
        assert session.intake_failure() is None
    finally:
        session.close()
    (error,) = events_of(events, "intake_error")  # the first one; then the 10th, 100th...
    assert error["where"] == "tlog" and "No space left on device" in error["error"]


def test_an_event_log_on_a_full_disk_costs_the_records_not_the_intake(
    hub: LinkHub, vehicle: Peer, tmp_path: Path
) -> None:
    events = tmp_path / "events.jsonl"
    session = FleetSession(hub, events=FullDiskEventLog(events)).start()
    try:
        vehicle.send(autopilot_heartbeat())  # "discovered": its record fails
        wait_for(lambda: session.fleet.get(0, SYSID) is not None, "the vehicle's discovery")
        vehicle.send(sys_status(11_100))
        wait_for(lambda: session.fleet.get(0, SYSID).battery_voltage == 11.1, "its telemetry")
        assert session.intake_errors.counts == {"event log": 1}
        assert session.intake_failure() is None
    finally:
        session.close()
    assert [e["where"] for e in events_of(events, "intake_error")] == ["event log"]


def test_handlers_that_raise_are_counted_and_the_intake_goes_on(
    hub: LinkHub, vehicle: Peer, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(*args: object) -> None:
        raise ZeroDivisionError("a bug in a handler")

    monkeypatch.setattr(Fleet, "_sys_status", broken)  # a decoded message's handler
    monkeypatch.setattr(Fleet, "_fast_attitude", broken)  # a fast-path one
    session = FleetSession(hub)
    session.add_listener(mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, broken)
    session.start()
    try:
        vehicle.send(autopilot_heartbeat())
        wait_for(lambda: session.fleet.get(0, SYSID) is not None, "the vehicle's discovery")
        vehicle.send(sys_status(12_000), attitude(0.5), gps_raw())
        v = session.fleet.get(0, SYSID)
        wait_for(lambda: v.gps_fix_type == 3, "the message after the failing ones")
        assert session.intake_errors.counts == {"message handler": 2, "listener": 1}
        assert session.intake_errors.describe() == "listener 1, message handler 2"
        assert v.battery_voltage is None and v.attitude is None
        assert session.intake_failure() is None
    finally:
        session.close()


# ---------------------------------------------------- a deaf intake stops the heartbeats


class IdleSetup:
    """A run that only waits: the subject here is its heartbeat to the agents, not a flight."""

    def prepare(self, ctx: RunContext) -> None:
        while True:
            ctx.sleep(0.05)

    def on_success(self, ctx: RunContext) -> None:
        pass


def kill_thread(thread: threading.Thread) -> None:
    """Raise SystemExit inside `thread` (no handler's guard catches it): the thread dies."""
    assert thread.ident is not None
    done = ctypes.pythonapi.PyThreadState_SetAsyncExc(
        ctypes.c_ulong(thread.ident), ctypes.py_object(SystemExit)
    )
    assert done == 1


@pytest.mark.parametrize("how", ["error outside the guards", "thread killed", "handler stuck"])
def test_a_deaf_ground_station_stops_the_agents_heartbeats_and_says_so(
    how: str,
    hub: LinkHub,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(gcs.fleet, "INTAKE_STALL_S", STUCK_AFTER_S)
    events_path = tmp_path / "events.jsonl"
    session = FleetSession(hub, events=EventLog(events_path))
    agents = AgentLink(session)
    release = threading.Event()
    if how == "handler stuck":  # e.g. a blocking publish: the thread lives, the loop stops
        session.add_listener(mavlink.MAVLINK_MSG_ID_STATUSTEXT, lambda *_: release.wait())
    session.start()
    agent = Peer(hub, component=AGENT_COMPONENT)
    assembly = Assembly(
        session, agents, AssemblyOptions(shape=load_shape("t5")), session.events, setup=IdleSetup()
    )
    states: list[AssemblyState] = []
    run = threading.Thread(target=lambda: states.append(assembly.run()), daemon=True)
    try:
        agent.send(agent_heartbeat())
        wait_for(lambda: agents.peer_of(0, SYSID) is not None, "the agent's discovery")
        run.start()
        wait_for(lambda: agent.heard_gcs_heartbeat() and agent.gcs_heartbeats >= 2, "heartbeats")

        if how == "error outside the guards":

            def broken_poll(*args: object) -> int:
                raise OSError(errno.EBADF, "selector on a closed socket")

            hub.poll = broken_poll  # type: ignore[method-assign]
        elif how == "thread killed":
            kill_thread(session._thread)  # type: ignore[arg-type]
        else:
            agent.send(mavlink.MAVLink_statustext_message(6, b"the listener blocks on this"))
        run.join(DEAF_RUN_ENDS_S)
        assert not run.is_alive(), "the run went on with a deaf ground station"

        (state,) = states
        assert state.phase == "failed"
        assert state.message.startswith("ground station deaf (the intake ")
        assert "heartbeats to the agents stopped" in state.message
        while agent.heard_gcs_heartbeat():  # what was on its way before they stopped
            pass
        # Nothing more comes, even once a stuck intake gets going again: deaf is for good.
        release.set()
        assert not wait_until(agent.heard_gcs_heartbeat, SILENCE_S)

        (stopped,) = events_of(events_path, "intake_stopped")
        assert state.message == (
            f"ground station deaf ({stopped['reason']}): heartbeats to the agents stopped, "
            "so their failsafe holds, then lands"
        )
        said = [r.getMessage() for r in caplog.records if r.name == "gcs.fleet"]
        assert any(line.startswith(f"ground station deaf: {stopped['reason']}") for line in said)
        ended = events_of(events_path, "mission_end")
        assert ended[-1]["message"] == state.message
        assert events_of(events_path, "abort") == []  # deaf: nothing commanded, the failsafe acts
    finally:
        release.set()
        assembly.request_abort()
        if run.is_alive():
            run.join(5.0)
        agent.close()
        agents.close()
        session.close()


def test_a_killed_intake_is_found_even_without_its_last_words(hub: LinkHub) -> None:
    """A thread that is gone without having said why (is_alive() false) is deaf too."""
    session = FleetSession(hub)
    session._thread = threading.Thread(target=lambda: None)  # ended, said nothing
    session._thread.start()
    session._thread.join()
    assert session.intake_failure() == "the intake thread is gone"


# ---------------------------------------------- a slow Zenoh subscriber stalls nothing


def small_buffer_session(mode: str, **endpoints: list[str]) -> zenoh.Session:
    """A session whose TCP and Zenoh queues hold a few kB, so that a subscriber that stops
    reading backs the publisher up after a few hundred events instead of ~50,000; a BLOCK put
    then waits 30 s (wait_before_close; 5 s by default), longer than the test waits."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(endpoints.get("listen", [])))
    config.insert_json5("connect/endpoints", json.dumps(endpoints.get("connect", [])))
    for key, value in {
        "transport/link/tcp/so_sndbuf": 8192,
        "transport/link/tcp/so_rcvbuf": 8192,
        "transport/link/tx/batch_size": 8192,
        "transport/link/tx/queue/size/data": 1,
        "transport/link/rx/buffer_size": 8192,
        "transport/link/tx/queue/congestion_control/block/wait_before_close": 30_000_000,
    }.items():
        config.insert_json5(key, json.dumps(value))
    return zenoh.open(config)


STATUSTEXTS = 1000  # > the ~400 in flight + the 100 queued: some are dropped
FRAMES_PER_DATAGRAM = 25
INTAKE_KEEPS_UP_S = 20.0  # for 1,000 messages on a loaded machine; a stalled intake: 30 s


def test_a_zenoh_subscriber_that_stops_reading_does_not_stall_the_intake(
    hub: LinkHub, vehicle: Peer
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = small_buffer_session("router", listen=[endpoint])
    viewer = small_buffer_session("client", connect=[endpoint])
    reading = threading.Event()
    stuck = viewer.declare_subscriber(FLEET_EVENTS_KEY, lambda _sample: reading.wait())
    publisher = FleetStatePublisher(
        small_buffer_session("client", connect=[endpoint]),
        owns_session=True,
        event_queue_length=100,
    )
    session = FleetSession(hub)
    session.publisher = publisher
    session.start()
    try:
        vehicle.send(autopilot_heartbeat())
        wait_for(lambda: session.fleet.get(0, SYSID) is not None, "the vehicle's discovery")
        v = session.fleet.get(0, SYSID)
        texts = [
            mavlink.MAVLink_statustext_message(6, f"event {i}".encode()) for i in range(STATUSTEXTS)
        ]
        for i in range(0, STATUSTEXTS, FRAMES_PER_DATAGRAM):  # each one a fleet event
            vehicle.send(*texts[i : i + FRAMES_PER_DATAGRAM])
        wait_for(
            lambda: v.last_text == (6, f"event {STATUSTEXTS - 1}"),
            "the intake through every STATUSTEXT",
            INTAKE_KEEPS_UP_S,
        )
        # The publisher could not keep up (its queue was full), and the intake never waited.
        wait_for(lambda: publisher.events_dropped > 0, "events dropped at the full queue")
        assert session.intake_failure() is None
    finally:
        reading.set()  # else closing waits for the blocked put (Zenoh's wait_before_close)
        session.close()
        stuck.undeclare()
        viewer.close()
        router.close()


# ------------------------------------------------------------- what the operator sees


def test_the_fleet_command_on_a_full_disk_counts_what_the_intake_survived() -> None:
    """`--tlog /dev/full`: a real ENOSPC from the OS on every flush of the tlog."""
    command = [sys.executable, "-m", "gcs.cli", "fleet", "--link", "udpin:127.0.0.1:0"]
    gcs = subprocess.Popen(
        [*command, "--duration", "3", "--tlog", "/dev/full"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert gcs.stderr is not None
        listening = gcs.stderr.readline()
        assert listening.startswith("listening on "), listening
        host, port = listening.split()[-1].removeprefix("udpin:").split(":")
        mav = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=1)
        frames = [autopilot_heartbeat(), *(attitude(i / 100) for i in range(400))]
        for i in range(0, len(frames), 20):  # ~18 kB of tlog: more than its 8 kB buffer
            sock.sendto(b"".join(f.pack(mav) for f in frames[i : i + 20]), (host, int(port)))
        out, err = gcs.communicate(timeout=60)
    finally:
        sock.close()
        if gcs.poll() is None:
            gcs.kill()
            gcs.wait()
    assert gcs.returncode == 0, err
    assert "1 vehicles (0 lost, 0 with agents)" in out
    assert re.search(r"; intake errors \(survived\): tlog \d+", out), out
    assert "ground station intake: tlog failed (1 so far), going on" in err
    assert "No space left on device" in err


def test_the_fleet_command_stops_and_says_so_when_its_intake_dies(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def broken_poll(*args: object) -> int:
        raise OSError(errno.EBADF, "selector on a closed socket")

    monkeypatch.setattr(LinkHub, "poll", broken_poll)
    done = run_main("fleet", "--link", "udpin:127.0.0.1:0", "--duration", "60")
    assert done.returncode == 1
    assert done.stderr.splitlines()[-1] == (
        "modquad-gcs: error: ground station deaf: the intake stopped on OSError: "
        "[Errno 9] selector on a closed socket"
    )
