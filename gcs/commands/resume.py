"""`modquad-gcs resume EVENTS`: go on with an assembly whose ground station stopped (a crash,
kill -9, a power cut, or a run that ended with everything holding).

    modquad-gcs resume EVENTS [--link URL ...] [--key FILE] [--report report.json] [--tlog run.tlog]
                       [--wait S] [--step-timeout S] [--force]

EVENTS is the event log of the run (`assemble --events`); the resumed run appends to it, so a
second crash can be resumed the same way. It is locked first (gcs/events.py: a ground station
that still holds it, hung or not, is named and the resume stops), then read. From the log
(gcs/run_log.py writes and fsyncs it ahead of each command, and reads it back as a `SavedRun`):
the plan, the vehicle -> module assignment, the staging geometry, the seq map of every mission
set uploaded, and every step and dock completed. Then, with the fleet:

1. wait for every assigned vehicle and its agent (by system id, on the given links);
2. refuse if any is landing (its lost-ground-station failsafe fired, or an abort);
3. hold everyone, and read each agent's report (its HEARTBEAT mode word, fresh after the hold):
   a docking master that completed its dock of the step in progress counts as docked even if
   the ground station died before it saw that;
4. rebuild the missions from the first plan step with a dock not made (the docks made are left
   out; staging is repeated only by modules that had not finished it; a docking master the
   hold stopped in its DOCK goes on from the DOCK, not staged again), upload them and run
   them to the end with the same runner as `assemble` (Assembly.run_from; the setup is
   gcs/recovery.py `ResumeFromLog`).

A damaged record (a field of the wrong type, a plan that breaks the rules) is a one-line error,
exit 2. So is a damaged line (not an event: it may have held a record a command depended on)
unless --force, which leaves it out with a warning. A partial last line (a crash mid-write) is
left out with a warning: by write-ahead no command depended on it.

Exit 0 when assembled, 1 when the run failed again, 2 for a log it cannot use.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from gcs.assembly import Assembly, AssemblyOptions
from gcs.commands.assemble import add_view_arguments
from gcs.commands.link_args import add_link_arguments, link_options
from gcs.events import EventLog
from gcs.recovery import ResumeFromLog
from gcs.run_log import SavedRun
from gcs.runner import RunOutputs, ViewOptions, execute
from planner.errors import InputError
from planner.shapes import Shape


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "resume",
        help="go on with an assembly from its event log (after the ground station stopped)",
        description="Restart an assembly from its append-only event log without repeating "
        "completed docks.",
    )
    parser.add_argument("events", help="the run's event log (assemble --events); appended to")
    add_link_arguments(parser)  # the same --link (and --key) as the run had
    parser.add_argument("--report", metavar="PATH", help="write report.json here")
    parser.add_argument("--tlog", metavar="PATH", help="MAVLink telemetry log")
    parser.add_argument("--wait", type=float, default=60.0, metavar="S")
    parser.add_argument("--step-timeout", type=float, default=240.0, metavar="S")
    add_view_arguments(parser)
    parser.add_argument(
        "--force",
        action="store_true",
        help="go on without the log's damaged lines (each may have held a record the run "
        "depended on: a dock made may be flown again)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for name in ("wait", "step_timeout"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"--{name.replace('_', '-')} must be a positive number, got {value:g}")
    if not Path(args.events).is_file():  # not created by opening it: a typo stays a typo
        missing = not Path(args.events).exists()
        raise InputError(f"{args.events}: {'no such event log' if missing else 'not a file'}")
    events = EventLog(args.events)  # locked before it is read: nobody appends behind the read
    try:
        saved = SavedRun.from_log(args.events, force=args.force)
        for warning in saved.warnings:
            print(f"modquad-gcs: warning: {warning}", file=sys.stderr)
        if saved.succeeded:
            print(f"modquad-gcs: nothing to resume: {saved.ended}", file=sys.stderr)
            return 0
        cells = frozenset(m.cell for m in saved.plan.modules)
        options = AssemblyOptions(
            shape=Shape(cells, saved.shape),
            config=saved.config,
            wait_timeout_s=args.wait,
            step_timeout_s=args.step_timeout,
        )
        return execute(
            link_options(args),
            RunOutputs(shape_name=saved.shape, report=args.report),
            lambda session, agents: Assembly(
                session, agents, options, session.events, setup=ResumeFromLog(saved)
            ),
            events,
            # The resumed part of the run: its own recording, beside the event log.
            ViewOptions(live=args.view, recording=args.record or f"{args.events}.resumed.rrd"),
        )
    finally:
        events.close()
