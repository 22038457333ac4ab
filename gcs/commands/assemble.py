"""`modquad-gcs assemble SHAPE`: assemble a structure with the fleet heard on the links.

    modquad-gcs assemble SHAPE [--algorithm steps|distance|multi] [--spares K] [--link URL ...]
                         [--max-steps N] [--step-trade PCT] [--distance-goal R]
                         [--plot plan.png] [--report report.json] [--tlog run.tlog]
                         [--events events.jsonl] [--key FILE] [--land]

Waits for enough vehicles with onboard agents, plans, assigns vehicles to module ids, uploads
each agent's phased mission with read-back and runs the phases with barriers (gcs/assembly.py,
run by gcs/runner.py).
Exit 0 when assembled, 1 when the run failed or was aborted (every vehicle holds; the message
says what failed and what to do), 2 for bad input. Ctrl-C: every vehicle holds, then lands.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from gcs.assembly import Assembly, AssemblyOptions
from gcs.commands.link_args import add_link_arguments, link_options
from gcs.commands.plan import add_step_trade_arguments, step_trade
from gcs.runner import RunOutputs, ViewOptions, execute
from gcs.staging import StagingConfig
from planner.errors import InputError
from planner.shapes import load_shape


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments shared by assemble and reconfigure."""
    add_link_arguments(parser)
    parser.add_argument("--spares", type=int, default=0, metavar="K", help="spare vehicles")
    parser.add_argument("--report", metavar="PATH", help="write report.json here")
    parser.add_argument("--tlog", metavar="PATH", help="MAVLink telemetry log")
    parser.add_argument("--events", metavar="PATH", help="event log (JSON lines)")
    parser.add_argument(
        "--gps-sigma",
        type=float,
        default=1.0,
        metavar="M",
        help="per-axis GPS error of one vehicle, for the staging distances",
    )
    parser.add_argument("--altitude", type=float, default=2.5, metavar="M")
    parser.add_argument(
        "--wait",
        type=float,
        default=60.0,
        metavar="S",
        help="how long to wait for the vehicles (default 60 s)",
    )
    parser.add_argument("--step-timeout", type=float, default=240.0, metavar="S")
    parser.add_argument("--land", action="store_true", help="land the structure at the end")
    add_view_arguments(parser)


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--view",
        action="store_true",
        help="serve the live view of the fleet on 127.0.0.1 (its URL is printed)",
    )
    parser.add_argument(
        "--record",
        metavar="PATH",
        help="the run's recording for `modquad-gcs replay` (default: beside --events, .rrd)",
    )


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "assemble",
        help="assemble a shape with the vehicles and agents heard on the links",
        description="Plan, assign, upload phased missions and run the assembly of SHAPE.",
    )
    parser.add_argument("shape", help="bundled shape name (e.g. square3) or shape file")
    parser.add_argument(
        "--algorithm",
        default="steps",
        choices=("steps", "distance", "multi"),
        help="distance: flown from the vehicles' positions when they are far enough apart; "
        "multi: several parts dock into one waiting part per step (fewer steps)",
    )
    parser.add_argument("--plot", metavar="PNG", help="draw the plan (Fig. 4 style)")
    add_step_trade_arguments(parser)
    add_run_arguments(parser)
    parser.set_defaults(func=run)


def check_run_arguments(args: argparse.Namespace) -> None:
    if args.spares < 0:
        raise InputError(f"--spares must be >= 0, got {args.spares}")
    for name in ("gps_sigma", "altitude", "wait", "step_timeout"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"--{name.replace('_', '-')} must be a positive number, got {value:g}")


def run(args: argparse.Namespace) -> int:
    check_run_arguments(args)
    shape = load_shape(args.shape)
    trade = step_trade(args)
    options = AssemblyOptions(
        shape=shape,
        algorithm=args.algorithm,
        spares=args.spares,
        config=StagingConfig(
            altitude_m=args.altitude, gps_sigma_m=args.gps_sigma, land_at_end=args.land
        ),
        wait_timeout_s=args.wait,
        step_timeout_s=args.step_timeout,
        trade=trade,
    )
    return execute(
        link_options(args),
        run_outputs(args),
        lambda session, agents: Assembly(session, agents, options, session.events),
        view=view_options(args),
    )


def view_options(args: argparse.Namespace) -> ViewOptions:
    """--view, and the recording: --record, else beside the event log (events.jsonl ->
    events.rrd), else none."""
    recording = args.record
    if recording is None and getattr(args, "events", None):
        recording = str(Path(args.events).with_suffix(".rrd"))
    return ViewOptions(live=args.view, recording=recording)


def run_outputs(args: argparse.Namespace) -> RunOutputs:
    """What the run writes: the report, and the plan's picture where the command has --plot."""
    return RunOutputs(shape_name=args.shape, report=args.report, plot=getattr(args, "plot", None))
