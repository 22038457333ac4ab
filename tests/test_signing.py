"""MAVLink 2 signing against real processes and sockets: the simulator, the agent, the ground
station's links and the `modquad-gcs keys` command.

A `modquad-sitl --key` vehicle obeys a pymavlink ground station signing with the fleet key
(arm, mission upload, takeoff, reposition) and ignores the same commands unsigned, signed with
another key, or replayed; a forged packet with a far-future timestamp does not lock the real
ground station out. Everything the attackers try is checked through the telemetry the signed
ground station receives (arm state, mode, mission count, position).
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs.fleet import FleetSession
from gcs.link import LinkHub
from onboard.gcs_link import GcsLink, parse_gcs_url
from onboard.interfaces.enums import AGENT_COMPONENT
from onboard.interfaces.phases import Land, Takeoff
from onboard.interfaces.signing import (
    NEW_STREAM_WINDOW,
    FleetKey,
    SigningClock,
    enable_signing,
    load_key,
    new_key,
    now_timestamp,
    write_key,
)
from sitl_mock.links import UdpLink as VehicleLink
from tests.support.agents import AgentHarness, agent_without_vehicle
from tests.support.cli import run_gcs, run_main
from tests.support.ground_station import GroundStation, px4_mode
from tests.support.ports import free_udp_port
from tests.support.sitl import Sitl, running_sitl
from tests.support.waiting import wait_until

NAN = math.nan
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
HOLD = (4, 3)
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
FORCE = 21196.0  # PX4's magic number: arm/disarm whatever the checks say
QUIET_S = 1.5  # how long the signed ground station watches for a reaction to an attack
METRES_PER_DEG_LAT = 111_320.0


@pytest.fixture(scope="module")
def key(tmp_path_factory: pytest.TempPathFactory) -> FleetKey:
    path = write_key(new_key(), tmp_path_factory.mktemp("keys") / "fleet.key")
    return load_key(path)


# ------------------------------------------------------------------ simulator


@pytest.fixture(scope="module")
def sitl(key: FleetKey) -> Iterator[Sitl]:
    args = ("--key", str(key.path), "--gps-noise", "0", "--no-wind", "--seed", "3")
    with running_sitl(1, *args, offboard=False) as sim:
        yield sim
        assert sim.alive(), sim.stderr_text()
        assert "Traceback" not in sim.stderr_text(), sim.stderr_text()


@pytest.fixture(scope="module")
def signed(sitl: Sitl, key: FleetKey) -> Iterator[GroundStation]:
    with GroundStation(sitl.gcs_port) as station:
        enable_signing(station.mav, key, link_id=1, name="test ground station")
        station.discover([1], timeout=10)
        yield station


@contextlib.contextmanager
def attacker(signed: GroundStation, secret: FleetKey | None = None) -> Iterator[GroundStation]:
    """A ground station on its own port aiming at vehicle 1: unsigned, or with `secret`."""
    with GroundStation(free_udp_port()) as station:
        if secret is not None:
            enable_signing(station.mav, secret, link_id=1, name="attacker")
        station.addresses[1] = signed.addresses[1]
        yield station


def collect(station: GroundStation, seconds: float) -> list[mavlink.MAVLink_message]:
    """Everything from vehicle 1 during `seconds`."""
    got: list[mavlink.MAVLink_message] = []
    with contextlib.suppress(TimeoutError):
        station.wait(lambda m: m.get_srcSystem() == 1 and bool(got.append(m)), seconds)
    return got


def of_type(messages: list[mavlink.MAVLink_message], kind: str) -> list[mavlink.MAVLink_message]:
    return [m for m in messages if m.get_type() == kind]


def armed_states(station: GroundStation, seen: list[mavlink.MAVLink_message]) -> set[bool]:
    """Arm states in the heartbeats `seen` during an attack plus the next one after it."""
    beats = [*of_type(seen, "HEARTBEAT"), station.wait_type(1, "HEARTBEAT", timeout=3)]
    return {bool(m.base_mode & ARMED) for m in beats}


def arm_message(arm: bool, force: bool = False) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, float(arm), FORCE if force else 0.0,
        0, 0, 0, 0, 0,
    )  # fmt: skip


def mission_count(station: GroundStation) -> int:
    station.drain()
    station.send(1, mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    count = station.wait_type(1, "MISSION_COUNT", timeout=3).count
    station.send(1, mavlink.MAVLink_mission_ack_message(1, 1, 0, 0))
    return count


def waypoint(seq: int, lat: float, lon: float) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT,
        0, 1, 0, 0, 0, NAN, int(lat * 1e7), int(lon * 1e7), 3.0,
    )  # fmt: skip


def position(station: GroundStation) -> tuple[float, float, float]:
    """Vehicle 1's (north m, east m, relative altitude m) from a fresh GLOBAL_POSITION_INT."""
    station.drain()
    m = station.wait_type(1, "GLOBAL_POSITION_INT", timeout=3)
    lat = m.lat * 1e-7
    east = m.lon * 1e-7 * METRES_PER_DEG_LAT * math.cos(math.radians(lat))
    return lat * METRES_PER_DEG_LAT, east, m.relative_alt / 1000.0


def settled_position(station: GroundStation, timeout: float = 15.0) -> tuple[float, ...]:
    """The position once it changes by less than 5 cm over half a second."""
    deadline = time.monotonic() + timeout
    last = position(station)
    while time.monotonic() < deadline:
        station.pump(0.5)
        now = position(station)
        if math.dist(now, last) < 0.05:
            return now
        last = now
    raise TimeoutError("the vehicle did not settle")


def test_the_signed_ground_station_hears_verified_telemetry(
    signed: GroundStation, sitl: Sitl, key: FleetKey
) -> None:
    beat = signed.wait_type(1, "HEARTBEAT", timeout=3)
    assert beat._signed  # verified with the fleet key, not merely passed through
    assert "gcs links signed" in sitl.ready_line and key.fingerprint in sitl.ready_line
    signed.send(1, mavlink.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert signed.wait_type(1, "PARAM_VALUE", param_id="MIS_TAKEOFF_ALT").param_value == 2.5


def test_unsigned_and_wrong_key_clients_cannot_arm(signed: GroundStation) -> None:
    for secret in (None, new_key()):
        with attacker(signed, secret) as intruder:
            intruder.send(1, arm_message(True))
            intruder.send(1, arm_message(True, force=True))
            seen = collect(signed, QUIET_S)
            assert armed_states(signed, seen) == {False}, f"armed by key {secret}"
            assert not of_type(seen, "COMMAND_ACK")  # the vehicle did not even answer
            assert not received_anything(intruder)  # and sent the intruder nothing


def received_anything(station: GroundStation) -> bool:
    station.sock.setblocking(False)
    try:
        station.sock.recv(65535)
    except BlockingIOError:
        return False
    return True


def test_unsigned_client_cannot_upload_a_mission_the_signed_one_can(
    signed: GroundStation,
) -> None:
    here = signed.wait_type(1, "GLOBAL_POSITION_INT")
    lat, lon = here.lat * 1e-7, here.lon * 1e-7
    for secret in (None, new_key()):
        with attacker(signed, secret) as intruder:
            intruder.send(1, mavlink.MAVLink_mission_count_message(1, 1, 2, 0))
            intruder.send(1, waypoint(0, lat + 1e-4, lon))
            intruder.send(1, waypoint(1, lat + 2e-4, lon))
            seen = collect(signed, QUIET_S)
            assert not of_type(seen, "MISSION_REQUEST_INT") and not of_type(seen, "MISSION_ACK")
    assert mission_count(signed) == 0

    signed.drain()
    signed.send(1, mavlink.MAVLink_mission_count_message(1, 1, 1, 0))
    assert signed.wait_type(1, "MISSION_REQUEST_INT", timeout=3, seq=0) is not None
    signed.send(1, waypoint(0, lat + 1e-4, lon))
    assert signed.wait_type(1, "MISSION_ACK", timeout=3).type == mavlink.MAV_MISSION_ACCEPTED
    assert mission_count(signed) == 1


def test_a_replayed_signed_arm_command_is_rejected(signed: GroundStation) -> None:
    signed.drain()
    captured = arm_message(True).pack(signed.mav)  # what an eavesdropper records off the air
    signed.mav.seq = (signed.mav.seq + 1) % 256
    signed.send_bytes(1, captured)
    ack = signed.wait_type(1, "COMMAND_ACK", command=mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    assert ack.result == ACCEPTED
    assert signed.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == ACCEPTED
    signed.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & ARMED, 3, "disarm")

    with attacker(signed) as intruder:
        intruder.send_bytes(1, captured)  # the very same signed bytes, again
        seen = collect(signed, QUIET_S)
    signed.send_bytes(1, captured)  # from the ground station's own address too
    seen += collect(signed, QUIET_S)
    assert armed_states(signed, seen) == {False}
    assert not of_type(seen, "COMMAND_ACK")


def test_a_forged_far_future_timestamp_does_not_lock_the_ground_station_out(
    signed: GroundStation,
) -> None:
    with attacker(signed, new_key()) as forger:
        # Same system, component and link id as the real ground station, one day ahead: a
        # receiver that recorded the timestamp before checking the signature would now
        # refuse every genuine packet of that stream as "old".
        forger.mav.signing.timestamp = now_timestamp() + 86_400 * 100_000
        forger.send(1, arm_message(True))
    assert signed.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == ACCEPTED


def test_unsigned_client_cannot_move_a_flying_vehicle_the_signed_one_can(
    signed: GroundStation, sitl: Sitl
) -> None:
    assert signed.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    assert signed.command(1, mavlink.MAV_CMD_NAV_TAKEOFF, *([NAN] * 7)).result == ACCEPTED
    signed.wait(
        lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.relative_alt > 2300,
        30,
        "takeoff to 2.5 m",
    )
    signed.wait(lambda m: m.get_type() == "HEARTBEAT" and px4_mode(m) == HOLD, 10, "hold")
    north, east, alt = settled_position(signed)
    here = signed.latest[(1, "GLOBAL_POSITION_INT")]
    local = signed.wait_type(1, "LOCAL_POSITION_NED", timeout=3)
    far_lat, far_lon = here.lat + 2000, here.lon + 2000  # ~20 m away

    for secret in (None, new_key()):
        with attacker(signed, secret) as intruder:
            intruder.send(1, mavlink.MAVLink_command_int_message(
                1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_DO_REPOSITION,
                0, 0, -1, 0, 0, NAN, far_lat, far_lon, 6.0,
            ))  # fmt: skip
            for _ in range(20):  # offboard setpoints 10 m north, then a switch to offboard
                intruder.send(1, mavlink.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                    local.x + 10, local.y, local.z, 0, 0, 0, 0, 0, 0, 0, 0,
                ))  # fmt: skip
                time.sleep(0.05)
            intruder.send(1, mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, CUSTOM, 6, 0, 0, 0, 0, 0,
            ))  # fmt: skip
            intruder.send(1, mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, NAN, NAN, NAN, NAN,
            ))  # fmt: skip
            intruder.send(1, arm_message(False, force=True))
            seen = collect(signed, QUIET_S)
        assert armed_states(signed, seen) == {True}
        assert {px4_mode(m) for m in of_type(seen, "HEARTBEAT")} <= {HOLD}
        assert px4_mode(signed.wait_type(1, "HEARTBEAT", timeout=3)) == HOLD
        assert not of_type(seen, "COMMAND_ACK")
        now_north, now_east, now_alt = position(signed)
        assert math.dist((now_north, now_east), (north, east)) < 0.5
        assert abs(now_alt - alt) < 0.3

    signed.drain()
    signed.send(1, mavlink.MAVLink_command_int_message(
        1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_DO_REPOSITION,
        0, 0, -1, 0, 0, NAN, here.lat + 500, here.lon, alt,
    ))  # fmt: skip
    assert signed.wait_type(1, "COMMAND_ACK", command=mavlink.MAV_CMD_DO_REPOSITION).result == 0
    signed.wait(
        lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.lat > here.lat + 200,
        15,
        "the signed reposition moving the vehicle north",
    )


def test_the_simulator_logs_what_signing_rejected(signed: GroundStation, sitl: Sitl) -> None:
    """Every kind of refusal this test makes itself (other tests may run on another worker,
    against another simulator) shows in the simulator's periodic report."""
    with attacker(signed) as intruder:
        intruder.send(1, arm_message(True))  # unsigned
    with attacker(signed, new_key()) as forger:
        forger.send(1, arm_message(True))  # signed with another key
    captured = mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0
    ).pack(signed.mav)  # a harmless signed request (HOME_POSITION), then replayed twice
    signed.mav.seq = (signed.mav.seq + 1) % 256
    for _ in range(3):
        signed.send_bytes(1, captured)

    def report() -> dict[str, int] | None:
        lines = [line for line in sitl.stderr_text().splitlines() if "signing: rejected " in line]
        if not lines:
            return None
        parts = lines[-1].split("signing: rejected ")[1].split()
        counts = {name: int(value) for name, value in (part.split("=") for part in parts)}
        rejected = (counts["unsigned"], counts["bad_signature"], counts["replayed"])
        return counts if min(rejected) > 0 and counts["replayed"] >= 2 else None

    deadline = time.monotonic() + 12.0  # the periodic report comes every 5 s
    while report() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert report() is not None, sitl.stderr_text()[-2000:]
    assert "vehicle 1 gcs link: signing on:" in sitl.stderr_text()  # the first refusal, at once


def test_the_simulator_refuses_a_key_file_others_can_read(key: FleetKey, tmp_path: Path) -> None:
    open_key = tmp_path / "open.key"
    open_key.write_bytes(Path(str(key.path)).read_bytes())
    open_key.chmod(0o644)
    result = subprocess.run(
        [sys.executable, "-m", "sitl_mock.sim", "--vehicles", "1", "--key", str(open_key)],
        capture_output=True, text=True, timeout=30, check=False,
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "chmod 600" in result.stderr


# ------------------------------------------------------------------ ground-station links


def global_position(mav: mavlink.MAVLink, lat_deg: float) -> bytes:
    msg = mav.global_position_int_encode(0, int(lat_deg * 1e7), 85000000, 0, 2000, 0, 0, 0, 0)
    data = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data


def beat(mav: mavlink.MAVLink) -> bytes:
    msg = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)
    data = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data


def test_ground_station_links_refuse_unsigned_frames_on_the_fast_path_too(key: FleetKey) -> None:
    hub = LinkHub.open(["udpin:127.0.0.1:0"])
    hub.enable_signing(key)
    session = FleetSession(hub, send_heartbeats=False).start()
    vehicle = mavlink.MAVLink(None, srcSystem=5, srcComponent=1)
    enable_signing(vehicle, key, link_id=1)
    stranger = mavlink.MAVLink(None, srcSystem=6, srcComponent=1)  # unsigned
    spoofer = mavlink.MAVLink(None, srcSystem=5, srcComponent=1)  # vehicle 5's ids, no key
    forger = mavlink.MAVLink(None, srcSystem=5, srcComponent=1)
    enable_signing(forger, new_key(), link_id=1)
    counts = hub.links[0].stats.signing
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        try:
            address = hub.links[0].address
            sock.sendto(beat(vehicle), address)
            recorded = global_position(vehicle, 47.5)
            sock.sendto(recorded, address)
            assert wait_until(lambda: session.fleet.get(0, 5) is not None)
            assert wait_until(lambda: session.fleet.get(0, 5).lat == pytest.approx(47.5))
            # GLOBAL_POSITION_INT takes the fast path: unsigned, forged and replayed frames of it
            # must be refused there as well as the decoded ones.
            for data in (
                beat(stranger),
                global_position(stranger, 10.0),
                global_position(spoofer, 11.0),
                global_position(forger, 12.0),
                recorded,
            ):
                sock.sendto(data, address)
            assert wait_until(lambda: counts.rejected == 5)
            assert (counts.unsigned, counts.bad_signature, counts.replayed) == (3, 1, 1)
            assert session.fleet.get(0, 6) is None
            assert session.fleet.get(0, 5).lat == pytest.approx(47.5)
            sock.sendto(global_position(vehicle, 47.6), address)  # the real one still gets in
            assert wait_until(lambda: session.fleet.get(0, 5).lat == pytest.approx(47.6))
            assert hub.links[0].stats.bad_frames == 0  # refusals are not counted as corruption

            # What the ground station sends is signed with the fleet key.
            hub.send(0, sock.getsockname(), mavlink.MAVLink_command_long_message(
                5, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0,
            ))  # fmt: skip
            sock.settimeout(3)
            data, _ = sock.recvfrom(65535)
            checker = mavlink.MAVLink(None)
            enable_signing(checker, key, link_id=1)  # the ground station's link 0
            assert checker.decode(bytearray(data))._signed
        finally:
            session.close()


def test_a_ground_station_without_a_key_says_the_vehicles_sign(
    key: FleetKey, caplog: pytest.LogCaptureFixture
) -> None:
    hub = LinkHub.open(["udpin:127.0.0.1:0"])
    session = FleetSession(hub, send_heartbeats=False).start()
    vehicle = mavlink.MAVLink(None, srcSystem=5, srcComponent=1)
    enable_signing(vehicle, key, link_id=1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.sendto(beat(vehicle) + beat(vehicle), hub.links[0].address)
            assert wait_until(lambda: hub.links[0].stats.signed_without_key == 2)
            assert session.fleet.get(0, 5) is not None  # heard (signatures are not checked)
        finally:
            session.close()
    warnings = [r for r in caplog.records if "no --key" in r.getMessage()]
    assert len(warnings) == 1  # once per link, not per frame


def test_fleet_command_with_a_key_sees_the_signed_vehicle_and_counts_refusals(
    key: FleetKey,
) -> None:
    with running_sitl(1, "--key", str(key.path), offboard=False) as sim:
        port = sim.gcs_port
        fleet = subprocess.Popen(
            [sys.executable, "-m", "gcs.cli", "fleet", "--link", f"udpin:127.0.0.1:{port}",
             "--key", str(key.path), "--duration", "3"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            out, err = fleet.communicate(timeout=60)
        finally:
            if fleet.poll() is None:
                fleet.send_signal(signal.SIGINT)
                fleet.wait(10)
    assert fleet.returncode == 0, err
    assert "1 vehicles" in out and "signing on: 0 packets rejected" in out


def frame_timestamp(frame: bytes) -> int:
    """The signing timestamp of a signed MAVLink 2 frame (its 6 bytes before the signature)."""
    return int.from_bytes(frame[-12:-6], "little")


def bound_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(3)
    return sock


def nothing_arrives(sock: socket.socket) -> bool:
    sock.setblocking(False)
    try:
        sock.recv(65535)
    except BlockingIOError:
        return True
    finally:
        sock.settimeout(3)
    return False


def test_a_frame_recorded_on_one_ground_station_link_is_refused_on_another() -> None:
    """System ids repeat across links (the simulator puts vehicles 1-240 on link 0 and 241-480
    on link 1): vehicle 7's signed heartbeat, recorded on link 0 and replayed to link 1, must
    not make the ground station take the replayer for system 7 of link 1, and a command for
    vehicle 7 recorded on link 0 must not be obeyed by system 7 of link 1 (vehicle 247)."""
    key = new_key()
    hub = LinkHub.open(["udpin:127.0.0.1:0", "udpin:127.0.0.1:0"])
    hub.enable_signing(key)
    session = FleetSession(hub).start()  # with its 1 Hz heartbeat to every vehicle heard
    vehicle_7 = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    enable_signing(vehicle_7, key, link_id=1)  # link 0's vehicles sign with link id 1
    vehicle_247 = VehicleLink("gcs", 7, hub.links[1].address)  # system 7 of link 1
    vehicle_247.enable_signing(key, 2, "vehicle 247 gcs link")
    link_0, link_1 = hub.links[0].address, hub.links[1].address
    first, replayer = bound_socket(), bound_socket()
    try:
        recorded = beat(vehicle_7)
        first.sendto(recorded, link_0)
        assert wait_until(lambda: session.fleet.get(0, 7) is not None)
        replayer.sendto(recorded, link_1)  # the same signed bytes, on the other link
        assert wait_until(lambda: hub.links[1].stats.datagrams == 1)  # parsed and handled
        assert session.fleet.get(1, 7) is None, "the replayer became system 7 of link 1"
        assert hub.links[1].stats.signing.wrong_link == 1

        vehicle_247.send(vehicle_247_heartbeat())
        vehicle_247.flush()
        assert wait_until(lambda: session.fleet.get(1, 7) is not None)
        replayer.sendto(recorded, link_1)  # once more, now that system 7 of link 1 exists
        assert wait_until(lambda: hub.links[1].stats.signing.wrong_link == 2)
        assert session.fleet.peer_of(1, 7) == vehicle_247.local_address
        # What the ground station sends to system 7 of link 1 goes to vehicle 247 only.
        hub.send(1, session.fleet.peer_of(1, 7), arm_message(True))
        assert wait_until(lambda: bool(vehicle_247.receive()) or vehicle_247.peer_heard)
        assert nothing_arrives(replayer)

        # The other way: a command for vehicle 7, recorded on link 0, replayed to vehicle 247.
        captured = hub.send(0, first.getsockname(), arm_message(True))
        before = vehicle_247.stats.rx_datagrams
        replayer.sendto(captured, vehicle_247.local_address)
        assert wait_until(
            lambda: vehicle_247.receive() == [] and vehicle_247.stats.rx_datagrams > before
        )
        assert vehicle_247.stats.signing.wrong_link == 1
    finally:
        for sock in (first, replayer):
            sock.close()
        vehicle_247.close()
        session.close()


def vehicle_247_heartbeat() -> mavlink.MAVLink_message:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3
    )


HOUR = 3600 * 100_000  # in signing units (10 µs)


def test_the_ground_station_signs_past_a_newer_timestamp_it_verified(key: FleetKey) -> None:
    """The spec's rule: after a verified frame with a newer timestamp, ours go on from there,
    although the ground station decodes with one MAVLink object and encodes with another."""
    hub = LinkHub.open(["udpin:127.0.0.1:0"])
    hub.enable_signing(key, SigningClock())
    vehicle = mavlink.MAVLink(None, srcSystem=5, srcComponent=1)
    enable_signing(vehicle, key, link_id=1)
    vehicle.signing.timestamp = now_timestamp() + HOUR  # a vehicle whose clock runs an hour fast
    sock = bound_socket()
    try:
        ahead = beat(vehicle)
        sock.sendto(ahead, hub.links[0].address)
        heard: list[int] = []
        assert wait_until(
            lambda: hub.poll(0.05, lambda *m: heard.append(m[2])) >= 0 and heard == [5]
        )
        sent = hub.send(0, sock.getsockname(), arm_message(True))
        assert frame_timestamp(sent) > frame_timestamp(ahead)
        assert frame_timestamp(sock.recv(65535)) > frame_timestamp(ahead)
    finally:
        sock.close()
        hub.close()


def test_the_simulated_vehicle_signs_past_a_newer_timestamp_it_verified(key: FleetKey) -> None:
    ground = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    enable_signing(ground, key, link_id=1)
    ground.signing.timestamp = now_timestamp() + HOUR
    sock = bound_socket()
    link = VehicleLink("gcs", 1, sock.getsockname())
    link.enable_signing(key, 1, "vehicle 1 gcs link")
    try:
        ahead = bytes(arm_message(True).pack(ground))
        sock.sendto(ahead, link.local_address)
        assert wait_until(lambda: bool(link.receive()))
        link.send(vehicle_247_heartbeat())
        link.flush()
        assert frame_timestamp(sock.recv(65535)) > frame_timestamp(ahead)
    finally:
        sock.close()
        link.close()


class RecordingAgent:
    """An AgentHandler that records the commands that reach it."""

    def __init__(self) -> None:
        self.commands: list[int] = []

    def command(self, command: int, params: tuple[float, ...]) -> tuple[int, str | None]:
        self.commands.append(command)
        return ACCEPTED, None


DAY_S = 86_400.0


def test_a_day_old_recorded_command_is_refused_after_the_clock_was_set_back(
    key: FleetKey, tmp_path: Path
) -> None:
    """A receiver that ran until today, restarted on a board whose clock reads 1970 (no
    real-time clock, no time sync yet), must not accept a COMMAND_LONG recorded yesterday:
    with the stored signing time it refuses everything (and signs nothing) until the clock is
    set, or, told to go on, starts from the stored time, a day past the recording."""
    today = time.time()
    store = tmp_path / "fleet.key.timestamp"
    ground = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    enable_signing(ground, key, link_id=1, clock=SigningClock(time_source=lambda: today - DAY_S))
    land = mavlink.MAVLink_command_long_message(
        7, AGENT_COMPONENT, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, NAN, NAN, NAN, NAN
    )
    recorded = bytes(land.pack(ground))  # yesterday, off the air
    ground.seq += 1

    def receiver(clock: SigningClock) -> tuple[GcsLink, RecordingAgent]:
        handler = RecordingAgent()
        url = f"udpin:127.0.0.1:{free_udp_port()}"
        return GcsLink(url, 7, handler, key=key, signing_clock=clock), handler  # type: ignore[arg-type]

    def deliver(link: GcsLink, data: bytes) -> None:
        before = link.signing_counts.accepted + link.signing_counts.rejected
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(data, link.conn.port.getsockname())
        assert wait_until(
            lambda: (
                link.poll() is None
                and link.signing_counts.accepted + link.signing_counts.rejected > before
            )
        )

    # Today: the receiver runs with a right clock and stores its signing time at exit.
    link, handler = receiver(SigningClock(store, time_source=lambda: today))
    link.close()
    assert stat.S_IMODE(store.stat().st_mode) == 0o600

    # Restarted with the clock at 1970: nothing accepted, nothing signed.
    link, handler = receiver(SigningClock(store, time_source=lambda: 0.0))
    try:
        deliver(link, recorded)
        assert handler.commands == [], "a day-old recording was obeyed"
        assert link.signing_counts.clock_behind == 1
        unsent = link.signing_counts.unsent  # its report of the refusal was not sent either
        link.statustext("anything")
        assert link.signing_counts.unsent == unsent + 1 > 1
    finally:
        link.close()

    # Told to go on with the clock behind: the stored time is the start, the recording is old.
    clock = SigningClock(store, time_source=lambda: 0.0, allow_behind=True)
    assert clock.now() >= now_timestamp(lambda: today)
    link, handler = receiver(clock)
    try:
        deliver(link, recorded)
        assert handler.commands == [] and link.signing_counts.replayed == 1
    finally:
        link.close()

    # A fresh command (signed now) is obeyed, on a receiver with a right clock.
    fresh = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    enable_signing(fresh, key, link_id=1)
    link, handler = receiver(SigningClock(store, time_source=time.time))
    try:
        deliver(link, bytes(land.pack(fresh)))
        assert handler.commands == [mavlink.MAV_CMD_NAV_LAND]
    finally:
        link.close()


def test_the_signing_clock_starts_from_the_stored_time_and_stores_it_atomically(
    tmp_path: Path,
) -> None:
    store = tmp_path / "fleet.key.timestamp"
    now = [time.time()]
    ticks = [0.0]
    clock = SigningClock(store, time_source=lambda: now[0], monotonic=lambda: ticks[0])
    assert not store.exists()
    clock.advance(clock.next_outgoing())
    assert not store.exists()  # not before SAVE_EVERY_S
    ticks[0] += 31.0
    clock.advance(clock.next_outgoing())
    assert store.exists() and [p.name for p in tmp_path.iterdir()] == [store.name]
    stored = clock.now()
    # A clock slow by less than the new-stream window starts from the stored time, unpaused.
    later = SigningClock(store, time_source=lambda: now[0] - 30.0)
    assert not later.behind() and later.next_outgoing() > stored - NEW_STREAM_WINDOW
    assert later.next_outgoing() >= stored
    # A damaged file is one line naming it.
    store.write_text("{not json")
    with pytest.raises(ValueError, match=f"signing time {store}: not a modquad-signing-time/1"):
        SigningClock(store)


# ------------------------------------------------------------------ agent


@pytest.fixture(scope="module")
def agent_and_harness(key: FleetKey) -> Iterator[tuple[subprocess.Popen[str], AgentHarness]]:
    harness = AgentHarness(9)  # no key yet: the test adds it after the unsigned attempts
    with agent_without_vehicle(harness, "--key", str(key.path)) as process:
        yield process, harness


def test_agent_rejects_an_unsigned_mission_and_accepts_the_signed_one(
    agent_and_harness: tuple[subprocess.Popen[str], AgentHarness], key: FleetKey
) -> None:
    process, harness = agent_and_harness
    mission = [Takeoff(altitude_m=1.5), Land()]
    # Unsigned: not even a MISSION_REQUEST_INT comes back, and nothing was stored.
    assert harness.upload(mission, timeout=2.0) is None
    assert harness.download(timeout=1.0) is None
    # The first refusal is reported at once (signed, so even this keyless harness reads it).
    report = harness.wait_text("packets rejected", 5.0)
    assert report is not None and "agent 9" in report, harness.got.statustexts
    assert " 0 unsigned" not in report
    harness.use_key(new_key())  # the wrong key is no better
    assert harness.upload(mission, timeout=2.0) is None

    harness.use_key(key)
    assert harness.upload(mission) == mavlink.MAV_MISSION_ACCEPTED
    assert harness.download() == mission
    assert process.poll() is None


def test_the_agents_ground_station_socket_is_bound_to_loopback_not_every_interface() -> None:
    link = GcsLink(parse_gcs_url(f"udpout:127.0.0.1:{free_udp_port()}"), 3, handler=None)  # type: ignore[arg-type]
    try:
        assert link.conn.port.getsockname()[0] == "127.0.0.1"
    finally:
        link.close()


def test_agent_refuses_a_key_file_others_can_read(tmp_path: Path, key: FleetKey) -> None:
    open_key = tmp_path / "open.key"
    open_key.write_bytes(Path(str(key.path)).read_bytes())
    open_key.chmod(0o640)
    result = subprocess.run(
        [sys.executable, "-m", "onboard.agent", "--id", "1", "--autopilot",
         "udpin://127.0.0.1:14541", "--gcs", "udpout:127.0.0.1:14550", "--key", str(open_key)],
        capture_output=True, text=True, timeout=30, check=False,
    )  # fmt: skip
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and "chmod 600" in result.stderr


# ------------------------------------------------------------------ keys command


def mode_of(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_keys_new_show_install(tmp_path: Path) -> None:
    path = tmp_path / "conf" / "fleet.key"
    created = run_gcs("keys", "new", "--key", str(path))
    assert created.returncode == 0, created.stderr
    assert mode_of(path) == 0o600 and mode_of(path.parent) == 0o700
    key = load_key(path)
    assert key.secret.hex() not in created.stdout + created.stderr  # never printed
    assert key.fingerprint in created.stdout

    shown = run_main("keys", "show", "--key", str(path))
    assert shown.returncode == 0 and key.fingerprint in shown.stdout and str(path) in shown.stdout
    assert key.secret.hex() not in shown.stdout + shown.stderr
    assert key.secret.hex() not in repr(key) and key.secret.hex() not in str(key)

    vehicle_dir = tmp_path / "vehicle7"
    vehicle_dir.mkdir()
    installed = run_main("keys", "install", str(vehicle_dir), "--key", str(path))
    assert installed.returncode == 0, installed.stderr
    copy = vehicle_dir / "fleet.key"
    assert mode_of(copy) == 0o600 and load_key(copy).secret == key.secret

    again = run_main("keys", "new", "--key", str(path))  # never overwritten by accident
    assert again.returncode == 2 and "--force" in again.stderr
    assert load_key(path).secret == key.secret
    assert run_main("keys", "new", "--key", str(path), "--force").returncode == 0
    assert load_key(path).secret != key.secret


def test_keys_new_uses_the_default_path_under_home(tmp_path: Path) -> None:
    env = {**os.environ, "HOME": str(tmp_path)}
    result = subprocess.run(
        [sys.executable, "-m", "gcs.cli", "keys", "new"],
        capture_output=True, text=True, timeout=30, check=False, env=env,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert mode_of(tmp_path / ".config" / "modquad" / "fleet.key") == 0o600


@pytest.mark.parametrize(
    ("content", "mode", "needle"),
    [
        (None, 0o600, "not found"),
        (b'{"format": "modquad-key/1", "key": "00"}', 0o600, "64 hex digits"),
        (b'{"format": "modquad-key/1", "key": "' + b"zz" * 32 + b'"}', 0o600, "64 hex digits"),
        (b'{"key": "' + b"00" * 32 + b'"}', 0o600, "format"),
        (b"\xff\xfe not json", 0o600, "not JSON"),
        (b'["a list"]', 0o600, "format"),
        (b'{"format": "modquad-key/1", "key": "' + b"00" * 32 + b'"}', 0o644, "chmod 600"),
        (b'{"format": "modquad-key/1", "key": "' + b"00" * 32 + b'"}', 0o604, "chmod 600"),
    ],
)
def test_bad_key_files_are_one_line_and_exit_2(
    tmp_path: Path, content: bytes | None, mode: int, needle: str
) -> None:
    path = tmp_path / "bad.key"
    if content is not None:
        path.write_bytes(content)
        path.chmod(mode)
    for args in (("keys", "show"), ("keys", "install", str(tmp_path / "copy")), ("fleet",)):
        result = run_main(*args, "--key", str(path))
        assert result.returncode == 2, (args, result)
        assert len(result.stderr.strip().splitlines()) == 1 and needle in result.stderr, result
    assert not (tmp_path / "copy").exists()


def test_key_arguments_of_the_commands_that_talk_to_vehicles(tmp_path: Path) -> None:
    missing = str(tmp_path / "none.key")
    for args in (("fleet",), ("abort",), ("assemble", "square3"), ("demo",)):
        result = run_main(*args, "--key", missing)
        assert result.returncode == 2, (args, result)
        assert "not found" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert run_main("keys").returncode == 2
    assert run_main("keys", "rotate").returncode == 2


def test_a_damaged_signing_time_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    key_file = write_key(new_key(), tmp_path / "fleet.key")
    (tmp_path / "fleet.key.timestamp").write_text("{half written")
    commands = (
        [sys.executable, "-m", "gcs.cli", "fleet", "--link", "udpin:127.0.0.1:0", "--duration", "1"],
        [sys.executable, "-m", "sitl_mock.sim", "--vehicles", "1", "--gcs-port", "0"],
    )  # fmt: skip
    for command in commands:
        result = subprocess.run(
            [*command, "--key", str(key_file)],
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        assert result.returncode == 2, result
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert "fleet.key.timestamp: not a modquad-signing-time/1 file" in result.stderr
