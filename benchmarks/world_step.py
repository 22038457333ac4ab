"""Simulator world cost: CPU per physics step, per snapshot, per estimate, by fleet size.

Every module armed and holding position at 2 m (GPS noise 1 m, wind on) on the grid layout, so
the dynamics, GPS, wind and contact search all run; one row also with all modules docked into a
single 10x10 structure (the contact search then sees 100 same-structure neighbours per step).
CPU time (process_time) of the stepping thread, steps of 5 ms (200 Hz).

    python3 -m benchmarks.world_step [--steps 2000]

Prints a table and writes benchmarks/results/world_step.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

from sitl_mock.world import MotionTarget, World

ROOT = Path(__file__).resolve().parents[1]
DT = 0.005
PHYSICS_HZ = 1.0 / DT


def hovering_world(n: int, layout: object = "grid") -> World:
    world = World(n, layout=layout, gps_noise_m=1.0, wind=True, seed=1, spacing=3.0)
    for v in world.module_ids():
        world.set_armed(v, True)
        home = world.home(v)
        world.command(v, MotionTarget(position=(home[0], home[1], 2.0), yaw=0.0))
    for _ in range(400):
        world.step(DT)
    return world


def docked_square(side: int) -> World:
    """side x side modules laid out face to face: the magnets snap them into one structure."""
    layout = [(c * 0.5, r * 0.5, 0.0) for r in range(side) for c in range(side)]
    world = World(side * side, layout=layout, gps_noise_m=1.0, wind=True, seed=1)
    for _ in range(5):
        world.step(DT)
    master = world.structure_master(1)
    world.set_armed(master, True)
    world.command(master, MotionTarget(position=(0.0, 0.0, 2.0), yaw=0.0))
    for _ in range(400):
        world.step(DT)
    assert len(world.structure_of(1)) == side * side, world.structure_of(1)
    return world


def cpu_per_call(fn: object, repeat: int) -> float:
    start = time.process_time()
    for _ in range(repeat):
        fn()  # type: ignore[operator]
    return (time.process_time() - start) / repeat


def measure(label: str, world: World, steps: int) -> dict[str, object]:
    step_s = cpu_per_call(lambda: world.step(DT), steps)
    snap_s = cpu_per_call(lambda: world.snapshot().to_bytes(), max(20, steps // 20))
    ids = world.module_ids()
    est_s = cpu_per_call(lambda: [world.estimate(v) for v in ids], max(20, steps // 20)) / len(ids)
    return {
        "case": label,
        "modules": world.n,
        "structures": len(world.snapshot().structures),
        "step_us": step_s * 1e6,
        "core_pct_200hz": step_s * PHYSICS_HZ * 100,
        "snapshot_us": snap_s * 1e6,
        "snapshot_kb": len(world.snapshot().to_bytes()) / 1024,
        "core_pct_snap_60hz": snap_s * 60 * 100,
        "estimate_us": est_s * 1e6,
    }


def table(rows: list[dict[str, object]]) -> str:
    head = (
        "| case | modules | structures | step µs | core % at 200 Hz | snapshot+JSON µs | KB "
        "| core % snapshots at 60 Hz | estimate() µs |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    lines = [
        f"| {r['case']} | {r['modules']} | {r['structures']} | {r['step_us']:.0f} "
        f"| {r['core_pct_200hz']:.1f} | {r['snapshot_us']:.0f} | {r['snapshot_kb']:.1f} "
        f"| {r['core_pct_snap_60hz']:.1f} | {r['estimate_us']:.1f} |"
        for r in rows
    ]
    return head + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="physics steps per row")
    args = parser.parse_args(argv)
    if args.steps < 100:
        print("world_step: --steps must be >= 100", file=sys.stderr)
        return 2
    rows = [measure("hovering singletons", hovering_world(n), args.steps) for n in (10, 100, 500)]
    rows.append(measure("one 10x10 structure", docked_square(10), args.steps))
    load = os.getloadavg()[0]
    text = (
        "# Simulator world: cost per step\n\n"
        "`python3 -m benchmarks.world_step` (sitl_mock.world.World; all modules armed and "
        "holding 2 m on GPS with 1 m noise, wind on; 5 ms steps; CPU time of one thread).\n\n"
        f"Machine: 2 cores shared with other work (load average {load:.2f} at the end), "
        f"Python {platform.python_version()}.\n\n" + table(rows)
    )
    print(text)
    out = ROOT / "benchmarks" / "results" / "world_step.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"written to {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
