"""The link arguments every command that talks to vehicles shares: --link and --key.

`add_link_arguments` adds them once; `link_options` reads them (with --tlog and --events, where
the command has them) into gcs/runner.py `LinkOptions`, which `open_session` opens.
"""

from __future__ import annotations

import argparse

from gcs.link import DEFAULT_URL
from gcs.runner import LinkOptions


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


def link_options(args: argparse.Namespace) -> LinkOptions:
    """The links (default DEFAULT_URL), the key, and the tlog and event log if the command has
    those arguments."""
    return LinkOptions(
        urls=tuple(args.link or [DEFAULT_URL]),
        key=args.key,
        tlog=getattr(args, "tlog", None),
        events=getattr(args, "events", None),
    )
