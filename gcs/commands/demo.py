"""`modquad-gcs demo [SHAPE]`: simulator + agents + ground station, assembling SHAPE.

    modquad-gcs demo [SHAPE] [--algorithm steps|distance|multi] [--speed K] [--seed S] [--spares K]
                     [--max-steps N] [--step-trade PCT] [--distance-goal R]
                     [--report report.json] [--plot plan.png] [--connections conn.png]
                     [--events events.jsonl] [--tlog run.tlog] [--agents-per-process K]

With `--algorithm distance` the simulated modules start scattered (seeded by --seed) rather
than on a 2 m grid, and the plan is flown from where they start when that is safe
(gcs/staging.py `starts_staging`). Everything it starts is stopped at the end, also on Ctrl-C
or failure (gcs/demo.py).
Exit 0 on success, 1 if the assembly failed, 2 for bad input.
"""

from __future__ import annotations

import argparse
import math
import signal
from types import FrameType
from typing import Any

from gcs.commands.plan import add_step_trade_arguments, step_trade
from gcs.demo import DemoOptions, default_agents_per_process, run_demo
from onboard.interfaces.calibration import DICTIONARY_SIZES, default_calibration
from onboard.interfaces.signing import load_key
from planner.errors import InputError
from planner.shapes import load_shape
from sitl_mock.sim import CliError, add_world_arguments
from sitl_mock.sim import Options as SimOptions
from sitl_mock.sim import validate as validate_sim_options


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="simulate a fleet with agents and assemble a shape, end to end",
        description="Start modquad-sitl, one modquad-agent per vehicle and the ground station; "
        "assemble SHAPE; write report.json and the pictures; stop everything.",
    )
    parser.add_argument("shape", nargs="?", default="square3", help="bundled name or file")
    parser.add_argument(
        "--algorithm",
        default="steps",
        choices=("steps", "distance", "multi"),
        help="distance: the modules start scattered (seeded) and are flown from there; "
        "multi: several parts dock into one waiting part per step (fewer steps)",
    )
    add_step_trade_arguments(parser)
    add_world_arguments(parser)  # --speed, --seed, --gps-noise, ...: the simulator's own
    parser.add_argument("--spares", type=int, default=0)
    parser.add_argument(
        "--view",
        action="store_true",
        help="serve the live view of the fleet on 127.0.0.1 (the URL is printed); every run "
        "records run.rrd in its log folder for `modquad-gcs replay`",
    )
    parser.add_argument("--report", default="report.json", metavar="PATH")
    parser.add_argument("--plot", default="plan.png", metavar="PNG")
    parser.add_argument("--connections", default="connections.png", metavar="PNG")
    parser.add_argument("--events", metavar="PATH")
    parser.add_argument("--tlog", metavar="PATH")
    parser.add_argument("--step-timeout", type=float, default=240.0, metavar="S")
    parser.add_argument("--logs", metavar="DIR", help="keep the processes' logs here")
    parser.add_argument(
        "--reconfigure-to", metavar="SHAPE", help="then reconfigure the structure into SHAPE"
    )
    parser.add_argument(
        "--key", metavar="FILE", help="fleet signing key (default: a new key for this run)"
    )
    parser.add_argument(
        "--agents-per-process",
        type=int,
        default=None,
        metavar="K",
        help="host K agents per modquad-agent process (default: 1, or 8 above 16 vehicles: "
        "41 agent processes do not fit two cores)",
    )
    parser.set_defaults(func=run)


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def simulator_options(args: argparse.Namespace) -> SimOptions:
    """The simulated world the demo asked for, checked as the simulator checks it."""
    world = SimOptions(
        seed=args.seed,
        speed=args.speed,
        pace_grace=args.pace_grace,
        no_pacing=args.no_pacing,
        gps_noise=args.gps_noise,
        gps_common=args.gps_common,
        no_wind=args.no_wind,
    )
    try:
        validate_sim_options(world)
    except CliError as exc:
        raise InputError(str(exc)) from None
    return world


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.step_timeout) and args.step_timeout > 0):
        raise InputError(f"--step-timeout must be a positive number, got {args.step_timeout:g}")
    if args.spares < 0:
        raise InputError(f"--spares must be >= 0, got {args.spares}")
    world = simulator_options(args)
    if args.agents_per_process is not None and args.agents_per_process < 1:
        raise InputError(f"--agents-per-process must be >= 1, got {args.agents_per_process}")
    shape = load_shape(args.shape)  # a bad shape is one line before anything starts
    _check_tag_ids(args.shape, len(shape) + args.spares)
    trade = step_trade(args)
    if args.reconfigure_to:
        _check_reconfiguration(args.shape, args.reconfigure_to)
    if args.key:
        load_key(args.key)  # so is a bad key file
    # SIGTERM ends the demo like Ctrl-C: vehicles hold and land, every child process is stopped.
    signal.signal(signal.SIGTERM, _interrupt)
    report = run_demo(
        DemoOptions(
            shape=args.shape,
            algorithm=args.algorithm,
            trade=trade,
            spares=args.spares,
            simulator=world,
            report=args.report,
            plot=args.plot,
            connections_plot=args.connections,
            events=args.events,
            tlog=args.tlog,
            step_timeout_s=args.step_timeout,
            log_dir=args.logs,
            reconfigure_to=args.reconfigure_to,
            key=args.key,
            agents_per_process=args.agents_per_process
            or default_agents_per_process(len(shape) + args.spares),
            view=args.view,
            progress=True,
        )
    )
    print(
        f"modquad-gcs demo: {args.shape}: {'success' if report['success'] else 'FAILED'}, "
        f"{report['docking_steps']} docking steps, wall {report['wall_time_s']:.1f} s, "
        f"sim {report['sim_time_s']} s; report {args.report}"
    )
    print(f"modquad-gcs demo: {pace_summary(report)}")
    again = report.get("reconfiguration")
    if again is not None:
        print(f"modquad-gcs demo: reconfiguration into {args.reconfigure_to}: "
              f"{'success' if again['success'] else 'FAILED'}: {again['message']}")  # fmt: skip
    ok = report["success"] and (args.reconfigure_to is None or bool(again and again["success"]))
    return 0 if ok else 1


def _check_tag_ids(shape: str, fleet: int) -> None:
    """Every simulated module must carry tags of its own: the tag dictionary's ids run out
    (onboard/interfaces/calibration.py), and a module without tags cannot be docked onto."""
    cal = default_calibration()
    limit = cal.max_module_id
    if fleet > limit:
        raise InputError(
            f"{shape}: {fleet} modules, but the camera tags name modules 1..{limit} only "
            f"({cal.tags_per_module} tagged faces x {cal.markers_per_face} markers of the "
            f"{DICTIONARY_SIZES[cal.tag_dictionary]} {cal.tag_dictionary} ids)"
        )


def _check_reconfiguration(shape: str, target: str) -> None:
    """The target is readable and has as many cells as the shape (one line, exit 2, if not)."""
    size, target_size = len(load_shape(shape)), len(load_shape(target))
    if size != target_size:
        raise InputError(
            f"--reconfigure-to {target}: {target_size} modules, but {shape} has {size}"
        )


def pace_summary(report: dict) -> str:
    """`assembly: sim 93.1 s in wall 120.4 s, rtf 0.77 (target max); waited 30.2 s for cameras
    (most on module 4 12.0 s)`."""
    sim, wall = report.get("assembly_sim_time_s"), report.get("assembly_wall_time_s")
    figures = report.get("simulator") or {}
    if sim is None or wall is None:
        return "assembly: no simulator figures"
    text = (
        f"assembly: sim {sim:.1f} s in wall {wall:.1f} s, rtf {figures.get('rtf') or 0:.2f} "
        f"(target {figures.get('speed_target')})"
    )
    waited, on = figures.get("waited_s"), figures.get("waited_on") or {}
    if waited is not None:
        text += f"; waited {waited:.1f} s for cameras"
        if on:
            module, seconds = next(iter(on.items()))
            text += f" (most on module {module} {seconds:.1f} s)"
    if figures.get("dropped"):
        text += f"; gave up waiting for modules {figures['dropped']}"
    return text
