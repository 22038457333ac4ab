"""The telemetry log (.tlog) reads back with pymavlink's own tools; the event log survives crashes."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

import gcs.events
from gcs.events import SEALED_KIND, EventLog, read_events
from gcs.fleet import FleetSession
from gcs.link import LinkHub
from gcs.tlog import TlogWriter


def _vehicle_messages(mav: mavlink.MAVLink) -> list[mavlink.MAVLink_message]:
    msgs: list[mavlink.MAVLink_message] = []
    for i in range(5):
        msgs.append(mav.heartbeat_encode(2, 12, 0x81, 3 << 16, 4))
        msgs.append(
            mav.global_position_int_encode(i, 399_526_100 + i, -751_652_000, 1, 2, 0, 0, 0, 0)
        )
        msgs.append(mav.attitude_encode(i, 0.1 * i, 0.0, 1.0, 0, 0, 0))
    return msgs


def _record_a_run(path: Path) -> tuple[list[bytes], float, float]:
    """A session with a tlog: a vehicle sends 15 messages, the GCS sends it one command."""
    t0 = time.time()
    with (
        LinkHub.open(["udpin:127.0.0.1:0"]) as hub,
        TlogWriter(path) as tlog,
        # No GCS heartbeats: the log then holds exactly the vehicle's messages and our command.
        FleetSession(hub, tlog=tlog, command_attempts=1, send_heartbeats=False) as session,
    ):
        mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sent = []
            for msg in _vehicle_messages(mav):
                sent.append(bytes(msg.pack(mav)))
                sock.sendto(sent[-1], hub.links[0].address)
                mav.seq = (mav.seq + 1) % 256
            assert session.wait_for(lambda f: hub.links[0].stats.messages == len(sent), 5.0)
            session.commands.send(0, 3, 1, mavlink.MAV_CMD_NAV_LAND)
        finally:
            sock.close()
    return sent, t0, time.time()


def _read_with_mavutil(path: Path) -> list[tuple[float, mavlink.MAVLink_message]]:
    log = mavutil.mavlink_connection(str(path))
    out = []
    while (msg := log.recv_match()) is not None:
        out.append((msg._timestamp, msg))
    log.close()
    return out


def test_tlog_reads_back_with_mavutil_with_the_same_messages(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    sent, t0, t1 = _record_a_run(path)
    logged = _read_with_mavutil(path)
    received = [m for _, m in logged if m.get_srcSystem() == 3]
    assert [bytes(m.get_msgbuf()) for m in received] == sent  # byte for byte, in order
    assert [m.get_type() for m in received[:3]] == ["HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE"]
    assert received[4].lat == 399_526_101 and received[0].custom_mode == 3 << 16
    # Our own command is logged too, as MAVProxy does.
    ours = [m for _, m in logged if m.get_srcSystem() == 255]
    assert [m.get_type() for m in ours] == ["COMMAND_LONG"]
    assert ours[0]._link == 3 and {m._link for m in received} == {0}  # MAVProxy's marks
    assert ours[0].command == mavlink.MAV_CMD_NAV_LAND
    stamps = [t for t, _ in logged]
    assert stamps == sorted(stamps) and t0 - 1 <= stamps[0] and stamps[-1] <= t1 + 1


@pytest.mark.skipif(shutil.which("mavlogdump.py") is None, reason="mavlogdump.py not installed")
def test_tlog_reads_back_with_mavlogdump(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    _record_a_run(path)
    done = subprocess.run(
        [shutil.which("mavlogdump.py"), "--format", "json", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    records = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    types = [r["meta"]["type"] for r in records]
    assert types.count("HEARTBEAT") == 5 and types.count("ATTITUDE") == 5
    assert types.count("GLOBAL_POSITION_INT") == 5 and types.count("COMMAND_LONG") == 1
    lats = [r["data"]["lat"] for r in records if r["meta"]["type"] == "GLOBAL_POSITION_INT"]
    assert lats == [399_526_100 + i for i in range(5)]


def test_tlog_records_are_timestamp_then_raw_packet(tmp_path: Path) -> None:
    path = tmp_path / "one.tlog"
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    packet = mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav)
    with TlogWriter(path) as tlog:
        tlog.write(2, packet, t=1_700_000_000.123456)  # received on link 2: in the sidecar
    data = path.read_bytes()
    assert data[8:] == packet
    assert int.from_bytes(data[:8], "big") == 1_700_000_000_123_456 & ~3  # direction: in


# -------------------------------------------------------------------------- events


def test_events_append_and_read_back(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with EventLog(path, clock=lambda: 12.5) as log:
        log.record("discovered", link=0, sysid=3)
        log.record("phase", link=0, sysid=3, detail="RUNNING #0 TAKEOFF")
    with EventLog(path) as log:  # reopening appends, never truncates
        log.record("lost", link=0, sysid=3)
    read = read_events(path)
    assert [e["kind"] for e in read.events] == ["discovered", "phase", "lost"]
    assert read.events[0] == {"t": 12.5, "kind": "discovered", "link": 0, "sysid": 3}
    assert (read.partial_lines, read.bad_lines) == (0, 0)


def test_phase_changes_and_failures_are_fsynced(tmp_path: Path, monkeypatch) -> None:
    synced = []
    real_fsync = gcs.events.os.fsync
    monkeypatch.setattr(gcs.events.os, "fsync", lambda fd: synced.append(fd) or real_fsync(fd))
    with EventLog(tmp_path / "e.jsonl") as log:
        log.record("discovered")
        assert log.sync_requests == 0
        log.record("phase", detail="x")
        log.record("failure", detail="y")
        log.record("note", durable=True)
        assert log.sync_requests == 3
        assert log.wait_durable(timeout=10.0)
        assert log.synced == log.written == 4 and synced  # on disk, by the background syncer


def test_recording_does_not_wait_for_the_disk(tmp_path: Path, monkeypatch) -> None:
    real_fsync = gcs.events.os.fsync
    monkeypatch.setattr(gcs.events.os, "fsync", lambda fd: time.sleep(1.0) or real_fsync(fd))
    with EventLog(tmp_path / "e.jsonl") as log:
        started = time.monotonic()
        for i in range(100):
            log.record("phase", n=i)
        assert time.monotonic() - started < 1.0  # 100 durable events, not 100 x 1 s
        assert log.wait_durable(timeout=10.0)  # coalesced into a few fsyncs
    assert len(read_events(tmp_path / "e.jsonl").events) == 100


_CRASHING_WRITER = """
import os, signal, sys
from gcs.events import EventLog
log = EventLog(sys.argv[1])
for i in range(3):
    log.record("phase", n=i)
# Die in the middle of the next event's line, as a crash or power cut would leave it.
log._file.write('{"t": 1.0, "kind": "phase", "n": 3, "detail": "half')
log._file.flush()
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_crash_mid_write_loses_only_the_partial_line(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    done = subprocess.run([sys.executable, "-c", _CRASHING_WRITER, str(path)], timeout=30)
    assert done.returncode == -9
    read = read_events(path)
    assert [e["n"] for e in read.events] == [0, 1, 2]
    assert read.partial_lines == 1
    # The next run appends on a fresh line; the fragment becomes one counted bad line, marked
    # as sealed by the record right after it (a write cut short, not damage).
    with EventLog(path) as log:
        log.record("phase", n=4)
    read = read_events(path)
    assert [e.get("n") for e in read.events] == [0, 1, 2, None, 4]
    assert read.events[3] == {"t": read.events[3]["t"], "kind": SEALED_KIND, "bytes": 51}
    assert (read.partial_lines, read.bad_lines) == (0, 1)
    assert read.sealed == [4] and read.damaged == []


def test_fleet_session_logs_discovery_and_loss(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    with (
        LinkHub.open(["udpin:127.0.0.1:0"]) as hub,
        EventLog(path) as events,
        FleetSession(hub, events=events, lost_after=0.5) as session,
    ):
        mav = mavlink.MAVLink(None, srcSystem=4, srcComponent=1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.sendto(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav), hub.links[0].address)
            assert session.wait_for(lambda f: f.get(0, 4) is not None and f.get(0, 4).lost, 5.0)
        finally:
            sock.close()
    kinds = [(e["kind"], e["sysid"]) for e in read_events(path).events]
    assert kinds == [("discovered", 4), ("lost", 4)]
