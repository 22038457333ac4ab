"""Zenoh beyond one machine: every process joins through one router, as on a real network.

A Zenoh session in router mode listens on a free loopback TCP port (no `zenohd` needed; no
multicast scouting anywhere). Two `modquad-sitl` processes publish their world truth through it
(`--zenoh-connect`), a `modquad-gcs fleet` process publishes the fleet state and events through it
(`--zenoh`), an agent publishes its state through it, and a subscriber, another client of the
router, receives all of them. No two of these sessions know each other's address: only the
router's. (`zenohd` is not installed here; a router-mode session is the same router.)
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from onboard.interfaces.enums import FLEET_EVENTS_KEY, FLEET_KEY, WORLD_KEY, state_key
from onboard.interfaces.zenoh_session import open_session
from sitl_mock.bodies import WorldSnapshot
from tests.support.cli import run_main
from tests.support.ports import free_tcp_port, free_udp_port
from tests.support.processes import stop_process
from tests.support.sitl import ROOT, running_sitl


class Inbox:
    """Samples of one key expression, kept for assertions (filled by a Zenoh callback)."""

    def __init__(self, session: Any, key: str) -> None:
        self.samples: list[Any] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        with self._lock:
            self.samples.append(json.loads(sample.payload.to_bytes()))

    def wait(self, condition: Callable[[list[Any]], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if condition(list(self.samples)):
                    return True
            time.sleep(0.05)
        with self._lock:
            return condition(list(self.samples))

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session(listen=[endpoint], mode="router")
    try:
        yield endpoint
    finally:
        session.close()


def module_counts(snapshots: list[dict[str, Any]]) -> set[int]:
    return {len(WorldSnapshot.from_bytes(json.dumps(s).encode()).modules) for s in snapshots}


def test_two_simulators_and_the_ground_station_meet_only_through_the_router(router: str) -> None:
    viewer = open_session(connect=[router], mode="client")
    world = Inbox(viewer, WORLD_KEY)
    fleet = Inbox(viewer, FLEET_KEY)
    events = Inbox(viewer, FLEET_EVENTS_KEY)
    agent_state = Inbox(viewer, state_key(AGENT_ID))
    agent = start_agent(router)
    try:
        # One simulator with 1 vehicle, one with 2: their snapshots tell them apart.
        with (
            running_sitl(1, "--zenoh-connect", router, offboard=False) as sim_a,
            running_sitl(2, "--zenoh-connect", router, offboard=False) as sim_b,
        ):
            assert world.wait(lambda s: module_counts(s) == {1, 2}, 15), module_counts(
                world.samples
            )
            # The ground station hears each simulator on its own link (both use system id 1).
            command = [sys.executable, "-m", "gcs.cli", "fleet", "--zenoh", router]
            command += ["--link", f"udpin:127.0.0.1:{sim_a.gcs_port}"]
            command += ["--link", f"udpin:127.0.0.1:{sim_b.gcs_port}", "--duration", "4"]
            gcs = subprocess.run(
                command, cwd=ROOT, capture_output=True, text=True, timeout=60, check=False
            )
        assert gcs.returncode == 0, gcs.stderr
        assert "3 vehicles" in gcs.stdout, gcs.stdout

        def all_three(samples: list[dict[str, Any]]) -> bool:
            if not samples:
                return False
            vehicles = samples[-1]["vehicles"]
            return sorted((v["link"], v["sysid"]) for v in vehicles) == [(0, 1), (1, 1), (1, 2)]

        assert fleet.wait(all_three, 5), fleet.samples[-1:] or "no fleet state"
        last = fleet.samples[-1]["vehicles"][0]
        assert last["mode"] and last["lat"] is not None and last["armed"] is False
        discovered = [e for e in events.samples if e["kind"] == "discovered"]
        assert sorted((e["link"], e["sysid"]) for e in discovered) == [(0, 1), (1, 1), (1, 2)]
        # An agent (a Zenoh client of the router too) publishes its state through it.
        assert agent_state.wait(lambda s: any(x["id"] == AGENT_ID for x in s), 10)
    finally:
        stop_process(agent)
        for inbox in (world, fleet, events, agent_state):
            inbox.close()
        viewer.close()


AGENT_ID = 7


def start_agent(router: str) -> subprocess.Popen[bytes]:
    """`modquad-agent` with no vehicle (it waits for one) and its Zenoh through the router."""
    command = [sys.executable, "-m", "onboard.agent", "--id", str(AGENT_ID), "--zenoh", router]
    command += ["--autopilot", f"udpin://127.0.0.1:{free_udp_port()}"]
    command += ["--gcs", f"udpout:127.0.0.1:{free_udp_port()}"]
    return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_fleet_zenoh_without_a_router_is_one_line_and_exit_2() -> None:
    nobody = f"tcp/127.0.0.1:{free_tcp_port()}"
    result = run_main("fleet", "--zenoh", nobody, "--link", "udpin:127.0.0.1:0", "--duration", "1")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--zenoh" in lines[0] and nobody in lines[0], result.stderr
    bad = run_main("fleet", "--zenoh", "not-an-endpoint", "--duration", "1")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_simulator_zenoh_connect_with_a_bad_endpoint_is_one_line_and_exit_2() -> None:
    command = [sys.executable, "-m", "sitl_mock.sim", "--vehicles", "1", "--gcs-port", "0"]
    command += ["--offboard-port-base", "0", "--zenoh-connect", "nonsense"]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--zenoh-connect nonsense" in lines[0], result.stderr
