"""`modquad-gcs reconfigure-plan --from CURRENT.json --to SHAPE`: turn an existing structure
into a target shape, breaking it up as little as needed (planner/reconfigure.py).

CURRENT.json is {"modules": [{"id", "cell", "heading"}, ...]} or an earlier plan (its final
structure). The plan is checked by the validator before it is written; a plan breaking a
rule is a planner bug (exit 1, nothing written). Bad input: one line, exit 2.
"""

from __future__ import annotations

import argparse
import sys

from gcs.commands.plan import check_outputs, write_plan, write_plot
from planner.errors import PlanningError
from planner.reconfigure import plan_reconfiguration
from planner.shapes import load_shape, load_structure
from planner.validate import validate_plan

EXIT_PLANNER_BUG = 1


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "reconfigure-plan",
        help="plan the reconfiguration of an existing structure into a target shape",
        description="Plan undock and dock steps turning an existing structure into a target "
        "shape, keeping attached whatever fits; writes a modquad-plan/1 file.",
    )
    parser.add_argument(
        "--from",
        dest="current",
        required=True,
        metavar="CURRENT.json",
        help='existing structure {"modules": [{"id", "cell", "heading"}]} or a plan file',
    )
    parser.add_argument("--to", dest="target", required=True, metavar="SHAPE", help="target")
    parser.add_argument("--out", default="plan.json", help="plan file to write (plan.json)")
    parser.add_argument("--plot", metavar="PLAN.png", help="also draw the plan to this PNG")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_outputs(args.out, args.plot)
    structure = load_structure(args.current)
    target = load_shape(args.target)
    try:
        plan = plan_reconfiguration(structure, target)
    except PlanningError as exc:
        print(f"modquad-gcs reconfigure-plan: planner bug: {exc}", file=sys.stderr)
        return EXIT_PLANNER_BUG
    problems = validate_plan(plan, target)
    if problems:
        print(
            f"modquad-gcs reconfigure-plan: planner bug: the plan breaks {len(problems)} "
            f"rule(s), first: {problems[0]}; not written",
            file=sys.stderr,
        )
        return EXIT_PLANNER_BUG
    write_plan(plan, args.out)
    m = plan.metrics
    print(f"{structure.name} -> {target.name}: {len(plan.modules)} modules -> {args.out}")
    print(
        f"  steps {m['total_steps']} ({m['undocking_steps']} undock + {m['docking_steps']} dock)"
        f" vs {m['full_disassembly_steps']} for full disassembly"
    )
    print(
        f"  pieces {m['pieces']}, modules kept attached {m['kept_modules']} "
        f"(largest piece {m['largest_piece']}), planned in {m['planning_time_s']:.3f} s"
    )
    if args.plot:
        write_plot(plan, args.plot, f"{structure.name} -> {target.name}")
    return 0
