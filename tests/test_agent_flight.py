"""Agents flying `modquad-sitl` vehicles, all as separate processes over real MAVLink and Zenoh.

A phased mission goes to each agent over the documented exchange (tests/support/agents.py);
the simulator's own ground-station link shows what the vehicles do (offboard mode kept, no
failsafe while the agents wait at a barrier), and its Zenoh event stream shows the dock.
Each agent's camera and latch sensor are chosen by name (`--camera sim --latch-sensor sim`):
the simulator's implementations, found through the agent's interfaces
(onboard/interfaces/sensors.py, entry points registered in pyproject.toml).
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import WORLD_EVENTS_KEY, Px4MainMode
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import (
    AgentStatus,
    Dock,
    DockedInto,
    DockState,
    Hold,
    Land,
    Ride,
    Stage,
    Takeoff,
    Undock,
    offset_to_global,
)
from onboard.interfaces.zenoh_session import open_session
from tests.support.agents import AGENT_UP_TIMEOUT_S, AgentHarness
from tests.support.ground_station import GroundStation, px4_mode
from tests.support.ports import free_tcp_port
from tests.support.sitl import Sitl, running_sitl

ORIGIN = (47.397742, 8.545594)  # the simulator's default origin (sitl_mock/world.py)
ALTITUDE = 1.5


@dataclass
class Fleet:
    sitl: Sitl
    zenoh_endpoint: str
    harness: dict[int, AgentHarness]
    agents: dict[int, subprocess.Popen[str]]
    events: list[dict[str, Any]] = field(default_factory=list)


def _start_agent(sitl: Sitl, vid: int, harness: AgentHarness, zenoh: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "onboard.agent",
            "--id",
            str(vid),
            "--autopilot",
            f"udpin://127.0.0.1:{sitl.offboard_port(vid)}",
            "--gcs",
            harness.url,
            "--zenoh",
            zenoh,
            "--camera",
            "sim",
            "--latch-sensor",
            "sim",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        text=True,
    )


@contextlib.contextmanager
def fleet(vehicles: int, seed: int) -> Iterator[Fleet]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with running_sitl(vehicles, "--zenoh", endpoint, "--seed", str(seed)) as sitl:
        session = open_session(connect=[endpoint], mode="client")
        events: list[dict[str, Any]] = []
        lock = threading.Lock()

        def on_event(sample: Any) -> None:
            with lock:
                events.append(json.loads(sample.payload.to_bytes()))

        subscriber = session.declare_subscriber(WORLD_EVENTS_KEY, on_event)
        harness = {vid: AgentHarness(vid) for vid in range(1, vehicles + 1)}
        agents = {vid: _start_agent(sitl, vid, harness[vid], endpoint) for vid in harness}
        try:
            yield Fleet(sitl, endpoint, harness, agents, events)
        finally:
            for process in agents.values():
                process.terminate()
            for process in agents.values():
                try:
                    process.wait(10)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait(5)
            for h in harness.values():
                h.close()
            subscriber.undeclare()
            session.close()


def _stage_latlon(east: float, north: float) -> tuple[float, float]:
    return offset_to_global(ORIGIN[0], ORIGIN[1], east, north)


def _watch_vehicles(gcs_port: int, seconds: float, vids: list[int]) -> tuple[set[int], list[str]]:
    """PX4 main modes seen in the vehicles' HEARTBEATs, and their failsafe STATUSTEXTs."""
    modes: set[int] = set()
    texts: list[str] = []
    with GroundStation(gcs_port) as gcs:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            for m in gcs._receive(left):
                if m.get_srcSystem() not in vids or m.get_srcComponent() != 1:
                    continue
                if m.get_type() == "HEARTBEAT":
                    modes.add(px4_mode(m)[0])
                elif m.get_type() == "STATUSTEXT" and "ailsafe" in m.text:
                    texts.append(m.text)
    return modes, texts


@pytest.mark.slow(expected_s=40)
@pytest.mark.timeout(600)
def test_two_modules_dock_by_camera_undock_and_land() -> None:
    with fleet(2, seed=4) as f:
        h1, h2 = f.harness[1], f.harness[2]
        # Module 1 (0, 0) heading east waits; module 2 (2, 0) stages 3.5 m north of it, but
        # turned 60 deg off the face: the tag starts out of view (the horizontal half field of
        # view is 45 deg, GPS errors add a few), the agent must look for it.
        m1 = [
            Takeoff(altitude_m=ALTITUDE),
            DockedInto(docking_master=2, face=Face.LEFT),
            Hold(duration_s=3.0),  # while 2 undocks and backs away
            Land(),
        ]
        m2 = [
            Takeoff(altitude_m=ALTITUDE),
            _stage(0.0, 3.5, 240.0),
            Dock(tag_module=1, tag_face=Face.LEFT, max_attempts=8, timeout_s=240.0),
            Undock(face=Face.FRONT, retreat_m=1.0),
            Land(barrier=False),
        ]
        for h, mission in ((h1, m1), (h2, m2)):
            assert h.wait_status(AgentStatus.IDLE, None, AGENT_UP_TIMEOUT_S) is not None, (
                "agent not up"
            )
            assert h.upload(mission) == mavlink.MAV_MISSION_ACCEPTED
        for h in (h1, h2):
            deadline = time.monotonic() + 20
            while h.start(0) != mavlink.MAV_RESULT_ACCEPTED:  # until MAVSDK has connected
                assert time.monotonic() < deadline, "start of phase 0 never accepted"
                time.sleep(0.5)
        assert h1.wait_status(AgentStatus.WAITING, 1, 60) is not None, h1.got.statustexts
        assert h2.wait_status(AgentStatus.WAITING, 2, 90) is not None, h2.got.statustexts

        # Both wait at the barrier: their 20 Hz setpoint streams must keep the vehicles in
        # offboard (COM_OF_LOSS_T is 1 s: a stalled stream would trip the failsafe).
        modes, failsafes = _watch_vehicles(f.sitl.gcs_port, 6.0, [1, 2])
        assert modes == {Px4MainMode.OFFBOARD} and failsafes == []

        assert h1.start(1) == mavlink.MAV_RESULT_ACCEPTED
        assert h2.start(2) == mavlink.MAV_RESULT_ACCEPTED
        word = h2.wait_mode(lambda w: w.seq == 3 or w.status is AgentStatus.FAILED, 240)
        assert word is not None and word.status is AgentStatus.PASSIVE, h2.got.statustexts[-6:]
        assert word.dock is DockState.DOCKED
        assert h1.wait_status(AgentStatus.WAITING, 2, 10) is not None
        docks = [e for e in f.events if e.get("type") == "dock"]
        assert docks, f"no dock event; events: {f.events[-3:]}"
        assert docks[0]["docking"] == 2 and docks[0]["waiting"] == 1
        assert docks[0]["docking_face"] == "front" and docks[0]["waiting_face"] == "left"
        # The agent looked for the tag first (it was out of view), then tracked it in.
        states = h2.got.dock_states
        assert DockState.SEARCH in states
        assert states.index(DockState.SEARCH) < states.index(DockState.ALIGN)
        assert 2 in h2.got.reached  # MISSION_ITEM_REACHED for the DOCK phase

        # Undock (the vehicle releases the latch, 2 backs away), then both land.
        assert h1.start(2) == mavlink.MAV_RESULT_ACCEPTED
        assert h2.start(3) == mavlink.MAV_RESULT_ACCEPTED
        assert h1.wait_status(AgentStatus.WAITING, 3, 20) is not None, h1.got.statustexts[-4:]
        assert h1.start(3) == mavlink.MAV_RESULT_ACCEPTED
        for h in (h1, h2):
            word = h.wait_mode(lambda w: w.status in (AgentStatus.DONE, AgentStatus.FAILED), 60)
            assert word is not None and word.status is AgentStatus.DONE, h.got.statustexts[-4:]
        undocks = [e for e in f.events if e.get("type") == "undock"]
        assert undocks, f"no undock event; events: {f.events[-3:]}"


def _stage(east: float, north: float, heading: float, barrier: bool = False) -> Stage:
    lat, lon = _stage_latlon(east, north)
    return Stage(
        latitude_deg=lat,
        longitude_deg=lon,
        altitude_m=ALTITUDE,
        heading_deg=heading,
        barrier=barrier,
    )


def _dock(module: int, face: Face, barrier: bool = True) -> Dock:
    return Dock(tag_module=module, tag_face=face, max_attempts=8, timeout_s=240.0, barrier=barrier)


def _start_all(harness: dict[int, AgentHarness], seqs: dict[int, int]) -> None:
    for vid, seq in seqs.items():
        assert harness[vid].start(seq) == mavlink.MAV_RESULT_ACCEPTED, harness[vid].got.statustexts


def _wait_barrier(harness: dict[int, AgentHarness], seqs: dict[int, int], timeout: float) -> None:
    """Every agent waiting (hovering or riding) at the barrier of its phase `seqs[vid]`."""
    deadline = time.monotonic() + timeout
    for vid, seq in seqs.items():
        word = harness[vid].wait_mode(
            lambda w, s=seq: w.seq == s and w.status in (AgentStatus.WAITING, AgentStatus.PASSIVE),
            max(0.1, deadline - time.monotonic()),
        )
        assert word is not None, (
            f"agent {vid} not at barrier {seq}: {harness[vid].got.statustexts[-4:]}"
        )


# 5-6 min and four camera dockings in a row (each ~93 % in the benchmark): opt-in, -m flight.
@pytest.mark.flight
@pytest.mark.timeout(900)
def test_a_three_module_structure_docks_onto_a_pair() -> None:
    """Grid start: 1 (0,0), 2 (2,0), 3 (4,0), 4 (0,2), 5 (2,2), all heading east.
    Step 1 (parallel): 4 docks onto 1's left face (pair 1+4); 5 onto 2's left and 3 onto 2's
    right (trio 2+5+3, master 2). Step 2: the trio's master flies the trio round and docks it,
    by camera, onto 1's back face; 5 meets 4 on the way in."""
    with fleet(5, seed=5) as f:
        h = f.harness
        up = Takeoff(altitude_m=ALTITUDE)
        stage, dock = _stage, _dock
        missions = {
            1: [
                up,
                DockedInto(docking_master=4, face=Face.LEFT, timeout_s=300.0),
                DockedInto(docking_master=2, face=Face.BACK, timeout_s=300.0),
            ],
            4: [up, stage(0.0, 3.5, 180.0), dock(1, Face.LEFT), Ride(master=1)],
            2: [
                up,
                DockedInto(docking_master=5, face=Face.LEFT, timeout_s=300.0),
                DockedInto(docking_master=3, face=Face.RIGHT, barrier=False, timeout_s=300.0),
                stage(2.0, -3.0, 90.0, barrier=True),
                stage(-3.5, -3.0, 90.0),
                stage(-3.5, 0.0, 90.0),
                dock(1, Face.BACK, barrier=False),
            ],
            5: [up, stage(2.0, 3.5, 180.0), dock(2, Face.LEFT), Ride(master=2)],
            3: [up, stage(2.0, -3.5, 0.0), dock(2, Face.RIGHT), Ride(master=2)],
        }
        for vid, mission in missions.items():
            assert h[vid].wait_status(AgentStatus.IDLE, None, AGENT_UP_TIMEOUT_S) is not None, (
                f"agent {vid} not up"
            )
            assert h[vid].upload(mission) == mavlink.MAV_MISSION_ACCEPTED
        deadline = time.monotonic() + 30
        for vid in missions:
            while h[vid].start(0) != mavlink.MAV_RESULT_ACCEPTED:
                assert time.monotonic() < deadline, f"agent {vid}: start never accepted"
                time.sleep(0.5)
        step1 = {1: 1, 4: 2, 2: 1, 5: 2, 3: 2}
        _wait_barrier(h, step1, 120)
        _start_all(h, step1)
        step2 = {1: 2, 4: 3, 2: 3, 5: 3, 3: 3}
        _wait_barrier(h, step2, 300)
        assert sorted(len(e["structure"]) for e in f.events if e.get("type") == "dock") == [2, 2, 3]
        _start_all(h, step2)
        word = h[2].wait_mode(lambda w: w.status in (AgentStatus.DONE, AgentStatus.FAILED), 300)
        assert word is not None and word.status is AgentStatus.DONE, h[2].got.statustexts[-6:]
        final = [e for e in f.events if e.get("type") == "dock"][-1]
        # The trio docks, the pair waits; which touching face pair the simulator names (2 onto
        # 1, or 5 onto 4 on the same contact) is whichever met best aligned.
        assert final["docking"] in (2, 5) and final["waiting"] in (1, 4)
        assert final["structure"] == [1, 2, 3, 4, 5] and final["master"] == 1
        assert len(final["latched"]) >= 2  # 2 onto 1 and, on the same contact, 5 onto 4
