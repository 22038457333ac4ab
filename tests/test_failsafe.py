"""The agent's lost-ground-station failsafe (onboard/failsafe.py): the state machine on a fake
clock, and one process test: a real agent flying a `modquad-sitl` vehicle holds, then lands,
when the ground station's heartbeats stop."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import types
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.failsafe import (
    Action,
    FailsafeConfig,
    FailsafeDriver,
    GcsLossMonitor,
    LinkState,
)
from onboard.interfaces.phases import AgentStatus, Hold, Takeoff
from tests.support.agents import AGENT_UP_TIMEOUT_S, AgentHarness, agent_without_vehicle
from tests.support.ground_station import GroundStation
from tests.support.sitl import running_sitl

CONFIG = FailsafeConfig(loss_timeout_s=5.0, land_after_s=10.0)


def _fly(monitor: GcsLossMonitor, t0: float, t1: float, **kw: bool) -> list[tuple[float, Action]]:
    """update() every 0.25 s from t0 to t1; the actions taken, with their times."""
    out = []
    t = t0
    while t <= t1:
        d = monitor.update(
            t, kw.get("in_air", True), kw.get("passive", False), kw.get("landing", False)
        )
        if d.action is not Action.NONE:
            out.append((t, d.action))
        t = round(t + 0.25, 6)
    return out


def test_never_heard_ground_station_never_fires() -> None:
    m = GcsLossMonitor(CONFIG)
    assert _fly(m, 0.0, 100.0) == []
    assert m.state is LinkState.NEVER_HEARD


def test_silence_holds_after_the_timeout_then_lands_after_the_further_time() -> None:
    m = GcsLossMonitor(CONFIG)
    assert m.heard(0.0).action is Action.REPORT  # "connected", nothing commanded
    actions = _fly(m, 0.0, 60.0)
    assert actions == [(5.25, Action.HOLD), (15.25, Action.LAND)]
    assert m.state is LinkState.LOST_LANDING


def test_heartbeats_keep_it_quiet() -> None:
    m = GcsLossMonitor(CONFIG)
    for t in range(100):
        m.heard(float(t))
        assert m.update(t + 0.9, True, False).action is Action.NONE
    assert m.state is LinkState.CONNECTED


def test_regained_before_landing_stays_held_and_does_not_land() -> None:
    m = GcsLossMonitor(CONFIG)
    m.heard(0.0)
    assert _fly(m, 0.0, 8.0) == [(5.25, Action.HOLD)]
    regained = m.heard(8.0)
    assert regained.action is Action.REPORT and "holding" in regained.reason
    for t in range(9, 40):  # the ground station is back: no landing, no new hold
        m.heard(float(t))
        assert m.update(t + 0.5, True, False).action is Action.NONE
    # Lost again (last heard at 39): a new hold, and the land clock starts again.
    assert _fly(m, 40.0, 60.0) == [(44.25, Action.HOLD), (54.25, Action.LAND)]


def test_on_the_ground_nothing_happens() -> None:
    m = GcsLossMonitor(CONFIG)
    m.heard(0.0)
    assert _fly(m, 0.0, 60.0, in_air=False) == []
    assert m.state is LinkState.CONNECTED


def test_a_passive_rider_reports_but_never_commands() -> None:
    m = GcsLossMonitor(CONFIG)
    m.heard(0.0)
    actions = _fly(m, 0.0, 60.0, passive=True)
    assert [a for _, a in actions] == [Action.REPORT, Action.REPORT]
    assert m.state is LinkState.LOST_LANDING


def test_a_landing_goes_on_and_is_not_turned_into_a_hold() -> None:
    m = GcsLossMonitor(CONFIG)
    m.heard(0.0)
    assert _fly(m, 0.0, 60.0, landing=True) == [(5.25, Action.REPORT)]


def test_negative_land_after_holds_forever() -> None:
    m = GcsLossMonitor(FailsafeConfig(5.0, -1.0))
    m.heard(0.0)
    assert _fly(m, 0.0, 600.0) == [(5.25, Action.HOLD)]


@pytest.mark.parametrize("timeout", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_config_is_refused(timeout: float) -> None:
    with pytest.raises(ValueError):
        FailsafeConfig(loss_timeout_s=timeout)


@pytest.mark.parametrize(
    "args",
    [["--gcs-loss-timeout", "0"], ["--gcs-loss-timeout", "x"], ["--gcs-loss-land-after", "nan"]],
)
def test_bad_failsafe_arguments_exit_2_with_one_line(args: list[str]) -> None:
    cmd = [sys.executable, "-m", "onboard.agent", "--id", "1", "--autopilot",
           "udpin://127.0.0.1:1", "--gcs", "udpout:127.0.0.1:2", *args]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr


class _Recorder:
    """Stands in for the agent's surroundings (its GCS link, autopilot telemetry and Zenoh
    session) so the driver's wiring can be checked on a fake clock."""

    def __init__(self) -> None:
        self.id = 7
        self.passive = False
        self.status = AgentStatus.RUNNING
        self.texts: list[tuple[str, int]] = []
        self.commands: list[int] = []
        self.published: list[dict] = []
        self.gcs = types.SimpleNamespace(
            conn=types.SimpleNamespace(message_hooks=[]),
            statustext=lambda text, severity: self.texts.append((text, severity)),
        )
        self.autopilot = types.SimpleNamespace(telemetry=types.SimpleNamespace(in_air=True))
        publisher = types.SimpleNamespace(put=lambda data: self.published.append(json.loads(data)))
        self.keys: list[str] = []
        self.zenoh = types.SimpleNamespace(
            declare_publisher=lambda key: self.keys.append(key) or publisher
        )

    def command(self, command: int, params: tuple[float, ...]) -> tuple[int, None]:
        self.commands.append(command)
        return mavlink.MAV_RESULT_ACCEPTED, None


def test_the_driver_hears_gcs_heartbeats_and_commands_the_agent() -> None:
    agent = _Recorder()
    now = [100.0]
    driver = FailsafeDriver(agent, FailsafeConfig(2.0, 3.0), clock=lambda: now[0])
    (hook,) = agent.gcs.conn.message_hooks
    gcs_beat = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
    )
    vehicle_beat = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3
    )
    hook(None, gcs_beat)
    assert driver.monitor.state is LinkState.CONNECTED
    for _ in range(12):  # only a ground station's heartbeat counts
        now[0] += 0.25
        hook(None, vehicle_beat)
        driver.tick()
    assert agent.commands == [mavlink.MAV_CMD_DO_PAUSE_CONTINUE]
    assert "ground station lost" in agent.texts[-1][0]
    assert agent.texts[-1][1] == mavlink.MAV_SEVERITY_CRITICAL
    assert agent.keys == ["modquad/agent/7/failsafe"]
    assert agent.published[-1]["state"] == "lost_holding"
    assert agent.published[-1]["action"] == "hold"
    now[0] += 3.0
    driver.tick()
    assert agent.commands[-1] == mavlink.MAV_CMD_NAV_LAND
    assert agent.published[-1]["state"] == "lost_landing"


# ---------------------------------------------------------------- process test


class Beater:
    """GCS HEARTBEATs to the agent at 1 Hz from the harness's socket, until stopped."""

    def __init__(self, harness: AgentHarness) -> None:
        self.harness = harness
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.0):
            self.harness.mav.heartbeat_send(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
            )
            self._stop.wait(1.0)

    def __enter__(self) -> Beater:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def __exit__(self, *exc: object) -> None:
        self.stop()


@pytest.fixture
def flying_agent() -> Iterator[tuple[AgentHarness, GroundStation, int]]:
    """One vehicle and its agent (failsafe 2 s hold, 3 s more to land); the harness is the
    agent's ground station, a GroundStation on the simulator's GCS port watches the vehicle."""
    with running_sitl(1) as sitl:
        harness = AgentHarness(1)
        watcher = GroundStation(sitl.gcs_port)
        extra = ("--gcs-loss-timeout", "2", "--gcs-loss-land-after", "3")
        with agent_without_vehicle(
            harness, *extra, autopilot=f"udpin://127.0.0.1:{sitl.offboard_port(1)}"
        ) as agent:
            yield harness, watcher, agent.pid
            watcher.close()
            harness.close()


def _landed_state(watcher: GroundStation, timeout: float) -> int:
    """The vehicle's landed state now (not from a message queued earlier)."""
    watcher.drain()
    return watcher.wait_type(1, "EXTENDED_SYS_STATE", timeout).landed_state


def test_lost_ground_station_holds_then_lands_a_flying_vehicle(
    flying_agent: tuple[AgentHarness, GroundStation, int],
) -> None:
    harness, watcher, _ = flying_agent
    with Beater(harness) as beater:
        assert harness.wait_status(AgentStatus.IDLE, None, AGENT_UP_TIMEOUT_S) is not None
        assert harness.upload([Takeoff(altitude_m=1.5), Hold(duration_s=600.0, barrier=False)]) == 0
        deadline = time.monotonic() + 30
        while harness.start(0) != mavlink.MAV_RESULT_ACCEPTED:  # autopilot may still connect
            assert time.monotonic() < deadline, "start refused for 30 s"
            time.sleep(0.5)
        # Flying the long HOLD phase, heartbeats flowing: well past the timeout, still flying.
        assert harness.wait_mode(lambda w: w.seq == 1 and w.status is AgentStatus.RUNNING, 40.0)
        watcher.discover([1], 10.0)
        # Longer than the 2 s timeout: the heartbeats keep the failsafe quiet.
        assert harness.wait_text("failsafe: ground station lost", 3.0) is None
        assert _landed_state(watcher, 5.0) == mavlink.MAV_LANDED_STATE_IN_AIR
        beater.stop()
        lost_at = time.monotonic()
        # Stage 1: HOLD (the running phase is interrupted), reported by STATUSTEXT.
        held = harness.wait_status(AgentStatus.HELD, 1, 10.0)
        assert held is not None
        assert harness.wait_text("failsafe: ground station lost", 5.0) is not None
        assert time.monotonic() - lost_at >= 0.9  # 2 s after the last beat, <= 1 s before stop
        assert _landed_state(watcher, 5.0) == mavlink.MAV_LANDED_STATE_IN_AIR
        # Stage 2: land, and the vehicle (not only the agent) is on the ground.
        assert harness.wait_status(AgentStatus.LANDING, None, 10.0) is not None
        deadline = time.monotonic() + 40
        while _landed_state(watcher, 5.0) != mavlink.MAV_LANDED_STATE_ON_GROUND:
            assert time.monotonic() < deadline, "the vehicle did not land"


def test_ground_station_back_before_landing_keeps_it_held(
    flying_agent: tuple[AgentHarness, GroundStation, int],
) -> None:
    harness, watcher, _ = flying_agent
    with Beater(harness) as beater:
        assert harness.wait_status(AgentStatus.IDLE, None, AGENT_UP_TIMEOUT_S) is not None
        assert harness.upload([Takeoff(altitude_m=1.5), Hold(duration_s=600.0, barrier=False)]) == 0
        deadline = time.monotonic() + 30
        while harness.start(0) != mavlink.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, "start refused for 30 s"
            time.sleep(0.5)
        assert harness.wait_mode(lambda w: w.seq == 1 and w.status is AgentStatus.RUNNING, 40.0)
        beater.stop()
        assert harness.wait_status(AgentStatus.HELD, 1, 10.0) is not None
    with Beater(harness):  # back within the 3 s before landing
        assert harness.wait_text("ground station regained", 5.0) is not None
        watcher.discover([1], 10.0)
        end = time.monotonic() + 6.0  # past when it would have landed
        while time.monotonic() < end:
            word = harness.wait_mode(lambda w: True, 2.0)
            assert word is not None and word.status is AgentStatus.HELD
        assert _landed_state(watcher, 5.0) == mavlink.MAV_LANDED_STATE_IN_AIR
        # Only the ground station's command resumes the phase.
        assert (
            harness.command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, [1]) == mavlink.MAV_RESULT_ACCEPTED
        )
        assert harness.wait_status(AgentStatus.RUNNING, 1, 5.0) is not None


def test_with_a_fleet_key_an_unsigned_gcs_heartbeat_does_not_count(tmp_path: Path) -> None:
    """A forged (unsigned) ground-station heartbeat can neither arm nor feed the failsafe."""
    from tests.support.cli import run_main

    key = tmp_path / "keys" / "fleet.key"
    key.parent.mkdir(mode=0o700)
    assert run_main("keys", "new", "--key", str(key)).returncode == 0
    harness = AgentHarness(1)  # unsigned
    with agent_without_vehicle(harness, "--key", str(key)):
        for _ in range(3):
            harness.mav.heartbeat_send(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
            )
        assert harness.wait_text("unsigned", 5.0) is not None  # the agent saw and refused them
        assert harness.wait_text("failsafe: ground station connected", 0.5) is None
