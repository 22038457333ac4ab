"""Fuzzing every MAVLink endpoint with the seeded mutator of tests/mavlink_fuzz.py.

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
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import pytest
from agent_harness import AgentHarness, free_udp_port
from mavlink_fuzz import Fuzzer, FuzzReport, Message
from pymavlink.dialects.v20 import common as mavlink

from onboard.phases import (
    AGENT_COMPONENT,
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
from sitl_mock.bodies import Face

SEED = 20261213
NAN, INF = math.nan, math.inf


def assert_substantial(report: FuzzReport, datagrams: int) -> None:
    """The fuzz did what it says: many datagrams of every kind, many valid-CRC types."""
    assert report.total >= datagrams, report.counts
    for kind in ("random", "magic", "corrupt", "truncated", "unknown_id", "valid_crc"):
        assert report.counts[kind] >= datagrams // 100, (kind, report.counts)
    assert len(report.message_types) >= 50, report.message_types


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
    dead_autopilot = free_udp_port()  # no vehicle: the agent keeps waiting for it
    command = [sys.executable, "-m", "onboard.agent", "--id", str(AGENT_ID)]
    command += ["--autopilot", f"udpin://127.0.0.1:{dead_autopilot}", "--gcs", harness.url]
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    try:
        assert harness.wait_status(AgentStatus.IDLE, None, 15) is not None, "no agent heartbeat"
        yield harness, process
    finally:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)
        harness.close()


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
    sock, send = udp_sender(address)
    fuzzer = Fuzzer(SEED, protect=[AGENT])
    try:
        report = fuzzer.run(send, 4000, 12.0, agent_invalid, pace_every=10, pace_s=0.005)
    finally:
        sock.close()
    print(report.line("modquad-agent"))
    replies = drain(harness)
    print(f"  the agent answered with {replies} messages (MISSION_ACK, COMMAND_ACK, STATUSTEXT)")
    assert_substantial(report, 3000)
    assert process.poll() is None, "the agent died"
    # Still answering: a valid command gets its ACK, the mission downloads unchanged.
    assert harness.command(31999) == mavlink.MAV_RESULT_UNSUPPORTED
    assert harness.download() == MISSION
    assert harness.wait_status(AgentStatus.WAITING, 0, 3) is not None
    # and a new valid upload still works.
    assert harness.upload(MISSION[:1]) == mavlink.MAV_MISSION_ACCEPTED
    assert harness.download() == MISSION[:1]


def test_agent_logged_no_handler_error(agent: tuple[AgentHarness, subprocess.Popen[str]]) -> None:
    """Runs after the fuzz: stop the agent and read everything it wrote to stderr."""
    _, process = agent
    process.terminate()
    _, stderr = process.communicate(timeout=10)
    assert "Traceback" not in stderr, stderr[-3000:]
    assert "ignored:" not in stderr, stderr[-3000:]
