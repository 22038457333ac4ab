"""The 41-module hourglass, end to end (`modquad-gcs demo hourglass41`): simulator, 41 agents
hosted 8 per process (`--agents-per-process`, docs/ARCHITECTURE.md), the ground station.

In the default suite: about 240 s alone on the 2-core machine and 375-450 s beside the other
tests and the camera flights (it starts first, tests/conftest.py; at twice real time it took
longer, see benchmarks/results/demo.md, so it runs at real time). It fits since the simulated camera renders a crowd
in half the time and the docking agent searches a window around the tag
(benchmarks/results/demo.md has the runs).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gcs.demo import DemoOptions, DemoRun, default_agents_per_process, run_demo
from planner.shapes import load_shape

N = 41


@pytest.mark.slow(expected_s=260)
@pytest.mark.timeout(1800)
def test_hourglass41_assembles(tmp_path: Path) -> None:
    runs: list[DemoRun] = []
    options = DemoOptions(
        shape="hourglass41",
        report=str(tmp_path / "report.json"),
        log_dir=str(tmp_path / "logs"),
        agents_per_process=default_agents_per_process(N),
        record=False,  # the docking agents need every core (gcs/demo.py DemoOptions.record)
    )
    report = run_demo(options, on_step=lambda run, k: runs.append(run), log=lambda line: None)
    assert json.loads((tmp_path / "report.json").read_text()) == report
    assert report["success"], report["message"]
    assert report["n"] == N and report["final_structure_matches"] is True
    assert len(report["final_cells"]) == len(load_shape("hourglass41").cells) == N
    assert len(report["dockings"]) == N - 1  # every dock made by camera, from the sim's events
    assert all(d["lateral_error_mm"] <= 10.0 for d in report["dockings"])
    processes = {id(child) for child in runs[0].agents.values()}
    assert len(processes) == 6  # 41 agents in 6 processes
    for run in runs[:1]:  # everything the demo started is gone
        assert run.sitl.process.poll() is not None
        assert all(a.process.poll() is not None for a in run.agents.values())
