"""The tlog names each packet's link without ambiguity and holds no frame a keyed receiver accepts.

MAVProxy's two low timestamp bits cannot name five links: they carry only the direction (0 in,
3 out) and the sidecar PATH.links names the link. Signed frames are logged with a zeroed
signature. Both ways the .tlog stays a standard tlog, read back here with pymavlink's mavutil.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from gcs.fleet import FleetSession
from gcs.link import LinkHub
from gcs.tlog import SIGNATURE_BYTES, TlogWriter, links_path, read_tlog
from onboard.interfaces.signing import new_key

LINKS = 5
VEHICLE = 7  # the same system id on every link, as fleets on separate radios have
MAVLINK_EPOCH_S = 1420070400


def _read_with_mavutil(path: Path) -> list[mavlink.MAVLink_message]:
    log = mavutil.mavlink_connection(str(path))
    try:
        return [m for m in iter(log.recv_match, None) if m.get_type() != "BAD_DATA"]
    finally:
        log.close()


@pytest.fixture
def sockets() -> Iterator[list[socket.socket]]:
    """One vehicle socket per link, on loopback."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(LINKS)]
    for sock in socks:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(5.0)
    yield socks
    for sock in socks:
        sock.close()


def test_five_links_each_packet_is_logged_with_its_own_link(
    tmp_path: Path, sockets: list[socket.socket]
) -> None:
    path = tmp_path / "run.tlog"
    vehicle = mavlink.MAVLink(None, srcSystem=VEHICLE, srcComponent=1)
    with (
        LinkHub.open(["udpin:127.0.0.1:0"] * LINKS) as hub,
        TlogWriter(path) as tlog,
        FleetSession(hub, tlog=tlog, command_attempts=1, send_heartbeats=False) as session,
    ):
        for link, sock in enumerate(sockets):  # custom_mode says which link it was sent to
            heartbeat = vehicle.heartbeat_encode(2, 12, 0, link, 4)
            sock.sendto(heartbeat.pack(vehicle), hub.links[link].address)
        assert session.wait_for(lambda _: all(k.stats.messages == 1 for k in hub.links), 5.0)
        for link in (3, 4):  # the links that looked like "sent" (3) and like link 0 (4)
            land = mavlink.MAVLink_command_long_message(VEHICLE, 1, 21, 0, link, 0, 0, 0, 0, 0, 0)
            hub.send(link, sockets[link].getsockname(), land)
    records = list(read_tlog(path))
    received = [(r.link, vehicle.decode(bytearray(r.packet))) for r in records if not r.sent]
    assert sorted((link, m.custom_mode) for link, m in received) == [(k, k) for k in range(LINKS)]
    sent = [(r.link, vehicle.decode(bytearray(r.packet))) for r in records if r.sent]
    assert [(link, m.param1) for link, m in sent] == [(3, 3.0), (4, 4.0)]

    # The tlog itself is standard: mavutil reads every message, the direction in `_link`.
    logged = _read_with_mavutil(path)
    assert [m.get_type() for m in logged] == ["HEARTBEAT"] * LINKS + ["COMMAND_LONG"] * 2
    assert [m._link for m in logged] == [0] * LINKS + [3, 3]  # MAVProxy's in and out marks


def test_reopened_tlog_appends_its_links_at_the_right_offsets(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for link in (1, 6):  # two runs, one file: offsets count from the start of the tlog
        with TlogWriter(path) as tlog:
            tlog.write(link, mav.heartbeat_encode(2, 12, 0, link, 4).pack(mav), t=1.7e9)
    assert [(r.link, mav.decode(bytearray(r.packet)).custom_mode) for r in read_tlog(path)] == [
        (1, 1),
        (6, 6),
    ]
    assert links_path(path).name == "run.tlog.links"


def test_a_tlog_without_its_sidecar_reads_with_unknown_links(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(path) as tlog:
        tlog.write(2, mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav), t=1.7e9)
    links_path(path).unlink()
    assert [(r.link, r.sent) for r in read_tlog(path)] == [(None, False)]


# ------------------------------------------------------------------ signatures


def _signing(mav: mavlink.MAVLink, secret: bytes, sign: bool) -> mavlink.MAVLink:
    """pymavlink's own signing (not the project's): what any MAVLink 2 receiver checks."""
    mav.signing.secret_key = secret
    mav.signing.sign_outgoing = sign
    mav.signing.link_id = 1
    mav.signing.timestamp = int((time.time() - MAVLINK_EPOCH_S) * 100_000)
    return mav


def _accepted_by_a_keyed_receiver(frame: bytes, secret: bytes) -> bool:
    receiver = _signing(mavlink.MAVLink(None), secret, sign=False)
    try:
        receiver.decode(bytearray(frame))
    except mavlink.MAVError:
        return False
    return True


def test_a_signed_frame_is_logged_with_its_signature_zeroed(tmp_path: Path) -> None:
    secret = new_key().secret
    sender = _signing(mavlink.MAVLink(None, srcSystem=3, srcComponent=1), secret, sign=True)
    arm = mavlink.MAVLink_command_long_message(3, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    frame = bytes(arm.pack(sender))
    assert _accepted_by_a_keyed_receiver(frame, secret)  # as heard on the air: replayable
    path = tmp_path / "run.tlog"
    with TlogWriter(path) as tlog:
        tlog.write(0, frame, t=1.7e9)
    (record,) = read_tlog(path)
    # Before: the whole signed frame, a corpus to replay to a receiver that lost its state.
    assert record.packet == frame[:-SIGNATURE_BYTES] + bytes(SIGNATURE_BYTES)
    assert record.packet[2] & mavlink.MAVLINK_IFLAG_SIGNED  # still marked as signed
    assert not _accepted_by_a_keyed_receiver(record.packet, secret)
    (logged,) = _read_with_mavutil(path)
    assert logged.get_type() == "COMMAND_LONG" and logged.command == 400 and logged.param1 == 1


def test_the_ground_stations_signed_commands_are_logged_unreplayable(
    tmp_path: Path, sockets: list[socket.socket]
) -> None:
    key = new_key()
    path = tmp_path / "run.tlog"
    with (
        LinkHub.open(["udpin:127.0.0.1:0"]) as hub,
        TlogWriter(path) as tlog,
        FleetSession(hub, tlog=tlog, command_attempts=1, send_heartbeats=False),
    ):
        hub.enable_signing(key)
        arm = mavlink.MAVLink_command_long_message(VEHICLE, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        hub.send(0, sockets[0].getsockname(), arm)
        on_air, _ = sockets[0].recvfrom(1024)
    assert on_air[2] & mavlink.MAVLINK_IFLAG_SIGNED  # the command went out signed
    (record,) = read_tlog(path)
    assert record.sent and record.link == 0
    assert record.packet == on_air[:-SIGNATURE_BYTES] + bytes(SIGNATURE_BYTES)
    (logged,) = _read_with_mavutil(path)
    assert logged.get_type() == "COMMAND_LONG" and logged.command == 400


def test_a_torn_last_record_ends_the_reading_without_an_error(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(path) as tlog:
        for link in (0, 5):
            tlog.write(link, mav.heartbeat_encode(2, 12, 0, link, 4).pack(mav), t=1.7e9)
    with path.open("r+b") as torn:  # a crash in the middle of the second record
        torn.truncate(path.stat().st_size - 4)
    assert [r.link for r in read_tlog(path)] == [0]
