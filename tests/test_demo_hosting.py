"""Several simulated agents in one `modquad-agent` process (`--id A-B`, the demo's
--agents-per-process): each must still be its own agent on the wire.

- no vehicle: one shared ground-station port hears each hosted agent as system i, component
  191, from its own UDP socket; bad ranges and URL lists are one line, exit 2;
- with vehicles: three agents in one process each take off through their own MAVSDK link and
  hover at their barrier in offboard, answering their own ground station.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time

import pytest

from tests.support.agents import AGENT_UP_TIMEOUT_S, AgentHarness
from tests.support.ground_station import GroundStation, px4_mode
from tests.support.ports import free_udp_port
from tests.support.sitl import running_sitl

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from gcs.demo import agent_groups
from onboard.agent import build_parser, hosted_args
from onboard.interfaces.enums import AGENT_COMPONENT, Px4MainMode
from onboard.interfaces.phases import AgentStatus, Hold, Takeoff
from tests.support.cli import run_gcs


def _agent(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "onboard.agent", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _stop(process: subprocess.Popen[str]) -> str:
    process.terminate()
    try:
        _, err = process.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()
        _, err = process.communicate(timeout=5)
    return err


def _agent_senders(sock: socket.socket, want: int, timeout: float) -> dict[int, set[tuple]]:
    """System id -> the UDP addresses its component-191 HEARTBEATs came from."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    senders: dict[int, set[tuple]] = {}
    deadline = time.monotonic() + timeout
    sock.settimeout(0.2)
    while len(senders) < want and time.monotonic() < deadline:
        try:
            data, address = sock.recvfrom(65535)
        except TimeoutError:
            continue
        for msg in parser.parse_buffer(data) or []:
            if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == AGENT_COMPONENT:
                senders.setdefault(msg.get_srcSystem(), set()).add(address)
    return senders


def test_hosted_agents_are_separate_components_with_their_own_sockets() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.bind(("127.0.0.1", 0))
        port = gcs.getsockname()[1]
        process = _agent(
            *("--id", "4-6", "--autopilot", f"udpin://127.0.0.1:{free_udp_port()}"),
            *("--gcs", f"udpout:127.0.0.1:{port}"),
        )
        try:
            senders = _agent_senders(gcs, 3, 30.0)
        finally:
            err = _stop(process)
    assert sorted(senders) == [4, 5, 6], err
    addresses = [next(iter(a)) for a in senders.values()]
    assert all(len(a) == 1 for a in senders.values())
    assert len(set(addresses)) == 3  # three sockets: the ground station answers each apart
    assert process.returncode == 0 and "Traceback" not in err


@pytest.mark.parametrize(
    ("ids", "autopilot", "gcs", "expected"),
    [
        ("4-6", "udpin://127.0.0.1:14541", "udpout:127.0.0.1:1,udpout:127.0.0.1:2", "2 URLs for 3"),
        ("4-5", "udpin://127.0.0.1:14541", "udpout:127.0.0.1:1,udpout:nowhere:1", "not an IPv4"),
        ("1-3", "udpin://127.0.0.1:65534", "udpout:127.0.0.1:14550", "port must be 1..65535"),
        ("1-2", "serial:///dev/ttyUSB0:57600", "udpout:127.0.0.1:14550", "UDP or TCP URL"),
    ],
)
def test_hosting_arguments_that_cannot_work_are_refused(
    ids: str, autopilot: str, gcs: str, expected: str
) -> None:
    args = build_parser().parse_args(["--id", ids, "--autopilot", autopilot, "--gcs", gcs])
    with pytest.raises(ValueError, match=re.escape(expected)):
        hosted_args(args)


def test_hosted_agents_get_consecutive_autopilot_ports() -> None:
    args = build_parser().parse_args(
        ["--id", "7-9", "--autopilot", "udpin://127.0.0.1:20007", "--gcs", "udpout:127.0.0.1:9"]
    )
    hosted = hosted_args(args)
    assert [(a.id, a.autopilot, a.gcs) for a in hosted] == [
        (7, "udpin://127.0.0.1:20007", "udpout:127.0.0.1:9"),
        (8, "udpin://127.0.0.1:20008", "udpout:127.0.0.1:9"),
        (9, "udpin://127.0.0.1:20009", "udpout:127.0.0.1:9"),
    ]


@pytest.mark.parametrize(("ids", "expected"), [("6-4", "empty id range"), ("4-300", "1..255")])
def test_a_bad_id_range_is_one_line_and_exit_2(ids: str, expected: str) -> None:
    result = subprocess.run(
        [
            *(sys.executable, "-m", "onboard.agent", "--id", ids),
            *("--autopilot", "udpin://127.0.0.1:14541", "--gcs", "udpout:127.0.0.1:14550"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], result.stderr


def test_agent_groups_cut_the_fleet_in_ranges() -> None:
    assert agent_groups(41, 8) == [(1, 8), (9, 16), (17, 24), (25, 32), (33, 40), (41, 41)]
    assert agent_groups(3, 1) == [(1, 1), (2, 2), (3, 3)]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_three_hosted_agents_fly_their_own_vehicles() -> None:
    with running_sitl(3) as sitl:
        harness = {i: AgentHarness(i) for i in (1, 2, 3)}
        process = _agent(
            *("--id", "1-3", "--autopilot", f"udpin://127.0.0.1:{sitl.offboard_port(1)}"),
            *("--gcs", ",".join(h.url for h in harness.values())),
        )
        try:
            for h in harness.values():
                assert h.wait_status(AgentStatus.IDLE, None, AGENT_UP_TIMEOUT_S) is not None, (
                    "agent not up"
                )
                assert h.upload([Takeoff(altitude_m=2.0), Hold()]) == 0
            for h in harness.values():
                deadline = time.monotonic() + 30
                while h.start(0) != mavlink.MAV_RESULT_ACCEPTED:  # until MAVSDK has connected
                    assert time.monotonic() < deadline, "start of phase 0 never accepted"
                    time.sleep(0.5)
            for i, h in harness.items():
                word = h.wait_status(AgentStatus.WAITING, 1, 90)
                assert word is not None, (i, h.got.statustexts[-4:])
            modes = _vehicle_modes(sitl.gcs_port, 3.0)
            assert modes == {
                1: {Px4MainMode.OFFBOARD},
                2: {Px4MainMode.OFFBOARD},
                3: {Px4MainMode.OFFBOARD},
            }
        finally:
            err = _stop(process)
            for h in harness.values():
                h.close()
        assert "Traceback" not in err, err


def _vehicle_modes(gcs_port: int, seconds: float) -> dict[int, set[int]]:
    """PX4 main modes of each vehicle's HEARTBEATs on the simulator's GCS link."""
    modes: dict[int, set[int]] = {}
    with GroundStation(gcs_port) as gcs:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            for m in gcs._receive(left):
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    modes.setdefault(m.get_srcSystem(), set()).add(px4_mode(m)[0])
    return modes


def test_demo_refuses_a_group_size_below_one() -> None:
    result = run_gcs("demo", "t5", "--agents-per-process", "0", timeout=30.0)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--agents-per-process" in lines[0], result.stderr
