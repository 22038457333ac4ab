"""Benchmark of the docking-step-minimal planner (make_plan, algorithm "steps").

Plans the bundled shapes, seeded random polyominoes of 10..200 modules and squares up to
100x100 (10,000 modules); prints a table (docking steps vs the ceil(log2 n) lower bound,
planning time, peak memory) and writes it to benchmarks/results/planning.md.

Time is measured in a plain run; peak memory (tracemalloc, Python allocations of the planning
call only) in a second run, since tracing slows the code down.

    python3 -m benchmarks.planning [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path

from planner.api import make_plan
from planner.assembly import lower_bound_steps
from planner.random_shapes import random_polyomino
from planner.shapes import Shape, bundled_shape_names, load_shape

RESULTS = Path(__file__).resolve().parent / "results" / "planning.md"
RANDOM_SIZES = (10, 16, 25, 30, 50, 60, 100, 120, 150, 200)
RANDOM_SEEDS = range(10)
SQUARE_SIDES = (10, 20, 32, 50, 71, 100)
LARGE_RANDOM = ((2000, 1), (10_000, 1))  # (n, seed), one blob each


@dataclass
class Row:
    shape: str
    n: int
    steps: str
    bound: int
    time_s: str
    peak_mib: str
    note: str = ""


def measure(shape: Shape) -> tuple[int, float, float]:
    started = time.perf_counter()
    plan = make_plan(shape)
    elapsed = time.perf_counter() - started
    tracemalloc.start()
    make_plan(shape)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return plan.docking_steps, elapsed, peak / 2**20


def single(shape: Shape, label: str) -> Row:
    steps, elapsed, peak = measure(shape)
    n = len(shape)
    per = elapsed / (n * math.log2(n)) * 1e6 if n > 1 else 0.0
    return Row(
        label,
        n,
        str(steps),
        lower_bound_steps(n),
        f"{elapsed:.3f}",
        f"{peak:.1f}",
        f"{per:.1f} us per n log2 n",
    )


def random_group(n: int, seeds: range) -> Row:
    steps, times, peaks = [], [], []
    for seed in seeds:
        s, t, p = measure(random_polyomino(n, seed))
        steps.append(s)
        times.append(t)
        peaks.append(p)
    bound = lower_bound_steps(n)
    at_bound = sum(1 for s in steps if s == bound)
    return Row(
        f"random x{len(seeds)} (mixed)",
        n,
        f"{min(steps)}..{max(steps)}",
        bound,
        f"mean {sum(times) / len(times):.3f}, max {max(times):.3f}",
        f"{max(peaks):.1f}",
        f"{at_bound}/{len(seeds)} at the bound",
    )


def table(rows: list[Row]) -> str:
    lines = [
        "| shape | n | docking steps | ceil(log2 n) | planning time (s) | peak memory (MiB) | note |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.shape} | {r.n} | {r.steps} | {r.bound} | {r.time_s} | {r.peak_mib} | {r.note} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer seeds, squares up to 50x50")
    args = parser.parse_args()
    seeds = range(3) if args.quick else RANDOM_SEEDS
    sides = SQUARE_SIDES[:4] if args.quick else SQUARE_SIDES
    rows = [single(load_shape(name), name) for name in bundled_shape_names()]
    for n in RANDOM_SIZES:
        rows.append(random_group(n, seeds))
        print(f"random {n} done", flush=True)
    for n, seed in LARGE_RANDOM if not args.quick else ():
        rows.append(single(random_polyomino(n, seed, "blob"), f"random blob s{seed}"))
        print(f"random blob {n} done", flush=True)
    for side in sides:
        square = Shape(frozenset((x, y) for x in range(side) for y in range(side)), f"square{side}")
        rows.append(single(square, f"square {side}x{side}"))
        print(f"square {side} done", flush=True)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    machine = (
        f"{platform.python_implementation()} {platform.python_version()}, {os.cpu_count()} cores "
        f"(shared with other work; load average at the end {load}), {platform.machine()}, "
        f"{time.strftime('%Y-%m-%d', time.gmtime())}"
    )
    text = "\n".join(
        [
            "# Planner benchmark: docking-step-minimal assembly (`make_plan`, algorithm steps)",
            "",
            f"Machine: {machine}. Command: `python3 -m benchmarks.planning`"
            + (" --quick" if args.quick else "")
            + ".",
            "Planning time includes master selection; peak memory is tracemalloc's peak of the",
            "planning call (Python allocations). Random rows: seeded `random_polyomino(n, seed)`,"
            f" seeds {seeds.start}..{seeds.stop - 1}.",
            "Sizes just below a power of two (16, 30, 120) are tight: every split must nearly halve.",
            "Where such a shape misses ceil(log2 n), the bound is not reachable with its master: a",
            "brute force over every valid split agrees with the planner on all tested small shapes",
            "(tests/test_assembly.py::test_small_shapes_reach_the_exact_optimum_for_their_master;",
            "also checked by hand for the n = 16 and n = 30 rows, seeds 0..9 and 0..6).",
            "",
            table(rows),
            "",
        ]
    )
    print(text)
    if not args.quick:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(text, encoding="utf-8")
        print(f"written to {RESULTS}")


if __name__ == "__main__":
    main()
