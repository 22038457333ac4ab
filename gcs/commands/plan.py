"""`modquad-gcs plan SHAPE`: plan the assembly of a shape, write the plan (and a picture).

SHAPE is a bundled shape name (`modquad-gcs plan --list`) or a shape file (ASCII or JSON).
`--algorithm distance --starts STARTS.json` plans the least flying from those starts;
`--max-steps`, `--step-trade` and `--distance-goal` set what it gives up in docking steps for
it (planner/distance.py StepTrade; assemble and demo take the same three).
Prints a short summary; shows progress on stderr (when it is a terminal) for shapes above
PROGRESS_MIN_MODULES modules.
The plan is checked by the validator before it is written: a plan breaking a rule is a
planner bug, reported with exit code 1 and never written.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from planner.api import make_plan
from planner.assembly import ProgressFn
from planner.distance import (
    DISTANCE_GOAL,
    EXTRA_STEPS,
    EXTRA_STEPS_LARGE,
    EXTRA_STEPS_SMALL,
    LARGE_MODULES,
    SMALL_MODULES,
    STEP_TRADE,
    StepTrade,
)
from planner.errors import InputError, PlanningError
from planner.plan import ALGORITHMS, Plan
from planner.shapes import Shape, bundled_shape_names, load_shape
from planner.starts import load_starts
from planner.validate import validate_plan

PROGRESS_MIN_MODULES = 500
EXIT_PLANNER_BUG = 1


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plan",
        help="plan the assembly of a target shape",
        description="Plan the assembly of a target shape and write a modquad-plan/1 file.",
    )
    parser.add_argument("shape", nargs="?", help="bundled shape name or shape file path")
    parser.add_argument(
        "--algorithm",
        default="steps",
        choices=[a for a in ALGORITHMS if a != "reconfigure"],
        help="steps: fewest sequential docking steps (default); distance: least flying; "
        "multi: several parts dock into one waiting part per step (fewer steps)",
    )
    parser.add_argument("--starts", metavar="STARTS.json", help="module start positions (m)")
    add_step_trade_arguments(parser)
    parser.add_argument("--out", default="plan.json", help="plan file to write (plan.json)")
    parser.add_argument("--plot", metavar="PLAN.png", help="also draw the plan to this PNG")
    parser.add_argument("--list", action="store_true", help="list the bundled shapes and exit")
    parser.set_defaults(func=run)


def add_step_trade_arguments(parser: argparse.ArgumentParser) -> None:
    """The distance planner's step budget: shared by plan, assemble and demo."""
    parser.add_argument(
        "--max-steps",
        type=int,
        metavar="N",
        help=f"distance: at most N docking steps (default: the steps planner's count + "
        f"{EXTRA_STEPS_SMALL}, +{EXTRA_STEPS} above {SMALL_MODULES} modules, "
        f"+{EXTRA_STEPS_LARGE} above {LARGE_MODULES})",
    )
    parser.add_argument(
        "--step-trade",
        type=float,
        metavar="PCT",
        help=f"distance: one more docking step must save PCT %% of the distance "
        f"(default {STEP_TRADE * 100:g}; 0: least distance at any step count)",
    )
    parser.add_argument(
        "--distance-goal",
        type=float,
        metavar="R",
        help=f"distance: no fewer steps than it takes to fly within R x the straight-flight "
        f"reference, when some step count does (default {DISTANCE_GOAL:g})",
    )


def run(args: argparse.Namespace) -> int:
    if args.list:
        for name in bundled_shape_names():
            print(f"{name:12s} {len(load_shape(name))} modules")
        return 0
    if not args.shape:
        print("modquad-gcs plan: error: a SHAPE is required (or --list)", file=sys.stderr)
        return 2
    check_outputs(args.out, args.plot)
    shape = load_shape(args.shape)
    starts = load_starts(args.starts, len(shape)) if args.starts else None
    trade = step_trade(args)
    try:
        # A bar only where someone watches: large shapes, stderr a terminal.
        show = len(shape) > PROGRESS_MIN_MODULES and sys.stderr.isatty()
        with _progress(show) as progress:
            plan = make_plan(shape, args.algorithm, starts, progress, trade)
        problems = _validate(plan, shape)
    except PlanningError as exc:
        print(f"modquad-gcs plan: planner bug: {exc}", file=sys.stderr)
        return EXIT_PLANNER_BUG
    if problems:
        print(
            f"modquad-gcs plan: planner bug: the plan breaks {len(problems)} rule(s), "
            f"first: {problems[0]}; not written",
            file=sys.stderr,
        )
        return EXIT_PLANNER_BUG
    write_plan(plan, args.out)
    metrics = plan.metrics
    print(f"{shape.name}: {len(shape)} modules, master {plan.master} -> {args.out}")
    print(
        f"  docking steps {metrics['docking_steps']} (lower bound {metrics['lower_bound_steps']}), "
        f"planned in {metrics['planning_time_s']:.3f} s"
    )
    if "binary_docking_steps" in metrics:  # multi plans: against the binary plan
        print(
            f"  binary plan {metrics['binary_docking_steps']} steps; up to "
            f"{metrics['most_dockers']} parts dock into one waiting part"
        )
    if "total_distance_m" in metrics:
        print(f"  total distance {metrics['total_distance_m']:.2f} m")
    if "distance_ratio" in metrics:  # distance plans: vs the straight-flight reference
        print(
            f"  distance ratio {metrics['distance_ratio']:.3f} x reference "
            f"{metrics['reference_distance_m']:.2f} m (best placement, straight flights)"
        )
    if "placement_ratio" in metrics:  # vs the placements a plan can end in (master unmoved)
        print(
            f"  placement ratio {metrics['placement_ratio']:.3f} x attainable "
            f"{metrics['placement_reference_m']:.2f} m (final master unmoved, straight flights)"
        )
    if "distance_by_steps" in metrics:
        print(f"  by docking steps: {_by_steps(metrics)}")
    if args.plot:
        write_plot(plan, args.plot, shape.name)
    return 0


def step_trade(args: argparse.Namespace) -> StepTrade | None:
    """The step budget given on the command line (None: the planner's defaults)."""
    if args.max_steps is None and args.step_trade is None and args.distance_goal is None:
        return None
    if args.algorithm != "distance":
        raise InputError("--max-steps, --step-trade and --distance-goal need --algorithm distance")
    default = StepTrade()
    per_step = default.per_step if args.step_trade is None else args.step_trade / 100
    goal = default.goal if args.distance_goal is None else args.distance_goal
    return StepTrade(args.max_steps, per_step, goal)  # it refuses bad values


def _by_steps(metrics: dict) -> str:
    """The least distance found per step count, its ratio, and which one the trade chose."""
    reference = metrics["reference_distance_m"]
    parts = []
    for steps, total in metrics["distance_by_steps"].items():
        chosen = ", chosen" if int(steps) == metrics["docking_steps"] else ""
        parts.append(f"{steps}: {total:.2f} m ({total / reference:.3f}x{chosen})")
    return "; ".join(parts)


def _validate(plan: Plan, shape: Shape) -> list[str]:
    return [v.message for v in validate_plan(plan, shape)]


def check_outputs(out: str, plot: str | None) -> None:
    """Fail before planning (which can take seconds) if an output cannot be written."""
    _check_writable(out, "plan")
    if plot:
        _check_writable(plot, "plot")
        _check_image_type(plot)
        if Path(plot).resolve() == Path(out).resolve():
            raise InputError(f"{plot}: cannot write the plot: it is the plan file (--out)")


def write_plan(plan: Plan, out: str) -> None:
    try:
        plan.write(out)
    except OSError as exc:
        raise InputError(f"{out}: cannot write the plan ({exc.strerror})") from None


def write_plot(plan: Plan, path: str, title: str) -> None:
    from planner.plot import plot_plan  # matplotlib only when a plot is asked for

    try:
        plot_plan(plan, path, title)
    except OSError as exc:
        raise InputError(f"{path}: cannot write the plot ({exc.strerror})") from None
    print(f"  plot -> {path}")


def _check_image_type(path: str) -> None:
    """The plot's type comes from its suffix (matplotlib's savefig); without a known one it
    would fail after planning, or (no suffix) write PATH.png instead of PATH."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in FigureCanvasAgg.get_supported_filetypes():
        found = f"'.{suffix}'" if suffix else "no suffix"
        raise InputError(
            f"{path}: cannot write the plot: {found} is not an image type (use .png, .svg, .pdf)"
        )


def _check_writable(path: str, what: str) -> None:
    folder = Path(path).resolve().parent
    if not folder.is_dir():
        raise InputError(f"{path}: cannot write the {what}: no such directory {folder}")
    if Path(path).is_dir():
        raise InputError(f"{path}: cannot write the {what}: it is a directory")


@contextmanager
def _progress(enabled: bool) -> Iterator[ProgressFn | None]:
    if not enabled:
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
    ) as bar:
        task = bar.add_task("planning", total=1.0)

        def report(phase: str, fraction: float) -> None:
            bar.update(task, description=phase, completed=fraction)

        yield report
