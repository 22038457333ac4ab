"""`modquad-gcs validate PLAN.json [--target SHAPE]`: check a plan against every docking rule.

Prints one line per violation, then a summary line. Exit 0: valid; 1: invalid;
2: unreadable or ill-formed plan or shape, or bad arguments (one line on stderr).
"""

from __future__ import annotations

import argparse
from typing import Any, TypeVar

from planner.plan import Plan, load_plan
from planner.shapes import Shape, load_shape
from planner.validate import validate_plan

EXIT_VALID = 0
EXIT_INVALID = 1

T = TypeVar("T")


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "validate",
        help="check a plan file against the docking rules",
        description="Check a modquad-plan/1 file against every docking rule "
        "(docs/PLAN_FORMAT.md). Exit 0 if valid, 1 if not, 2 for unreadable input.",
    )
    parser.add_argument("plan", metavar="PLAN.json", help="the plan file")
    parser.add_argument(
        "--target",
        metavar="SHAPE",
        help="also require the final cells to be this shape up to a translation "
        "(a bundled shape name or a shape file)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    plan: Plan = load_plan(args.plan)
    target: Shape | None = None
    if args.target is not None:
        target = load_shape(args.target)
    violations = validate_plan(plan, target)
    for violation in violations:
        print(violation)
    print(_summary(args.plan, plan, target, len(violations)))
    return EXIT_INVALID if violations else EXIT_VALID


def _summary(source: str, plan: Plan, target: Shape | None, count: int) -> str:
    docks = sum(1 for s in plan.steps if s.kind == "dock")
    facts = f"{len(plan.modules)} modules, {len(plan.steps)} steps ({docks} dock)"
    against = f", target {target.name}" if target is not None else ""
    if count == 0:
        return f"{source}: valid ({facts}{against})"
    noun = "violation" if count == 1 else "violations"
    return f"{source}: INVALID: {count} {noun} ({facts}{against})"
