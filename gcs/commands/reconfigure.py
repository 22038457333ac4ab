"""`modquad-gcs reconfigure SHAPE`: turn the structure flying now into SHAPE.

    modquad-gcs reconfigure SHAPE [--from PLAN_OR_STRUCTURE] [--plan-out plan.json] [--plan-only]
                            [--link URL ...] [--report report.json] [--tlog run.tlog]
                            [--events events.jsonl] [--land] [--step-timeout S] ...

Without --from, the structure is read from what the fleet reports: the agents' latch sensors
(which module is latched on which face) and the vehicles' headings (gcs/flying_structure.py).
With it, STRUCTURE is the structure as the ground station knows it: the plan of the assembly
that built it (its final cells and headings; module ids are the vehicles' system ids) or a
structure file (planner/shapes.py load_structure). Either way the vehicles must report it:
every module heard with its agent, flying, each where the structure puts it (GPS). The
reconfiguration planner gives undock steps, then docks; gcs/reconfiguration.py flies them with
the assembly's runner. `--plan-only` plans and prints without flying (without --from it still
connects, to read the structure). Exit 0 when reconfigured (or planned), 1 when the run failed
(every vehicle holds; the message says what failed and what to do), 2 for bad input.
"""

from __future__ import annotations

import argparse
from typing import Any

from gcs.assembly import AssemblyOptions
from gcs.commands.assemble import (
    add_run_arguments,
    check_run_arguments,
    run_outputs,
    view_options,
)
from gcs.commands.link_args import link_options
from gcs.reconfiguration import reconfiguration
from gcs.runner import execute
from gcs.staging import StagingConfig
from planner.errors import InputError
from planner.plan import Plan
from planner.reconfigure import plan_reconfiguration
from planner.shapes import load_shape, load_structure


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "reconfigure",
        help="reconfigure the flying structure into another shape",
        description="Plan the reconfiguration of the structure flying now into SHAPE and fly it.",
    )
    parser.add_argument("shape", help="target: bundled shape name or shape file")
    parser.add_argument(
        "--from",
        dest="structure",
        metavar="PLAN_OR_STRUCTURE",
        help="the structure flying now: the assembly's plan.json or a structure file "
        "(default: as the agents' latch reports and the headings give it)",
    )
    parser.add_argument("--plan-out", metavar="PATH", help="write the reconfiguration plan")
    parser.add_argument("--plan-only", action="store_true", help="plan and print; fly nothing")
    parser.add_argument("--plot", metavar="PNG", help="draw the reconfiguration plan")
    add_run_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_run_arguments(args)
    if args.spares:
        raise InputError("reconfigure takes no --spares (the structure's modules are the fleet)")
    target = load_shape(args.shape)
    options = AssemblyOptions(
        shape=target,
        config=StagingConfig(
            altitude_m=args.altitude,
            gps_sigma_m=args.gps_sigma,
            land_at_end=args.land,
            takeoff=False,
        ),
        wait_timeout_s=args.wait,
        step_timeout_s=args.step_timeout,
    )

    def announce(plan: Plan) -> None:
        if args.plan_out:
            plan.write(args.plan_out)
        undocks = sum(1 for s in plan.steps if s.kind == "undock")
        print(
            f"reconfiguration of {len(plan.modules)} modules into {target.name}: "
            f"{undocks} undock steps, {plan.docking_steps} docking steps",
            flush=True,
        )

    if args.structure is None:  # read from the fleet: plan (and maybe fly) once it is read
        return execute(
            link_options(args),
            run_outputs(args),
            lambda session, agents: reconfiguration(
                session,
                agents,
                options,
                None,
                session.events,
                on_plan=announce,
                plan_only=args.plan_only,
            ),
            view=view_options(args),
        )
    structure = load_structure(args.structure)
    plan = plan_reconfiguration(structure, target)
    announce(plan)
    if args.plan_only:
        return 0
    return execute(
        link_options(args),
        run_outputs(args),
        lambda session, agents: reconfiguration(
            session, agents, options, structure, session.events, plan=plan
        ),
        view=view_options(args),
    )
