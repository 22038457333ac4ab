"""Pacing benchmark: the same seeded demo at several speeds, alone and beside a busy core.

    python3 -m benchmarks.pacing [--shapes t5 square3] [--seeds 0 1 2 3 4]
                                 [--speeds 1 4 max] [--loads quiet busy] [--unpaced]

Each cell is `modquad-gcs demo SHAPE --seed S --speed V` end to end (real processes); `busy`
runs a pure-Python busy loop (one core's worth) beside it for the whole flight; agents are
grouped per process as the demo's command line groups them. Per cell over
its seeds: success, docks made, per-dock lateral error at the snap (p50, p95, max), the
assembly's simulated and wall time (from its first step: gcs/report.py) and real-time factor,
how long the world waited for docking cameras (sitl_mock/pacing.py), and how many of its
seeds flew the same flight as in the first cell: the same assignment of vehicles to modules
and the same docks (docking and waiting parts) in the same steps. `--unpaced` adds the
same cells with `--no-pacing` (the clock before pacing) for comparison. Prints the table and
writes benchmarks/results/pacing.md (text after its NOTES marker is kept).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks.tables import kept_notes, percentile
from gcs.demo import DemoOptions, default_agents_per_process, run_demo
from planner.shapes import load_shape
from sitl_mock.sim import Options as SimOptions
from sitl_mock.sim import speed_argument, speed_text
from tests.support.processes import busy_core

RESULTS = Path(__file__).resolve().parent / "results" / "pacing.md"
NOTES_MARKER = "<!-- NOTES: kept by benchmarks/pacing.py -->"


@dataclass
class Cell:
    shape: str
    speed: float
    load: str
    paced: bool
    runs: list[dict] = field(default_factory=list)
    same: list[bool] = field(default_factory=list)  # per run: the first cell's flight again

    def row(self) -> str:
        runs = self.runs
        lateral = sorted(d["lateral_error_mm"] for r in runs for d in r["dockings"])
        ok = sum(1 for r in runs if r["success"])
        docks = sum(len(r["dockings"]) for r in runs)
        expected = sum(r["n"] - 1 for r in runs)
        sims = [r["assembly_sim_time_s"] for r in runs if r["assembly_sim_time_s"] is not None]
        walls = [r["assembly_wall_time_s"] for r in runs if r["assembly_wall_time_s"] is not None]
        waited = [(r.get("simulator") or {}).get("waited_s") or 0.0 for r in runs]
        rtf = sum(sims) / sum(walls) if walls and sum(walls) > 0 else math.nan
        return (
            f"| {self.shape} | {speed_text(self.speed)} | {self.load} | "
            f"{'yes' if self.paced else 'no'} | {ok}/{len(runs)} | {docks}/{expected} | "
            f"{percentile(lateral, 50):.1f} | {percentile(lateral, 95):.1f} | "
            f"{max(lateral, default=math.nan):.1f} | {_mean(sims):.1f} | {_mean(walls):.1f} | "
            f"{rtf:.2f} | {_mean(waited):.1f} | {sum(self.same)}/{len(self.same)} |"
        )


def flight_of(report: dict) -> tuple:
    """What a seeded flight must repeat at any speed and load: the assignment of vehicles to
    modules and, step by step, which parts docked onto which (not the order within a step:
    parallel docks end in any order)."""
    docks = sorted(
        (d["step"], tuple(sorted(d["docking"])), tuple(sorted(d["waiting"])))
        for d in report["dockings"]
    )
    return tuple(sorted(report["assignment"].items())), tuple(docks)


def _mean(values: list[float]) -> float:
    return statistics.fmean(values) if values else math.nan


def one(shape: str, seed: int, speed: float, busy: bool, paced: bool) -> dict:
    with tempfile.TemporaryDirectory(prefix="pacing-bench-") as tmp, busy_core(busy):
        report = run_demo(
            DemoOptions(
                shape=shape,
                simulator=SimOptions(speed=speed, seed=seed, no_pacing=not paced),
                report=os.path.join(tmp, "report.json"),
                log_dir=os.path.join(tmp, "logs"),
                agents_per_process=default_agents_per_process(len(load_shape(shape))),
                record=False,
            ),
            log=lambda line: None,
        )
    return report


HEADER = (
    "| shape | speed | load | paced | success | docks | lateral p50 mm | p95 mm | max mm | "
    "assembly sim s | assembly wall s | rtf | waited s | same flight |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shapes", nargs="+", default=["t5", "square3"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--speeds", nargs="+", type=speed_argument, default=[1.0, 4.0, math.inf])
    p.add_argument("--loads", nargs="+", choices=("quiet", "busy"), default=["quiet", "busy"])
    p.add_argument("--unpaced", action="store_true", help="also run each cell with --no-pacing")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    cells = [
        Cell(shape, speed, load, paced)
        for shape in args.shapes
        for paced in ([True, False] if args.unpaced else [True])
        for load in args.loads
        for speed in args.speeds
    ]
    started = time.monotonic()
    print(HEADER, flush=True)
    runs_log: list[str] = []
    first_flight: dict[tuple[str, int], tuple] = {}  # (shape, seed) -> its first cell's flight
    for cell in cells:
        for seed in args.seeds:
            r = one(cell.shape, seed, cell.speed, cell.load == "busy", cell.paced)
            cell.runs.append(r)
            flight = flight_of(r)
            first = first_flight.setdefault((cell.shape, seed), flight)
            parts = zip(("assignment", "docks"), first, flight, strict=True)
            differs = [what for what, a, b in parts if a != b]
            cell.same.append(not differs)
            worst = max((d["lateral_error_mm"] for d in r["dockings"]), default=math.nan)
            runs_log.append(
                f"| {cell.shape} | {seed} | {speed_text(cell.speed)} | {cell.load} | "
                f"{'yes' if cell.paced else 'no'} | {'yes' if r['success'] else 'no'} | "
                f"{len(r['dockings'])} | {worst:.1f} | {r['assembly_sim_time_s']} | "
                f"{r['assembly_wall_time_s']} | {'no: ' + ', '.join(differs) if differs else 'yes'} | "
                f"{r['message'][:60]} |"
            )
            print(runs_log[-1], file=sys.stderr, flush=True)
        print(cell.row(), flush=True)
    command = (
        f"python3 -m benchmarks.pacing --shapes {' '.join(args.shapes)} --seeds "
        f"{' '.join(map(str, args.seeds))} --speeds {' '.join(map(speed_text, args.speeds))} "
        f"--loads {' '.join(args.loads)}{' --unpaced' if args.unpaced else ''}"
    )
    text = "\n".join(
        [
            "# Pacing: the same seeded flight at any speed and load",
            "",
            f"`{command}` on the 2-core machine, {time.strftime('%Y-%m-%d')}, "
            f"{(time.monotonic() - started) / 60:.0f} min. One `modquad-gcs demo` per seed and "
            "cell (real processes); `busy`: a pure-Python busy loop beside the flight. Lateral "
            "errors are every dock's at the snap (simulator truth); sim and wall time are the "
            "assembly's, from its first step; rtf = their ratio; waited = wall time the world "
            "stood for docking cameras (mean per run); same flight = seeds whose assignment and "
            "docks per step were those of the seed's first cell.",
            "",
            HEADER,
            *(cell.row() for cell in cells),
            "",
            "Runs:",
            "",
            "| shape | seed | speed | load | paced | success | docks | worst mm | sim s | wall s "
            "| same flight | message |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
            *runs_log,
            "",
            NOTES_MARKER,
        ]
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + kept_notes(args.out, NOTES_MARKER))
    print(f"written {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
