"""`modquad-agent`: the onboard agent beside one module's autopilot.

It is the only thing that commands its autopilot during an assembly (MAVSDK: onboard/autopilot.py),
receives its phased mission from the ground station (MAVLink component 191: onboard/gcs_link.py,
phases in onboard/interfaces/phases.py), executes the phases and publishes its state on Zenoh
(onboard/state_publisher.py). Exchange: docs/PROTOCOL.md.

This module is the command line and the hosting of agents; one agent is `Agent`
(onboard/mission_agent.py: mission state, the phase runner, the report loops), its phases are in
onboard/flight_phases.py and onboard/dock_phase.py (docking by camera: onboard/docking.py, the
controller onboard/docking_control.py), its sensors in onboard/agent_sensors.py.

    modquad-agent --id I --autopilot udpin://127.0.0.1:14541 --gcs udpout:127.0.0.1:14550
                  [--camera sim|DEVICE] [--latch-sensor NAME] [--config CALIBRATION.json]
                  [--zenoh tcp/127.0.0.1:7447]

The camera and the latch sensor are chosen by name through the interfaces of
onboard/interfaces/sensors.py (entry points; the simulator registers `sim`); the agent imports
nothing of the simulator.

Simulation only: `--id A-B` hosts agents A..B in this one process (one Python interpreter, one
asyncio loop, one Zenoh session), so a big simulated fleet fits on a small machine. Each is still
its own agent on the wire: MAVLink component 191 of system i with its own ground-station socket,
its own MAVSDK instance on its own autopilot link (agent i listens on the --autopilot port +
i - A) and its own Zenoh keys. --gcs is one URL for all or a comma-separated list, one per id.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import signal
import sys
import tempfile
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from onboard.agent_sensors import NO_LATCH_SENSOR, SIM_SENSORS
from onboard.autopilot import AutopilotError, AutopilotUrlError, check_autopilot_url
from onboard.failsafe import add_failsafe_arguments
from onboard.gcs_link import LinkUrlError, parse_gcs_url
from onboard.interfaces.bindings import INSECURE_FLAG, INSECURE_HELP, check_link_exposure
from onboard.interfaces.signing import load_key
from onboard.mission_agent import Agent

EXIT_BAD_INPUT = 2
EXECUTOR_THREADS = 3  # per agent: a camera read, a tag detection and a MAVSDK call at once


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        # `--opt=--`: argparse drops the "--" and hands the option an empty list instead
        if action.nargs is None and action.option_strings and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected one argument")
        return super()._get_values(action, arg_strings)


def _module_id(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 255:
        raise argparse.ArgumentTypeError(f"module id must be 1..255, got {text!r}")
    return int(text)


def _module_ids(text: str) -> list[int]:
    """`I` or `A-B` (A <= B): the agents this process hosts."""
    first, sep, last = text.partition("-")
    ids = [_module_id(first)] if not sep else list(range(_module_id(first), _module_id(last) + 1))
    if not ids:
        raise argparse.ArgumentTypeError(f"empty id range {text!r} (expected A-B with A <= B)")
    return ids


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="modquad-agent", description="ModQuad-Vi onboard agent (one per module).")
    p.add_argument(
        "--id",
        type=_module_ids,
        required=True,
        help="module id = MAVLink system id; A-B hosts agents A..B in this process (simulation)",
    )
    p.add_argument(
        "--autopilot",
        required=True,
        help="MAVSDK URL, e.g. udpin://127.0.0.1:14541 (with --id A-B: agent A's, then +1 each)",
    )
    p.add_argument(
        "--gcs",
        required=True,
        help="ground station, e.g. udpout:127.0.0.1:14550 (with --id A-B: one, or one per id "
        "separated by commas)",
    )
    p.add_argument(
        "--camera",
        help=f'a registered camera ("{SIM_SENSORS}": the simulator\'s, needs --zenoh) or an OpenCV '
        "device (0, /dev/video0) with --config",
    )
    p.add_argument(
        "--latch-sensor",
        metavar="NAME",
        help=f'a registered latch sensor, or "{NO_LATCH_SENSOR}" (default: "{SIM_SENSORS}", the '
        "simulator's, when --zenoh is given, else none)",
    )
    p.add_argument("--config", help="camera/tag calibration JSON (default: the bundled one)")
    p.add_argument("--zenoh", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--key", metavar="FILE", help="fleet key: sign the ground-station link")
    p.add_argument(INSECURE_FLAG, action="store_true", help=INSECURE_HELP)
    add_failsafe_arguments(p)
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _autopilot_url(url: str, offset: int) -> str:
    """The autopilot URL of the agent `offset` places after the first: the port + offset."""
    if offset == 0:
        return check_autopilot_url(url)
    scheme, _, rest = check_autopilot_url(url).partition("://")
    host, sep, port = rest.rpartition(":")
    if scheme not in ("udpin", "udpout", "tcpin", "tcpout") or not sep:
        raise AutopilotUrlError(f"--autopilot {url!r}: several agents need a UDP or TCP URL")
    return check_autopilot_url(f"{scheme}://{host}:{int(port) + offset}")


def hosted_args(args: argparse.Namespace) -> list[argparse.Namespace]:
    """One namespace per hosted agent (its id, autopilot URL and ground-station URL), checked:
    AutopilotUrlError, LinkUrlError or ValueError for the first bad one (an unsigned link other
    machines can reach without --insecure included)."""
    ids: list[int] = args.id
    gcs_urls = args.gcs.split(",")
    if len(gcs_urls) not in (1, len(ids)):
        raise ValueError(
            f"--gcs: {len(gcs_urls)} URLs for {len(ids)} agents (give 1 or {len(ids)})"
        )
    if len(ids) > 1 and args.camera not in (None, SIM_SENSORS):
        raise ValueError(
            f"--id A-B (several agents in one process) is for simulation: --camera {SIM_SENSORS}"
        )
    hosted = []
    for k, module_id in enumerate(ids):
        gcs = gcs_urls[k if len(gcs_urls) > 1 else 0]
        host = parse_gcs_url(gcs).split(":")[1]
        # udpin listens on host; udpout binds the address that routes to host: off loopback,
        # either socket takes datagrams from whoever reaches it.
        check_link_exposure(f"--gcs {gcs}", host, args.key, args.insecure)
        one = argparse.Namespace(**vars(args))
        one.id, one.autopilot, one.gcs = module_id, _autopilot_url(args.autopilot, k), gcs
        hosted.append(one)
    return hosted


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        hosted = hosted_args(args)
        if args.key:
            load_key(args.key)  # missing, open to others or malformed: one line, exit 2
    except (AutopilotUrlError, LinkUrlError, ValueError) as exc:
        print(f"modquad-agent: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s modquad-agent %(levelname)s %(message)s",
    )
    with _own_temp_dir():
        return _host(hosted)


@contextlib.contextmanager
def _own_temp_dir() -> Iterator[None]:
    """TMPDIR is a directory of this process's own while it runs, removed on the way out.
    MAVSDK makes a `mavsdk-component-metadata-*` directory in TMPDIR for every vehicle it
    meets and never removes it: one more in /tmp for every agent ever started."""
    before = os.environ.get("TMPDIR")
    with tempfile.TemporaryDirectory(prefix="modquad-agent-", ignore_cleanup_errors=True) as own:
        os.environ["TMPDIR"] = own
        try:
            yield
        finally:
            if before is None:
                os.environ.pop("TMPDIR", None)
            else:
                os.environ["TMPDIR"] = before


def _host(hosted: list[argparse.Namespace]) -> int:
    """Run the agents of `hosted` (one Namespace each) until a signal stops them."""
    args = hosted[0]
    agents: list[Agent] = []
    shared_zenoh: Any = None
    try:
        if len(hosted) > 1 and args.zenoh:
            from onboard.interfaces.zenoh_session import open_session

            shared_zenoh = open_session(connect=[args.zenoh], mode="client")
        for one in hosted:
            agents.append(Agent(one, zenoh=shared_zenoh))
            agents[-1].open_side_channels()
    except Exception as exc:  # calibration file, camera, zenoh, sockets: one line
        print(f"modquad-agent: error: {exc}", file=sys.stderr)
        _close_all(agents, shared_zenoh)
        return EXIT_BAD_INPUT
    for agent in agents:
        print(
            f"modquad-agent {agent.id}: ready (autopilot {agent.args.autopilot}, "
            f"gcs {agent.args.gcs})",
            flush=True,
        )
    try:
        return asyncio.run(_serve(agents))
    except AutopilotError as exc:
        print(f"modquad-agent: error: {exc}", file=sys.stderr)
        return 1
    finally:
        _close_all(agents, shared_zenoh)


def _close_all(agents: list[Agent], shared_zenoh: Any) -> None:
    for agent in agents:
        agent.close()
    if shared_zenoh is not None:
        with contextlib.suppress(Exception):
            shared_zenoh.close()


async def _serve(agents: list[Agent]) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    # Each agent keeps blocking calls in the default executor (camera reads that wait for the
    # next frame, tag detection, MAVSDK calls); its default size (CPUs + 4) made agents hosted
    # together wait for each other's frames.
    loop.set_default_executor(ThreadPoolExecutor(max_workers=4 + EXECUTOR_THREADS * len(agents)))
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await asyncio.gather(*(agent.run(stop) for agent in agents))
    return 0


if __name__ == "__main__":
    sys.exit(main())
