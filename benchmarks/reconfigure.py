"""Benchmark of least-breaking reconfiguration (planner/reconfigure.py).

The existing structure is what a steps plan of the first shape leaves (cells and camera
headings); it is reconfigured into the second shape. Per pair: total steps (undock + dock),
modules kept attached and pieces, against full disassembly (every module alone: undock along
the step planner's tree, then the step planner's assembly). Bundled pairs of equal size,
then seeded random pairs of 12, 25 and 64 modules, then planning time at 1,000 modules.
Prints a table and writes it to benchmarks/results/reconfigure.md.

    python3 -m benchmarks.reconfigure [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from planner.api import make_plan
from planner.random_shapes import random_polyomino
from planner.reconfigure import plan_reconfiguration
from planner.shapes import Shape, Structure, StructureModule, load_shape
from planner.validate import validate_plan

RESULTS = Path(__file__).resolve().parent / "results" / "reconfigure.md"
BUNDLED_PAIRS = (
    ("square3", "horseshoe9"),
    ("horseshoe9", "square3"),
    ("t5", "plus5"),
    ("plus5", "line5"),
    ("line5", "t5"),
)
RANDOM_SIZES = (12, 25, 64)
SEEDS = (0, 1, 2)


def structure_of(shape: Shape) -> Structure:
    plan = make_plan(shape)
    modules = tuple(StructureModule(m.id, m.cell, m.heading) for m in plan.modules)
    return Structure(modules, shape.name)


def row(current: Shape, target: Shape) -> tuple[str, int, int]:
    started = time.perf_counter()
    plan = plan_reconfiguration(structure_of(current), target)
    elapsed = time.perf_counter() - started
    assert validate_plan(plan, target) == [], "planner bug: invalid plan"
    m = plan.metrics
    saved = m["full_disassembly_steps"] - m["total_steps"]
    line = (
        f"| {current.name} | {target.name} | {len(target)} | **{m['total_steps']}** "
        f"({m['undocking_steps']} + {m['docking_steps']}) | {m['full_disassembly_steps']} | "
        f"{saved} | {m['kept_modules']} | {m['pieces']} | {m['largest_piece']} | "
        f"{m['piece_sets_tried']} | {rejections(m['piece_sets_rejected'])} | {elapsed:.2f} |"
    )
    return line, m["total_steps"], m["full_disassembly_steps"]


def rejections(rejected: dict[str, int]) -> str:
    """'dock 10, dead-pieces 2; stop: time' (why piece sets failed, then why the search ended)."""
    ends = ("time", "all-singletons", "retries-used-up")
    why = ", ".join(f"{k} {v}" for k, v in sorted(rejected.items()) if k not in ends)
    stop = [k for k in ends if k in rejected]
    return "; ".join(part for part in (why, "stop: " + stop[0] if stop else "") if part) or "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="bundled pairs only")
    parser.add_argument("--large", type=int, default=1000, help="modules of the timing pair")
    args = parser.parse_args()
    lines = [
        "| from | to | n | steps (undock + dock) | full disassembly | saved | kept attached "
        "| pieces | largest piece | piece sets tried | rejected (why) | time (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    pairs = [(load_shape(a), load_shape(b)) for a, b in BUNDLED_PAIRS]
    if not args.quick:
        pairs += [(load_shape("ring12"), random_polyomino(12, s)) for s in SEEDS]
        pairs += [(load_shape("bridge24"), random_polyomino(24, s)) for s in SEEDS]
        for n in RANDOM_SIZES:
            pairs += [(random_polyomino(n, 100 + s), random_polyomino(n, 200 + s)) for s in SEEDS]
        large = (random_polyomino(args.large, 1, "blob"), random_polyomino(args.large, 2, "blob"))
        pairs.append(large)
    totals = []
    for current, target in pairs:
        line, total, full = row(current, target)
        lines.append(line)
        totals.append((total, full))
        print(line, flush=True)
    better = sum(1 for t, f in totals if t < f)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    machine = (
        f"{platform.python_implementation()} {platform.python_version()}, {os.cpu_count()} cores "
        f"(shared with other work; load average at the end {load}), "
        f"{time.strftime('%Y-%m-%d', time.gmtime())}"
    )
    text = "\n".join(
        [
            "# Least-breaking reconfiguration (`modquad-gcs reconfigure-plan`)",
            "",
            f"Machine: {machine}. Command: `python3 -m benchmarks.reconfigure`"
            + (" --quick" if args.quick else "")
            + ".",
            "",
            "The existing structure is the final structure of a steps plan of `from` (its "
            "headings included). 'kept attached' counts modules never alone (in pieces of 2 or "
            "more); 'full disassembly' breaks every module off and assembles from singletons. "
            "Paper (Fig. 5): 9-module square to double horseshoe in 8 steps (4 + 4) against 9.",
            "",
            *lines,
            "",
            f"Fewer steps than full disassembly in {better}/{len(totals)} pairs; never more "
            "(by construction: the better of the two plans is returned).",
            "",
            "'piece sets tried': sets of kept pieces the search built (placed by translation) "
            "and tried to plan; 'rejected (why)': why they failed (`planner/reconfigure.py` "
            "SearchLog). `dead-pieces`: two or more kept pieces could host no docking master "
            "(no kept camera facing a target cell outside the piece whose module does not face "
            "straight back, with the piece sliding clear): each would have to hold the final "
            "master. `dock`: no dock tree among the splits searched for any final master "
            "choice (kept headings fix which module can dock which way; the pieces interlock). "
            "`dock-search-limit`: as `dock`, but a search stopped at its expansion limit. "
            "`undock`: no undock tree. How the search ended: `time` (RETRY_TIME_S), "
            "`retries-used-up`, `all-singletons` (nothing left to keep); none when a set "
            "succeeded. Placement itself never rejects: single modules always fit, so a piece "
            "that fits nowhere is split before any tree search.",
            "",
            "Tried on the pairs still at full disassembly, none of which helped (2026-12-13): "
            "exhaustive split candidates up to 13 pieces with 20,000 expansions, 12 final "
            "master choices or 4 docking masters per docking part (bridge24 -> "
            "random24_branchy_s0 stays at no dock tree for every piece set); preferring "
            "translations where more kept cameras could dock (worse: bridge24 -> "
            "random24_branchy_s1 lost its 8-step plan); peeling single pieces as extra split "
            "candidates above 10 pieces; halving the size cap down to pairs (bridge24 -> "
            "random24_branchy_s0 then keeps 12 modules but still needs 10 steps). The 64-module "
            "pairs stop at RETRY_TIME_S = 20 s with most dock searches at their expansion "
            "limit: the search is the limit there, not a proof that no piece set works; the "
            "1000-module pair gets through 4 piece sets in those 20 s, each with several dead "
            "pieces. Before these rules (dead pieces, a second docking master per part; table "
            "of 2026-12-13 at load 19): 14/21 pairs, bridge24 -> random24_branchy_s1 in 10 "
            "steps, random25_blob_s100 -> random25_blob_s200 keeping 0 modules, the "
            "1000-module pair in 216 s.",
            "",
        ]
    )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text, encoding="utf-8")
    print(f"-> {RESULTS}")


if __name__ == "__main__":
    main()
