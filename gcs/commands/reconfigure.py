"""`modquad-gcs reconfigure SHAPE --from STRUCTURE`: turn the structure flying now into SHAPE.

STRUCTURE is the structure as the ground station knows it: the plan of the assembly that built
it (its final cells and headings; module ids are the vehicles' system ids) or a structure file
(planner/shapes.py load_structure). The reconfiguration planner (planner/reconfigure.py) gives
undock steps, then docks.

Not done yet: flying the undock phases. The command plans, prints the steps and says so
(exit 1); see docs/PROTOCOL.md "Assembly" for what is missing.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from planner.reconfigure import plan_reconfiguration
from planner.shapes import load_shape, load_structure


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "reconfigure",
        help="reconfigure the flying structure into another shape (planning only so far)",
        description="Plan the reconfiguration of the structure flying now into SHAPE.",
    )
    parser.add_argument("shape", help="target: bundled shape name or shape file")
    parser.add_argument(
        "--from",
        dest="structure",
        required=True,
        metavar="PLAN_OR_STRUCTURE",
        help="the structure flying now: the assembly's plan.json or a structure file",
    )
    parser.add_argument("--plan-out", metavar="PATH", help="write the reconfiguration plan")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    structure = load_structure(args.structure)
    target = load_shape(args.shape)
    plan = plan_reconfiguration(structure, target)
    if args.plan_out:
        plan.write(args.plan_out)
    undocks = sum(1 for s in plan.steps if s.kind == "undock")
    print(
        f"reconfiguration of {len(structure.modules)} modules into {target.name}: "
        f"{undocks} undock steps, {plan.docking_steps} docking steps"
    )
    print(
        "modquad-gcs reconfigure: flying undock phases is not implemented yet; plan only",
        file=sys.stderr,
    )
    return 1
