"""`modquad-gcs abort [--link URL ...] [--key FILE]`: every onboard agent heard holds, then lands.

Listens for the agents' heartbeats (1 Hz) for --listen seconds, then sends each agent the abort
command (onboard/interfaces/phases.py ABORT_COMMAND; retried until acknowledged) and prints one line per
agent. Exit 0 if every agent heard acknowledged, 1 if one did not or none was heard, 2 for bad
input. With --events it appends its record without the log's lock (gcs/events.py): the run
that holds it may be the one that hung.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from typing import Any

from gcs.assembly import abort_fleet
from gcs.commands.link_args import add_link_arguments, link_options
from gcs.mission_upload import AgentLink
from gcs.runner import open_session
from planner.errors import InputError


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "abort",
        help="every vehicle's agent holds, then lands",
        description="Send the abort command (hold, then land) to every onboard agent heard.",
    )
    add_link_arguments(parser)
    parser.add_argument(
        "--listen",
        type=float,
        default=2.5,
        metavar="S",
        help="how long to listen for agents first (default 2.5 s)",
    )
    parser.add_argument("--tlog", metavar="PATH")
    parser.add_argument("--events", metavar="PATH")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.listen) and args.listen > 0):
        raise InputError(f"--listen must be a positive number of seconds, got {args.listen:g}")
    # Without the event log's lock: the run that holds it may be the one that hung.
    session = open_session(dataclasses.replace(link_options(args), events_exclusive=False))
    events = session.events
    agents = AgentLink(session)
    try:
        session.start()
        time.sleep(args.listen)
        keys = agents.agents()
        if not keys:
            print("modquad-gcs abort: no agent heard", file=sys.stderr)
            return 1
        results = abort_fleet(agents, keys, events.record if events else None)
        for (link, sysid), name in sorted(results.items()):
            print(f"link {link} agent {sysid}: {name}")
        return 0 if all(r == "ACCEPTED" for r in results.values()) else 1
    finally:
        agents.close()
        session.close()
