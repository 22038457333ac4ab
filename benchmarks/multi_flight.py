"""Flown multi-dock plans against binary ones: `modquad-gcs demo SHAPE --algorithm multi` and
`--algorithm steps`, per shape and seed, one flight at a time at `--speed max` without the
recording (as the suite flies): success, docking steps, docks, simulated and wall time of the
assembly, lateral error (p95, worst), collisions, failures.

    python3 -m benchmarks.multi_flight [--shapes square3 hourglass41] [--seeds 0 1 2]
                                       [--algorithms multi steps] [--step-timeout 240]

Prints a row per flight and a summary per shape and algorithm, and writes
benchmarks/results/multi_flight.md (text after its NOTES marker is kept).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.tables import kept_notes, percentile
from gcs.demo import DemoOptions, default_agents_per_process, run_demo
from planner.shapes import load_shape
from sitl_mock.sim import Options as SimOptions

RESULTS = Path(__file__).resolve().parent / "results" / "multi_flight.md"
NOTES_MARKER = "<!-- NOTES: kept by benchmarks/multi_flight.py -->"

RUN_HEADER = (
    "| shape | algorithm | seed | success | docking steps | docks | assembly sim s | "
    "assembly wall s | lateral p95 mm | worst mm | worst per step mm | collisions | failures |\n"
    "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---|---:|---:|"
)
SUMMARY_HEADER = (
    "| shape | algorithm | success | docking steps | mean assembly sim s | vs steps | "
    "mean assembly wall s | lateral p50 mm | p95 mm | worst mm |\n"
    "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"
)


def fly(shape: str, algorithm: str, seed: int, step_timeout: float) -> dict:
    n = len(load_shape(shape))
    with tempfile.TemporaryDirectory(prefix="multi-flight-") as tmp:
        return run_demo(
            DemoOptions(
                shape=shape,
                algorithm=algorithm,
                simulator=SimOptions(speed=math.inf, seed=seed),
                report=os.path.join(tmp, "report.json"),
                log_dir=os.path.join(tmp, "logs"),
                step_timeout_s=step_timeout,
                agents_per_process=default_agents_per_process(n),
                record=False,
            ),
            log=lambda line: print(line, file=sys.stderr, flush=True),
        )


def run_row(shape: str, algorithm: str, seed: int, r: dict) -> str:
    lateral = [d["lateral_error_mm"] for d in r["dockings"]]
    return (
        f"| {shape} | {algorithm} | {seed} | {'yes' if r['success'] else 'no'} | "
        f"{r['docking_steps']} | {len(lateral)} | {r['assembly_sim_time_s']} | "
        f"{r['assembly_wall_time_s']} | {percentile(lateral, 95):.2f} | "
        f"{max(lateral, default=math.nan):.2f} | {_worst_per_step(r)} | "
        f"{len(r.get('collisions', []))} | {len(r['failures'])} |"
    )


def _worst_per_step(r: dict) -> str:
    """The worst lateral error of each docking step's docks, in step order ("2.6 / 4.1")."""
    worst: dict[int, float] = {}
    for d in r["dockings"]:
        worst[d["step"]] = max(worst.get(d["step"], 0.0), d["lateral_error_mm"])
    return " / ".join(f"{worst[k]:.1f}" for k in sorted(worst))


def summary_row(shape: str, algorithm: str, runs: list[dict], steps_sim: float | None) -> str:
    lateral = [d["lateral_error_mm"] for r in runs for d in r["dockings"]]
    sim = statistics.fmean(r["assembly_sim_time_s"] or math.nan for r in runs)
    wall = statistics.fmean(r["assembly_wall_time_s"] or math.nan for r in runs)
    versus = f"{100 * (sim / steps_sim - 1):+.0f} %" if steps_sim else "-"
    return (
        f"| {shape} | {algorithm} | {sum(r['success'] for r in runs)}/{len(runs)} | "
        f"{runs[0]['docking_steps']} | {sim:.1f} | {versus} | {wall:.1f} | "
        f"{percentile(lateral, 50):.2f} | {percentile(lateral, 95):.2f} | "
        f"{max(lateral, default=math.nan):.2f} |"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shapes", nargs="+", default=["square3", "hourglass41"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument(
        "--algorithms", nargs="+", choices=("multi", "steps"), default=["multi", "steps"]
    )
    p.add_argument("--step-timeout", type=float, default=240.0)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    runs: dict[tuple[str, str], list[dict]] = {}
    rows = []
    print(RUN_HEADER, flush=True)
    for shape in args.shapes:
        for seed in args.seeds:
            for algorithm in args.algorithms:
                r = fly(shape, algorithm, seed, args.step_timeout)
                runs.setdefault((shape, algorithm), []).append(r)
                rows.append(run_row(shape, algorithm, seed, r))
                print(rows[-1], flush=True)
    summary = []
    for shape in args.shapes:
        steps_runs = runs.get((shape, "steps"))
        steps_sim = (
            statistics.fmean(r["assembly_sim_time_s"] or math.nan for r in steps_runs)
            if steps_runs
            else None
        )
        for algorithm in args.algorithms:
            summary.append(summary_row(shape, algorithm, runs[(shape, algorithm)], steps_sim))
    command = (
        f"python3 -m benchmarks.multi_flight --shapes {' '.join(args.shapes)} "
        f"--seeds {' '.join(map(str, args.seeds))} --algorithms {' '.join(args.algorithms)}"
    )
    text = "\n".join(
        [
            "# Flying multi-dock plans against binary ones",
            "",
            f"`{command}` ({started}, {os.cpu_count()} cores, one flight at a time, "
            "`--speed max`, no recording; figures from report.json: simulator truth; "
            '"assembly" runs from the first docking step\'s start to the end).',
            "",
            SUMMARY_HEADER,
            *summary,
            "",
            "Each flight:",
            "",
            RUN_HEADER,
            *rows,
            "",
            NOTES_MARKER,
        ]
    )
    text += kept_notes(args.out, NOTES_MARKER)
    print(text)
    args.out.write_text(text)
    return 0 if all(r["success"] for rs in runs.values() for r in rs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
