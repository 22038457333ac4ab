"""`modquad-gcs demo` as a user runs it: bad input is one line and exit 2; Ctrl-C (or SIGTERM)
in the middle of a run stops every process the demo started."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support.cli import run_gcs
from tests.support.processes import kill_demo

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["demo", "no-such-shape"], "no such shape"),
        (["demo", "t5", "--speed", "0"], "--speed"),
        (["demo", "t5", "--speed", "nan"], "--speed"),
        (["demo", "t5", "--speed", "maximum"], "--speed"),
        (["demo", "t5", "--pace-grace", "-1"], "--pace-grace"),
        (["demo", "t5", "--algorithm", "magic"], "invalid choice"),
        (["demo", "square10"], "camera tags name modules 1..97 only"),
        (["demo", "hourglass41", "--spares", "57"], "98 modules"),
        (["assemble", "t5", "--spares", "-1"], "--spares"),
        (["assemble", "t5", "--link", "udpin:999.1.1.1:5"], "udpin"),
        (["abort", "--listen", "-1"], "--listen"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args: list[str], needle: str) -> None:
    result = run_gcs(*args, timeout=30.0)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert "Traceback" not in result.stderr


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupting_the_demo_stops_every_process(tmp_path: Path, sig: signal.Signals) -> None:
    logs = tmp_path / "logs"
    demo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gcs.cli",
            "demo",
            "t5",
            "--logs",
            str(logs),
            "--report",
            str(tmp_path / "r.json"),
            "--plot",
            str(tmp_path / "p.png"),
            "--connections",
            str(tmp_path / "c.png"),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    pids_file = logs / "pids"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # simulator + 5 agents started
            if pids_file.exists() and len(pids_file.read_text().splitlines()) == 6:
                break
            assert demo.poll() is None, demo.communicate()
            time.sleep(0.2)
        else:
            pytest.fail("the demo did not start its processes within 60 s")
        pids = [int(line.split()[0]) for line in pids_file.read_text().splitlines()]
        assert all(_alive(pid) for pid in pids)
        time.sleep(3.0)  # let the agents come up and the ground station start planning
        demo.send_signal(sig)
        _out, err = demo.communicate(timeout=60)
    finally:
        if demo.poll() is None:
            kill_demo(demo, pids_file)
    assert demo.returncode in (1, 130), err
    assert "Traceback" not in err
    assert not [pid for pid in pids if _alive(pid)]


def test_assemble_without_vehicles_says_what_is_missing(tmp_path: Path) -> None:
    report = tmp_path / "report.json"
    result = run_gcs(
        "assemble",
        "t5",
        "--link",
        "udpin:127.0.0.1:0",
        "--wait",
        "1.5",
        "--report",
        str(report),
        timeout=30.0,
    )
    assert result.returncode == 1, result.stderr
    assert "only 0 of 5 vehicles" in result.stderr and "--gcs" in result.stderr
    import json

    data = json.loads(report.read_text())
    assert data["success"] is False and "only 0 of 5" in data["message"]


def test_report_reads_the_final_structure_from_true_poses() -> None:
    import math

    from gcs.assembly import AssemblyState
    from gcs.report import build_report, final_cells, same_shape
    from planner.api import make_plan
    from planner.shapes import load_shape
    from sitl_mock.bodies import ModulePose, WorldSnapshot

    plan = make_plan(load_shape("t5"), "steps")
    vehicle = {m.id: m.id + 10 for m in plan.modules}
    # The T built, turned by 90 degrees and shifted, as the simulator would report it.
    yaw = math.pi / 2
    poses = []
    for m in plan.modules:
        x, y = m.cell[0] * 0.5, m.cell[1] * 0.5
        poses.append(
            ModulePose(vehicle[m.id], 7 - y, 3 + x, 2.5, yaw + m.heading.yaw_deg * math.pi / 180)
        )
    snap = WorldSnapshot(t=42.0, modules=poses, structures=[sorted(vehicle.values())])
    cells = final_cells(snap, sorted(vehicle.values()))
    assert same_shape(cells, plan)
    broken = [list(c) for c in cells]
    broken[0][0] += 1
    assert not same_shape(broken, plan)

    class Observer:
        first_t = 10.0
        assembly_start = (12.0, 0.0)  # (world time, wall time) of the first step

        def latest(self) -> WorldSnapshot:
            return snap

        def docks(self) -> list:
            return [
                {
                    "ids": [11, 12],
                    "docking": 11,
                    "waiting": 12,
                    "lateral_mm": 3.2,
                    "vertical_mm": 1.0,
                    "yaw_error_deg": 0.4,
                    "t": 20.0,
                    "latched": [[11, "front", 12, "left"]],
                    "structure": [11, 12],
                }
            ]

        _lock = __import__("threading").Lock()
        events = ()  # no collisions

        def flown_m(self) -> dict[int, float]:
            return {11: 3.0, 12: 1.5, 99: 7.0}  # 99: not one of ours

    state = AssemblyState(plan=plan, assignment=vehicle, success=True, message="ok")
    report = build_report(state, "t5", Observer(), 12.5)  # type: ignore[arg-type]
    assert report["success"] and report["final_structure_matches"]
    assert report["sim_time_s"] == 32.0 and report["n"] == 5 and report["docking_steps"] == 3
    assert report["assembly_sim_time_s"] == 30.0  # from the first step's start
    assert report["total_distance_m"] == 4.5  # flown, not the plan's figure
    again = build_report(state, "t5", Observer(), 12.5, flown_before={11: 1.0})  # type: ignore[arg-type]
    assert again["total_distance_m"] == 3.5
    (dock,) = report["dockings"]
    assert dock["step"] == 1 and dock["lateral_error_mm"] == 3.2 and dock["time_s"] == 10.0
    assert sorted(dock["docking"] + dock["waiting"]) == [11, 12]


def test_the_odometer_counts_flight_legs_not_hovering_in_the_wind() -> None:
    import math

    from gcs.report import Odometer
    from sitl_mock.bodies import ModulePose, WorldSnapshot

    odometer = Odometer()
    for k in range(601):  # 10 s of 60 Hz snapshots
        t = k / 60
        flying = ModulePose(1, 0.6 * t, 0.8 * t, 2.5 + 0.1 * t, 0.0)  # 1 m/s, climbing
        jitter = 0.004 * math.sin(37 * t)
        hovering = ModulePose(2, 5 + jitter, -3 - jitter, 2.5, 0.0)
        odometer.update(WorldSnapshot(t=t, modules=[flying, hovering], structures=[[1], [2]]))
    assert odometer.flown_m[1] == pytest.approx(10.0, abs=0.06)  # horizontal: climb left out
    assert odometer.flown_m.get(2, 0.0) == 0.0


def test_progress_view_shows_steps_and_vehicles() -> None:
    from rich.console import Console

    from gcs.assembly import Assembly, AssemblyOptions, StepRecord
    from gcs.fleet import FleetSession
    from gcs.link import LinkHub
    from gcs.mission_upload import AgentLink
    from gcs.progress import view
    from planner.shapes import load_shape

    with LinkHub.open(["udpin:127.0.0.1:0"]) as hub:
        session = FleetSession(hub)
        agents = AgentLink(session)
        try:
            assembly = Assembly(session, agents, AssemblyOptions(shape=load_shape("t5")))
            s = assembly.state
            s.phase = "step 1"
            s.assignment = {1: 7, 2: 8}
            s.keys = {7: (0, 7), 8: (0, 8), 9: (0, 9)}
            s.steps = [StepRecord(0, 0.0, 12.0, 3, 3), StepRecord(1, 12.0, None, 1, 3)]
            console = Console(record=True, width=120)
            console.print(view(assembly))
            text = console.export_text()
        finally:
            agents.close()
    assert "assembly: step 1" in text
    assert "3/3" in text and "1/3" in text
    assert "spare" in text  # vehicle 9 has no module


def test_port_blocks_for_agents_lie_below_the_kernels_ephemeral_range() -> None:
    """The simulator binds its own sockets to port 0 before the agents bind their block: a
    block inside the ephemeral range lost a port to it (three hourglass41 runs died in step 0)."""
    from pathlib import Path

    from tests.support.ports import free_udp_block

    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    for _ in range(20):
        base = free_udp_block(41)
        assert base + 41 < low


def test_agents_run_at_a_lower_cpu_priority_than_the_simulator(tmp_path) -> None:
    """A starved simulator moves the world in bursts; starved agents only see fewer frames."""
    import os
    import sys

    from gcs.demo import AGENT_NICENESS, Processes

    processes = Processes(tmp_path)
    try:
        sleep = [sys.executable, "-c", "import time; time.sleep(30)"]
        agent = processes.start("agent", sleep, nicer_by=AGENT_NICENESS)
        sim = processes.start("sitl", sleep)
        own = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, sim.process.pid) == own
        assert os.getpriority(os.PRIO_PROCESS, agent.process.pid) == min(19, own + AGENT_NICENESS)
        processes.kill(agent)
        again = processes.restart(agent)  # a restarted agent keeps its place behind
        assert os.getpriority(os.PRIO_PROCESS, again.process.pid) == min(19, own + AGENT_NICENESS)
    finally:
        processes.stop()


def test_the_demo_gives_the_simulator_its_own_options_object() -> None:
    """The demo's world options are the simulator's (declared once, sitl_mock/sim.py), and the
    command line it starts the simulator with parses back into the same options."""
    from gcs.cli import build_parser
    from gcs.commands.demo import simulator_options
    from gcs.demo import start_layout
    from gcs.staging import StagingConfig
    from sitl_mock.sim import Options, parse_options

    args = build_parser().parse_args(
        ["demo", "t5", "--speed", "max", "--seed", "7", "--gps-noise", "0.25", "--no-wind",
         "--pace-grace", "2"]
    )  # fmt: skip
    world = simulator_options(args)
    assert world == Options(speed=math.inf, seed=7, gps_noise=0.25, no_wind=True, pace_grace=2.0)
    scattered = start_layout("distance", StagingConfig(), world)
    assert scattered.layout == "random" and scattered.seed == 7
    full = Options(vehicles=9, zenoh="tcp/127.0.0.1:7447", key="fleet.key", light=True)
    for options in (world, scattered, full):
        assert parse_options(options.argv()) == options
