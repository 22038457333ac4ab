"""End to end: modquad-sitl + one modquad-agent per vehicle + the ground station (gcs/demo.py),
real processes, real UDP MAVLink and Zenoh on free ports. Docking is by each agent's camera
only; the results are checked against the simulator's truth (report.json from its Zenoh world
and dock events). The flights run the simulator at `--speed max` (FLIGHT_SPEED, paced): the paper's
T, the square by each algorithm and the spare replacing a killed agent, each 1-2 minutes on
one worker. The fault and Ctrl-C runs need no successful dock."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from pymavlink import mavutil

from gcs.demo import DemoRun
from gcs.events import read_events
from tests.support.demo import run_test_demo

pytestmark = pytest.mark.slow
# The camera flights run one after another on one worker (`--dist loadgroup`, pyproject): side
# by side on two cores each starved the others' cameras, and late frames cost searches.
camera_flight = pytest.mark.xdist_group("camera_flights")


def _assert_assembled(report: dict, n: int) -> None:
    assert report["success"], report["message"]
    assert report["final_structure_matches"] is True
    assert report["n"] == n and len(report["final_cells"]) == n
    assert len(report["dockings"]) == n - 1  # one snap per dock action, from the sim's events
    for dock in report["dockings"]:
        assert dock["lateral_error_mm"] <= 10.0 and dock["yaw_error_deg"] <= 2.0
    assert report["failures"] == []


@camera_flight
@pytest.mark.slow(expected_s=70)
@pytest.mark.timeout(900)  # a busy machine slows the flight; the steps have their own budget
def test_t5_assembles_by_local_vision(tmp_path: Path) -> None:
    """The paper's experiment: five modules assemble a T, each dock closed by camera."""
    report, _ = run_test_demo(tmp_path, "t5")
    _assert_assembled(report, 5)
    assert report["docking_steps"] == 3
    assert sorted({d["step"] for d in report["dockings"]}) == [1, 2, 3]
    events = read_events(tmp_path / "events.jsonl").events
    kinds = {e["kind"] for e in events}
    assert {"decision", "upload", "phase_change", "phase", "mission_end"} <= kinds
    assert [e["step"] for e in events if e["kind"] == "step_complete"] == [0, 1, 2, 3]
    log = mavutil.mavlink_connection(str(tmp_path / "run.tlog"))
    types = set()
    while (msg := log.recv_match()) is not None:
        types.add(msg.get_type())
    assert {"MISSION_ITEM_INT", "MISSION_ACK", "COMMAND_LONG", "HEARTBEAT"} <= types
    assert (tmp_path / "plan.png").stat().st_size > 0
    assert (tmp_path / "connections.png").stat().st_size > 0


@camera_flight
@pytest.mark.slow(expected_s=100)
@pytest.mark.timeout(900)
@pytest.mark.parametrize("algorithm", ["steps", "distance"])
def test_square3_assembles(tmp_path: Path, algorithm: str) -> None:
    report, _ = run_test_demo(tmp_path, "square3", algorithm=algorithm)
    _assert_assembled(report, 9)
    assert report["algorithm"] == algorithm
    if algorithm == "distance":  # scattered starts (gcs/demo.py start_layout), flown from there
        (staging,) = [
            e for e in read_events(tmp_path / "events.jsonl").events if e.get("what") == "staging"
        ]
        assert staging["at"] == "starts", staging["why"]
        # Flown (simulator truth) is the plan's straight flights plus each dock's stand-off
        # approach, GPS error and searches: 166-216 m for 108-118 m planned in 6 runs
        # (benchmarks/results/demo.md), so no bound on their ratio is asserted here.
        assert report["total_distance_m"] > report["planned_distance_m"] > 0


@camera_flight
@pytest.mark.slow(expected_s=80)
@pytest.mark.timeout(900)
def test_square3_assembles_with_several_dockers_per_step(tmp_path: Path) -> None:
    """The multi plan: two and three parts dock into one waiting part at once (2 steps, not
    4), each docker from its own side, every dock closed by its camera."""
    report, _ = run_test_demo(tmp_path, "square3", algorithm="multi")
    _assert_assembled(report, 9)  # 8 snaps, one per dock action
    assert report["algorithm"] == "multi" and report["docking_steps"] == 2
    assert {d["step"] for d in report["dockings"]} == {1, 2}  # each snap is a planned dock
    # Step 2: both rows slide along the right column's place, so the column holds at its hold
    # gap until they latched and the ground station cleared it (gcs/missions.py close-in
    # order); it latches last.
    step2 = sorted((d for d in report["dockings"] if d["step"] == 2), key=lambda d: d["time_s"])
    assert len(step2) == 3 and len(step2[-1]["docking"]) == 3, step2
    events = read_events(tmp_path / "events.jsonl").events
    (clear,) = [e for e in events if e.get("what") == "clear_to_close"]
    assert clear["step"] == 2 and len(clear["after"]) == 2, clear
    # A snap no longer strikes a docker closing in beside it (it once knocked one from 1.4 to
    # 11.7 mm, benchmarks/results/multi_flight.md): within the magnets' window with room.
    assert all(d["lateral_error_mm"] <= 8.0 for d in report["dockings"])


def _kill_module(module: int, at_step: int):
    def hook(run: DemoRun, k: int) -> None:
        assembly = run.assembly
        assert assembly is not None
        if k == at_step and not getattr(hook, "done", False):
            hook.done = True  # type: ignore[attr-defined]
            vehicle = assembly.state.assignment[module]
            run.processes.kill(run.agents[vehicle])

    return hook


@camera_flight
@pytest.mark.slow(expected_s=80)
@pytest.mark.timeout(900)
def test_a_spare_replaces_a_killed_agent(tmp_path: Path) -> None:
    # Module 3 of t5 stays alone until the last step: killed at step 1, a spare takes over.
    report, _ = run_test_demo(tmp_path, "t5", hook=_kill_module(3, 1), spares=1)
    assert report["success"], report["message"]
    (failure,) = report["failures"]
    assert failure["module"] == 3 and "silent" in failure["reason"]
    assert failure["replaced_by"] is not None and failure["replaced_by"] != failure["vehicle"]
    assert report["assignment"]["3"] == failure["replaced_by"]
    assert report["final_structure_matches"] is True


@pytest.mark.flight
@pytest.mark.timeout(900)
def test_a_spare_replaces_an_agent_killed_while_a_neighbour_closes_its_dock(
    tmp_path: Path,
) -> None:
    """Killed 0.7 s into step 1, module 3's silence holds everyone 3 s later, as step 1's docks
    close: each dock is then made before the hold, caught by the magnets during it, or
    stopped in its DOCK, and the assembly must complete whichever it is. Opt-in (a minute on the flights' worker); the
    agent's side is tested in test_unplanned_dock.py, the re-plan's in test_missions.py."""
    killed = threading.Event()

    def hook(run: DemoRun, k: int) -> None:
        if k == 1 and not killed.is_set():
            killed.set()
            vehicle = run.assembly.state.assignment[3]  # type: ignore[union-attr]
            threading.Timer(0.7, run.processes.kill, [run.agents[vehicle]]).start()

    report, _ = run_test_demo(tmp_path, "t5", hook=hook, spares=1)
    assert report["success"], report["message"]
    assert report["final_structure_matches"] is True
    (failure,) = report["failures"]
    assert failure["module"] == 3 and failure["replaced_by"] is not None


@pytest.mark.slow(expected_s=40)
def test_without_a_spare_everything_holds_and_the_failure_is_reported(tmp_path: Path) -> None:
    report, _ = run_test_demo(tmp_path, "t5", hook=_kill_module(3, 1))
    assert not report["success"]
    (failure,) = report["failures"]
    assert failure["module"] == 3 and failure["replaced_by"] is None
    assert "holds" in report["message"] and "modquad-gcs abort" in report["message"]
    events = read_events(tmp_path / "events.jsonl").events
    failed_at = next(e["t"] for e in events if e["kind"] == "failure")
    held = {
        e["sysid"]
        for e in events
        if e["kind"] == "phase" and e["t"] > failed_at and e["detail"].startswith("HELD")
    }
    alive = set(report["assignment"].values()) - {failure["vehicle"]}
    assert held == alive


@pytest.mark.slow(expected_s=26)
def test_ctrl_c_during_assemble_holds_then_lands_every_vehicle(tmp_path: Path) -> None:
    """`modquad-gcs assemble` as its own process against a running simulator and agents."""
    import signal
    import sys
    import time

    from gcs.demo import Processes, agent_command, sitl_command
    from gcs.report import WorldObserver
    from tests.support.ports import free_tcp_port, free_udp_block, free_udp_port
    from tests.support.sitl import start_sitl

    n = 5
    processes = Processes(tmp_path)
    observer = None
    try:
        gcs_port, base = free_udp_port(), free_udp_block(n)
        zenoh = f"tcp/127.0.0.1:{free_tcp_port()}"
        start_sitl(processes, sitl_command(n, base, gcs_port, zenoh))
        observer = WorldObserver(zenoh)
        for i in range(1, n + 1):
            processes.start(f"agent{i}", agent_command(i, base, gcs_port, zenoh))
        events = tmp_path / "events.jsonl"
        gcs = processes.start(
            "assemble",
            [
                sys.executable,
                "-m",
                "gcs.cli",
                "assemble",
                "t5",
                "--link",
                f"udpin:127.0.0.1:{gcs_port}",
                "--events",
                str(events),
            ],
        )
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # staged: every module flying at its place
            if events.exists() and '"step_complete","step":0' in events.read_text():
                break
            assert gcs.process.poll() is None, gcs.log_path.read_text()
            time.sleep(0.5)
        else:
            pytest.fail("staging did not complete within 120 s")
        snap = observer.latest()
        assert snap is not None and not set(snap.extra.get("landed", [])) & set(range(1, n + 1))
        gcs.process.send_signal(signal.SIGINT)
        assert gcs.process.wait(30) in (1, 130)
        assert "Traceback" not in gcs.log_path.read_text()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            snap = observer.latest()
            if snap is not None and set(range(1, n + 1)) <= set(snap.extra.get("landed", [])):
                break
            time.sleep(0.5)
        else:
            pytest.fail(f"not every vehicle landed: {observer.latest().extra.get('landed')}")
        log = read_events(events).events
        assert any(e["kind"] == "abort" for e in log)
    finally:
        if observer is not None:
            observer.close()
        processes.stop()
