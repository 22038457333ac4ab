"""`modquad-gcs reconfigure SHAPE --from STRUCTURE`: turn the structure flying now into SHAPE.

STRUCTURE is the structure as the ground station knows it: the plan of the assembly that built
it (its final cells and headings; module ids are the vehicles' system ids) or a structure file
(planner/shapes.py load_structure). The reconfiguration planner (planner/reconfigure.py) gives
undock steps, then docks.

Not done yet: flying it. The command plans, prints the steps, checks which docks the
simulator could fly and says so (exit 1). The simulator moves a structure only by its master
(the waiting side's master after a dock, the old master's side keeps it after an undock, the
module on the cut commands the other side), and a dock needs its docking master (the module
whose camera faces the docking direction) to command its structure; there is no MAVLink way to
hand command to another member, so a dock whose docking master is a member of a kept piece
cannot be flown.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from planner.plan import DockAction, Plan, UndockAction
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
    master = _master_of(args.structure) or min(m.id for m in structure.modules)
    for line in blocked_docks(plan, master):
        print(f"  cannot fly: {line}")
    print(
        "modquad-gcs reconfigure: flying a reconfiguration is not implemented yet; plan only",
        file=sys.stderr,
    )
    return 1


def blocked_docks(plan: Plan, master: int) -> list[str]:
    """Docks whose docking master would not command its structure in the simulator. Undocks
    give the detached part to one of its modules on the cut: the one that docks next if it is
    there (the ground station chooses which module releases the latch)."""
    assert plan.initial is not None
    cell = {m.id: m.cell for m in plan.initial}
    of: dict[int, int] = {m.id: master for m in plan.initial}
    later_masters = [a.docking_master for s in plan.steps if s.kind == "dock" for a in s.actions]
    out = []
    for number, step in enumerate(plan.steps, start=1):
        for action in step.actions:
            if isinstance(action, UndockAction):
                moving, staying = set(action.moving), set(action.staying)
                detached = staying if of[next(iter(moving))] in moving else moving
                other = (moving | staying) - detached
                cut = [m for m in detached if any(_adjacent(cell[m], cell[o]) for o in other)]
                head = next((m for m in later_masters if m in cut), min(cut))
                for m in detached:
                    of[m] = head
            elif isinstance(action, DockAction):
                a = action.docking_master
                if of[a] != a:
                    out.append(
                        f"step {number}: docking master {a} is not the master of its structure "
                        f"(module {of[a]} commands it)"
                    )
                waiting_master = of[action.tag_module]
                for m in [k for k, v in of.items() if v == of[a]]:
                    of[m] = waiting_master
    return out


def _master_of(path: str) -> int | None:
    """The structure's master when the file is a plan (its "master"), else None."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    master = data.get("master") if isinstance(data, dict) else None
    return master if isinstance(master, int) and not isinstance(master, bool) else None


def _adjacent(a: tuple[int, int], b: tuple[int, int]) -> bool:
    return abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1
