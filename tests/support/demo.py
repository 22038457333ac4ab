"""The whole demo (gcs/demo.py `run_demo`) in a test, with every output in the test's directory."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gcs.demo import DemoOptions, DemoRun, run_demo
from sitl_mock.sim import Options as SimOptions
from tests.support.sitl import FLIGHT_SPEED

# The assembly's own budget (per docking step) keeps a broken run from hanging the suite.
STEP_TIMEOUT_S = 240.0


def run_test_demo(
    tmp_path: Path, shape: str, hook: Any = None, **options: Any
) -> tuple[dict, list[DemoRun]]:
    """`run_demo` of `shape` at FLIGHT_SPEED, not recorded (unless `options` say otherwise) writing its report,
    plots, events, tlog and logs under `tmp_path`; `hook(run, k)` at each step. Checks that
    the report on disk is the one returned and that every process it started is gone."""
    runs: list[DemoRun] = []

    def on_step(run: DemoRun, k: int) -> None:
        if not runs:
            runs.append(run)
        if hook is not None:
            hook(run, k)

    demo_options = DemoOptions(
        shape=shape,
        report=str(tmp_path / "report.json"),
        plot=str(tmp_path / "plan.png"),
        connections_plot=str(tmp_path / "connections.png"),
        events=str(tmp_path / "events.jsonl"),
        tlog=str(tmp_path / "run.tlog"),
        step_timeout_s=STEP_TIMEOUT_S,
        log_dir=str(tmp_path / "logs"),
        **{"simulator": SimOptions(speed=FLIGHT_SPEED), "record": False, **options},
    )
    report = run_demo(demo_options, on_step=on_step, log=lambda line: None)
    assert json.loads((tmp_path / "report.json").read_text()) == report
    for run in runs:  # everything the demo started is gone
        assert run.sitl.process.poll() is not None
        assert all(a.process.poll() is not None for a in run.agents.values())
    return report, runs
