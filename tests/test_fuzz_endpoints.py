"""Fuzzing every MAVLink endpoint with the seeded mutator of tests/support/mavlink_fuzz.py.

Random bytes, corrupted and truncated frames, unknown ids, MAVLink 1, and well-formed frames
with a valid CRC but wrong field values, for a bounded count (and time) each:

- the onboard agent (a real `modquad-agent` process, its ground-station link over real UDP);
- the simulator (a real `modquad-sitl` process: its ground-station and offboard links);
- the ground station (the LinkHub + fleet model in this process, and one `modquad-gcs fleet`
  process).

Each must survive (no crash, no handler error logged), still answer afterwards, and show no
state change from the invalid input: the agent keeps its accepted mission, the vehicle stays
disarmed where it was, the fleet table holds only the real vehicles. Each test prints what it
sent (`-s` shows it) and asserts the counts are not trivial.

The same endpoints are fuzzed with signing on too (a fleet key on both sides): then the
fuzzer's well-formed frames are signed correctly, unsigned, with another key, for another link,
replayed or an hour old, and each endpoint's refusal counters must match what was sent of
each kind (exactly for replays and other links' frames, at least for the rest, which corrupted
frames may add to), while the correctly signed hostile content is refused by the handlers as
before.
"""

from __future__ import annotations

import contextlib
import math
import re
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs.fleet import FleetSession, plausible_heartbeat
from gcs.link import LinkHub
from onboard.interfaces.enums import AGENT_COMPONENT
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import (
    MISSION_TYPE,
    AgentStatus,
    Dock,
    Land,
    MissionItemFields,
    PhaseItemError,
    Stage,
    Takeoff,
    decode_item,
)
from onboard.interfaces.signing import FleetKey, enable_signing, load_key, new_key, write_key
from tests.support.agents import AgentHarness, agent_without_vehicle
from tests.support.ground_station import GroundStation
from tests.support.mavlink_fuzz import Fuzzer, FuzzReport, Message
from tests.support.sitl import running_sitl
from tests.support.waiting import wait_until

SEED = 20261213
NAN, INF = math.nan, math.inf


def assert_substantial(report: FuzzReport, datagrams: int) -> None:
    """The fuzz did what it says: many datagrams of every kind, many valid-CRC types."""
    assert report.total >= datagrams, report.counts
    for kind in ("random", "magic", "corrupt", "truncated", "unknown_id", "valid_crc"):
        assert report.counts[kind] >= datagrams // 100, (kind, report.counts)
    assert len(report.message_types) >= 50, report.message_types


@pytest.fixture(scope="module")
def key(tmp_path_factory: pytest.TempPathFactory) -> FleetKey:
    return load_key(write_key(new_key(), tmp_path_factory.mktemp("fuzz-key") / "fleet.key"))


REFUSALS = re.compile(
    r"(\d+) packets rejected \((\d+) unsigned, (\d+) bad signature, (\d+) replayed, "
    r"(\d+) wrong link\)"
)


def assert_refusals_match(
    report: FuzzReport, unsigned: int, bad: int, replayed: int, wrong: int
) -> None:
    """An endpoint's signing refusals against what the fuzzer sent of each kind: replays and
    other links' frames exactly; unsigned and badly signed at least (corrupted frames that
    still frame correctly add to those)."""
    sent = report.signing
    print(
        f"  refused: {unsigned} unsigned, {bad} bad signature, {replayed} replayed, "
        f"{wrong} wrong link"
    )
    assert wrong == sent["wrong_link"] > 0
    assert replayed == sent["replayed"] + sent["stale"] > 0
    assert unsigned >= sent["unsigned"] + report.counts["mavlink1"] > 0
    assert bad >= sent["wrong_key"] > 0


def udp_sender(address: tuple[str, int]) -> tuple[socket.socket, Callable[[bytes], None]]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(data: bytes) -> None:
        sock.sendto(data, address)

    return sock, send


# ---------------------------------------------------------------- the onboard agent

AGENT_ID = 9
AGENT = (AGENT_ID, AGENT_COMPONENT)
MISSION = [
    Takeoff(altitude_m=1.5),
    Stage(latitude_deg=47.3977, longitude_deg=8.5456, altitude_m=1.5, heading_deg=90.0),
    Dock(tag_module=1, tag_face=Face.BACK),
    Land(),
]
# Commands the agent acts on; the fuzzer sends them only with invalid parameters.
AGENT_COMMANDS = {
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT,
    mavlink.MAV_CMD_DO_PAUSE_CONTINUE,
    mavlink.MAV_CMD_NAV_LAND,
    mavlink.MAV_CMD_USER_3,
}
BAD_SEQ_PARAMS = (NAN, INF, -INF, -1.0, 1.5, 4.0, 255.0, 65535.0, 3.4e38, -3.4e38)


def invalid_item(f: Fuzzer) -> mavlink.MAVLink_mission_item_int_message:
    """A MISSION_ITEM_INT that is not a phase (checked with the agent's own decoder)."""
    while True:
        base = MissionItemFields(
            command=f.rng.choice((31011, 31011, 16, 0, 65535)),
            frame=f.rng.choice((2, 6, 0, 255)),
            param1=f.rng.choice((1.0, 2.0, 4.0, 8.0, 9.0, 0.0, NAN)),
            x=f.rng.choice((0, 1, -(2**31))),
        )
        message = f.poisoned(
            base.to_message(*AGENT, f.rng.randrange(0, 5)),
            *f.rng.sample(["param1", "param2", "param3", "param4", "x", "y", "z", "frame"], 3),
        )
        if f.rng.random() < 0.3:
            message.autocontinue = f.rng.randrange(2, 256)
        try:
            decode_item(MissionItemFields.from_message(message))
        except PhaseItemError:
            return message


def agent_invalid(f: Fuzzer) -> Message:
    """One message to the agent that must not change its accepted mission or status."""
    r = f.rng.randrange(9)
    if r == 0:  # too long to fit the 8-bit seq: NO_SPACE
        return mavlink.MAVLink_mission_count_message(*AGENT, f.rng.choice((201, 4096, 65535)), 0)
    if r == 1:  # a fresh upload starts; its items below are invalid or out of sequence
        return mavlink.MAVLink_mission_count_message(*AGENT, f.rng.randint(1, 200), 0)
    if r in (2, 3):
        return invalid_item(f)
    if r == 4:
        seq = f.rng.choice((len(MISSION), 255, 65535))
        return mavlink.MAVLink_mission_set_current_message(*AGENT, seq)
    if r == 5:
        command = f.rng.choice(sorted(AGENT_COMMANDS - {mavlink.MAV_CMD_NAV_LAND, 31012}))
        params = [f.rng.choice(BAD_SEQ_PARAMS) for _ in range(7)]
        return mavlink.MAVLink_command_long_message(*AGENT, command, 0, *params)
    if r == 6:
        while (command := f.rng.randrange(65536)) in AGENT_COMMANDS:
            pass
        params = [f.float_value() for _ in range(7)]
        return mavlink.MAVLink_command_long_message(*AGENT, command, 0, *params)
    if r == 7:  # a mission type other than the mission: UNSUPPORTED, even for clear-all
        mission_type = f.rng.choice((1, 2, 255))
        if f.rng.random() < 0.5:
            return mavlink.MAVLink_mission_clear_all_message(*AGENT, mission_type)
        return mavlink.MAVLink_mission_count_message(*AGENT, 0, mission_type)
    seq = f.rng.choice((len(MISSION), 1000, 65535))
    return mavlink.MAVLink_mission_request_int_message(*AGENT, seq, MISSION_TYPE)


@pytest.fixture(scope="module")
def agent() -> Iterator[tuple[AgentHarness, subprocess.Popen[str]]]:
    harness = AgentHarness(AGENT_ID)
    with agent_without_vehicle(harness) as process:
        yield harness, process


def drain(harness: AgentHarness, quiet_s: float = 0.3, limit_s: float = 10.0) -> int:
    """Read (and drop) the agent's replies until it has been quiet for `quiet_s`."""
    count, deadline = 0, time.monotonic() + limit_s
    last = time.monotonic()
    while time.monotonic() < deadline and time.monotonic() - last < quiet_s:
        msg = harness.conn.recv_match(blocking=True, timeout=0.05)
        if msg is not None:
            count, last = count + 1, time.monotonic()
    return count


def test_agent_survives_fuzz_and_keeps_its_mission(
    agent: tuple[AgentHarness, subprocess.Popen[str]],
) -> None:
    harness, process = agent
    assert harness.upload(MISSION) == mavlink.MAV_MISSION_ACCEPTED
    assert harness.wait_status(AgentStatus.WAITING, 0, 3) is not None
    (address,) = harness.conn.clients  # the agent is the only one sending to the harness
    # Room for every answer while we are busy sending (the default buffer holds ~250).
    harness.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    report = _fuzz_agent(address, Fuzzer(SEED, protect=[AGENT]), 4000, 12.0)
    print(report.line("modquad-agent"))
    replies = drain(harness)
    print(f"  the agent answered with {replies} messages (MISSION_ACK, COMMAND_ACK, STATUSTEXT)")
    assert_substantial(report, 3000)
    assert replies >= 600  # it parsed and refused the invalid messages, not just dropped them
    assert process.poll() is None, "the agent died"
    # Still answering: a valid command gets its ACK, the mission downloads unchanged.
    assert harness.command(31999) == mavlink.MAV_RESULT_UNSUPPORTED
    assert harness.download() == MISSION
    assert harness.wait_status(AgentStatus.WAITING, 0, 3) is not None
    # and a new valid upload still works.
    assert harness.upload(MISSION[:1]) == mavlink.MAV_MISSION_ACCEPTED
    assert harness.download() == MISSION[:1]


def _fuzz_agent(address: tuple[str, int], fuzzer: Fuzzer, count: int, seconds: float) -> FuzzReport:
    """`count` fuzzed datagrams (at most `seconds`) to the agent's GCS link at `address`, paced."""
    sock, send = udp_sender(address)
    try:
        return fuzzer.run(send, count, seconds, agent_invalid, pace_every=10, pace_s=0.005)
    finally:
        sock.close()


@pytest.fixture(scope="module")
def signed_agent(key: FleetKey) -> Iterator[tuple[AgentHarness, subprocess.Popen[str]]]:
    harness = AgentHarness(AGENT_ID, key=key)
    with agent_without_vehicle(harness, "--key", str(key.path)) as process:
        yield harness, process


def test_signed_agent_survives_fuzz_and_refuses_what_signing_must(
    signed_agent: tuple[AgentHarness, subprocess.Popen[str]], key: FleetKey
) -> None:
    harness, process = signed_agent
    assert harness.upload(MISSION) == mavlink.MAV_MISSION_ACCEPTED
    (address,) = harness.conn.clients
    harness.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    fuzzer = Fuzzer(SEED + 6, protect=[AGENT], key=key)
    report = _fuzz_agent(address, fuzzer, 2000, 6.0)
    print(report.line("modquad-agent, signed"))
    replies = drain(harness)
    print(f"  the agent answered with {replies} messages")
    assert_substantial(report, 1500)
    assert replies >= 100  # the correctly signed invalid messages were parsed and refused
    assert process.poll() is None, "the agent died"
    assert harness.command(31999) == mavlink.MAV_RESULT_UNSUPPORTED
    assert harness.download() == MISSION
    process.terminate()
    _, stderr = process.communicate(timeout=10)
    assert "Traceback" not in stderr and "ignored:" not in stderr, stderr[-3000:]
    last = REFUSALS.findall(stderr)[-1]  # the totals the agent logs at exit
    _, unsigned, bad, replayed, wrong = map(int, last)
    assert_refusals_match(report, unsigned, bad, replayed, wrong)


@pytest.mark.parametrize("garbage", [b"\xfd\xff\x00\x00\x00", b"\xfe\xff\x00"])
def test_agent_garbage_datagram_does_not_swallow_the_next_command(
    agent: tuple[AgentHarness, subprocess.Popen[str]], garbage: bytes
) -> None:
    """Found by the fuzz: a frame start with a large length at the end of one datagram made the
    agent's stream parser wait for bytes that never belonged to it, eating the valid frames of
    the datagrams after it (49 of 50 commands lost). Each datagram now parses on its own."""
    harness, _ = agent
    drain(harness)
    (address,) = harness.conn.clients
    sock, send = udp_sender(address)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    try:
        for _ in range(20):
            send(garbage)
            send(mavlink.MAVLink_mission_request_list_message(*AGENT, MISSION_TYPE).pack(mav))
            time.sleep(0.02)
    finally:
        sock.close()
    answers = 0
    while harness.recv(["MISSION_COUNT"], 1.0) is not None:
        answers += 1
    assert answers == 20


def test_agent_logged_no_handler_error(agent: tuple[AgentHarness, subprocess.Popen[str]]) -> None:
    """Runs after the fuzz: stop the agent and read everything it wrote to stderr."""
    _, process = agent
    process.terminate()
    _, stderr = process.communicate(timeout=10)
    assert "Traceback" not in stderr, stderr[-3000:]
    assert "ignored:" not in stderr, stderr[-3000:]


# ---------------------------------------------------------------- the simulator

SIM = (1, 1)  # vehicle 1's autopilot
SIM_TARGETS = (SIM, (1, 0), (0, 0))  # addressed to it, to any component, to everyone
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
BAD_ARM_PARAM = (NAN, INF, -INF, 7.0, -1.0, 0.5, 2.0, 1e9, 3.4e38)
# Commands refused or without effect on a disarmed vehicle on the ground whatever the params.
SIM_HARMLESS_COMMANDS = (
    mavlink.MAV_CMD_NAV_TAKEOFF,
    mavlink.MAV_CMD_NAV_LAND,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    mavlink.MAV_CMD_DO_REPOSITION,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mavlink.MAV_CMD_USER_1,  # undock: nothing is docked
)
SIM_MISSION = [  # (frame, command, x, y, z): two waypoints
    (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT, 473977420, 85455940, 5.0),
    (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT, 473977520, 85455940, 5.0),
]  # fmt: skip


def sim_bad_params(f: Fuzzer, command: int) -> list[float]:
    """Seven COMMAND_LONG params that make `command` invalid for the simulator."""
    params = [f.float_value() for _ in range(7)]
    if command == ARM:
        params[0] = f.rng.choice(BAD_ARM_PARAM)
    elif command == mavlink.MAV_CMD_DO_SET_MODE:  # no custom-mode flag, or no such PX4 mode
        params[0] = f.rng.choice((0.0, 4.0, NAN, -1.0)) if f.rng.random() < 0.5 else 1.0
        params[1] = f.rng.choice((0.0, 11.0, 200.0, NAN, -1.0, 3.4e38))
    elif command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
        params[0] = f.rng.choice((NAN, -1.0, float(len(SIM_MISSION)), 65535.0, 3.4e38))
    elif command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
        params[1] = f.rng.choice((NAN, INF, 0.0, -5.0, 1e9, -3.4e38))
    elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
        params[1] = f.rng.choice((NAN, INF, -5.0, -3.4e38))
    return params


def sim_invalid(f: Fuzzer) -> Message:
    """One message to the simulated vehicle that must leave it disarmed, in place, with its
    mode, mission and parameters unchanged."""
    target = f.rng.choice(SIM_TARGETS)
    r = f.rng.randrange(10)
    if r in (0, 1, 2):
        command = f.rng.choice(
            (ARM, ARM, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT,
             mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
             *SIM_HARMLESS_COMMANDS, f.rng.randrange(65536))
        )  # fmt: skip
        if command == mavlink.MAV_CMD_MISSION_START:
            command = ARM  # would switch a disarmed vehicle with a mission to Mission mode
        params = sim_bad_params(f, command)
        if r == 2:
            frame = f.rng.randrange(256)
            x, y = f.int_value("int32_t"), f.int_value("int32_t")
            return mavlink.MAVLink_command_int_message(
                *target, frame, command, 0, 0, *params[:4], x, y, params[6]
            )
        return mavlink.MAVLink_command_long_message(*target, command, 0, *params)
    if r == 3:
        return mavlink.MAVLink_mission_count_message(*target, f.rng.choice((1001, 65535)), 0)
    if r == 4:  # an upload that never completes: its items are out of sequence or unsupported
        return mavlink.MAVLink_mission_count_message(*target, f.rng.randint(1, 1000), 0)
    if r == 5:
        frame = f.rng.choice((mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 255))
        seq = f.rng.randrange(0, 65536) if frame == 255 else f.rng.randrange(2000, 65536)
        item = mavlink.MAVLink_mission_item_int_message(
            *target, seq, frame, f.rng.randrange(65536), 0, 1, *[f.float_value() for _ in range(4)],
            f.int_value("int32_t"), f.int_value("int32_t"), f.float_value(), 0,
        )  # fmt: skip
        return item
    if r == 6:
        return f.rng.choice(
            (
                mavlink.MAVLink_mission_clear_all_message(*target, f.rng.choice((1, 2, 254))),
                mavlink.MAVLink_mission_set_current_message(*target, f.rng.randrange(2, 65536)),
                mavlink.MAVLink_mission_request_int_message(*target, f.rng.randrange(65536), 0),
                mavlink.MAVLink_mission_request_list_message(*target, f.rng.randrange(256)),
            )
        )
    if r == 7:  # a real parameter name with a value it refuses, or a name that does not exist
        name = f.rng.choice(
            (b"COM_ARM_WO_GPS", b"MPC_XY_VEL_MAX", b"NAV_DLL_ACT", b"NO_SUCH_PARAM_")
        )
        value = f.rng.choice((NAN, INF, -INF, 3.4e38, -3.4e38))
        kind = f.rng.choice((mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32, 0, 200))
        if name == b"NO_SUCH_PARAM_":
            value = f.float_value()
        return mavlink.MAVLink_param_set_message(*target, name, value, kind)
    if r == 8:  # a setpoint: the vehicle is disarmed and not in Offboard
        return f.poisoned(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, *target, mavlink.MAV_FRAME_LOCAL_NED, 0, *([0.0] * 11)
            ),
            *f.rng.sample(["x", "y", "z", "vx", "vy", "vz", "yaw", "type_mask", "coordinate_frame"], 4),
        )  # fmt: skip
    return f.hostile_message(
        f.rng.choice((mavlink.MAVLink_param_request_read_message, mavlink.MAVLink_timesync_message,
                      mavlink.MAVLink_ping_message, mavlink.MAVLink_param_request_list_message))
    )  # fmt: skip


def sim_state(gcs: GroundStation) -> dict[str, object]:
    """What must not change: armed flag, mode, landed state, position, mission, parameters."""
    gcs.drain()
    beat = gcs.wait_type(1, "HEARTBEAT", timeout=3)
    position = gcs.wait_type(1, "GLOBAL_POSITION_INT", timeout=3)
    landed = gcs.wait_type(1, "EXTENDED_SYS_STATE", timeout=3)
    gcs.send(1, mavlink.MAVLink_mission_request_list_message(*SIM, 0))
    count = gcs.wait_type(1, "MISSION_COUNT", timeout=3).count
    items = []
    for seq in range(count):
        gcs.send(1, mavlink.MAVLink_mission_request_int_message(*SIM, seq, 0))
        item = gcs.wait_type(1, "MISSION_ITEM_INT", timeout=3, seq=seq)
        items.append((item.frame, item.command, item.x, item.y, item.z))
    gcs.send(1, mavlink.MAVLink_mission_ack_message(*SIM, 0, 0))
    params: dict[str, float] = {}
    gcs.send(1, mavlink.MAVLink_param_request_list_message(*SIM))
    first = gcs.wait_type(1, "PARAM_VALUE", timeout=3)
    params[first.param_id] = first.param_value
    while len(params) < first.param_count:
        value = gcs.wait_type(1, "PARAM_VALUE", timeout=3)
        params[value.param_id] = value.param_value
    return {
        "armed": bool(beat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        "mode": (beat.base_mode, beat.custom_mode),
        "landed": landed.landed_state,
        "position": (position.lat, position.lon, round(position.relative_alt / 100)),  # 0.1 m
        "mission": items,
        "params": params,
    }


def count_replies(gcs: GroundStation, types: tuple[str, ...], quiet_s: float = 0.5) -> int:
    """How many messages of `types` arrive until the link has been quiet for `quiet_s`."""
    count = 0

    def accept(message: mavlink.MAVLink_message) -> bool:
        nonlocal count
        count += message.get_type() in types
        return False

    for _ in range(100):  # at most 100 * quiet_s: the fuzz's replies are finite
        before = count
        with contextlib.suppress(TimeoutError):
            gcs.wait(accept, timeout=quiet_s)  # accepts nothing: counts for quiet_s
        if count == before:
            break
    return count


def upload_sim_mission(gcs: GroundStation) -> None:
    gcs.send(1, mavlink.MAVLink_mission_count_message(*SIM, len(SIM_MISSION), 0))
    for seq, (frame, command, x, y, z) in enumerate(SIM_MISSION):
        gcs.wait_type(1, "MISSION_REQUEST_INT", seq=seq)
        gcs.send(1, mavlink.MAVLink_mission_item_int_message(
            *SIM, seq, frame, command, 0, 1, 0, 0, 0, NAN, x, y, z, 0))  # fmt: skip
    assert gcs.wait_type(1, "MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED


def test_simulator_survives_fuzz_on_both_links_unchanged() -> None:
    with (
        running_sitl(1, "--gps-noise", "0", "--no-wind") as sim,
        GroundStation(sim.gcs_port) as gcs,
    ):
        gcs.discover([1])
        upload_sim_mission(gcs)
        before = sim_state(gcs)
        assert before["armed"] is False and len(before["mission"]) == 2
        offboard, send_offboard = udp_sender(("127.0.0.1", sim.offboard_port(1)))
        try:
            reports = []
            for name, send, seed in (
                ("modquad-sitl GCS link", lambda d: gcs.send_bytes(1, d), SEED + 1),
                ("modquad-sitl offboard link", send_offboard, SEED + 2),
            ):
                fuzzer = Fuzzer(seed, protect=[SIM])
                reports.append(fuzzer.run(send, 4000, 10.0, sim_invalid, pace_every=20))
                print(reports[-1].line(name))
        finally:
            offboard.close()
        for report in reports:
            assert_substantial(report, 3000)
        acks = count_replies(gcs, ("COMMAND_ACK", "MISSION_ACK", "MISSION_REQUEST_INT"))
        print(f"  the simulator answered the GCS-link fuzz with {acks} ACKs and requests")
        assert acks >= 300  # it parsed and refused the invalid messages, not just dropped them
        assert sim.alive(), "the simulator died"
        # Still serving: a PING to everyone is answered, a valid command is acknowledged.
        gcs.drain()
        gcs.send(1, mavlink.MAVLink_ping_message(123456, 77, 0, 0))
        assert gcs.wait_type(1, "PING", timeout=3, seq=77).time_usec == 123456
        version = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        assert gcs.command(1, mavlink.MAV_CMD_REQUEST_MESSAGE, version).result == 0
        after = sim_state(gcs)
        for key in before:
            assert after[key] == before[key], key
        stderr = sim.stderr_text()
        assert "Traceback" not in stderr, stderr[-3000:]
        assert "ignored:" not in stderr, stderr[-3000:]  # no handler raised


def test_signed_simulator_survives_fuzz_and_refuses_what_signing_must(key: FleetKey) -> None:
    with (
        running_sitl(1, "--gps-noise", "0", "--no-wind", "--key", str(key.path)) as sim,
        GroundStation(sim.gcs_port) as gcs,
    ):
        enable_signing(gcs.mav, key, link_id=1, name="test ground station")
        gcs.discover([1])
        before = sim_state(gcs)
        fuzzer = Fuzzer(SEED + 7, protect=[SIM], key=key)
        report = fuzzer.run(lambda d: gcs.send_bytes(1, d), 3000, 5.0, sim_invalid, pace_every=20)
        print(report.line("modquad-sitl GCS link, signed"))
        assert_substantial(report, 2000)
        acks = count_replies(gcs, ("COMMAND_ACK", "MISSION_ACK", "MISSION_REQUEST_INT"))
        print(f"  the simulator answered with {acks} ACKs and requests")
        assert acks >= 50  # the correctly signed invalid messages were parsed and refused
        assert sim.alive(), "the simulator died"
        after = sim_state(gcs)
        for name in before:
            assert after[name] == before[name], name
        sent = report.signing
        expected = f"replayed={sent['replayed'] + sent['stale']} wrong_link={sent['wrong_link']}"

        def refusals() -> tuple[int, ...] | None:  # the simulator's 5 s status line
            lines = [line for line in sim.stderr_text().splitlines() if expected in line]
            if not lines:
                return None
            counts = dict(
                part.split("=") for part in lines[-1].split("signing: rejected ")[1].split()
            )
            return tuple(
                int(counts[k]) for k in ("unsigned", "bad_signature", "replayed", "wrong_link")
            )

        assert wait_until(lambda: refusals() is not None, 12), sim.stderr_text()[-2000:]
        assert_refusals_match(report, *refusals())  # type: ignore[misc]
        stderr = sim.stderr_text()
        assert "Traceback" not in stderr and "ignored:" not in stderr, stderr[-3000:]


# ---------------------------------------------------------------- the ground station

REAL = 42  # the one real vehicle on the link
TELEMETRY = (
    mavlink.MAVLink_global_position_int_message,
    mavlink.MAVLink_attitude_message,
    mavlink.MAVLink_local_position_ned_message,
    mavlink.MAVLink_sys_status_message,
    mavlink.MAVLink_battery_status_message,
    mavlink.MAVLink_gps_raw_int_message,
    mavlink.MAVLink_extended_sys_state_message,
    mavlink.MAVLink_home_position_message,
    mavlink.MAVLink_statustext_message,
    mavlink.MAVLink_command_ack_message,
    mavlink.MAVLink_mission_ack_message,
    mavlink.MAVLink_mission_current_message,
)


def implausible_heartbeat(f: Fuzzer) -> mavlink.MAVLink_heartbeat_message:
    """A HEARTBEAT with a valid CRC that no real system sends (checked with the GCS's rule)."""
    real = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)  # a PX4 quadrotor, standby
    while True:
        names = f.rng.sample(["type", "autopilot", "system_status", "mavlink_version"], 2)
        message = f.poisoned(real, *names, "base_mode", "custom_mode")
        if not plausible_heartbeat(message):
            return message


def gcs_invalid(f: Fuzzer) -> tuple[Message, tuple[int, int]]:
    """Garbage for the ground station: implausible heartbeats (also in the real vehicle's
    name), telemetry from systems never announced, hostile telemetry from the real one."""
    r = f.rng.randrange(3)
    if r == 0:
        system = f.rng.choice((REAL, f.rng.randrange(256)))
        return implausible_heartbeat(f), (system, f.rng.choice((1, 191, 0)))
    if r == 1:
        while (system := f.rng.randrange(256)) == REAL:
            pass
        return f.hostile_message(f.rng.choice(TELEMETRY)), (system, f.rng.randrange(256))
    return f.hostile_message(f.rng.choice(TELEMETRY)), (REAL, 1)


class FakeVehicle:
    """A real vehicle's heartbeat and position from its own UDP socket."""

    def __init__(
        self, system_id: int, address: tuple[str, int], key: FleetKey | None = None
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.address = address
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
        if key is not None:
            enable_signing(self.mav, key, link_id=1)  # a vehicle of the ground station's link 0

    def beat(self) -> None:
        custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        for message in (
            mavlink.MAVLink_heartbeat_message(2, 12, custom, 3 << 16, 3, 3),  # POSCTL
            mavlink.MAVLink_global_position_int_message(
                0, 473977420, 85455940, 488000, 0, 0, 0, 0, 0
            ),
        ):
            self.sock.sendto(message.pack(self.mav), self.address)

    def heard_ground_station(self, timeout: float = 3.0) -> bool:
        """Whether the ground station's 1 Hz HEARTBEAT reaches us."""
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                data = self.sock.recv(65535)
                for message in parser.parse_buffer(data) or []:
                    if message.get_type() == "HEARTBEAT" and message.type == 6:
                        return True
        return False

    def close(self) -> None:
        self.sock.close()


def test_ground_station_intake_survives_fuzz_without_phantom_vehicles() -> None:
    session = FleetSession(LinkHub.open(["udpin:127.0.0.1:0"])).start()
    address = session.hub.links[0].address
    real = FakeVehicle(REAL, address)
    sock, send = udp_sender(address)
    try:
        real.beat()
        assert session.wait_for(lambda fleet: fleet.get(0, REAL) is not None, 3)
        vehicle = session.fleet.get(0, REAL)
        assert vehicle is not None and vehicle.mode == "POSCTL"
        fuzzer = Fuzzer(SEED + 3, exclude_types=["HEARTBEAT"])  # heartbeats: gcs_invalid's
        report = fuzzer.run(send, 20000, 10.0, gcs_invalid, pace_every=100)
        print(report.line("modquad-gcs intake (in-process LinkHub)"))
        assert_substantial(report, 15000)
        stats = session.hub.links[0].stats
        assert session.wait_for(lambda _: stats.datagrams >= report.total, 5), stats
        fleet = session.fleet
        print(f"  {stats}; {fleet.invalid_heartbeats} implausible heartbeats ignored")
        assert session._thread is not None and session._thread.is_alive(), "intake died"
        assert [v.key for v in fleet] == [(0, REAL)], "phantom vehicles"
        assert fleet.invalid_heartbeats >= 1000
        assert (vehicle.mode, vehicle.armed, vehicle.component_id) == ("POSCTL", False, 1)
        assert min(stats.bad_frames, stats.truncated, stats.unknown_ids) > 0
        # Still answering: a new vehicle is discovered, the real one hears our heartbeat.
        newcomer = FakeVehicle(REAL + 1, address)
        try:
            newcomer.beat()
            assert session.wait_for(lambda fleet: len(fleet) == 2, 3)
        finally:
            newcomer.close()
        assert real.heard_ground_station()
    finally:
        sock.close()
        real.close()
        session.close()


def test_signed_ground_station_intake_survives_fuzz_and_refuses_what_signing_must() -> None:
    key = new_key()
    session = FleetSession(LinkHub.open(["udpin:127.0.0.1:0"]))
    session.hub.enable_signing(key)
    session.start()
    address = session.hub.links[0].address
    real = FakeVehicle(REAL, address, key)
    sock, send = udp_sender(address)
    try:
        real.beat()
        assert session.wait_for(lambda fleet: fleet.get(0, REAL) is not None, 3)
        vehicle = session.fleet.get(0, REAL)
        stats = session.hub.links[0].stats
        counts = stats.signing
        accepted_before, datagrams_before = counts.accepted, stats.datagrams
        fuzzer = Fuzzer(SEED + 5, exclude_types=["HEARTBEAT"], key=key)
        report = fuzzer.run(send, 6000, 4.0, gcs_invalid, pace_every=100)
        print(report.line("modquad-gcs intake (in-process LinkHub), signed"))
        assert_substantial(report, 4000)
        assert session.wait_for(lambda _: stats.datagrams >= datagrams_before + report.total, 5)
        fleet = session.fleet
        print(f"  {stats}; {fleet.invalid_heartbeats} implausible heartbeats ignored")
        assert session._thread is not None and session._thread.is_alive(), "intake died"
        assert [v.key for v in fleet] == [(0, REAL)], "phantom vehicles"
        assert fleet.invalid_heartbeats >= 100  # signed and implausible: refused by the model
        assert vehicle is not None
        assert (vehicle.mode, vehicle.armed, vehicle.component_id) == ("POSCTL", False, 1)
        assert counts.accepted - accepted_before >= report.signing["signed"]
        assert_refusals_match(
            report, counts.unsigned, counts.bad_signature, counts.replayed, counts.wrong_link
        )
        assert real.heard_ground_station()
    finally:
        sock.close()
        real.close()
        session.close()


def test_fleet_command_process_survives_fuzz_and_shows_only_the_real_vehicle() -> None:
    """`modquad-gcs fleet` as a user runs it: its final table lists the real vehicle only."""
    command = [sys.executable, "-m", "gcs.cli", "fleet", "--link", "udpin:127.0.0.1:0"]
    process = subprocess.Popen(
        [*command, "--duration", "6"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert process.stderr is not None
        line = process.stderr.readline()  # "listening on udpin:127.0.0.1:PORT" (test timeout)
        assert line.startswith("listening on udpin:127.0.0.1:"), line
        address = ("127.0.0.1", int(line.strip().rsplit(":", 1)[1]))
        real = FakeVehicle(REAL, address)
        sock, send = udp_sender(address)
        try:
            real.beat()
            fuzzer = Fuzzer(SEED + 4, exclude_types=["HEARTBEAT"])
            report = fuzzer.run(send, 6000, 3.0, gcs_invalid, pace_every=100)
            print(report.line("modquad-gcs fleet (process)"))
            deadline = time.monotonic() + 20
            while process.poll() is None and time.monotonic() < deadline:
                real.beat()  # alive until the end, as a real vehicle is
                time.sleep(0.3)
        finally:
            sock.close()
            real.close()
        stdout, stderr = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert_substantial(report, 4000)
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr
    assert "1 vehicles (0 lost" in stdout, stdout
    rows = [row for row in stdout.splitlines() if "127.0.0.1" in row and "POSCTL" in row]
    assert len(rows) == 1 and f" {REAL} " in rows[0], stdout
