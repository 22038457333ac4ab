"""Mission upload and the end-to-end demo over lossy links (tests/support/fault_proxy.py).

    python3 -m benchmarks.reliability                       # upload table, results file
    python3 -m benchmarks.reliability --seeds 3 --sizes 9 41 --losses 0 0.1 0.3 0.5
    python3 -m benchmarks.reliability --demo t5 --demo-seeds 3 --demo-losses 0 0.3

Upload: the ground station's real upload path (gcs.assembly's parallel upload: AgentLink's
MISSION_COUNT / items / ACK, then the read-back compared field by field) of the real missions
for square3 (9 agents) or hourglass41 (41 agents), through the fault proxy with the same faults
both ways. The agents' side is the real onboard/gcs_link.py (the agent's MAVLink component,
one UDP socket each), all in one process polled every 20 ms, with a handler that accepts every
mission: no autopilot, MAVSDK or camera. 41 full agent processes (each with MAVSDK's server)
would measure two busy cores, not the link. Time = from the first MISSION_COUNT until every
agent's mission is verified.

Demo: `modquad-gcs demo SHAPE` (gcs.demo.run_demo) with the proxy inserted between the
simulator + agents and the ground station (run_demo's fleet_port); success over seeds.

Signing (`--signing`): replays of recorded signed frames against the real links in one process
(a two-link LinkHub, simulated vehicles' links, the agent's GcsLink): to the other
ground-station link, to the same link, to a vehicle of the other link, and to a receiver
restarted with its clock set back a day (stored signing time), counted tried and refused.

    python3 -m benchmarks.reliability --no-upload --signing
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gcs.assembly import Assembly, AssemblyFailed, AssemblyOptions
from gcs.fleet import FleetSession
from gcs.mission_upload import AgentLink, same_item
from gcs.missions import build_missions
from onboard.gcs_link import GcsLink
from onboard.interfaces.phases import AgentStatus, ModeWord, Phase, encode_phase
from onboard.interfaces.signing import SigningClock, enable_signing, load_key, new_key, write_key
from planner.api import make_plan
from planner.shapes import load_shape
from tests.support.fault_proxy import FaultProxy, FaultSpec

ROOT = Path(__file__).resolve().parents[1]

RESULTS = ROOT / "benchmarks" / "results" / "reliability.md"
SHAPES = {9: "square3", 41: "hourglass41"}
ORIGIN = (47.397742, 8.545594)  # the simulator's home
DISCOVER_TIMEOUT_S = 60.0
POLL_S = 0.02
HEARTBEAT_S = 1.0


def faults(loss: float) -> FaultSpec:
    """The lossy rows add 100 ms delay with 50 ms jitter; the clean row has none."""
    if loss == 0:
        return FaultSpec()
    return FaultSpec(loss=loss, delay_s=0.1, jitter_s=0.05)


# ---------------------------------------------------------------- agents' side


class _AcceptAll:
    """An agent handler that takes every mission (what the real agent does when idle)."""

    def __init__(self) -> None:
        self.phases: list[Phase] = []

    def accept_mission(self, phases: list[Phase]) -> str | None:
        self.phases = phases
        return None

    def clear_mission(self) -> str | None:
        self.phases = []
        return None

    def start_phase(self, seq: int) -> tuple[int, str | None]:
        return 0, None

    def command(self, command: int, params: tuple[float, ...]) -> tuple[int, str | None]:
        return 0, None


class AgentLinks:
    """`count` agents' GcsLink components sending to `port`, polled by one thread."""

    def __init__(self, count: int, port: int) -> None:
        self.handlers = {i: _AcceptAll() for i in range(1, count + 1)}
        self.links = {
            i: GcsLink(f"udpout:127.0.0.1:{port}", i, h) for i, h in self.handlers.items()
        }
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="agents", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        word = ModeWord(0, 0, AgentStatus.IDLE, 0)
        next_beat = 0.0
        while not self._stop.wait(POLL_S):
            now = time.monotonic()
            beat = now >= next_beat
            if beat:
                next_beat = now + HEARTBEAT_S
            for link in self.links.values():
                link.poll()
                if beat:
                    link.send_heartbeat(word, 4)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        for link in self.links.values():
            link.close()


# ---------------------------------------------------------------- one upload run


@dataclass
class UploadRun:
    agents: int
    loss: float
    seed: int
    ok: bool
    seconds: float
    resends: int
    attempts: int
    reason: str = ""


def upload_run(agents: int, loss: float, seed: int) -> UploadRun:
    shape = load_shape(SHAPES[agents])
    plan = make_plan(shape)
    assignment = {m.id: m.id for m in plan.modules}
    missions = build_missions(plan, assignment, ORIGIN, (0.0, 0.0))
    with tempfile.TemporaryDirectory() as tmp:
        events_path = os.path.join(tmp, "events.jsonl")
        session = FleetSession.open(["udpin:127.0.0.1:0"], None, events_path)
        agent_link = AgentLink(session)
        spec = faults(loss)
        proxy = FaultProxy(session.hub.links[0].address, spec, spec, seed).start()
        fleet = AgentLinks(agents, proxy.port)
        try:
            session.start()
            deadline = time.monotonic() + DISCOVER_TIMEOUT_S
            while len(agent_link.agents()) < agents:
                if time.monotonic() > deadline:
                    return UploadRun(agents, loss, seed, False, 0.0, 0, 0, "agents not heard")
                time.sleep(0.05)
            assembly = Assembly(session, agent_link, AssemblyOptions(shape), session.events)
            assembly.state.keys = {vid: (0, vid) for vid in assignment.values()}
            t0 = time.monotonic()
            reason = ""
            try:
                assembly.uploader.upload(missions, sorted(assignment.values()))  # as run() does
            except AssemblyFailed as exc:
                reason = str(exc)
            seconds = time.monotonic() - t0
        finally:
            fleet.close()
            proxy.stop()
            agent_link.close()
            session.close()
        uploads = _upload_events(events_path)
    # The agents hold exactly what was planned, as it travels (the read-back compared it too).
    held = all(
        len(fleet.links[v].items) == len(m.phases)
        and all(map(same_item, fleet.links[v].items, map(encode_phase, m.phases)))
        for v, m in missions.by_vehicle().items()
    )
    ok = not reason and held and len(uploads) == agents and all(u["ok"] for u in uploads)
    return UploadRun(
        agents,
        loss,
        seed,
        ok,
        seconds,
        sum(u["resends"] for u in uploads),
        sum(u["attempts"] for u in uploads),
        reason or ("" if held else "an agent holds another mission"),
    )


def _upload_events(path: str) -> list[dict[str, Any]]:
    from gcs.events import read_events

    return [e for e in read_events(path).events if e["kind"] == "upload"]


# ---------------------------------------------------------------- the demo through the proxy


@dataclass
class DemoRunResult:
    shape: str
    loss: float
    seed: int
    success: bool
    wall_s: float
    message: str
    docks: str = "-"  # dock events the simulator reported / dock actions needed


def demo_run(shape: str, loss: float, seed: int, speed: float, log_dir: Path) -> DemoRunResult:
    from gcs.demo import DemoOptions, run_demo
    from sitl_mock.sim import Options as SimOptions

    spec = faults(loss)
    proxies: list[FaultProxy] = []

    def through_proxy(gcs_port: int) -> int:
        proxy = FaultProxy(("127.0.0.1", gcs_port), spec, spec, seed).start()
        proxies.append(proxy)
        return proxy.port

    options = DemoOptions(
        shape=shape,
        simulator=SimOptions(seed=seed, speed=speed),
        report=None,
        log_dir=str(log_dir),
    )
    t0 = time.monotonic()
    try:
        report = run_demo(options, log=lambda line: None, fleet_port=through_proxy)
        success, message = bool(report["success"]), str(report.get("message", ""))
        docks = f"{len(report['dockings'])}/{report['n'] - 1}"
    except Exception as exc:  # a crashed run is a failed run, reported as such
        success, message, docks = False, f"{type(exc).__name__}: {exc}", "-"
    finally:
        for proxy in proxies:
            proxy.stop()
    return DemoRunResult(shape, loss, seed, success, time.monotonic() - t0, message, docks)


# ---------------------------------------------------------------- report


def _loss_label(loss: float) -> str:
    return f"{loss:.0%}" + ("" if loss == 0 else " + 100 ms +- 50 ms")


def upload_table(runs: list[UploadRun]) -> list[str]:
    lines = [
        "| loss (both ways) | agents | success | median upload s | max s | resends/agent |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    keys = sorted({(r.loss, r.agents) for r in runs})
    for loss, agents in keys:
        rows = [r for r in runs if (r.loss, r.agents) == (loss, agents)]
        good = [r for r in rows if r.ok]
        med = f"{statistics.median(r.seconds for r in good):.2f}" if good else "-"
        top = f"{max(r.seconds for r in good):.2f}" if good else "-"
        resends = statistics.mean(r.resends / agents for r in rows)
        lines.append(
            f"| {_loss_label(loss)} | {agents} | {len(good)}/{len(rows)} | {med} | {top} "
            f"| {resends:.1f} |"
        )
    return lines


def demo_table(runs: list[DemoRunResult]) -> list[str]:
    lines = [
        "| shape | loss (both ways) | success | docks per run | wall s per run | outcome |",
        "|---|---|---:|---|---|---|",
    ]
    for shape, loss in sorted({(r.shape, r.loss) for r in runs}):
        rows = [r for r in runs if (r.shape, r.loss) == (shape, loss)]
        good = sum(r.success for r in rows)
        walls = ", ".join(f"{r.wall_s:.0f}" for r in rows)
        docks = ", ".join(r.docks for r in rows)
        outcome = "; ".join(f"seed {r.seed}: {r.message[:90]}" for r in rows if not r.success)
        lines.append(
            f"| {shape} | {_loss_label(loss)} | {good}/{len(rows)} | {docks} | {walls} "
            f"| {outcome or 'ok'} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[9, 41], choices=sorted(SHAPES))
    p.add_argument("--losses", type=float, nargs="+", default=[0.0, 0.1, 0.3, 0.5])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--demo", metavar="SHAPE", help="also run the demo through the proxy")
    p.add_argument("--demo-losses", type=float, nargs="+", default=[0.0, 0.3])
    p.add_argument("--demo-seeds", type=int, default=2)
    p.add_argument("--speed", type=float, default=1.0, help="the demo's simulator speed")
    p.add_argument("--no-upload", action="store_true", help="only the demo section")
    p.add_argument("--signing", action="store_true", help="also the signing replay section")
    p.add_argument("--replay-vehicles", type=int, default=20)
    p.add_argument("--replay-frames", type=int, default=50, help="recorded per vehicle")
    p.add_argument("--no-write", action="store_true", help="print only")
    args = p.parse_args(argv)

    upload_runs = []
    for loss in [] if args.no_upload else args.losses:
        for agents in args.sizes:
            for seed in range(args.seeds):
                run = upload_run(agents, loss, seed)
                upload_runs.append(run)
                print(f"upload {run}", file=sys.stderr, flush=True)
    demo_runs = []
    if args.demo:
        for loss in args.demo_losses:
            for seed in range(args.demo_seeds):
                with tempfile.TemporaryDirectory(prefix="reliability-demo-") as tmp:
                    run = demo_run(args.demo, loss, seed, args.speed, Path(tmp))
                demo_runs.append(run)
                print(f"demo {run}", file=sys.stderr, flush=True)

    sections = {}
    when = f"on {os.cpu_count()} cores (shared), {time.strftime('%Y-%m-%d')}"
    if upload_runs:
        sections[UPLOAD_TITLE] = [
            f"`python3 -m benchmarks.reliability --seeds {args.seeds}` {when}. Same faults both "
            "ways; upload = gcs.assembly's parallel upload (16 at a time) with read-back, to the "
            "agents' real MAVLink component (onboard/gcs_link.py), all in one process.",
            "",
            *upload_table(upload_runs),
        ]
    if demo_runs:
        sections[DEMO_TITLE] = [
            f"`python3 -m benchmarks.reliability --no-upload --demo {args.demo} --demo-seeds "
            f"{args.demo_seeds} --speed {args.speed:g}` {when}: `modquad-gcs demo` with the proxy "
            "between the simulator + agents and the ground station.",
            "",
            *demo_table(demo_runs),
        ]
    if args.signing:
        rows = signing_replays(args.replay_vehicles, args.replay_frames)
        sections[SIGNING_TITLE] = [
            f"`python3 -m benchmarks.reliability --no-upload --signing` {when}: "
            f"{args.replay_vehicles} vehicles on ground-station link 0, "
            f"{args.replay_frames} signed frames recorded from each, replayed.",
            "",
            "| replay | tried | refused | counted as |",
            "|---|---:|---:|---|",
            *(f"| {name} | {tried} | {refused} | {kind} |" for name, tried, refused, kind in rows),
        ]
    for title, body in sections.items():
        print("\n".join([title, "", *body]) + "\n")
    if not args.no_write:
        write_sections(sections)
    return 0


UPLOAD_TITLE = "## Mission upload through the fault proxy"
DEMO_TITLE = "## End-to-end demo through the fault proxy"
SIGNING_TITLE = "## Signing"


def signing_replays(vehicles: int, frames: int) -> list[tuple[str, int, int, str]]:
    """(replay, tried, refused, counted as) for each way of replaying recorded signed frames."""
    from pymavlink.dialects.v20 import common as mavlink

    from gcs.link import LinkHub
    from sitl_mock.links import UdpLink as VehicleLink

    rows: list[tuple[str, int, int, str]] = []
    with tempfile.TemporaryDirectory(prefix="reliability-signing-") as tmp:
        key = load_key(write_key(new_key(), Path(tmp) / "fleet.key"))
        hub = LinkHub.open(["udpin:127.0.0.1:0", "udpin:127.0.0.1:0"])
        hub.enable_signing(key, SigningClock())
        heard: list[int] = []

        def pump(until: int, link: int, count: Any) -> None:
            deadline = time.monotonic() + 10
            while count() < until and time.monotonic() < deadline:
                hub.poll(0.02, lambda *m: heard.append(m[2]))

        senders = []
        for sysid in range(1, vehicles + 1):
            mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
            enable_signing(mav, key, link_id=1)  # link 0's vehicles
            senders.append(mav)
        recorded = []
        with socket_pair() as (sock, _):
            for _ in range(frames):
                for mav in senders:
                    beat = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
                    data = beat.pack(mav)
                    mav.seq = (mav.seq + 1) % 256
                    recorded.append(data)
                    sock.sendto(data, hub.links[0].address)
            link0, link1 = (hub.links[i].stats.signing for i in (0, 1))
            pump(len(recorded), 0, lambda: link0.accepted)
            for data in recorded:
                sock.sendto(data, hub.links[1].address)
            pump(len(recorded), 1, lambda: link1.wrong_link)
            rows.append(("vehicles' frames to the other GCS link", len(recorded), link1.rejected, "wrong link"))  # fmt: skip
            for data in recorded:
                sock.sendto(data, hub.links[0].address)
            pump(len(recorded), 0, lambda: link0.replayed)
            rows.append(("vehicles' frames to the same GCS link", len(recorded), link0.rejected, "replayed"))  # fmt: skip

            # The ground station's commands to link 0's vehicles, replayed to link 1's.
            vehicle = VehicleLink("gcs", 1, hub.links[1].address)
            vehicle.enable_signing(key, 2, "a vehicle of link 1")
            commands = []
            for sysid in range(1, vehicles + 1):
                for _ in range(frames):
                    land = mavlink.MAVLink_command_long_message(
                        sysid, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0
                    )
                    commands.append(hub.send(0, sock.getsockname(), land))
            got = 0
            for i, data in enumerate(commands):
                sock.sendto(data, vehicle.local_address)
                if i % 50 == 49 or i == len(commands) - 1:
                    deadline = time.monotonic() + 5
                    while vehicle.stats.rx_datagrams <= i and time.monotonic() < deadline:
                        got += len(vehicle.receive())
            counts = vehicle.stats.signing
            rows.append(("GCS commands to a vehicle of the other link", len(commands), counts.rejected, "wrong link"))  # fmt: skip
            vehicle.close()
        hub.close()

        # A receiver that ran until a day after the recording restarts with its clock at 1970.
        store = Path(tmp) / "fleet.key.timestamp"
        SigningClock(store, time_source=lambda: time.time() + 86_400).close()
        at_1970 = SigningClock(store, time_source=lambda: 0.0)
        told_to_go_on = SigningClock(store, time_source=lambda: 0.0, allow_behind=True)
        for name, clock, kind in (
            (
                "GCS commands, a day later, to a receiver whose clock reads 1970",
                at_1970,
                "clock behind",
            ),
            ("the same, told to go on from the stored time", told_to_go_on, "replayed"),
        ):
            handler = _CommandCounter()
            link = GcsLink(f"udpin:127.0.0.1:{_free_port()}", 1, handler, key=key, signing_clock=clock)  # type: ignore[arg-type]  # fmt: skip
            day_old = [d for d in commands if d[5] == 255][: vehicles * frames]
            with socket_pair() as (sock, _):
                for i, data in enumerate(day_old):
                    sock.sendto(data, link.conn.port.getsockname())
                    if i % 100 == 99:
                        link.poll()
                deadline = time.monotonic() + 5
                total = link.signing_counts
                while (
                    total.rejected + total.accepted < len(day_old) and time.monotonic() < deadline
                ):
                    link.poll()
                    time.sleep(0.01)
            rows.append((name, len(day_old), total.rejected, kind))
            link.close()
    return rows


class _CommandCounter:
    def __init__(self) -> None:
        self.commands = 0

    def command(self, command: int, params: tuple[float, ...]) -> tuple[int, str | None]:
        self.commands += 1
        return 0, None


def _free_port() -> int:
    from tests.support.ports import free_udp_port

    return free_udp_port()


@contextlib.contextmanager
def socket_pair() -> Any:
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    try:
        yield sock, sock.getsockname()
    finally:
        sock.close()


def _row_key(line: str) -> tuple[Any, ...]:
    """A table row's first two cells, numbers compared as numbers ("30% + ..." as 30)."""
    cells = [c.strip() for c in line.strip("|").split("|")[:2]]
    key: list[Any] = []
    for cell in cells:
        number = cell.split("%")[0].split()[0] if cell else ""
        key.append((0, float(number), cell) if number.replace(".", "").isdigit() else (1, 0, cell))
    return tuple(key)


def _merge_rows(old_section: str, body: list[str]) -> list[str]:
    """The new table rows, plus the old section's rows for keys this run did not measure."""

    def is_row(line: str) -> bool:
        header = line.startswith(("| loss", "| shape"))
        return line.startswith("| ") and not header and "---" not in line

    new_rows = [line for line in body if is_row(line)]
    keys = {_row_key(line) for line in new_rows}
    old_rows = [
        line
        for line in old_section.partition("<!-- notes -->")[0].splitlines()
        if is_row(line) and _row_key(line) not in keys
    ]
    rows = sorted(new_rows + old_rows, key=_row_key)
    first = next(i for i, line in enumerate(body) if is_row(line))
    return body[:first] + rows + [line for line in body[first:] if not is_row(line)]


def write_sections(sections: dict[str, list[str]]) -> None:
    """Replace these sections of the results file, keep the others (and any notes in them
    that follow a line `<!-- notes -->`); table rows of settings not run again are kept."""
    old = RESULTS.read_text() if RESULTS.exists() else "# Reliability over lossy links\n"
    head, *parts = old.split("\n## ")
    kept = {"## " + part.split("\n", 1)[0]: "## " + part for part in parts}
    for title, body in sections.items():
        notes = kept.get(title, "").partition("<!-- notes -->")[2]
        if title != SIGNING_TITLE:  # its rows are not keyed by loss or shape
            body = _merge_rows(kept.get(title, ""), body)
        text = "\n".join([title, "", *body]) + "\n"
        kept[title] = text + ("\n<!-- notes -->" + notes if notes else "")
    first = (UPLOAD_TITLE, DEMO_TITLE, SIGNING_TITLE)
    order = [*first, *(t for t in kept if t not in first)]
    body = "\n".join(kept[t].rstrip("\n") + "\n" for t in order if t in kept)
    RESULTS.write_text(head.rstrip("\n") + "\n\n" + body)


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
