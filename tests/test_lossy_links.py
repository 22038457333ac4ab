"""Mission upload, phase barriers and abort over a bad link: 30% loss, 100 ms delay, 50 ms jitter,
both ways, between the ground station and the fleet (tests/support/fault_proxy.py).

Real processes and sockets, every link signed (a fleet key, as the demo does): modquad-sitl
(light physics) with two vehicles, one modquad-agent per vehicle (no camera: nothing here
docks), the ground station's real assembly code in this process, and `modquad-gcs abort` as the
operator runs it. The run stops after the staging
barrier and the first docking step's start: the dockings themselves are the camera's business
(tests/test_assembly_e2e.py).
"""

from __future__ import annotations

import select
import socket
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs.assembly import Assembly, AssemblyOptions
from gcs.demo import Processes, demo_key, sitl_command
from gcs.events import read_events
from gcs.fleet import FleetSession, Vehicle
from gcs.mission_upload import AgentLink, same_item
from onboard.gcs_link import GcsLink
from onboard.interfaces.enums import ABORT_COMMAND, AGENT_COMPONENT
from onboard.interfaces.phases import MISSION_TYPE, AgentStatus, Takeoff, encode_phase
from planner.shapes import parse_shape
from tests.support.cli import run_gcs
from tests.support.fault_proxy import FaultProxy, FaultSpec
from tests.support.ports import free_tcp_port, free_udp_block, free_udp_port
from tests.support.sitl import start_sitl

pytestmark = pytest.mark.slow

VEHICLES = 2
LOSSY = FaultSpec(loss=0.3, delay_s=0.1, jitter_s=0.05)
SEED = 7
AGENT = AGENT_COMPONENT
SHAPE = parse_shape("##\n", "<test>", "pair")  # staging needs no camera, docking does


@dataclass
class Rig:
    session: FleetSession
    agents: AgentLink
    proxy: FaultProxy
    processes: Processes
    log_dir: Path
    key: str

    def vehicle(self, system_id: int) -> Vehicle:
        v = self.session.fleet.get(0, system_id)
        assert v is not None
        return v

    def wait(self, what: str, condition: Callable[[], bool], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                raise AssertionError(f"not within {timeout:g} s: {what}; logs in {self.log_dir}")
            time.sleep(0.1)


def _agent_command(module_id: int, offboard_base: int, gcs_port: int, key: str) -> list[str]:
    return [
        *(sys.executable, "-m", "onboard.agent", "--id", str(module_id)),
        *("--autopilot", f"udpin://127.0.0.1:{offboard_base + module_id}"),
        *("--gcs", f"udpout:127.0.0.1:{gcs_port}", "--key", key),
    ]


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    log_dir = tmp_path
    with demo_key(None) as key:  # signed, as the demo and a real fleet run
        session = FleetSession.open(["udpin:127.0.0.1:0"], None, str(log_dir / "events.jsonl"))
        session.hub.enable_signing(key)
        agents = AgentLink(session)
        proxy = FaultProxy(session.hub.links[0].address, LOSSY, LOSSY, SEED).start()
        processes = Processes(log_dir)
        try:
            session.start()
            base = free_udp_block(VEHICLES)
            zenoh = f"tcp/127.0.0.1:{free_tcp_port()}"
            sim_options = ["--light", "--seed", str(SEED), "--key", str(key.path)]
            start_sitl(processes, sitl_command(VEHICLES, base, proxy.port, zenoh, sim_options))
            for i in range(1, VEHICLES + 1):
                processes.start(f"agent{i}", _agent_command(i, base, proxy.port, str(key.path)))
            yield Rig(session, agents, proxy, processes, log_dir, str(key.path))
        finally:
            processes.stop()
            proxy.stop()
            agents.close()
            session.close()


@pytest.mark.slow(expected_s=54)
def test_upload_barrier_and_abort_survive_30_percent_loss(rig: Rig) -> None:
    # The real run, up to where the camera is needed: upload with read-back, the staging barrier
    # (take off + stage, every agent waits at the next barrier), then the first docking step's
    # start, where the agents fail for want of a camera and the run stops with everyone held.
    assembly = Assembly(
        rig.session,
        rig.agents,
        AssemblyOptions(SHAPE, wait_timeout_s=60.0, stage_timeout_s=90.0),
        rig.session.events,
    )
    state = assembly.run()
    events = read_events(rig.log_dir / "events.jsonl").events
    uploads = [e for e in events if e["kind"] == "upload"]
    assert state.missions is not None, state.message
    by_vehicle = state.missions.by_vehicle()
    assert sorted(e["vehicle"] for e in uploads if e["ok"]) == sorted(by_vehicle), state.message
    assert [e["step"] for e in events if e["kind"] == "step_complete"] == [0], state.message
    assert [e["step"] for e in events if e["kind"] == "phase_change"] == [0, 1]
    # Step 1's start reached the agents: one ran its docking phase and failed (no camera, no
    # latch), which is what ended the run, not a silence, a lost upload or a refused start.
    assert "failed in step 1: agent FAILED phase" in state.message, state.message
    assert rig.proxy.stats["down"].dropped > 0 and rig.proxy.stats["up"].dropped > 0

    # Every agent holds its own mission, item for item (read back again over the bad link).
    with ThreadPoolExecutor(len(by_vehicle)) as pool:
        backs = dict(
            zip(
                by_vehicle,
                pool.map(rig.agents.read_back, (state.keys[v] for v in by_vehicle)),
                strict=True,
            )
        )
    for vid, mission in by_vehicle.items():
        back = backs[vid]
        assert back is not None, f"agent {vid}: read-back failed"
        sent = [encode_phase(p) for p in mission.phases]
        assert len(back) == len(sent) and all(map(same_item, back, sent)), f"agent {vid}"
        assert (rig.vehicle(vid).relative_alt or 0.0) > 1.5  # staged, flying

    # `modquad-gcs abort` through the same bad link: every agent acknowledges, holds, lands.
    abort_port = free_udp_port()
    rig.proxy.retarget(("127.0.0.1", abort_port))
    result = run_gcs("abort", "--link", f"udpin:127.0.0.1:{abort_port}", "--key", rig.key)
    rig.proxy.retarget(rig.session.hub.links[0].address)
    assert result.returncode == 0, result.stdout + result.stderr
    for vid in by_vehicle:
        assert f"agent {vid}: ACCEPTED" in result.stdout
    rig.wait(
        "every vehicle landed",
        lambda: all(_landed(rig.vehicle(vid)) for vid in by_vehicle),
        40.0,
    )


def _landed(v: Vehicle) -> bool:
    word = v.agent.mode_word if v.agent is not None else None
    return (
        word is not None
        and word.status is AgentStatus.LANDING
        and v.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        and (v.relative_alt or 0.0) < 0.3
    )


# -- the agent's side of a bad link, message by message (onboard/gcs_link.py, in this process)


class _Counting:
    """An agent handler that accepts everything and counts the commands it ran."""

    def __init__(self) -> None:
        self.commands: list[int] = []
        self.missions = 0

    def accept_mission(self, phases: list) -> str | None:
        self.missions += 1
        return None

    def clear_mission(self) -> str | None:
        return None

    def start_phase(self, seq: int) -> tuple[int, str | None]:
        return mavlink.MAV_RESULT_ACCEPTED, None

    def command(self, command: int, params: tuple[float, ...]) -> tuple[int, str | None]:
        self.commands.append(command)
        return mavlink.MAV_RESULT_ACCEPTED, None


@dataclass
class _Exchange:
    link: GcsLink
    handler: _Counting
    gcs: socket.socket
    mav: mavlink.MAVLink
    agent: tuple[str, int] | None = None

    def send(self, msg: mavlink.MAVLink_message) -> None:
        assert self.agent is not None
        self.gcs.sendto(msg.pack(self.mav), self.agent)

    def replies(self, kind: str, quiet_s: float = 0.1) -> list[mavlink.MAVLink_message]:
        """What the agent sends of this type until it has been quiet for quiet_s (the rest of
        what it sent is read and dropped)."""
        out, parser = [], mavlink.MAVLink(None)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            self.link.poll()
            if not select.select([self.gcs], [], [], quiet_s)[0]:
                break
            data, self.agent = self.gcs.recvfrom(65535)
            out += [m for m in parser.parse_buffer(data) or [] if m.get_type() == kind]
        return out


@pytest.fixture
def exchange() -> Iterator[_Exchange]:
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    handler = _Counting()
    link = GcsLink(f"udpout:127.0.0.1:{gcs.getsockname()[1]}", 7, handler)
    ex = _Exchange(link, handler, gcs, mavlink.MAVLink(None, srcSystem=255, srcComponent=190))
    link.statustext("hello")  # the ground station learns the agent's address
    ex.replies("STATUSTEXT")
    yield ex
    link.close()
    gcs.close()


def _seqs(requests: list[mavlink.MAVLink_message]) -> list[int]:
    """The items asked for (a slow machine may let the agent's 0.25 s re-request in too)."""
    return sorted({m.seq for m in requests})


def _item(seq: int) -> mavlink.MAVLink_message:
    return encode_phase(Takeoff(altitude_m=2.0 + seq)).to_message(7, AGENT, seq)


def test_late_duplicate_items_and_a_resent_count_do_not_break_an_upload(
    exchange: _Exchange,
) -> None:
    ex = exchange
    ex.send(mavlink.MAVLink_mission_count_message(7, AGENT, 3, MISSION_TYPE))
    assert _seqs(ex.replies("MISSION_REQUEST_INT")) == [0]
    ex.send(_item(0))
    ex.send(_item(1))
    assert _seqs(ex.replies("MISSION_REQUEST_INT")) == [1, 2]
    ex.send(_item(0))  # late: two behind (was INVALID_SEQUENCE, ending the upload)
    assert ex.replies("MISSION_ACK") == []
    ex.send(mavlink.MAVLink_mission_count_message(7, AGENT, 3, MISSION_TYPE))  # a resent count
    assert _seqs(ex.replies("MISSION_REQUEST_INT")) == [2]  # goes on, no restart
    ex.send(_item(2))
    (ack,) = ex.replies("MISSION_ACK")
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED and ex.handler.missions == 1
    assert len(ex.link.items) == 3


def test_an_item_after_the_agent_gave_the_transfer_up_is_answered_cancelled(
    exchange: _Exchange,
) -> None:
    ex = exchange
    ex.send(_item(1))  # no transfer open, no mission: the ground station must start again
    (ack,) = ex.replies("MISSION_ACK")
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED


def test_a_resent_command_is_acknowledged_again_and_not_run_twice(exchange: _Exchange) -> None:
    ex = exchange
    for confirmation in (0, 1, 2):  # the ground station did not get the first two ACKs
        ex.send(
            mavlink.MAVLink_command_long_message(
                7, AGENT, ABORT_COMMAND, confirmation, 0, 0, 0, 0, 0, 0, 0
            )
        )
    acks = ex.replies("COMMAND_ACK")
    assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED] * 3
    assert ex.handler.commands == [ABORT_COMMAND]
    ex.send(mavlink.MAVLink_command_long_message(7, AGENT, ABORT_COMMAND, 0, 0, 0, 0, 0, 0, 0, 0))
    ex.replies("COMMAND_ACK")
    assert ex.handler.commands == [ABORT_COMMAND] * 2  # a new command (confirmation 0) runs
