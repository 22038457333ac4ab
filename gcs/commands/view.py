"""`modquad-gcs view --zenoh ENDPOINT [--plan PLAN] [--record PATH] [--port N] [--duration S]`:
the live view of a running fleet, from its Zenoh state (simulator truth when a simulator
publishes it, else the ground station's GPS estimates from `modquad-gcs fleet --zenoh`).

Serves a page on 127.0.0.1 (Rerun's web viewer beside a status table) and prints its address
on stdout as `view: URL` (then `viewer: URL`, Rerun's viewer alone); with --record it also writes the recording. Runs until Ctrl-C or the
end of --duration. Exit 0; 2 for a bad endpoint, plan or duration (one line on stderr).
"""

from __future__ import annotations

import argparse
import math
import threading
from typing import Any

from onboard.interfaces.zenoh_session import error_reason
from planner.errors import InputError


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "view",
        help="live view of a running fleet in the browser (from its Zenoh state)",
        description="Serve a page on 127.0.0.1 showing the fleet live: every module, its "
        "heading and camera field of view, structures, phases, link health and events.",
    )
    parser.add_argument(
        "--zenoh",
        metavar="ENDPOINT",
        required=True,
        help="the fleet's Zenoh endpoint (the simulator's --zenoh, or a router), "
        "e.g. tcp/127.0.0.1:7447",
    )
    parser.add_argument("--plan", metavar="PLAN", help="a plan JSON: its shape is ghosted")
    parser.add_argument("--record", metavar="PATH", help="also record the run (.rrd)")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to serve on (default %(default)s)"
    )
    parser.add_argument("--port", type=int, default=0, help="the page's port (default: a free one)")
    parser.add_argument("--duration", metavar="S", type=float, help="stop after S seconds")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise InputError(f"--duration must be a positive number of seconds, got {args.duration:g}")
    from gcs.view import start_live_view

    try:
        view = start_live_view(
            args.zenoh, plan=args.plan, host=args.host, port=args.port, recording=args.record
        )
    except InputError:
        raise  # a bad plan file: its own one-line message
    except (OSError, ValueError) as exc:
        raise InputError(f"view: {exc}") from None
    except Exception as exc:  # zenoh.ZError: bad endpoint or nothing there
        raise InputError(f"--zenoh {args.zenoh}: {error_reason(exc)}") from None
    print(f"view: {view.url}", flush=True)
    print(f"viewer: {view.viewer_url}", flush=True)
    try:
        threading.Event().wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        view.close()
    return 0
