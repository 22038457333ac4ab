"""Bad MAVLink bytes and bad commands are ignored or refused; the simulator keeps serving.

Bad command lines exit 2 with one line on stderr.
"""

from __future__ import annotations

import math
import random
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import common as mavlink

from tests.support.ground_station import GroundStation
from tests.support.ports import free_udp_port
from tests.support.sitl import ROOT, Sitl, running_sitl

SYSID = 1
NAN = math.nan
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


@pytest.fixture(scope="module")
def sitl() -> Iterator[Sitl]:
    with running_sitl(1) as sim:
        yield sim
        assert sim.alive()
        assert "Traceback" not in sim.stderr_text()
        assert "ignored:" not in sim.stderr_text()  # no handler ever raised


@pytest.fixture(scope="module")
def gcs(sitl: Sitl) -> Iterator[GroundStation]:
    with GroundStation(sitl.gcs_port) as station:
        station.discover([SYSID])
        yield station


def arm_frame(gcs: GroundStation, arm: float = 1.0, **pack: bool) -> bytes:
    message = mavlink.MAVLink_command_long_message(SYSID, 1, ARM, 0, arm, 0, 0, 0, 0, 0, 0)
    data = message.pack(gcs.mav, **pack)
    gcs.mav.seq = (gcs.mav.seq + 1) % 256
    return data


def assert_still_serving(gcs: GroundStation) -> None:
    """Heartbeats continue and a valid command gets its ACK."""
    gcs.wait_type(SYSID, "HEARTBEAT", timeout=2.5)
    ack = gcs.command(SYSID, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)  # fmt: skip
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.wait_type(SYSID, "AUTOPILOT_VERSION").capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT  # fmt: skip


def assert_no_ack_and_disarmed(gcs: GroundStation) -> None:
    with pytest.raises(TimeoutError):
        gcs.wait_type(SYSID, "COMMAND_ACK", timeout=0.7, command=ARM)
    beat = gcs.wait_type(SYSID, "HEARTBEAT", timeout=2.5)
    assert not beat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_garbage_datagrams_are_ignored(gcs: GroundStation) -> None:
    rng = random.Random(7)
    for size in [0, 1, 2, 10, 280, 1500, 65000] + [rng.randrange(1, 300) for _ in range(200)]:
        gcs.send_bytes(SYSID, bytes(rng.randrange(256) for _ in range(size)))
    # Garbage that starts with the MAVLink 2 magic byte and a plausible header.
    for _ in range(200):
        gcs.send_bytes(SYSID, bytes([0xFD, rng.randrange(256), 0, 0]) + rng.randbytes(40))
    assert_still_serving(gcs)


def test_wrong_crc_frame_is_dropped(gcs: GroundStation) -> None:
    frame = bytearray(arm_frame(gcs))
    frame[-1] ^= 0xFF
    gcs.send_bytes(SYSID, bytes(frame))
    assert_no_ack_and_disarmed(gcs)
    assert_still_serving(gcs)


def test_truncated_frame_does_not_swallow_the_next_datagram(gcs: GroundStation) -> None:
    frame = arm_frame(gcs, arm=0.0)
    gcs.send_bytes(SYSID, frame[: len(frame) // 2])
    assert_still_serving(gcs)  # the very next datagram parses on its own


def test_unknown_message_id_is_ignored(gcs: GroundStation) -> None:
    payload = bytes(range(20))
    header = bytes([0xFD, len(payload), 0, 0, 9, 255, 190, 0xDE, 0xBC, 0x0A])  # msgid 0x0ABCDE
    gcs.send_bytes(SYSID, header + payload + b"\x12\x34")
    assert_still_serving(gcs)


def test_mavlink1_frames_are_ignored(gcs: GroundStation) -> None:
    gcs.send_bytes(SYSID, arm_frame(gcs, force_mavlink1=True))
    assert_no_ack_and_disarmed(gcs)


def test_mutated_valid_frames_never_stop_the_sim(gcs: GroundStation) -> None:
    rng = random.Random(11)
    for _ in range(300):
        frame = bytearray(arm_frame(gcs, arm=0.0))  # disarm: harmless if a mutation survives
        for _ in range(rng.randrange(1, 4)):
            frame[rng.randrange(len(frame))] = rng.randrange(256)
        gcs.send_bytes(SYSID, bytes(frame))
    assert_still_serving(gcs)


def denied_with_reason(gcs: GroundStation, command: int, *params: float) -> str:
    gcs.latest.pop((SYSID, "STATUSTEXT"), None)
    ack = gcs.command(SYSID, command, *params)
    assert ack.result == mavlink.MAV_RESULT_DENIED
    return gcs.latest[(SYSID, "STATUSTEXT")].text  # the reason arrives just before the ACK


def test_out_of_range_commands_are_denied_with_a_reason(gcs: GroundStation) -> None:
    assert "param1" in denied_with_reason(gcs, ARM, 7)
    assert "not armed" in denied_with_reason(gcs, mavlink.MAV_CMD_NAV_TAKEOFF, *([NAN] * 7))
    assert gcs.command(SYSID, ARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    # param7 is AMSL (PX4): -5 m is far below home at 488 m.
    reason = denied_with_reason(gcs, mavlink.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, -5)
    assert "above home" in reason
    assert gcs.command(SYSID, ARM, 0).result == mavlink.MAV_RESULT_ACCEPTED
    assert "face" in denied_with_reason(gcs, mavlink.MAV_CMD_USER_1, 4)
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    assert gcs.command(SYSID, interval, 33, -5).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command(SYSID, interval, 99999, 1000).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command(SYSID, 12345).result == mavlink.MAV_RESULT_UNSUPPORTED
    set_mode = mavlink.MAV_CMD_DO_SET_MODE
    assert gcs.command(SYSID, set_mode, NAN, NAN, NAN).result == mavlink.MAV_RESULT_UNSUPPORTED
    assert_still_serving(gcs)


def test_command_int_is_answered_like_command_long(gcs: GroundStation) -> None:
    message = mavlink.MAVLink_command_int_message(
        SYSID, 1, mavlink.MAV_FRAME_GLOBAL_INT, ARM, 0, 0, 7, 0, 0, 0, 0, 0, 0.0
    )
    gcs.send(SYSID, message)
    assert gcs.wait_type(SYSID, "COMMAND_ACK", command=ARM).result == mavlink.MAV_RESULT_DENIED


def test_mission_item_out_of_range_is_nacked(gcs: GroundStation) -> None:
    gcs.send(SYSID, mavlink.MAVLink_mission_count_message(SYSID, 1, 2, 0))
    gcs.wait_type(SYSID, "MISSION_REQUEST_INT", seq=0)
    item = mavlink.MAVLink_mission_item_int_message(
        SYSID, 1, 5, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT,
        0, 1, 0, 0, 0, NAN, 473977420, 85455940, 5.0, 0,
    )  # fmt: skip
    gcs.send(SYSID, item)
    ack = gcs.wait_type(SYSID, "MISSION_ACK")
    assert ack.type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    gcs.send(SYSID, mavlink.MAVLink_mission_request_int_message(SYSID, 1, 9, 0))  # download
    assert gcs.wait_type(SYSID, "MISSION_ACK").type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    gcs.send(SYSID, mavlink.MAVLink_mission_clear_all_message(SYSID, 1, 0))
    assert gcs.wait_type(SYSID, "MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--vehicles", "0"], "--vehicles"),
        (["--vehicles", "two"], "--vehicles"),
        (["--vehicles", "2", "--speed", "-1"], "--speed"),
        (["--vehicles", "2", "--speed", "fastest"], "--speed"),
        (["--vehicles", "2", "--pace-grace", "0"], "--pace-grace"),
        (["--vehicles", "20"], "GCS port 14550"),
        (["--vehicles", "2", "--bind", "10.1.2.3"], "loopback"),
        (["--vehicles", "2", "--frobnicate"], "frobnicate"),
    ],
)
def test_bad_command_line_exits_2_with_one_line(args: list[str], needle: str) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "sitl_mock.sim", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert needle in lines[0]
    assert result.stdout == ""


def test_installed_entry_point_starts_and_stops_on_sigterm() -> None:
    executable = shutil.which("modquad-sitl")
    if executable is None:
        pytest.skip("modquad-sitl is not installed (pip install -e .)")
    gcs = free_udp_port()
    process = subprocess.Popen(
        [executable, "--vehicles", "2", "--offboard-port-base", "0", "--gcs-port", str(gcs)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout is not None
        ready = process.stdout.readline()  # bounded by the test timeout
        assert ready.startswith("modquad-sitl: ready 2 vehicles")
        with GroundStation(gcs) as station:
            station.discover([1, 2])
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0
    assert "Traceback" not in stderr
    assert "modquad-sitl: stopped" in stderr
