"""The link arguments every command that talks to vehicles shares: --link and --key.

`add_link_arguments` adds them once; `open_session` opens the links (signed when --key is
given) with the tlog and event log. The key is read before any socket is bound, so a bad key
file is one line and exit 2 with nothing opened.
"""

from __future__ import annotations

import argparse

from gcs.fleet import FleetSession
from gcs.link import DEFAULT_URL
from onboard.interfaces.signing import load_key


def add_link_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--link",
        metavar="URL",
        action="append",
        help=f"udpin:HOST:PORT to listen on; repeat for more links (default {DEFAULT_URL})",
    )
    parser.add_argument(
        "--key",
        metavar="FILE",
        help="fleet signing key (modquad-gcs keys new): sign every packet, refuse unsigned ones",
    )


def open_session(args: argparse.Namespace) -> FleetSession:
    """A FleetSession on args.link (default DEFAULT_URL) with args.tlog / args.events."""
    key = load_key(args.key) if args.key else None
    session = FleetSession.open(
        args.link or [DEFAULT_URL], getattr(args, "tlog", None), getattr(args, "events", None)
    )
    if key is not None:
        session.hub.enable_signing(key)  # before start(): even the first heartbeat is signed
    return session
