"""Plan the assembly of a shape drawn in ASCII art, check the plan and plot it to a PNG.

A shape is drawn with '#' for a module and '.' for an empty cell, top row first (the format of
planner/shapes.py and of the bundled shapes in planner/shapes/). The planner chooses the
structure's master, the docking order and every module's camera heading; the validator checks
the plan against the docking rules; the picture shows the structure, its docks by step and the
connections made per step.

    python3 examples/plan_shape.py                     # the arch below, to plan.png
    python3 examples/plan_shape.py my_shape.txt --out my_shape.png
"""

import argparse
from pathlib import Path

from planner.api import make_plan
from planner.plot import plot_plan
from planner.shapes import parse_shape
from planner.validate import validate_plan

ARCH = """\
#####
#...#
#...#
"""


def ids(modules: list[int]) -> str:
    return "+".join(str(m) for m in modules)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ascii_file", nargs="?", help="a shape in ASCII art (default: an arch)")
    parser.add_argument("--out", default="plan.png", help="the picture to write (PNG)")
    args = parser.parse_args()

    if args.ascii_file:
        path = Path(args.ascii_file)
        shape = parse_shape(path.read_text(encoding="utf-8"), str(path), name=path.stem)
    else:
        shape = parse_shape(ARCH, "ARCH", name="arch")
    print(f"shape {shape.name}: {len(shape)} modules")
    print(shape.to_ascii(), end="")

    plan = make_plan(shape)  # the default algorithm: fewest docking steps
    print(f"plan: master {plan.master}, {plan.docking_steps} docking steps")
    for step in plan.steps:
        docks = ", ".join(f"{ids(a.docking)} onto {ids(a.waiting)}" for a in step.actions)
        print(f"  step {step.index}: {docks}")

    problems = validate_plan(plan, shape)
    for problem in problems:
        print(f"  invalid: {problem}")
    print("plan valid" if not problems else f"plan INVALID ({len(problems)} problems)")

    plot_plan(plan, args.out, title=shape.name)
    print(f"wrote {args.out}")
    return 0 if not problems else 1


if __name__ == "__main__":
    raise SystemExit(main())
