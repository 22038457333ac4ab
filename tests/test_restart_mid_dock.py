"""An agent killed -9 in the middle of its camera dock and started again (issue 7, crashes and
restarts): the whole demo (modquad-sitl, one modquad-agent per vehicle, the ground station),
real processes, real UDP MAVLink and Zenoh.

Two modules in a line, one camera dock. As the docking agent reports its dock controller in
ALIGN or APPROACH (its heartbeat's mode word, as the ground station sees it), its process group
gets SIGKILL; the vehicle, no longer fed setpoints, holds (the autopilot's offboard-loss
failsafe), and the agent is started again with the same command line. The ground station's
defaults tolerate the silence (no spare could take the module's place, so it waits up to
`restart_grace_s` beyond the 3 s silence rule), sees the restarted agent IDLE, uploads the
phases it has left from the DOCK it died in (no STAGE, no takeoff) and starts them; the dock
is flown again from where the vehicle held and made once.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from gcs.assembly import SILENT_AFTER_S
from gcs.demo import DemoRun
from gcs.events import read_events
from onboard.interfaces.phases import DockState, PhaseKind
from tests.support.demo import run_test_demo

# ~45 s on a quiet machine, ~90 s at load 40 (one camera dock, its approach flown twice).
pytestmark = pytest.mark.slow

MID_DOCK = (DockState.ALIGN, DockState.APPROACH)
DOCK_START_TIMEOUT_S = 240.0
BACK_TIMEOUT_S = 60.0


class MidDockKiller:
    """on_step hook: as the docking step starts, a thread waits for the docking agent to be
    mid-dock, kills it -9 and starts it again (the run goes on meanwhile, as it would)."""

    def __init__(self) -> None:
        self.vehicle: int | None = None
        self.dock_state: DockState | None = None
        self.killed_at: float | None = None
        self.back_after_s: float | None = None
        self.lowest_while_dead_m: float | None = None  # the autopilot's relative altitude
        self.landed_states_while_dead: set[int] = set()
        self.error: str | None = None
        self.thread: threading.Thread | None = None

    def __call__(self, run: DemoRun, k: int) -> None:
        if k != 1 or self.thread is not None:
            return
        assembly = run.assembly
        assert assembly is not None and assembly.state.plan is not None
        master = assembly.state.plan.steps[0].actions[0].docking_master
        self.vehicle = assembly.state.assignment[master]
        self.thread = threading.Thread(target=self._kill_mid_dock, args=(run,), daemon=True)
        self.thread.start()

    def _vehicle(self, run: DemoRun) -> Any:
        assert run.assembly is not None and self.vehicle is not None
        return run.assembly.context.vehicle(self.vehicle)

    def _agent(self, run: DemoRun) -> Any:
        v = self._vehicle(run)
        return None if v is None or v.agent is None else v.agent

    def _watch_vehicle(self, run: DemoRun) -> None:
        """What the autopilot itself reports while nothing commands it."""
        v = self._vehicle(run)
        if v is not None and v.relative_alt is not None:
            low = self.lowest_while_dead_m
            self.lowest_while_dead_m = v.relative_alt if low is None else min(low, v.relative_alt)
            self.landed_states_while_dead.add(v.landed_state)

    def _kill_mid_dock(self, run: DemoRun) -> None:
        assert self.vehicle is not None
        deadline = time.monotonic() + DOCK_START_TIMEOUT_S
        while True:
            agent = self._agent(run)
            word = agent.mode_word if agent is not None else None
            if word is not None and word.kind == PhaseKind.DOCK and word.dock in MID_DOCK:
                self.dock_state = word.dock
                break
            if time.monotonic() > deadline:
                self.error = f"no ALIGN/APPROACH within {DOCK_START_TIMEOUT_S:g} s: {word}"
                return
            time.sleep(0.05)
        old = run.agents[self.vehicle]
        run.processes.kill(old)  # SIGKILL to its process group
        self.killed_at = time.monotonic()
        heard_before = agent.last_heartbeat
        run.agents[self.vehicle] = run.processes.restart(old)
        while time.monotonic() < self.killed_at + BACK_TIMEOUT_S:
            self._watch_vehicle(run)
            agent = self._agent(run)
            if agent is not None and agent.last_heartbeat > heard_before:
                self.back_after_s = time.monotonic() - self.killed_at
                return
            time.sleep(0.05)
        self.error = f"restarted agent not heard within {BACK_TIMEOUT_S:g} s"


@pytest.mark.slow(expected_s=35)
def test_an_agent_killed_mid_dock_restarts_rejoins_and_docks_once(tmp_path: Path) -> None:
    shape = tmp_path / "two.txt"
    shape.write_text("##\n")
    killer = MidDockKiller()
    wall0 = time.monotonic()
    report, runs = run_test_demo(tmp_path, str(shape), hook=killer)
    wall = time.monotonic() - wall0
    assert killer.thread is not None
    killer.thread.join(5.0)
    assert killer.error is None, killer.error
    assert killer.dock_state in MID_DOCK and killer.back_after_s is not None
    print(f"killed in {killer.dock_state.name}, heard again after {killer.back_after_s:.1f} s "
          f"(lowest {killer.lowest_while_dead_m} m meanwhile), run {wall:.0f} s")  # fmt: skip
    # Its vehicle stayed in the air, held by the autopilot, while its agent was dead.
    assert killer.lowest_while_dead_m is not None and killer.lowest_while_dead_m > 1.0
    assert killer.landed_states_while_dead == {mavutil.mavlink.MAV_LANDED_STATE_IN_AIR}
    vid = killer.vehicle
    assert report["success"], report["message"]
    assert report["failures"] == []
    assert report["final_structure_matches"] is True
    (dock,) = report["dockings"]  # the simulator's snaps: one, not repeated
    assert dock["lateral_error_mm"] <= 10.0 and dock["yaw_error_deg"] <= 2.0
    events = read_events(tmp_path / "events.jsonl").events
    (rejoin,) = [e for e in events if e.get("what") == "rejoin"]
    assert rejoin["vehicle"] == vid and rejoin["from_step"] == 1
    uploads = [e for e in events if e["kind"] == "upload" and e["vehicle"] == vid]
    assert [u.get("rejoin", False) for u in uploads] == [False, True]
    assert all(u["ok"] for u in uploads)
    # It died in its DOCK: the DOCK again, from where its vehicle held (no STAGE, no TAKEOFF).
    assert rejoin["from_dock"] is True
    assert uploads[1]["items"] == 1 < uploads[0]["items"]
    assert not any(e["kind"] == "failure" for e in events)
    awaited = [e for e in events if e.get("what") == "await_restart"]
    assert all(e["vehicle"] == vid for e in awaited)
    if killer.back_after_s > SILENT_AFTER_S + 1.0:  # it was silent past the 3 s rule: waited
        assert awaited
    assert [e["step"] for e in events if e["kind"] == "step_complete"] == [0, 1]
    (run,) = runs
    restarted = run.agents[vid]
    assert "-restart1" in restarted.name
    assert "Traceback" not in restarted.log_path.read_text(errors="replace")
