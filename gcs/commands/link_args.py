"""The link arguments every command that talks to vehicles shares: --link, --key, --insecure.

`add_link_arguments` adds them once; `link_options` reads them (with --tlog and --events, where
the command has them) into gcs/runner.py `LinkOptions`, which `open_session` opens. A link on an
address other machines can reach needs --key or --insecure (onboard/interfaces/bindings.py).
"""

from __future__ import annotations

import argparse

from gcs.link import DEFAULT_URL, parse_link_url
from gcs.runner import LinkOptions
from onboard.interfaces.bindings import INSECURE_FLAG, INSECURE_HELP, check_link_exposure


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
    parser.add_argument(INSECURE_FLAG, action="store_true", help=INSECURE_HELP)


def link_options(args: argparse.Namespace) -> LinkOptions:
    """The links (default DEFAULT_URL), the key, and the tlog and event log if the command has
    those arguments. InputError (one line) for a bad URL, or an unsigned link other machines
    can reach without --insecure."""
    urls = tuple(args.link or [DEFAULT_URL])
    for url in urls:
        check_link_exposure(f"--link {url}", parse_link_url(url).host, args.key, args.insecure)
    return LinkOptions(
        urls=urls,
        key=args.key,
        tlog=getattr(args, "tlog", None),
        events=getattr(args, "events", None),
    )
