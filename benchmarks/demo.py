"""Demo benchmark: `modquad-gcs demo` end to end (simulator + one agent per vehicle + ground
station, real processes), per shape: success, docking steps, docks made, wall and sim time.

    python3 -m benchmarks.demo [--shapes square3 hourglass41] [--speed 1] [--seed 0]
                               [--step-timeout 240] [--agents-per-process K]

Agents per process: the demo's default (one process each up to 16 vehicles, 8 per process
above) unless --agents-per-process is given. Prints a table and writes
benchmarks/results/demo.md (text after its NOTES marker is kept: runs recorded by hand).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.tables import kept_notes
from gcs.demo import DemoOptions, default_agents_per_process, run_demo
from planner.shapes import load_shape
from sitl_mock.sim import Options as SimOptions

RESULTS = Path(__file__).resolve().parent / "results" / "demo.md"
NOTES_MARKER = "<!-- NOTES: kept by benchmarks/demo.py -->"


def one(shape: str, speed: float, seed: int, step_timeout: float, per_process: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="demo-bench-") as tmp:
        t0 = time.monotonic()
        report = run_demo(
            DemoOptions(
                shape=shape,
                simulator=SimOptions(speed=speed, seed=seed),
                report=os.path.join(tmp, "report.json"),
                step_timeout_s=step_timeout,
                log_dir=os.path.join(tmp, "logs"),
                agents_per_process=per_process,
            ),
            log=lambda line: print(line, file=sys.stderr, flush=True),
        )
        report["measured_wall_s"] = time.monotonic() - t0
    return report


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shapes", nargs="+", default=["square3", "hourglass41"])
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--step-timeout", type=float, default=240.0)
    p.add_argument("--agents-per-process", type=int, default=None)
    args = p.parse_args()
    rows = []
    for shape in args.shapes:
        per_process = args.agents_per_process or default_agents_per_process(len(load_shape(shape)))
        r = one(shape, args.speed, args.seed, args.step_timeout, per_process)
        load = os.getloadavg()[0]
        docks = len(r["dockings"])
        lateral = max((d["lateral_error_mm"] for d in r["dockings"]), default=float("nan"))
        rows.append(
            f"| {shape} | {r['n']} | {per_process} | {r['docking_steps']} | "
            f"{'yes' if r['success'] else 'no'} | "
            f"{docks}/{r['n'] - 1} | {r['wall_time_s']:.0f} | {r['sim_time_s']} | "
            f"{lateral:.1f} | {len(r['collisions'])} | {load:.1f} | {r['message'][:90]} |"
        )
        print(rows[-1], flush=True)
    table = "\n".join(
        [
            "# Demo: end-to-end assembly (modquad-gcs demo)",
            "",
            f"`python3 -m benchmarks.demo --shapes {' '.join(args.shapes)} --speed {args.speed:g}"
            f" --seed {args.seed}` on the shared 2-core machine (other engineers' work running;"
            " load average in the table). One run per shape: simulator, one agent process per"
            " vehicle (simulated camera, docking by camera only; `agents/proc` agents hosted per"
            " `modquad-agent` process), the ground station in-process."
            " docks = dock events the simulator reported / dock actions needed; lateral = worst"
            " lateral error of a snap (simulator truth); collisions = contacts that did not snap.",
            "",
            "| shape | n | agents/proc | docking steps | success | docks | wall s | sim s |"
            " worst lateral mm | collisions | load | message |",
            "|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---|",
            *rows,
            "",
            NOTES_MARKER + kept_notes(RESULTS, NOTES_MARKER),
        ]
    )
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
