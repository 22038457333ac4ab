"""Paced flights (sitl_mock/pacing.py): docking agents that lag make the world wait for them, so
they dock as accurately as fast ones; a flight at 4x beside a busy core docks as accurately as
one at 1x alone."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sitl_mock.sensors import FRAME_DELAY_ENV
from sitl_mock.sim import Options as SimOptions
from tests.support.demo import run_test_demo
from tests.support.processes import busy_core

PAIR = "##\n"  # one dock: the smallest flight that docks by camera
# The pair's dock at 1x on a quiet machine: 0.1-1.9 mm in ten flights (seed 1); a docking loop
# that let its own-velocity model drift between velocity estimates gave 0.1-3.6 mm.
WITHIN_MM = 3.0


def _worst_mm(report: dict) -> float:
    return max(d["lateral_error_mm"] for d in report["dockings"])


def _pair(tmp_path: Path) -> str:
    shape = tmp_path / "pair.txt"
    shape.write_text(PAIR)
    return str(shape)


@pytest.mark.slow(expected_s=60)
@pytest.mark.timeout(600)
def test_a_lagging_docking_agent_makes_the_world_wait_and_docks_as_accurately(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every frame reaches the agents 0.1 s late in wall time (a slow onboard computer: 10
    frames a second at most, where the camera gives 30), at --speed max. Unpaced, the docking
    loop would see a third of its frames; paced, the world waits."""
    monkeypatch.setenv(FRAME_DELAY_ENV, "0.1")
    report, _ = run_test_demo(tmp_path, _pair(tmp_path), simulator=SimOptions(speed=math.inf))
    assert report["success"], report["message"]
    assert len(report["dockings"]) == 1
    assert _worst_mm(report) <= WITHIN_MM
    figures = report["simulator"]
    assert figures["speed_target"] == "max"
    assert figures["waited_s"] > 3.0  # the world stood for the slow camera
    assert figures["dropped"] == []  # slow is not dead: nobody was given up


@pytest.mark.slow(expected_s=80)
@pytest.mark.timeout(900)
def test_a_flight_at_4x_beside_a_busy_core_docks_as_accurately_as_at_1x_alone(
    tmp_path: Path,
) -> None:
    shape = _pair(tmp_path)
    (tmp_path / "alone").mkdir()
    (tmp_path / "busy").mkdir()
    alone, _ = run_test_demo(tmp_path / "alone", shape, simulator=SimOptions(speed=1.0, seed=1))
    with busy_core():
        busy, _ = run_test_demo(tmp_path / "busy", shape, simulator=SimOptions(speed=4.0, seed=1))
    assert alone["success"] and busy["success"], (alone["message"], busy["message"])
    assert busy["assignment"] == alone["assignment"]  # the same seeded plan and assignment
    assert _worst_mm(alone) <= WITHIN_MM
    assert _worst_mm(busy) <= max(WITHIN_MM, _worst_mm(alone) + 1.0)
