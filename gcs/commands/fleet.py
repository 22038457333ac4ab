"""`modquad-gcs fleet [--link URL ...] [--key FILE] [--duration S]`: a live table of every vehicle heard.

Listens on each link (default udpin:127.0.0.1:14550; give --link once per port for fleets above
~250 vehicles), discovers vehicles by HEARTBEAT and shows per vehicle: link, system id, PX4 mode,
armed, battery, GPS fix and position, link health (heartbeat age, message rate, loss from MAVLink
sequence numbers) and the onboard agent (component 191) with its phase. On a terminal the table
refreshes live; otherwise (or at the end of --duration) it is printed once. The summary counts
the errors the intake survived (a full disk under --tlog, ...) and the Zenoh events dropped for
a slow subscriber. Exit 0; 1 if the intake stopped (the ground station went deaf: it says why
and stops early); 2 for a bad URL, a port that cannot be bound, or a bad duration (one line on
stderr).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

from gcs.commands.link_args import add_link_arguments, link_options
from gcs.fleet import FleetSession, Vehicle
from gcs.runner import open_session
from gcs.state_publisher import FleetStatePublisher
from planner.errors import InputError

GPS_FIX_NAMES = {0: "none", 1: "no fix", 2: "2D", 3: "3D", 4: "DGPS", 5: "RTK float", 6: "RTK"}
REFRESH_HZ = 4.0


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "fleet",
        help="live table of the vehicles and agents heard on the MAVLink links",
        description="Listen on one or more UDP MAVLink links and show every vehicle: mode, "
        "armed, battery, GPS, link health and its onboard agent's phase.",
    )
    add_link_arguments(parser)
    parser.add_argument(
        "--duration",
        metavar="S",
        type=float,
        help="stop after S seconds and print the table (default: until Ctrl-C)",
    )
    parser.add_argument("--tlog", metavar="PATH", help="also write a MAVLink telemetry log")
    parser.add_argument("--events", metavar="PATH", help="also append events (JSON lines)")
    parser.add_argument(
        "--zenoh",
        metavar="ENDPOINT",
        help="also publish fleet state and events on Zenoh (modquad/gcs/fleet, "
        "modquad/gcs/events), connecting to a router there, e.g. tcp/127.0.0.1:7447",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    duration = args.duration
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise InputError(f"--duration must be a positive number of seconds, got {duration:g}")
    publisher = None if args.zenoh is None else FleetStatePublisher.open(args.zenoh)  # first
    try:
        session = open_session(link_options(args))
    except InputError:
        if publisher is not None:
            publisher.close()
        raise
    session.publisher = publisher
    hub = session.hub
    console = Console() if Console().is_terminal else Console(width=170)
    # Say where we listen (port 0 picks a free port), so scripts can point vehicles at it.
    print(f"listening on {', '.join(link.url for link in hub.links)}", file=sys.stderr, flush=True)
    try:
        session.start()
        deaf = _watch(session, console, duration)
    finally:
        session.close()
    console.print(fleet_table(session))
    console.print(_summary(session))
    if deaf is not None:
        print(f"modquad-gcs: error: ground station deaf: {deaf}", file=sys.stderr)
        return 1
    return 0


def _watch(session: FleetSession, console: Console, duration: float | None) -> str | None:
    """Until the duration ends, Ctrl-C, or the intake stops (then: why)."""
    end = math.inf if duration is None else time.monotonic() + duration
    live = Live(fleet_table(session), console=console, transient=True)
    try:
        with live if console.is_terminal else contextlib.nullcontext():
            while time.monotonic() < end:
                time.sleep(min(1.0 / REFRESH_HZ, max(0.0, end - time.monotonic())))
                deaf = session.intake_failure()
                if deaf is not None:
                    return deaf
                if console.is_terminal:
                    live.update(fleet_table(session))
    except KeyboardInterrupt:
        pass  # Ctrl-C ends the watch; the final table is still printed
    return None


def fleet_table(session: FleetSession) -> Table:
    now = session.fleet.clock()
    urls = [link.url for link in session.hub.links]
    table = Table(title=f"modquad-gcs fleet: {len(session.fleet)} vehicles on {', '.join(urls)}")
    for name, justify in (
        ("link", "left"),
        ("sysid", "right"),
        ("mode", "left"),
        ("armed", "center"),
        ("battery", "right"),
        ("GPS", "left"),
        ("position", "left"),
        ("heartbeat", "right"),
        ("msg/s", "right"),
        ("loss", "right"),
        ("agent", "left"),
    ):
        table.add_column(name, justify=justify, no_wrap=True)  # type: ignore[arg-type]
    for vehicle in session.fleet:
        table.add_row(*vehicle_row(vehicle, now, urls))
    return table


def vehicle_row(v: Vehicle, now: float, urls: list[str]) -> list[str]:
    link = urls[v.link].removeprefix("udpin:") if v.link < len(urls) else str(v.link)
    age = v.heartbeat_age(now)
    heartbeat = f"LOST {age:.1f}s" if v.lost else f"{age:.1f}s"
    agent = "-" if v.agent is None else (v.agent.phase or "seen")
    return [
        link,
        str(v.system_id),
        v.mode,
        "ARMED" if v.armed else "disarmed" if v.component_id else "-",
        _battery(v),
        _gps(v),
        _position(v),
        heartbeat,
        f"{v.message_rate:.0f}",
        f"{100 * v.loss_ratio:.1f}%",
        agent,
    ]


def _battery(v: Vehicle) -> str:
    parts = []
    if v.battery_voltage is not None:
        parts.append(f"{v.battery_voltage:.1f}V")
    if v.battery_remaining is not None:
        parts.append(f"{v.battery_remaining}%")
    return " ".join(parts) or "-"


def _gps(v: Vehicle) -> str:
    if v.satellites is None and not v.gps_fix_type:
        return "-"
    fix = GPS_FIX_NAMES.get(v.gps_fix_type, str(v.gps_fix_type))
    return f"{fix} {v.satellites}sat" if v.satellites is not None else fix


def _position(v: Vehicle) -> str:
    if v.lat is None or v.lon is None:
        return "-"
    alt = f" {v.relative_alt:.1f}m" if v.relative_alt is not None else ""
    return f"{v.lat:.6f},{v.lon:.6f}{alt}"


def _summary(session: FleetSession) -> str:
    stats = [link.stats for link in session.hub.links]
    rejected = sum(s.bad_frames + s.truncated + s.unknown_ids for s in stats)
    lost = sum(1 for v in session.fleet if v.lost)
    agents = sum(1 for v in session.fleet if v.agent is not None)
    signed = any(link.signing is not None for link in session.hub.links)
    signing = f"; signing on: {session.hub.signing_counts().describe()}" if signed else ""
    unchecked = sum(s.signed_without_key for s in stats)
    if unchecked:
        signing = f"; {unchecked} signed frames heard but no --key: vehicles ignore our commands"
    errors = session.intake_errors
    survived = f"; intake errors (survived): {errors.describe()}" if errors.total else ""
    publisher = session.publisher
    dropped = getattr(publisher, "events_dropped", 0)
    zenoh = f"; {dropped} Zenoh events dropped (a slow subscriber)" if dropped else ""
    return (
        f"{len(session.fleet)} vehicles ({lost} lost, {agents} with agents) on "
        f"{len(stats)} link(s); {sum(s.messages for s in stats)} messages, "
        f"{rejected} frames rejected, {sum(s.garbage_bytes for s in stats)} garbage bytes"
        f"{signing}{survived}{zenoh}"
    )
