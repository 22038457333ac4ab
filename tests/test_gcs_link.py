"""Ground-station links and the command sender over real UDP sockets on 127.0.0.1 (free ports)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from gcs.commands_rt import CommandInFlightError, CommandSender, NoRouteError
from gcs.fleet import Fleet, FleetSession
from gcs.link import LinkHub, UdpLink, parse_link_url
from planner.errors import InputError
from tests.support.waiting import wait_until

WAIT_S = 5.0


def encoder(sysid: int, compid: int = 1) -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def heartbeat(mav: mavlink.MAVLink, *, mavlink1: bool = False) -> bytes:
    msg = mav.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 3 << 16, 4, 3
    )
    buf = msg.pack(mav, force_mavlink1=mavlink1)
    mav.seq = (mav.seq + 1) % 256
    return bytes(buf)


def udp_peer() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(WAIT_S)
    return sock


def recv_command(sock: socket.socket) -> mavlink.MAVLink_message:
    """The next COMMAND_LONG a peer receives (the GCS's 1 Hz heartbeats are skipped)."""
    while True:
        data, _ = sock.recvfrom(65535)
        msg = mavlink.MAVLink(None).decode(bytearray(data))
        if msg.get_type() == "HEARTBEAT":
            assert msg.type == mavlink.MAV_TYPE_GCS and msg.get_srcSystem() == 255
            continue
        assert msg.get_type() == "COMMAND_LONG"
        return msg


@pytest.fixture
def session() -> Iterator[FleetSession]:
    hub = LinkHub.open(["udpin:127.0.0.1:0", "udpin:127.0.0.1:0"])
    # Short resends keep the retry tests quick; 5 sends leave room for a loaded machine.
    s = FleetSession(hub, command_attempts=5, command_interval=0.3).start()
    yield s
    s.stop()
    hub.close()


# -------------------------------------------------------------------------- URLs


def test_link_urls_parse_and_bad_ones_say_why() -> None:
    assert parse_link_url("udpin:0.0.0.0:14550").port == 14550
    assert parse_link_url("udpin:0.0.0.0:14550").host == "0.0.0.0"
    assert parse_link_url("udp:127.0.0.1:0").port == 0
    assert parse_link_url("udpin:14551").host == "127.0.0.1"
    for bad in ("tcp:127.0.0.1:5760", "udpin:127.0.0.1:99999", "udpin:nohost:1", "14550", ""):
        with pytest.raises(InputError, match="bad link URL"):
            parse_link_url(bad)


def test_a_busy_port_is_an_input_error_not_a_traceback() -> None:
    with LinkHub.open(["udpin:127.0.0.1:0"]) as hub:
        taken = hub.links[0].url
        with pytest.raises(InputError, match="cannot listen"):
            LinkHub.open(["udpin:127.0.0.1:0", taken])


# -------------------------------------------------------------------------- peers and links


def test_same_system_id_on_two_links_is_two_vehicles_and_replies_reach_the_right_peer(
    session: FleetSession,
) -> None:
    peer_a, peer_b = udp_peer(), udp_peer()
    try:
        port_a = session.hub.links[0].address
        port_b = session.hub.links[1].address
        peer_a.sendto(heartbeat(encoder(1)), port_a)
        peer_b.sendto(heartbeat(encoder(1)), port_b)
        assert session.wait_for(lambda f: len(f) == 2, WAIT_S)
        a, b = session.fleet.get(0, 1), session.fleet.get(1, 1)
        assert a is not None and b is not None and a is not b
        assert a.peer == peer_a.getsockname() and b.peer == peer_b.getsockname()

        # A command to (link 1, sys 1) reaches B only: A's first command is the later one.
        session.commands.send(1, 1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
        to_b = recv_command(peer_b)
        session.commands.send(0, 1, 1, mavlink.MAV_CMD_NAV_LAND)
        to_a = recv_command(peer_a)
        assert to_b.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and to_b.param1 == 1
        assert to_a.command == mavlink.MAV_CMD_NAV_LAND
        assert to_a.get_srcSystem() == 255 and to_a.target_system == 1
    finally:
        peer_a.close()
        peer_b.close()


def test_two_vehicles_on_one_link_are_told_apart_by_system_id(session: FleetSession) -> None:
    peers = [udp_peer(), udp_peer()]
    try:
        for sysid, peer in zip((3, 4), peers, strict=True):
            peer.sendto(heartbeat(encoder(sysid)), session.hub.links[0].address)
        assert session.wait_for(lambda f: len(f) == 2, WAIT_S)
        session.commands.send(0, 4, 1, mavlink.MAV_CMD_NAV_LAND)
        assert recv_command(peers[1]).target_system == 4
    finally:
        for peer in peers:
            peer.close()


def test_the_ground_station_heartbeats_every_vehicle_it_hears(session: FleetSession) -> None:
    peer = udp_peer()
    try:
        peer.sendto(heartbeat(encoder(8)), session.hub.links[1].address)
        data, source = peer.recvfrom(65535)  # within WAIT_S, or the socket timeout fails the test
        msg = mavlink.MAVLink(None).decode(bytearray(data))
        assert source == session.hub.links[1].address
        assert (msg.get_type(), msg.type, msg.get_srcSystem()) == ("HEARTBEAT", 6, 255)
    finally:
        peer.close()


def test_listeners_get_the_messages_the_fleet_model_does_not_keep() -> None:
    hub = LinkHub.open(["udpin:127.0.0.1:0"])
    session = FleetSession(hub)
    got: list[tuple[int, int, str]] = []
    session.add_listener(
        mavlink.MAVLINK_MSG_ID_MISSION_ACK,
        lambda link, peer, sysid, compid, seq, msg: got.append((sysid, compid, msg.get_type())),
    )
    with pytest.raises(ValueError, match="fast path"):
        session.add_listener(mavlink.MAVLINK_MSG_ID_ATTITUDE, lambda *a: None)
    peer = udp_peer()
    try:
        session.start()
        mav = encoder(14, 191)
        peer.sendto(heartbeat(mav), hub.links[0].address)
        ack = mav.mission_ack_encode(255, 190, mavlink.MAV_MISSION_ACCEPTED)
        peer.sendto(ack.pack(mav), hub.links[0].address)
        assert wait_until(lambda: got == [(14, 191, "MISSION_ACK")], WAIT_S)
    finally:
        session.stop()
        hub.close()
        peer.close()


# -------------------------------------------------------------------------- bad bytes


@dataclass
class Collected:
    messages: list[tuple[int, int, int, str]] = field(default_factory=list)

    def __call__(self, link, peer, sysid, compid, seq, msg) -> None:
        self.messages.append((sysid, compid, seq, msg.get_type()))


@pytest.fixture
def link() -> Iterator[UdpLink]:
    lk = UdpLink(parse_link_url("udpin:127.0.0.1:0"))
    yield lk
    lk.close()


def test_garbage_bad_crc_and_truncated_frames_are_counted_and_skipped(link: UdpLink) -> None:
    mav = encoder(9)
    good = heartbeat(mav)
    bad_crc = bytearray(heartbeat(mav))
    bad_crc[-1] ^= 0xFF
    truncated = heartbeat(mav)[:-4]
    datagrams = [
        b"hello, not mavlink",  # 18 garbage bytes
        bytes(bad_crc),
        truncated,
        b"\xfd\x09",  # header cut short
        b"\x00\x01\x02" + good,  # 3 garbage bytes, then a good frame
        good + heartbeat(mav),  # two frames in one datagram
        b"\xfe\xff" + good,  # a start byte whose length overruns: resync finds the good frame
    ]
    got = Collected()
    sender = udp_peer()
    try:
        for data in datagrams:
            sender.sendto(data, link.address)
        assert wait_until(
            lambda: link.read_available(got) >= 0 and link.stats.datagrams == 7, WAIT_S
        )
    finally:
        sender.close()
    assert [m[3] for m in got.messages] == ["HEARTBEAT"] * 4
    assert link.stats.bad_frames == 1
    assert link.stats.truncated == 3
    assert link.stats.garbage_bytes == 18 + 3
    assert link.stats.messages == 4


def test_mavlink1_frames_are_accepted_and_counted(link: UdpLink) -> None:
    got = Collected()
    link.parse_datagram(heartbeat(encoder(5), mavlink1=True), ("127.0.0.1", 1), got)
    assert got.messages == [(5, 1, 0, "HEARTBEAT")]
    assert link.stats.mavlink1 == 1


def test_unknown_message_ids_are_counted_not_delivered(link: UdpLink) -> None:
    # A well-framed MAVLink 2 packet with message id 0x0ABCDE, which no dialect we use defines.
    frame = bytes([0xFD, 2, 0, 0, 7, 1, 1, 0xDE, 0xBC, 0x0A, 0x11, 0x22, 0x33, 0x44])
    got = Collected()
    link.parse_datagram(frame, ("127.0.0.1", 1), got)
    assert got.messages == [] and link.stats.unknown_ids == 1


def _telemetry_frames(mav: mavlink.MAVLink) -> list[bytes]:
    msgs = [
        mav.global_position_int_encode(5, 399_526_100, -751_652_000, 14_500, 2_500, 1, 0, 0, 0),
        mav.attitude_encode(5, 0.25, -0.5, 1.5, 0.0, 0.0, 0.0),  # zeros at the end: trimmed
        mav.local_position_ned_encode(5, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0),
    ]
    frames = [heartbeat(mav)]
    for msg in msgs:
        frames.append(bytes(msg.pack(mav)))
        mav.seq += 1
    return frames


def _state_after(frames: list[bytes], fast: bool) -> tuple:
    fleet = Fleet()
    lk = UdpLink(parse_link_url("udpin:127.0.0.1:0"))
    try:
        if fast:
            for message_type, handler in fleet.fast_paths().items():
                lk.add_fast_path(message_type, handler)
        for frame in frames:
            lk.parse_datagram(frame, ("127.0.0.1", 1), fleet.on_message)
    finally:
        lk.close()
    v = fleet.get(0, 6)
    assert v is not None
    return (
        v.lat, v.lon, v.alt_msl, v.relative_alt, v.attitude, v.local_ned,
        v.messages, v.autopilot_link.received, v.autopilot_link.lost, lk.stats.messages,
    )  # fmt: skip


def test_fast_path_gives_the_same_state_as_full_decoding() -> None:
    frames = _telemetry_frames(encoder(6))
    assert len(frames[2]) < 12 + mavlink.MAVLink_attitude_message.unpacker.size  # trimmed
    fast, full = _state_after(frames, fast=True), _state_after(frames, fast=False)
    assert fast == full
    assert fast[0] == pytest.approx(39.95261) and fast[4] == pytest.approx((0.25, -0.5, 1.5))
    assert fast[6:] == (4, 4, 0, 4)


def test_fast_path_rejects_a_corrupt_frame(link: UdpLink) -> None:
    fleet = Fleet()
    for message_type, handler in fleet.fast_paths().items():
        link.add_fast_path(message_type, handler)
    frames = _telemetry_frames(encoder(6))
    corrupt = bytearray(frames[1])
    corrupt[14] ^= 0x40  # a latitude byte
    for frame in (frames[0], bytes(corrupt)):
        link.parse_datagram(frame, ("127.0.0.1", 1), fleet.on_message)
    assert link.stats.bad_frames == 1 and fleet.get(0, 6).lat is None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_no_byte_string_breaks_the_parser(data: bytes) -> None:
    lk = UdpLink(parse_link_url("udpin:127.0.0.1:0"))
    try:
        got = Collected()
        fast_got: list[tuple] = []
        lk.add_fast_path(mavlink.MAVLink_attitude_message, lambda *args: fast_got.append(args))
        lk.parse_datagram(data + heartbeat(encoder(2)), ("127.0.0.1", 1), got)
        lk.parse_datagram(data, ("127.0.0.1", 1), got)
        lk.parse_datagram(data + _telemetry_frames(encoder(3))[2], ("127.0.0.1", 1), got)
        assert all(len(args[5]) == 7 for args in fast_got)  # ATTITUDE payload tuples only
        # The good frame after arbitrary bytes still arrives unless the junk ends in a
        # frame header that swallows it (then it is counted as a bad or truncated frame).
        s = lk.stats
        assert got.messages or s.bad_frames or s.truncated or s.unknown_ids
    finally:
        lk.close()


# -------------------------------------------------------------------------- commands


class Responder(threading.Thread):
    """A vehicle made of pymavlink's mavutil: heartbeats, and COMMAND_ACK after ``drop`` sends."""

    def __init__(self, gcs: tuple[str, int], sysid: int, drop: int = 0, answer: bool = True):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(
            f"udpout:{gcs[0]}:{gcs[1]}", source_system=sysid, source_component=1
        )
        self.drop = drop
        self.answer = answer
        self.confirmations: list[int] = []
        self.stop_event = threading.Event()

    def run(self) -> None:
        next_heartbeat = 0.0
        while not self.stop_event.is_set():
            if time.monotonic() >= next_heartbeat:
                next_heartbeat = time.monotonic() + 0.2
                self.conn.mav.heartbeat_send(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 3 << 16, 4
                )
            msg = self.conn.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.05)
            if msg is None:
                continue
            self.confirmations.append(msg.confirmation)
            if self.answer and len(self.confirmations) > self.drop:
                self.conn.mav.command_ack_send(
                    msg.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 255, 190
                )

    def stop(self) -> None:
        self.stop_event.set()
        self.join(timeout=WAIT_S)
        self.conn.close()


@pytest.fixture
def responder_factory(session: FleetSession) -> Iterator:
    started: list[Responder] = []

    def make(sysid: int, **kwargs) -> Responder:
        r = Responder(session.hub.links[0].address, sysid, **kwargs)
        r.start()
        started.append(r)
        assert session.wait_for(lambda f: f.get(0, sysid) is not None, WAIT_S)
        return r

    yield make
    for r in started:
        r.stop()


def test_command_ack_is_matched(session: FleetSession, responder_factory) -> None:
    responder = responder_factory(11)
    result = session.commands.send(0, 11, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
    outcome = result.result(timeout=WAIT_S)
    assert outcome.accepted and outcome.name == "ACCEPTED"
    assert outcome.rtt_s is not None and 0 < outcome.rtt_s < WAIT_S
    # Normally one send; a resend only if the ACK took longer than the resend interval.
    assert responder.confirmations[0] == 0 and outcome.attempts <= len(responder.confirmations)


def test_a_lost_command_is_resent_with_rising_confirmation(
    session: FleetSession, responder_factory
) -> None:
    responder = responder_factory(12, drop=2)
    outcome = session.commands.send(0, 12, 1, mavlink.MAV_CMD_NAV_LAND).result(timeout=WAIT_S)
    assert outcome.accepted and outcome.attempts >= 3
    assert responder.confirmations[:3] == [0, 1, 2]


def test_an_unanswered_command_times_out(session: FleetSession, responder_factory) -> None:
    responder = responder_factory(13, answer=False)
    called = []
    future = session.commands.send(0, 13, 1, mavlink.MAV_CMD_NAV_LAND, callback=called.append)
    outcome = future.result(timeout=WAIT_S)
    assert outcome.timed_out and outcome.name == "TIMEOUT" and outcome.attempts == 5
    assert called == [outcome]
    assert wait_until(lambda: responder.confirmations == [0, 1, 2, 3, 4], WAIT_S)


def test_command_to_an_unheard_system_fails_at_once(session: FleetSession) -> None:
    with pytest.raises(NoRouteError):
        session.commands.send(0, 200, 1, mavlink.MAV_CMD_NAV_LAND).result(timeout=1)


# -------------------------------------------------------------------------- commands, unit


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def ack(command: int, result: int, sysid: int = 1, compid: int = 1, target: int = 255):
    msg = mavlink.MAVLink_command_ack_message(command, result, 50, 0, target, 190)
    return (0, ("127.0.0.1", 9), sysid, compid, 0, msg)


def test_sender_rules_in_flight_progress_and_foreign_acks() -> None:
    clock = FakeClock()
    sent = []
    sender = CommandSender(
        lambda link, peer, msg: sent.append(msg), lambda link, sysid: ("127.0.0.1", 9), clock
    )
    first = sender.send(0, 1, 1, mavlink.MAV_CMD_NAV_TAKEOFF)
    with pytest.raises(CommandInFlightError):
        sender.send(0, 1, 1, mavlink.MAV_CMD_NAV_TAKEOFF).result(timeout=0)
    sender.on_message(*ack(mavlink.MAV_CMD_NAV_TAKEOFF, 0, target=42))  # another GCS's ACK
    assert not first.done()
    sender.on_message(*ack(mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_RESULT_IN_PROGRESS))
    clock.now += 2.0
    sender.tick()
    assert len(sent) == 1 and not first.done()  # the vehicle has it: no resend
    sender.on_message(*ack(mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_RESULT_DENIED))
    outcome = first.result(timeout=0)
    assert outcome.name == "DENIED" and outcome.progress == 50
    assert outcome.rtt_s == pytest.approx(2.0)
    sender.on_message(*ack(mavlink.MAV_CMD_NAV_TAKEOFF, 0))
    assert sender.unmatched_acks == 1
