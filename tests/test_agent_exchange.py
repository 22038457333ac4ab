"""The agent's MAVLink exchange with the ground station, against a real `modquad-agent` process.

No vehicle here (the agent waits for its autopilot meanwhile): mission upload, download, clear,
rejections with a MISSION_ACK error plus a STATUSTEXT, the barrier command's refusals, and the
command line's refusal of the MAVSDK URL traps.
"""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import CLEAR_COMMAND
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import (
    AgentStatus,
    Dock,
    DockedInto,
    Land,
    Stage,
    Takeoff,
    encode_phase,
)
from tests.support.agents import AGENT_UP_TIMEOUT_S, AgentHarness, agent_without_vehicle
from tests.support.ports import free_udp_port

AGENT_ID = 7


@pytest.fixture(scope="module")
def agent() -> Iterator[AgentHarness]:
    harness = AgentHarness(AGENT_ID)
    with agent_without_vehicle(harness):
        yield harness


MISSION = [
    Takeoff(altitude_m=1.5),
    Stage(
        latitude_deg=47.3977, longitude_deg=8.5456, altitude_m=1.5, heading_deg=90.0, barrier=False
    ),
    Dock(tag_module=1, tag_face=Face.BACK),
    Land(),
]


def test_heartbeat_identifies_an_onboard_controller_of_the_vehicle(agent: AgentHarness) -> None:
    msg = agent.recv(["HEARTBEAT"], 3)
    assert msg is not None
    assert msg.get_srcSystem() == AGENT_ID and msg.get_srcComponent() == 191
    assert msg.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID


def test_upload_then_download_returns_the_same_phases(agent: AgentHarness) -> None:
    assert agent.upload(MISSION) == mavlink.MAV_MISSION_ACCEPTED
    assert agent.download() == MISSION
    word = agent.wait_status(AgentStatus.WAITING, 0, 3)
    assert word is not None and word.kind == 1  # waiting at the barrier of phase 0, TAKEOFF
    current = agent.recv(["MISSION_CURRENT"], 3)
    assert current is not None and current.total == len(MISSION)
    assert current.mission_state == mavlink.MISSION_STATE_PAUSED


def test_every_status_change_is_told_at_once_not_at_the_next_beat(agent: AgentHarness) -> None:
    """Four uploads and clears in quick succession: each WAITING and IDLE comes in a heartbeat
    before the ACK of the request that caused it (the ground station's step barrier waits on
    it; at the 1 Hz beat alone most of them would never show)."""
    assert agent.clear() == mavlink.MAV_MISSION_ACCEPTED
    first = len(agent.got.heartbeats)
    for _ in range(4):
        assert agent.upload(MISSION) == mavlink.MAV_MISSION_ACCEPTED
        assert agent.got.heartbeats[-1].status is AgentStatus.WAITING
        assert agent.clear() == mavlink.MAV_MISSION_ACCEPTED
        assert agent.got.heartbeats[-1].status is AgentStatus.IDLE
    told = [w.status for w in agent.got.heartbeats[first:]]
    changes = [s for k, s in enumerate(told) if k == 0 or s is not told[k - 1]]
    assert changes == [AgentStatus.WAITING, AgentStatus.IDLE] * 4


def test_unknown_phase_is_nacked_with_a_statustext_and_the_old_mission_kept(
    agent: AgentHarness,
) -> None:
    assert agent.upload(MISSION) == mavlink.MAV_MISSION_ACCEPTED
    bad = dataclasses.replace(encode_phase(Land()), param1=42.0)
    items = [encode_phase(Takeoff(altitude_m=1.5)), bad]
    assert agent.upload_items(items) == mavlink.MAV_MISSION_INVALID_PARAM1
    text = agent.wait_text("unknown phase kind 42", 3)
    assert text is not None and "item 1" in text
    assert agent.download() == MISSION


def test_bad_params_name_the_parameter(agent: AgentHarness) -> None:
    bad = dataclasses.replace(encode_phase(DockedInto(docking_master=2)), param3=9.0)
    assert agent.upload_items([bad]) == mavlink.MAV_MISSION_INVALID_PARAM3
    assert agent.wait_text("face code 9 unknown", 3) is not None


def test_out_of_order_item_is_nacked(agent: AgentHarness) -> None:
    items = [encode_phase(p) for p in MISSION]
    result = agent.upload_items(items, seq_of=lambda seq: 3 if seq == 1 else seq)
    assert result == mavlink.MAV_MISSION_INVALID_SEQUENCE
    assert agent.wait_text("out of order", 3) is not None


def test_barrier_start_is_refused_for_a_bad_step_and_without_an_autopilot(
    agent: AgentHarness,
) -> None:
    assert agent.upload(MISSION) == mavlink.MAV_MISSION_ACCEPTED
    assert agent.start(9) == mavlink.MAV_RESULT_DENIED
    assert agent.wait_text("no phase 9", 3) is not None
    assert agent.start(0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert agent.wait_text("autopilot not connected", 3) is not None


def test_unknown_command_is_unsupported(agent: AgentHarness) -> None:
    assert agent.command(mavlink.MAV_CMD_DO_SET_SERVO, [1, 1500]) == mavlink.MAV_RESULT_UNSUPPORTED


def test_clear_to_close_in_is_taken_for_a_dock_only(agent: AgentHarness) -> None:
    """The ground station's CLEAR_COMMAND (a multi step's held docker may close in)."""
    held = [*MISSION[:2], Dock(tag_module=1, tag_face=Face.BACK, hold_gap_m=0.75), Land()]
    assert agent.upload(held) == mavlink.MAV_MISSION_ACCEPTED
    assert agent.download() == held  # the hold gap travels in z
    assert agent.command(CLEAR_COMMAND, [2]) == mavlink.MAV_RESULT_ACCEPTED  # before it runs
    assert agent.command(CLEAR_COMMAND, [2]) == mavlink.MAV_RESULT_ACCEPTED  # again: harmless
    assert agent.command(CLEAR_COMMAND, [3]) == mavlink.MAV_RESULT_DENIED
    assert agent.wait_text("phase 3 is not a DOCK", 3) is not None
    assert agent.command(CLEAR_COMMAND, [9]) == mavlink.MAV_RESULT_DENIED
    assert agent.wait_text("clear: no phase 9", 3) is not None


def test_clear_empties_the_mission(agent: AgentHarness) -> None:
    assert agent.upload(MISSION) == mavlink.MAV_MISSION_ACCEPTED
    assert agent.clear() == mavlink.MAV_MISSION_ACCEPTED
    assert agent.download() == []
    assert agent.wait_status(AgentStatus.IDLE, None, 3) is not None


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--autopilot", "udp://127.0.0.1:14540"], "SENDS instead of listening"),
        (["--autopilot", "udpin://:14540"], "no network interface"),
        (["--autopilot", "udpin://localhost:14540"], "not an IPv4 address"),
        (["--autopilot", "serial:/dev/ttyUSB0"], "expected SCHEME://"),
        (["--gcs", "tcp:127.0.0.1:5760"], "expected udpout:IP:PORT"),
        (["--gcs", "udpout:127.0.0.1:99999"], "port must be 1..65535"),
        (["--id", "0"], "module id must be 1..255"),
        (["--camera", "sim"], "needs --zenoh"),
    ],
)
def test_bad_command_line_is_one_line_and_exit_2(args: list[str], words: str) -> None:
    base = {
        "--id": "1",
        "--autopilot": "udpin://127.0.0.1:14541",
        "--gcs": "udpout:127.0.0.1:14550",
    }
    argv: list[str] = []
    given = dict(zip(args[::2], args[1::2], strict=True))
    for key, value in {**base, **given}.items():
        argv += [key, value]
    result = subprocess.run(
        [sys.executable, "-m", "onboard.agent", *argv],
        capture_output=True,
        text=True,
        timeout=20,
        check=False,
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], result.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_stops_the_agent_cleanly(sig: signal.Signals) -> None:
    harness = AgentHarness(AGENT_ID + 1)
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "onboard.agent",
            "--id",
            str(AGENT_ID + 1),
            "--autopilot",
            f"udpin://127.0.0.1:{free_udp_port()}",
            "--gcs",
            harness.url,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert harness.wait_status(AgentStatus.IDLE, None, AGENT_UP_TIMEOUT_S) is not None
        process.send_signal(sig)
        _, stderr = process.communicate(timeout=10)
        assert process.returncode == 0
        assert "Traceback" not in stderr
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(5)
        harness.close()
