"""Benchmark of the distance-minimal planner (make_plan, algorithm "distance").

Per shape and seed: random starts in a 50 m x 50 m box (heights 1..3 m), then
  - the default strategy ("assign": cheapest attainable placements, split tree whose parts
    gather at hubs between their modules and the master, pilot rebuilds, swaps),
  - the paper's strategy ("path": Christofides path split by distance),
  - the steps planner with the same starts (ids in reading order),
each as total distance / reference (best placement found, straight flights: a lower bound,
see planner/assignment.py) and docking steps; the default also against the attainable
placement bound (the structure ends where its never-moving master started). Then planning
time for 1,000 modules. Times are wall clock and CPU time of the process (the machine is
shared, so wall clock varies with the load).
Prints a table and writes it to benchmarks/results/distance.md.

    python3 -m benchmarks.distance [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.api import make_plan
from planner.distance import (
    DISTANCE_GOAL,
    STEP_TRADE,
    StepTrade,
    choose_steps,
    plan_distance,
)
from planner.plan import Plan
from planner.random_shapes import random_polyomino
from planner.shapes import Shape, load_shape

RESULTS = Path(__file__).resolve().parent / "results" / "distance.md"
SEEDS = (0, 1, 2)
BOX_M = 50.0
GOAL = 1.10
# Measured by hand (2026-12-13), kept with the table: the pilot builder's effect, and why
# bridge24 seed 1 stays above the goal.
NOTES = [
    "Before the pilot builder (planner/distance.py `_PilotBuilder`; same day, same seeds): "
    "13/15 within the goal, median 1.072, worst 1.120 (random25_branchy_s1 seed 1, now "
    "1.077); bridge24 seed 1 was 1.113.",
    "",
    "bridge24 seed 1 misses the goal. Its attainable bound alone is 1.064 x the reference "
    "(444.4 m against 417.7 m: no module starts where the best translation wants the final "
    "master), so 1.10 leaves 3.4 % of the attainable bound for detours; the plan flies 4.2 % "
    "more than straight flights from its own placement (17.2 m of detours at hubs, and 1.6 m "
    "because its assignment is not the straight-optimal one). What was measured on it: a "
    "relaxation without the shape (any tree over the modules that fits 7 docking steps, each "
    "module on its straight-optimal cell, simulated annealing) reaches 1.092, 9 steps 1.088; "
    "that same tree put on the planner's cells costs 1.126, because a hub must sit on its "
    "split's docking-master cell (the middle of a contact line), which moves its x by up to "
    "4.5 m from where the relaxation puts it. Within the shape, at 7 steps: 12 final masters, "
    "8 docking-master cells per split, 16 options per pilot node, a subtree-rebuild local "
    "search and hub swaps with an optimal re-assignment of the leaves all stay at 1.106 or "
    "above; 8 steps (+3 over the steps planner) give 1.101, and 1.096 only with a nested "
    "16-option pilot over 6 final masters (223 s, not used).",
    "",
    "Second look at bridge24 seed 1 (same day; figures are this instance at 7 steps unless "
    "said, CPU time per plan, the planner's code unchanged by it). Both figures of the ratio "
    "were checked first: the reference equals a brute-force minimum over every assignment "
    "and the best translation for it (5 modules, 6 seeds), and `total_distance_m` equals a "
    "recomputation from the starts and cells through the never-moving modules, every module "
    "ending on one translated copy of the target (tests/test_distance_checks.py); no "
    "mistake inflates the instance. Then, none of which reaches 1.10: a nested pilot (each "
    "option completed by a pilot itself) 1.1049 with 8 then 4 options (6 s), 1.1042 with 16 "
    "then 8 (16 s), 1.1049 with three levels, and on the other instances it was not better "
    "(bridge24 seed 2 1.072 -> 1.089, random25 seed 0 1.050 -> 1.059, hourglass41 3x the "
    "CPU); 3 hubs per split and contact cell as pilot options 1.1087 (8 options), 1.1066 "
    "(16); pilot completions ranked after a swap search of the completed part 1.1087; "
    "scoring a part's members on their nearest cell instead of the part's centroid 1.118 "
    "(and worse on seeds 0, 2). For a fixed assignment the best split tree over the same "
    "candidate splits, found exactly (branch and bound, bound: every module straight to the "
    "part's hub), is the pilot tree itself; alternating that tree search with the swap "
    "search from the straight-optimal assignment gives 468.6 m (the plan: 463.1 m), and an "
    "iterated search over both (30 kicks of 3 random swaps, each followed by the swap search "
    "and the tree search) leaves the 7- and 8-step plans at 463.1 and 460.0 m: the plan is "
    "a local optimum of module assignment and split tree together. Every candidate split "
    "(not 64) and a pilot rebuild of every greedy tree give 1.1057, hourglass41 seed 1 "
    "1.077, but hourglass41 seed 2 1.059 (was 1.051) and random25 seed 0 1.058 (was 1.050), "
    "where a cheaper plan with one step fewer now wins the step trade, at twice the CPU "
    "(hourglass41 17-20 s): not used. Letting a part gather at a hub on any of its cells "
    "while another module on the contact line guides the dock (the format, the validator "
    "and the distance model allow it; the ground station refuses it for assembly plans, "
    "gcs/missions.py builds them without take-command) gains 1.4 m here (461.7 m, before "
    "headings), and most such trees have no consistent headings (a contact cell's own "
    "single-module dock fixes its heading another way): not pursued. The budget +3: 8 steps "
    "460.0 m (1.101), 9 steps 456.1 m (1.092, +4); with four budgets `_choose` can also "
    "pick a plan two steps shorter that is within 2 % of the best while the plan one step "
    "shorter than the best is clearly better (hourglass41 seed 1: 7 steps at 1.097 chosen "
    "over 8 steps 1.5 % shorter), so a fourth budget needs a different step-trade rule.",
    "",
    "What was used from then (planner/distance.py): up to 32 modules the budget goes to +3 (the "
    "brief's limit) and the cheapest greedy tree of that budget is also rebuilt by the "
    "nested pilot (16 options, each completed by the pilot of 8; never costlier than the "
    "pilot, tests/test_distance.py), and the step trade charges every step above the fewest "
    "1 % of the distance (`_choose`: the least charged total wins). bridge24 seed 1 then "
    "takes 8 steps at 457.8 m (1.096; 7 steps stay at 463.1 m); the margin is thin: nested "
    "pilots of 16/4 or 12/6 options reach only 458.9 m at 8 steps, short of the 1 % a step "
    "must save, and the plan stays at 7 steps and 1.109. Measured on all 15 instances "
    "before this table (same code): 15/15 within the goal, median 1.054 (was 1.061); "
    "ratios changed on square3 seed 0 (1.025 -> 1.006, 5 steps instead of 4), bridge24 "
    "seed 2 (1.072 -> 1.060, 8 steps), random25 seed 2 (1.092 -> 1.054, 8 steps), "
    "random64 seed 2 (1.058 -> 1.043, 8 steps instead of 7: the new step trade), the rest "
    "as before. CPU per plan up to 32 modules 1-14 s (was 0.5-5 s; wall clock in the table "
    "up to 39 s, the machine shared at a load of 4-7); from 41 modules on only the step "
    "trade changed (the 1,000-module row: 11.3 s CPU against 15.3 s in the table before, the "
    "machine was quieter).",
    "",
    "The step trade (2026-12-14). The 1 % rule above took +2 docking steps over the steps "
    "planner in 11 of these 15 instances and +3 in 3 (square3 seeds 1 and 2 in 6 steps where "
    "the steps planner needs 4, for 2.5-3.5 % less distance). A docking step costs every "
    "module a stage and a camera approach (tens of seconds in the flights of tests/) and is "
    "one more dock that can fail, while 3 % of the distance is under a metre per module "
    "here. So the default now asks 3 % per step, and never takes fewer steps than the fewest "
    "whose distance meets the 1.10 goal while some count meets it (bridge24 seed 1 needs 8, "
    "its 7-step plan flies 1.109). The plans built per step count are unchanged; only the "
    "choice among them moved (the trade table above). `modquad-gcs plan --algorithm "
    "distance` takes `--max-steps N`, `--step-trade PCT` and `--distance-goal R` to choose "
    "otherwise per plan, and prints the distance of every step count it found.",
    "",
]


def starts_for(n: int, seed: int) -> dict[int, tuple[float, float, float]]:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, BOX_M, size=(n, 2))
    z = rng.uniform(1.0, 3.0, size=n)
    return {i + 1: (float(xy[i, 0]), float(xy[i, 1]), float(z[i])) for i in range(n)}


def shapes(quick: bool) -> list[Shape]:
    chosen = [load_shape("square3"), load_shape("bridge24"), load_shape("hourglass41")]
    chosen += [random_polyomino(25, 1), random_polyomino(64, 2)]
    return chosen[:3] if quick else chosen


def timed_plan(shape: Shape, starts: dict) -> tuple[Plan, float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    plan = make_plan(shape, "distance", starts)
    return plan, time.perf_counter() - wall, time.process_time() - cpu


@dataclass
class Result:
    metrics: dict
    steps_planner_steps: int


def row(shape: Shape, seed: int, with_path: bool) -> tuple[str, Result]:
    n = len(shape)
    starts = starts_for(n, seed)
    plan, wall, cpu = timed_plan(shape, starts)
    m = plan.metrics
    reference = m["reference_distance_m"]
    steps_plan = make_plan(shape, "steps", starts)
    steps_ratio = steps_plan.metrics["total_distance_m"] / reference
    path = "-"
    if with_path:
        p = plan_distance(shape, starts, strategy="path")
        path = f"{p.metrics['total_distance_m'] / reference:.3f} / {p.docking_steps}"
    ratio = m["distance_ratio"]
    line = (
        f"| {shape.name} | {n} | {seed} | {reference:.1f} | **{ratio:.3f}** | "
        f"{m['placement_reference_m']:.1f} | {m['placement_ratio']:.3f} | "
        f"{m['docking_steps']} | {path} | {steps_ratio:.3f} / {steps_plan.docking_steps} | "
        f"{m['lower_bound_steps']} | {by_steps(m)} | {wall:.2f} / {cpu:.2f} |"
    )
    return line, Result(m, steps_plan.docking_steps)


def by_steps(metrics: dict) -> str:
    """Ratio of the least distance found per docking step count; the chosen one in bold."""
    reference = metrics["reference_distance_m"]
    parts = []
    for steps, total in metrics.get("distance_by_steps", {}).items():
        text = f"{steps}: {total / reference:.3f}"
        parts.append(f"**{text}**" if int(steps) == metrics["docking_steps"] else text)
    return ", ".join(parts) or "-"


TRADES = (
    ("0 (least distance)", StepTrade(per_step=0.0)),
    ("1 (the default before 2026-12-14)", StepTrade(per_step=0.01)),
    ("2", StepTrade(per_step=0.02)),
    (f"{STEP_TRADE * 100:g} (default)", StepTrade()),
    ("100 (fewest steps within the goal)", StepTrade(per_step=1.0)),
)


def trade_table(results: list[Result]) -> list[str]:
    """What other `--step-trade` values pick on the same instances: the step counts are
    re-chosen from each plan's `distance_by_steps` (planner/distance.py choose_steps)."""
    lines = [
        "The step trade on these instances (`--step-trade PCT`, distance goal "
        f"{DISTANCE_GOAL:.2f}; re-chosen from each row's distance per docking step count):",
        "",
        "| step trade (%) | within the goal | median ratio | worst ratio | docking steps "
        "minus the steps planner's | median | total |",
        "|---|---:|---:|---:|---|---:|---:|",
    ]
    for label, trade in TRADES:
        ratios, extras = [], []
        for r in results:
            totals = {int(k): v for k, v in r.metrics["distance_by_steps"].items()}
            reference = r.metrics["reference_distance_m"]
            steps = choose_steps(totals, trade, reference)
            ratios.append(totals[steps] / reference)
            extras.append(steps - r.steps_planner_steps)
        lines.append(
            f"| {label} | {sum(x <= GOAL for x in ratios)}/{len(ratios)} | "
            f"{statistics.median(ratios):.3f} | {max(ratios):.3f} | "
            f"{', '.join(f'{e:+d}' for e in extras)} | {statistics.median(extras):+g} | "
            f"{sum(extras):+d} |"
        )
    return lines


def timing(n: int) -> str:
    shape = random_polyomino(n, 0, "blob")
    plan, wall, cpu = timed_plan(shape, starts_for(n, 0))
    m = plan.metrics
    return (
        f"| {shape.name} | {n} | 0 | {m['reference_distance_m']:.1f} | "
        f"**{m['distance_ratio']:.3f}** | {m['placement_reference_m']:.1f} | "
        f"{m['placement_ratio']:.3f} | {m['docking_steps']} | - | - | "
        f"{m['lower_bound_steps']} | {by_steps(m)} | {wall:.1f} / {cpu:.1f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="bundled shapes only, no 1,000")
    parser.add_argument("--large", type=int, default=1000, help="modules of the timing run")
    args = parser.parse_args()
    lines = [
        "| shape | n | seed | reference (m) | ratio (assign) | attainable (m) | "
        "ratio to attainable | docking steps | paper path: ratio / steps | "
        "steps planner: ratio / steps | ceil(log2 n) | ratio by docking steps | "
        "time (s): wall / CPU |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    results = []
    for shape in shapes(args.quick):
        for seed in SEEDS:
            line, result = row(shape, seed, with_path=len(shape) <= 64)
            lines.append(line)
            results.append(result)
            print(line, flush=True)
    ratios = [r.metrics["distance_ratio"] for r in results]
    attainable = [r.metrics["placement_ratio"] for r in results]
    extra_steps = [r.metrics["docking_steps"] - r.steps_planner_steps for r in results]
    if not args.quick:
        line = timing(args.large)
        lines.append(line)
        print(line, flush=True)
    within = sum(1 for r in ratios if r <= GOAL)
    within_attainable = sum(1 for r in attainable if r <= GOAL)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    machine = (
        f"{platform.python_implementation()} {platform.python_version()}, {os.cpu_count()} cores "
        f"(shared with other work; load average at the end {load}), "
        f"{time.strftime('%Y-%m-%d', time.gmtime())}"
    )
    text = "\n".join(
        [
            "# Distance-minimal assembly (`make_plan`, algorithm distance)",
            "",
            f"Machine: {machine}. Command: `python3 -m benchmarks.distance`"
            + (" --quick" if args.quick else "")
            + ".",
            "",
            f"Random starts in a {BOX_M:.0f} m box (heights 1..3 m, numpy seed = `seed`); module "
            "width 0.5 m. Ratio = total distance (planner/distance_model.py) / reference, the "
            "reference being the best placement found with each module flying straight to its "
            "optimally assigned cell (a lower bound up to the placement search, see "
            "planner/assignment.py). 'paper path' is Algorithm 2 as published (Christofides "
            "path split by distance, no step budget); 'steps planner' is Algorithm 1 with the "
            "same starts (ids in reading order). 'attainable' is the tighter lower bound over "
            "the placements a plan can end in (the never-moving final master's start minus "
            "its cell; exact up to 128 modules, see planner/assignment.py "
            "`best_root_placements`): the gap between the two references is what no plan can "
            "recover.",
            "",
            *lines,
            "",
            f"Goal ratio <= {GOAL}: met in {within}/{len(ratios)} instances "
            f"(median {statistics.median(ratios):.3f}, worst {max(ratios):.3f}); against the "
            f"attainable bound in {within_attainable}/{len(attainable)} (median "
            f"{statistics.median(attainable):.3f}, worst {max(attainable):.3f}). Docking "
            f"steps minus the steps planner's: {', '.join(f'{e:+d}' for e in extra_steps)} "
            "(the planner tries up to +3 up to 32 modules, +2 beyond; the step trade passes "
            f"over step counts above {DISTANCE_GOAL:.2f} x the reference while one meets it, "
            f"then one more step must save {STEP_TRADE * 100:g} % of the distance).",
            "",
            *trade_table(results),
            "",
            *NOTES,
        ]
    )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text, encoding="utf-8")
    print(f"-> {RESULTS}")


if __name__ == "__main__":
    main()
