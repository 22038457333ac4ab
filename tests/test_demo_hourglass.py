"""The 41-module hourglass, end to end (`modquad-gcs demo hourglass41`): simulator, 41 agents
hosted 8 per process (`--agents-per-process`, docs/ARCHITECTURE.md), the ground station.

At `--speed max`: the docking cameras pace the simulator's clock (sitl_mock/pacing.py), so the
sixteen docks of step 1 get every frame however busy the two cores are, and every dock snaps
well inside the magnets' 10 mm window (unpaced at real time, 13 of 40 snapped above 5 mm and 18
contacts did not snap: benchmarks/results/demo.md); staging runs at up to 4x. It starts first
(tests/conftest.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gcs.demo import DemoOptions, DemoRun, default_agents_per_process, run_demo
from planner.shapes import load_shape
from sitl_mock.sim import Options as SimOptions
from tests.support.sitl import FLIGHT_SPEED

N = 41


@pytest.mark.slow(expected_s=260)
@pytest.mark.timeout(1800)
@pytest.mark.parametrize(
    "algorithm",
    # multi: 4 steps, up to three parts into one waiting part (issue 22); opt-in, as the
    # suite's time has no room for a second hourglass (benchmarks/results/multi_flight.md)
    ["steps", pytest.param("multi", marks=pytest.mark.flight)],
)
def test_hourglass41_assembles(tmp_path: Path, algorithm: str) -> None:
    runs: list[DemoRun] = []
    options = DemoOptions(
        shape="hourglass41",
        algorithm=algorithm,
        simulator=SimOptions(speed=FLIGHT_SPEED),
        report=str(tmp_path / "report.json"),
        log_dir=str(tmp_path / "logs"),
        agents_per_process=default_agents_per_process(N),
        record=False,  # the docking agents need every core (gcs/demo.py DemoOptions.record)
    )
    report = run_demo(options, on_step=lambda run, k: runs.append(run), log=lambda line: None)
    assert json.loads((tmp_path / "report.json").read_text()) == report
    assert report["success"], report["message"]
    assert report["n"] == N and report["final_structure_matches"] is True
    assert report["docking_steps"] == {"steps": 6, "multi": 4}[algorithm]
    assert len(report["final_cells"]) == len(load_shape("hourglass41").cells) == N
    assert len(report["dockings"]) == N - 1  # every dock made by camera, from the sim's events
    # Paced, binary: p95 4.0 mm / worst 5.0 mm beside a loaded machine, p95 3.0 / worst 6.3 in
    # the suite under CI (load 17); unpaced at real time, 13 of 40 were above 5 mm. Multi,
    # seeds 0-3: p95 3.6-4.3 mm, worst 6.6 (a snap jolts the waiting part under a docker
    # closing in on another face; benchmarks/results/multi_flight.md).
    lateral = sorted(d["lateral_error_mm"] for d in report["dockings"])
    assert lateral[int(0.95 * len(lateral)) - 1] <= {"steps": 4.5, "multi": 5.5}[algorithm], lateral
    assert lateral[-1] <= 8.0, lateral
    processes = {id(child) for child in runs[0].agents.values()}
    assert len(processes) == 6  # 41 agents in 6 processes
    for run in runs[:1]:  # everything the demo started is gone
        assert run.sitl.process.poll() is not None
        assert all(a.process.poll() is not None for a in run.agents.values())
