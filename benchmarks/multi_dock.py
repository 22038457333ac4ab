"""Benchmark of multi-dock plans (issue 22): docking steps of binary and multi plans.

Plans every bundled shape and seeded random polyominoes (planner/random_shapes.py) up to
1,000 modules with the binary planner (`"algorithm": "steps"`) and the multi planner
(`"algorithm": "multi"`, up to 4 dockers per waiting part), checks each multi plan with the
validator, and writes a table (docking steps against ceil(log2 n), the multi-dock model's
lower bound and the 4-docker bound; planning time) to benchmarks/results/multi_dock.md.

    python3 -m benchmarks.multi_dock [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

from planner.assembly import lower_bound_steps, plan_assembly
from planner.multi import DEFAULT_MAX_DOCKERS, plan_multi
from planner.multi_geometry import dockers_lower_bound_steps, multi_lower_bound_steps
from planner.random_shapes import random_polyomino
from planner.shapes import Shape, bundled_shape_names, load_shape
from planner.validate import validate_plan

RESULTS = Path(__file__).resolve().parent / "results" / "multi_dock.md"
# (n, seeds): three shapes per size up to 200 modules, one above (a 1,000-module plan takes
# minutes on this machine).
RANDOM = ((10, 3), (25, 3), (50, 3), (100, 3), (200, 3), (500, 1), (1000, 1))
QUICK_RANDOM = ((10, 2), (25, 2), (50, 1), (100, 1))


@dataclass
class Row:
    shape: str
    n: int
    binary_steps: int
    multi_steps: int
    most_dockers: int
    binary_s: float
    multi_s: float

    @property
    def log2_bound(self) -> int:
        return lower_bound_steps(self.n)

    @property
    def model_bound(self) -> int:
        return multi_lower_bound_steps(self.n)

    @property
    def dockers_bound(self) -> int:
        return dockers_lower_bound_steps(self.n, DEFAULT_MAX_DOCKERS)

    def cells(self) -> list[str]:
        bound = max(self.model_bound, self.dockers_bound)
        return [
            self.shape,
            str(self.n),
            str(self.binary_steps),
            str(self.multi_steps),
            str(self.log2_bound),
            str(self.model_bound),
            str(self.dockers_bound),
            f"+{self.multi_steps - bound}",
            str(self.most_dockers),
            f"{self.binary_s:.3f}",
            f"{self.multi_s:.2f}",
        ]


def measure(shape: Shape) -> Row:
    started = time.perf_counter()
    binary = plan_assembly(shape)
    binary_s = time.perf_counter() - started
    started = time.perf_counter()
    multi = plan_multi(shape)
    multi_s = time.perf_counter() - started
    problems = validate_plan(multi, shape)
    if problems:
        raise SystemExit(f"{shape.name}: the multi plan breaks a rule: {problems[0]}")
    return Row(
        shape.name,
        len(shape),
        binary.docking_steps,
        multi.docking_steps,
        multi.metrics["most_dockers"],
        binary_s,
        multi_s,
    )


HEADER = (
    "| shape | n | binary steps | multi steps | ceil(log2 n) | model bound | 4-docker bound "
    "| multi - best bound | most dockers | binary time (s) | multi time (s) |\n"
    "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer and smaller random shapes")
    args = parser.parse_args()
    rows = []
    for name in bundled_shape_names():
        rows.append(measure(load_shape(name)))
        print(" | ".join(rows[-1].cells()), flush=True)
    for n, seeds in QUICK_RANDOM if args.quick else RANDOM:
        for seed in range(seeds):
            rows.append(measure(random_polyomino(n, seed)))
            print(" | ".join(rows[-1].cells()), flush=True)
    bundled = [r for r in rows if not r.shape.startswith("random")]
    goal = all(r.multi_steps < r.log2_bound for r in bundled if r.n >= 5)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    text = f"""# Multi-dock benchmark: binary against multi plans (issue 22)

Machine: CPython {platform.python_version()}, {os.cpu_count()} cores (shared with other work;
load average at the end {load}), {platform.machine()}, {time.strftime("%Y-%m-%d")}. Command:
`python3 -m benchmarks.multi_dock{" --quick" if args.quick else ""}`.

Binary: `plan_assembly` (`"algorithm": "steps"`, one docker per waiting part). Multi:
`plan_multi` (`"algorithm": "multi"`, up to {DEFAULT_MAX_DOCKERS} dockers per waiting part,
one per direction; its time includes the binary plan it starts from, its fallback); every
multi plan passed the validator. Random rows: seeded
`random_polyomino(n, seed)` (style mixed), seeds 0.. as listed.

Bounds (docs/PLAN_FORMAT.md, "Multi-dock plans"): ceil(log2 n) is the binary floor; the model
bound is the fewest steps any plan obeying the multi-dock rules can have (counting faces: 4
modules in one step, 44 in two, 4004 in three); the 4-docker bound is ceil(log5 n), the floor
with at most 4 dockers per waiting part. "multi - best bound" is the multi plan's distance
from the larger of the two. Goal "fewer steps than ceil(log2 n) on every bundled shape of 5 or
more modules": {"met" if goal else "NOT met"}.

{HEADER}
"""
    text += "\n".join("| " + " | ".join(r.cells()) + " |" for r in rows) + "\n"
    RESULTS.write_text(text, encoding="utf-8")
    print(f"-> {RESULTS}")


if __name__ == "__main__":
    main()
