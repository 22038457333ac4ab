"""Flown multi-dock plans against binary ones: `modquad-gcs demo SHAPE --algorithm multi` and
`--algorithm steps`, per shape and seed, one flight at a time at `--speed max` without the
recording (as the suite flies): success, docking steps, docks, simulated and wall time of the
assembly, lateral error (p95, worst), collisions, failures; and whether a snap on one face
disturbs an approach on another: the lateral error of docks that latched soon after another
dock onto the same waiting part, against the rest.

    python3 -m benchmarks.multi_flight [--shapes square3 hourglass41] [--seeds 0 1 2]
                                       [--algorithms multi steps] [--step-timeout 240]

Each flight's figures are kept in benchmarks/results/multi_flight.json (a flight flown again
replaces the one of the same shape, algorithm and seed), so seeds can be added run by run; the
table, benchmarks/results/multi_flight.md, is made from all of them (text after its NOTES
marker is kept).
"""

from __future__ import annotations

import argparse
import json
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
# A dock that latched this soon after another dock onto the same waiting part closed in while
# that snap's jolt (velocities merge by momentum) was still being braked out.
AFTER_SNAP_S = 4.0
NOTES_MARKER = "<!-- NOTES: kept by benchmarks/multi_flight.py -->"

RUN_HEADER = (
    "| shape | algorithm | seed | success | docking steps | docks | assembly sim s | "
    "assembly wall s | lateral p95 mm | worst mm | worst per step mm | collisions | failures |\n"
    "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---|---:|---:|"
)
SNAP_HEADER = "| shape | algorithm | docks | lateral p50 / p95 / worst mm |\n|---|---|---|---|"
SUMMARY_HEADER = (
    "| shape | algorithm | success | docking steps | mean assembly sim s | vs steps | "
    "mean assembly wall s | lateral p50 mm | p95 mm | worst mm |\n"
    "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"
)


def fly(shape: str, algorithm: str, seed: int, step_timeout: float) -> dict:
    """One flight's figures as kept in multi_flight.json: the report's, its docks cut to what the
    table uses."""
    n = len(load_shape(shape))
    with tempfile.TemporaryDirectory(prefix="multi-flight-") as tmp:
        r = run_demo(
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
    dock_keys = ("step", "time_s", "docking", "waiting", "lateral_error_mm")
    return {
        "shape": shape,
        "algorithm": algorithm,
        "seed": seed,
        "success": r["success"],
        "docking_steps": r["docking_steps"],
        "assembly_sim_time_s": r["assembly_sim_time_s"],
        "assembly_wall_time_s": r["assembly_wall_time_s"],
        "dockings": [{k: d[k] for k in dock_keys} for d in r["dockings"]],
        "collisions": len(r.get("collisions", [])),
        "failures": len(r["failures"]),
        "flown": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def after_snap(r: dict) -> tuple[list[float], list[float]]:
    """The lateral errors (mm) of the docks that latched within AFTER_SNAP_S after another dock
    of the same step onto the same waiting part, and of the others."""
    after, rest = [], []
    docks = r["dockings"]
    for d in docks:
        jolted = any(
            p is not d
            and p["step"] == d["step"]
            and 0.0 <= d["time_s"] - p["time_s"] < AFTER_SNAP_S
            and set(p["docking"]) <= set(d["waiting"])
            for p in docks
        )
        (after if jolted else rest).append(d["lateral_error_mm"])
    return after, rest


def _spread(lateral: list[float]) -> str:
    if not lateral:
        return "-"
    worst = max(lateral)
    return f"{percentile(lateral, 50):.2f} / {percentile(lateral, 95):.2f} / {worst:.2f}"


def run_row(shape: str, algorithm: str, seed: int, r: dict) -> str:
    lateral = [d["lateral_error_mm"] for d in r["dockings"]]
    return (
        f"| {shape} | {algorithm} | {seed} | {'yes' if r['success'] else 'no'} | "
        f"{r['docking_steps']} | {len(lateral)} | {r['assembly_sim_time_s']} | "
        f"{r['assembly_wall_time_s']} | {percentile(lateral, 95):.2f} | "
        f"{max(lateral, default=math.nan):.2f} | {_worst_per_step(r)} | "
        f"{r['collisions']} | {r['failures']} |"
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


def load_flights(path: Path) -> list[dict]:
    return json.loads(path.read_text()) if path.exists() else []


def dump_flights(flights: list[dict]) -> str:
    """A flight a line: a flight flown again changes one line of the diff."""
    return "[\n" + ",\n".join(json.dumps(f) for f in flights) + "\n]\n"


def merged(kept: list[dict], new: list[dict]) -> list[dict]:
    """`kept` with `new` added, a new flight replacing a kept one of the same shape,
    algorithm and seed; ordered by shape, seed and algorithm."""
    by_key = {(f["shape"], f["algorithm"], f["seed"]): f for f in [*kept, *new]}
    return sorted(by_key.values(), key=lambda f: (f["shape"], f["seed"], f["algorithm"]))


def table(flights: list[dict], notes: str) -> str:
    shapes = list(dict.fromkeys(f["shape"] for f in flights))
    algorithms = list(dict.fromkeys(f["algorithm"] for f in sorted(flights, key=_multi_first)))
    summary, snaps = [], []
    for shape in shapes:
        of = {
            a: [f for f in flights if (f["shape"], f["algorithm"]) == (shape, a)]
            for a in algorithms
        }
        steps_runs = of.get("steps")
        steps_sim = (
            statistics.fmean(r["assembly_sim_time_s"] or math.nan for r in steps_runs)
            if steps_runs
            else None
        )
        for algorithm, runs in of.items():
            if not runs:
                continue
            summary.append(summary_row(shape, algorithm, runs, steps_sim))
            split = [after_snap(r) for r in runs]
            after = [e for jolted, _ in split for e in jolted]
            rest = [e for _, others in split for e in others]
            snaps.append(
                f"| {shape} | {algorithm} | within {AFTER_SNAP_S:.0f} s of another snap on "
                f"their waiting part: {len(after)} | {_spread(after)} |"
            )
            snaps.append(f"| {shape} | {algorithm} | the others: {len(rest)} | {_spread(rest)} |")
    seeds = sorted({f["seed"] for f in flights})
    flown = sorted({f["flown"] for f in flights})
    header = (
        f"`python3 -m benchmarks.multi_flight` ({os.cpu_count()} cores, one flight at a time, "
        "`--speed max`, no recording; figures from report.json: simulator truth; "
        '"assembly" runs from the first docking step\'s start to the end). Seeds '
        f"{', '.join(map(str, seeds))}, flown {flown[0]} to {flown[-1]}; every flight is kept "
        "in multi_flight.json."
    )
    snap_question = (
        "Does a snap on one face disturb an approach on another? (Velocities merge by momentum, "
        "so a snap jolts the waiting part; a binary plan has one docker a waiting part.)"
    )
    lines = [
        "# Flying multi-dock plans against binary ones",
        "",
        header,
        "",
        SUMMARY_HEADER,
        *summary,
        "",
        snap_question,
        "",
        SNAP_HEADER,
        *snaps,
        "",
        "Each flight:",
        "",
        RUN_HEADER,
        *(run_row(f["shape"], f["algorithm"], f["seed"], f) for f in flights),
        "",
        NOTES_MARKER,
    ]
    return "\n".join(lines) + notes


def _multi_first(f: dict) -> int:
    return 0 if f["algorithm"] == "multi" else 1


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
    flights_path = args.out.with_suffix(".json")
    new: list[dict] = []
    print(RUN_HEADER, flush=True)
    for shape in args.shapes:
        for seed in args.seeds:
            for algorithm in args.algorithms:
                new.append(fly(shape, algorithm, seed, args.step_timeout))
                print(run_row(shape, algorithm, seed, new[-1]), flush=True)
                # Kept after every flight: an interrupted run loses one flight, not all.
                flights = merged(load_flights(flights_path), new[-1:])
                flights_path.write_text(dump_flights(flights))
    text = table(load_flights(flights_path), kept_notes(args.out, NOTES_MARKER))
    print(text)
    args.out.write_text(text)
    return 0 if all(f["success"] for f in new) else 1


if __name__ == "__main__":
    raise SystemExit(main())
