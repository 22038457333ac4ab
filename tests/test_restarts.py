"""Crashes and restarts: the run's event log and `modquad-gcs resume`, a restarted agent
rejoining, over real processes (modquad-sitl, modquad-agent, modquad-gcs) and real UDP.

Camera docks take minutes and are not yet reliable in the simulator, so the default-suite tests
use the smallest runs that show the behaviour without a dock: one module staging and landing
(`--land`) for the ground station's kill -9 and resume, two modules for an agent's kill -9 and
restart (it rejoins with the phases of the docking step, its staging not repeated; without a
camera its dock then fails, which ends the run). The resume of a run with a dock made is the
`flight` test at the end. A vehicle whose link dies (agent killed, silent > 3 s) is marked
failed while the others hold: tests/test_assembly_e2e.py
::test_without_a_spare_everything_holds_and_the_failure_is_reported covers it.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from gcs.assembly import Assembly, AssemblyOptions
from gcs.demo import Child, Processes, sitl_command
from gcs.events import read_events
from gcs.fleet import FleetSession
from gcs.mission_upload import AgentLink
from gcs.missions import MissionSet, build_missions
from gcs.recovery import remaining_mission
from gcs.run_log import SavedRun, record_missions
from onboard.interfaces.phases import NO_SEQ, AgentStatus, ModeWord, PhaseKind
from planner.api import make_plan
from planner.shapes import load_shape, parse_shape
from tests.support.ports import free_tcp_port, free_udp_block, free_udp_port
from tests.support.run_logs import ORIGIN, logged_run
from tests.support.sitl import start_sitl

# ---------------------------------------------------------------- the log -> where to go on


def _word(seq: int, status: AgentStatus) -> ModeWord:
    from onboard.interfaces.phases import DockState

    return ModeWord(seq, 0, status, DockState.IDLE)


def test_resume_point_leaves_out_the_docks_made_and_repeats_nothing_done(tmp_path: Path) -> None:
    assembly, _missions, path = logged_run(tmp_path, "####")  # 4 in a line: 2 steps
    plan = assembly.state.plan
    assert plan is not None and len(plan.steps) == 2
    log = assembly.log
    log("step_complete", step=0, plan_step=0, seconds=1.0)
    log("step_complete", step=1, plan_step=1, seconds=1.0)  # both docks of step 1 made
    (second,) = plan.steps[1].actions
    master = second.docking_master
    assert assembly.events is not None
    assembly.events.close()
    saved = SavedRun.from_log(path)
    assert saved.step_in_progress() == 2
    # Nobody reports the step-2 dock done: go on from plan step 2, nothing restaged.
    point = saved.resume_point({})
    assert point.first_step == 2 and point.done == set() and point.restage == set()
    assert {(1, 0), (1, 1)} <= point.all_done
    # The docking master of step 2 reports it done (after the ground station died): all made.
    vid = saved.assignment[master]
    last = saved.missions[vid].steps[2][1]
    point = saved.resume_point({vid: _word(last, AgentStatus.DONE)})
    assert point.first_step == 3 and (2, 0) in point.all_done
    # A restarted agent (IDLE, no mission) proves nothing.
    point = saved.resume_point({vid: _word(NO_SEQ, AgentStatus.IDLE)})
    assert point.first_step == 2


def test_resume_point_within_a_step_keeps_the_docks_already_reported(tmp_path: Path) -> None:
    assembly, _missions, path = logged_run(tmp_path, "####")
    plan = assembly.state.plan
    assert plan is not None
    first, other = plan.steps[0].actions
    log = assembly.log
    log("step_complete", step=0, plan_step=0, seconds=1.0)
    log("phase_change", step=1, plan_step=1, modules=4)
    log("step_done", step=1, plan_step=1, vehicle=10 + first.docking_master,
        module=first.docking_master, role="dock")  # fmt: skip
    assert assembly.events is not None
    assembly.events.close()
    saved = SavedRun.from_log(path)
    point = saved.resume_point({})
    assert point.first_step == 1 and point.done == {(1, 0)}
    # The resumed missions hold the modules of the dock made and dock only the other pair.
    from gcs.missions import resume_missions

    previous = MissionSet({}, saved.staging, saved.origin, saved.config, saved.first_step)
    resumed = resume_missions(plan, saved.assignment, saved.origin, previous, 1, point.done, set())
    assert resumed.missions[first.docking_master].roles[1] in ("hold", "ride")
    assert resumed.missions[other.docking_master].roles[1] == "dock"
    assert all(m.roles[0] == "hold" for m in resumed.missions.values())  # no new staging
    kinds = [p.kind for p in resumed.missions[first.docking_master].phases]
    assert PhaseKind.TAKEOFF not in kinds and PhaseKind.STAGE not in kinds


def test_resume_point_during_staging_restages_only_the_unstaged(tmp_path: Path) -> None:
    assembly, missions, path = logged_run(tmp_path, "##")
    log = assembly.log
    log("phase_change", step=0, plan_step=0, modules=2)
    staged = missions.missions[1].vehicle
    log("step_done", step=0, plan_step=0, vehicle=staged, module=1, role="stage")
    assert assembly.events is not None
    assembly.events.close()
    point = SavedRun.from_log(path).resume_point({})
    assert point.first_step == 1 and point.restage == {2}


def test_resume_point_goes_on_from_the_dock_a_docker_was_held_in(tmp_path: Path) -> None:
    from gcs.missions import resume_missions
    from onboard.interfaces.phases import Dock, DockState

    assembly, missions, path = logged_run(tmp_path, "####")  # step 1: two docks
    plan = assembly.state.plan
    assert plan is not None
    held, staging = (a.docking_master for a in plan.steps[0].actions)
    assembly.log("step_complete", step=0, plan_step=0, seconds=1.0)
    assembly.log("phase_change", step=1, plan_step=1, modules=4)
    assert assembly.events is not None
    assembly.events.close()
    saved = SavedRun.from_log(path)

    def word(module: int, kind: PhaseKind) -> ModeWord:
        mission = missions.missions[module]
        first, last = mission.steps[1]
        seq = next(n for n in range(first, last + 1) if mission.phases[n].kind == kind)
        return ModeWord(seq, kind, AgentStatus.HELD, DockState.ALIGN)

    vid = saved.assignment
    words = {vid[held]: word(held, PhaseKind.DOCK), vid[staging]: word(staging, PhaseKind.STAGE)}
    point = saved.resume_point(words)
    assert point.first_step == 1 and point.done == set() and point.from_dock == {(1, 0)}
    previous = MissionSet({}, saved.staging, saved.origin, saved.config, saved.first_step)
    resumed = resume_missions(
        plan, saved.assignment, saved.origin, previous, 1, point.done, set(), point.from_dock
    )

    def kinds(module: int) -> list[PhaseKind]:
        mission = resumed.missions[module]
        first, last = mission.steps[1]
        return [p.kind for p in mission.phases[first : last + 1]]

    assert PhaseKind.STAGE not in kinds(held) and kinds(held)[-1] == PhaseKind.DOCK
    assert PhaseKind.STAGE in kinds(staging)  # held while staging: stages again
    dock = resumed.missions[held].phases[resumed.missions[held].steps[1][0]]
    assert isinstance(dock, Dock) and dock.barrier
    # A docker held in its STAGE, or one whose dock is already made, is not resumed in a DOCK.
    assert saved.resume_point({vid[held]: word(held, PhaseKind.STAGE)}).from_dock == set()
    last = missions.missions[held].steps[1][1]
    made = {vid[held]: ModeWord(last, PhaseKind.DOCK, AgentStatus.DONE, DockState.DOCKED)}
    assert saved.resume_point(made).from_dock == set()


def test_a_replacement_in_the_log_changes_the_assignment(tmp_path: Path) -> None:
    assembly, _missions, path = logged_run(tmp_path, "##")
    assembly.state.assignment[2] = 99
    assembly.state.missions = build_missions(
        assembly.state.plan, assembly.state.assignment, ORIGIN, (0.0, 0.0)
    )  # type: ignore[arg-type]
    record_missions(assembly.context)
    assert assembly.events is not None
    assembly.events.close()
    saved = SavedRun.from_log(path)
    assert saved.assignment == {1: 11, 2: 99} and 99 in saved.missions


def test_a_second_resume_knows_the_docks_the_first_one_found(tmp_path: Path) -> None:
    """Docks only the agents had reported (the log never saw them) are in the first resume's
    record, so a crash of the resumed run does not lose them."""
    assembly, _missions, path = logged_run(tmp_path, "####")
    plan = assembly.state.plan
    assert plan is not None
    assembly.log("decision", what="resume_point", first_step=2, done=[[1, 0], [1, 1]],
                 restage=[], docks_done=2)  # fmt: skip
    from gcs.missions import resume_missions

    assembly.state.missions = resume_missions(
        plan, assembly.state.assignment, ORIGIN, _missions, 2, set(), set()
    )
    record_missions(assembly.context)
    assert assembly.events is not None
    assembly.events.close()
    point = SavedRun.from_log(path).resume_point({})
    assert point.first_step == 2 and {(1, 0), (1, 1)} <= point.all_done


def test_only_this_runs_events_count(tmp_path: Path) -> None:
    """After the run's end, another run's mission sets (a reconfiguration in the same log) are
    not taken for this one's; a resume of this run reopens it."""
    assembly, _missions, path = logged_run(tmp_path, "##")
    assembly.log("mission_end", success=False, message="module 2 failed")
    assembly.state.assignment = {1: 50, 2: 51}
    assembly.state.missions = build_missions(
        assembly.state.plan, assembly.state.assignment, ORIGIN, (0.0, 0.0)
    )  # type: ignore[arg-type]
    record_missions(assembly.context)  # not this run's
    assert assembly.events is not None
    saved = SavedRun.from_events(read_events(path).events)
    assert set(saved.missions) == {11, 12} and saved.ended == "module 2 failed"
    assembly.log("decision", what="resume", log=str(path))
    record_missions(assembly.context)
    assembly.events.close()
    saved = SavedRun.from_log(path)
    assert set(saved.missions) == {50, 51} and not saved.closed


def test_the_records_resume_reads_are_fsynced_as_they_happen(tmp_path: Path) -> None:
    from gcs.events import DURABLE_KINDS

    assert {"mission_start", "missions", "phase_change", "step_done", "step_complete"} <= (
        DURABLE_KINDS
    )


def test_remaining_mission_is_renumbered_from_the_step() -> None:
    plan = make_plan(load_shape("t5"), "steps")
    missions = build_missions(plan, {m.id: m.id for m in plan.modules}, ORIGIN, (0.0, 0.0))
    mission = missions.missions[1]
    rest = remaining_mission(mission, 2)
    offset = mission.steps[2][0]
    assert rest.phases == mission.phases[offset:]
    assert min(rest.steps) == 2 and rest.steps[2][0] == 0
    assert all(
        rest.steps[k] == (a - offset, b - offset) for k, (a, b) in mission.steps.items() if k >= 2
    )
    assert rest.phases[0].barrier  # waits for the ground station's start


def test_an_agent_that_died_in_its_dock_gets_its_phases_from_the_dock() -> None:
    from onboard.interfaces.phases import AgentStatus, Dock, DockState, ModeWord, PhaseKind

    plan = make_plan(load_shape("t5"), "steps")
    missions = build_missions(plan, {m.id: m.id for m in plan.modules}, ORIGIN, (0.0, 0.0))
    docker = plan.steps[0].actions[0].docking_master
    mission = missions.missions[docker]
    first, final = mission.steps[1]
    dock_seq = next(n for n in range(first, final + 1) if isinstance(mission.phases[n], Dock))
    assert dock_seq > first  # it stages first
    rest = remaining_mission(mission, 1, dock_seq)
    assert isinstance(rest.phases[0], Dock) and rest.phases[0].barrier
    assert rest.phases[1:] == mission.phases[dock_seq + 1 :]
    assert rest.steps[1] == (0, final - dock_seq)
    assert rest.steps[2] == tuple(n - dock_seq for n in mission.steps[2])

    assembly = Assembly(None, None, AssemblyOptions(shape=load_shape("t5")))  # type: ignore[arg-type]
    assembly.uploader.uploaded_at[docker] = 10.0

    def heard(seq: int, kind: PhaseKind, status: AgentStatus, at: float = 11.0) -> int | None:
        assembly.rejoin.last_word[docker] = (ModeWord(seq, kind, status, DockState.ALIGN), at)
        return assembly.rejoin.died_in_dock(mission, 1)

    assert heard(dock_seq, PhaseKind.DOCK, AgentStatus.RUNNING) == dock_seq
    assert heard(dock_seq, PhaseKind.DOCK, AgentStatus.HELD) == dock_seq
    assert heard(first, PhaseKind.STAGE, AgentStatus.RUNNING) is None  # stages again
    assert heard(dock_seq, PhaseKind.DOCK, AgentStatus.FAILED) is None  # a failed dock
    assert heard(dock_seq, PhaseKind.DOCK, AgentStatus.RUNNING, at=9.0) is None  # older mission


@pytest.mark.parametrize(
    "content",
    ["", '{"t":1,"kind":"decision"}\n', '{"t":1,"kind":"mission_start","plan":{}}\n', "\x00\xff"],
)
def test_resume_refuses_a_log_it_cannot_use_with_one_line(tmp_path: Path, content: str) -> None:
    from tests.support.cli import run_main

    path = tmp_path / "events.jsonl"
    path.write_text(content, errors="surrogateescape")
    done = run_main("resume", str(path))
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr


# ---------------------------------------------------------------- real processes


@dataclass
class Fleet:
    processes: Processes
    gcs_port: int
    base: int
    zenoh: str
    agent_args: list[str]
    agents: dict[int, Child]

    def agent_command(self, vid: int) -> list[str]:
        return [
            *(sys.executable, "-m", "onboard.agent", "--id", str(vid)),
            *("--autopilot", f"udpin://127.0.0.1:{self.base + vid}"),
            *("--gcs", f"udpout:127.0.0.1:{self.gcs_port}", "--zenoh", self.zenoh),
            *self.agent_args,
        ]

    def start_agent(self, vid: int) -> Child:
        self.agents[vid] = self.processes.start(
            f"agent{vid}-{time.monotonic_ns()}", self.agent_command(vid)
        )
        return self.agents[vid]


@contextlib.contextmanager
def fleet(tmp_path: Path, n: int, gcs_port: int, agent_args: list[str]) -> Iterator[Fleet]:
    """modquad-sitl and one agent per vehicle (no camera: no dock can be flown)."""
    (tmp_path / "logs").mkdir(exist_ok=True)
    processes = Processes(tmp_path / "logs")
    try:
        base = free_udp_block(n)
        zenoh = f"tcp/127.0.0.1:{free_tcp_port()}"
        start_sitl(processes, sitl_command(n, base, gcs_port, zenoh))
        f = Fleet(processes, gcs_port, base, zenoh, agent_args, {})
        for vid in range(1, n + 1):
            f.start_agent(vid)
        yield f
    finally:
        processes.stop()


def _wait_for(condition: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {timeout:g} s")
        time.sleep(0.2)


def _events(path: Path) -> list[dict[str, Any]]:
    return read_events(path).events if path.exists() else []


def _gcs(*args: str) -> list[str]:
    return [sys.executable, "-m", "gcs.cli", *args]


class AgentStates:
    """The agents' own state reports on Zenoh (modquad/agent/<id>/state)."""

    def __init__(self, endpoint: str) -> None:
        from onboard.interfaces.zenoh_session import open_session

        self.session: Any = open_session(connect=[endpoint], mode="client")
        self.latest: dict[int, dict[str, Any]] = {}
        self._sub = self.session.declare_subscriber("modquad/agent/*/state", self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        data = json.loads(sample.payload.to_bytes())
        self.latest[int(data["id"])] = data

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@pytest.mark.slow(expected_s=20)
def test_ground_station_killed_then_resume_finishes_without_repeating(tmp_path: Path) -> None:
    """`modquad-gcs assemble --land` of one module hangs (SIGSTOP) while staging, the agent
    finishes staging on its own, then the ground station is killed -9: nothing in the log says
    staging ended, the agent's own report does. `resume` holds, reads it, does not stage again
    and finishes the run (the landing step)."""
    shape = tmp_path / "one.txt"
    shape.write_text("#\n")
    events = tmp_path / "events.jsonl"
    port = free_udp_port()
    link = f"udpin:127.0.0.1:{port}"
    # A long failsafe timeout: the agent must finish staging while its ground station hangs.
    with fleet(tmp_path, 1, port, ["--gcs-loss-timeout", "120"]) as f:
        states = AgentStates(f.zenoh)
        try:
            gcs = f.processes.start("assemble", _gcs("assemble", str(shape), "--link", link,
                                                     "--events", str(events), "--land"))  # fmt: skip
            _wait_for(
                lambda: (
                    states.latest.get(1, {}).get("status") == "RUNNING"
                    or gcs.process.poll() is not None
                ),
                90.0,
                "staging started",
            )
            assert gcs.process.poll() is None, gcs.log_path.read_text()
            os.killpg(gcs.process.pid, signal.SIGSTOP)
            _wait_for(lambda: states.latest[1]["status"] == "WAITING", 90.0, "staged")
            stuck_at = states.latest[1]["seq"]
            f.processes.kill(gcs)  # kill -9
        finally:
            states.close()
        before = _events(events)
        assert [e["step"] for e in before if e["kind"] == "phase_change"] == [0]
        assert not any(e["kind"] in ("step_done", "step_complete", "mission_end") for e in before)
        resumed = f.processes.start("resume", _gcs("resume", str(events), "--link", link))
        assert resumed.process.wait(120) == 0, resumed.log_path.read_text()
    after = _events(events)[len(before) :]
    assert stuck_at == 3  # WAITING at the landing barrier: its staging phases 0-2 done
    (point,) = [e for e in after if e.get("what") == "resume_point"]
    assert point["restage"] == [] and point["first_step"] == 1
    (missions,) = [e for e in after if e["kind"] == "missions"]
    (mission,) = missions["missions"].values()
    assert mission["roles"] == {"0": "hold", "1": "land"}  # no takeoff, no staging again
    assert mission["items"] == 2
    assert [e["step"] for e in after if e["kind"] == "step_complete"] == [0, 1]
    assert after[-1]["kind"] == "mission_end" and after[-1]["success"] is True


@pytest.mark.slow(expected_s=26)
def test_an_agent_killed_and_restarted_rejoins_with_its_remaining_phases(tmp_path: Path) -> None:
    """Two modules; the docking master's agent is killed -9 as the docking step starts and
    started again: the ground station re-uploads the phases of that step on (not the takeoff
    and staging it had done), and it flies them; without a camera the dock then fails."""
    shape = parse_shape("##\n", "two", "two")
    events_path = tmp_path / "events.jsonl"
    session = FleetSession.open(["udpin:127.0.0.1:0"], None, str(events_path))
    agents = AgentLink(session)
    port = session.hub.links[0].address[1]
    try:
        with fleet(tmp_path, 2, port, []) as f:
            session.start()
            options = AssemblyOptions(shape=shape, silent_after_s=20.0, wait_timeout_s=60.0,
                                      step_timeout_s=90.0)  # fmt: skip
            assembly = Assembly(session, agents, options, session.events)
            restarted: list[int] = []

            def on_step(k: int) -> None:
                if k == 1 and not restarted:
                    plan = assembly.state.plan
                    assert plan is not None
                    master = plan.steps[0].actions[0].docking_master
                    vid = assembly.state.assignment[master]
                    f.processes.kill(f.agents[vid])
                    restarted.append(vid)
                    f.start_agent(vid)

            assembly.on_step = on_step
            result: list[Any] = []
            runner = threading.Thread(target=lambda: result.append(assembly.run()), daemon=True)
            runner.start()
            runner.join(240)
            if runner.is_alive():
                assembly.request_abort()
                runner.join(30)
                pytest.fail("the run did not end within 240 s")
    finally:
        agents.close()
        session.close()
    (vid,) = restarted
    log = read_events(events_path).events
    (rejoin,) = [e for e in log if e.get("what") == "rejoin"]
    assert rejoin["vehicle"] == vid and rejoin["from_step"] == 1
    uploads = [e for e in log if e["kind"] == "upload" and e["vehicle"] == vid]
    assert [u.get("rejoin", False) for u in uploads] == [False, True]
    assert all(u["ok"] for u in uploads)
    assert uploads[1]["items"] == 2 < uploads[0]["items"]  # STAGE + DOCK, no TAKEOFF
    state = result[0]
    # It flew what it was given, renumbered: phase 0 STAGE, phase 1 the DOCK, which fails
    # without a camera.
    (failure,) = state.failures
    assert failure.vehicle == vid and "phase 1 DOCK failed: no camera" in failure.reason


@pytest.mark.flight
def test_resume_after_a_dock_does_not_dock_again(tmp_path: Path) -> None:
    """Two modules by camera (minutes; camera docking not yet reliable): the ground station
    hangs (SIGSTOP) while the dock is flown and is killed -9 once it is made, so only the
    agents' reports know it; `resume` lands the structure without docking again."""
    shape = tmp_path / "two.txt"
    shape.write_text("##\n")
    events = tmp_path / "events.jsonl"
    port = free_udp_port()
    link = f"udpin:127.0.0.1:{port}"
    camera = ["--camera", "sim", "--gcs-loss-timeout", "300"]
    with fleet(tmp_path, 2, port, camera) as f:
        states = AgentStates(f.zenoh)
        try:
            gcs = f.processes.start("assemble", _gcs("assemble", str(shape), "--link", link,
                                                     "--events", str(events), "--land"))  # fmt: skip

            def docking() -> bool:
                return any(a.get("phase") == "DOCK" for a in states.latest.values())

            _wait_for(lambda: docking() or gcs.process.poll() is not None, 300.0, "docking")
            assert gcs.process.poll() is None, gcs.log_path.read_text()
            os.killpg(gcs.process.pid, signal.SIGSTOP)

            def settled() -> bool:
                status = [a["status"] for a in states.latest.values()]
                ok = all(s in ("WAITING", "PASSIVE") for s in status) and not docking()
                return ok or "FAILED" in status

            _wait_for(settled, 600.0, "the dock")
            assert not any(a["status"] == "FAILED" for a in states.latest.values())
            f.processes.kill(gcs)
        finally:
            states.close()
        before = _events(events)
        assert not any(e["kind"] == "step_complete" and e["step"] == 1 for e in before)
        resumed = f.processes.start("resume", _gcs("resume", str(events), "--link", link))
        assert resumed.process.wait(300) == 0, resumed.log_path.read_text()
    after = _events(events)[len(before) :]
    (point,) = [e for e in after if e.get("what") == "resume_point"]
    assert point["first_step"] == 2 and point["docks_done"] == 1
    (missions,) = [e for e in after if e["kind"] == "missions"]
    roles = [m["roles"] for m in missions["missions"].values()]
    assert all("dock" not in r.values() and "docked_into" not in r.values() for r in roles)
    assert after[-1]["kind"] == "mission_end" and after[-1]["success"] is True
