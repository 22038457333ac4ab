"""Fleet-state fan-out through a Zenoh router: latency from the ground station to 10 subscribers.

Three processes, as on a network: a Zenoh router (a session in router mode on a loopback TCP
port), the ground station's FleetStatePublisher (this process: a Fleet of V vehicles fed with
heartbeats and telemetry, published as `modquad/gcs/fleet` JSON), and S subscriber sessions
(one process, S Zenoh client sessions, each connected to the router only). Latency is from the
moment the publisher samples the fleet (the sample's `t`, wall clock; includes the JSON
encoding) to each subscriber's callback: one value per sample per subscriber.

    python3 -m benchmarks.zenoh_fanout [--subscribers 10] [--seconds 10] [--rate 20]

Prints a table and writes benchmarks/results/zenoh_fanout.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from benchmarks.tables import percentile
from gcs.fleet import Fleet
from gcs.ports import free_tcp_port
from gcs.state_publisher import FleetStatePublisher, fleet_dict
from onboard.interfaces.enums import FLEET_KEY
from onboard.interfaces.zenoh_session import open_session

ROOT = Path(__file__).resolve().parents[1]
FLEET_SIZES = (9, 41, 100)


# ---------------------------------------------------------------- the other processes


def run_router(endpoint: str) -> None:
    session = open_session(listen=[endpoint], mode="router")
    print("ready", flush=True)
    sys.stdin.read()  # until the benchmark closes our stdin
    session.close()


def run_subscribers(endpoint: str, count: int) -> None:
    """S client sessions; on stdin EOF print {"latencies": [...], "received": [...]}."""
    latencies: list[float] = []
    received = [0] * count
    lock = threading.Lock()
    sessions, subscribers = [], []

    def callback(index: int):  # type: ignore[no-untyped-def]
        def on_sample(sample) -> None:  # type: ignore[no-untyped-def]
            now = time.time()
            raw = sample.payload.to_bytes()  # b'{"t":<unix s>,...': read t without parsing all
            sent = float(raw[5 : raw.index(b",")])
            with lock:
                latencies.append(now - sent)
                received[index] += 1

        return on_sample

    for i in range(count):
        session = open_session(connect=[endpoint], mode="client")
        sessions.append(session)
        subscribers.append(session.declare_subscriber(FLEET_KEY, callback(i)))
    print("ready", flush=True)
    sys.stdin.read()
    with lock:
        result = {"latencies": list(latencies), "received": list(received)}
    for sub in subscribers:
        sub.undeclare()
    for session in sessions:
        session.close()
    print(json.dumps(result), flush=True)


def _spawn(*args: str) -> subprocess.Popen[str]:
    process = subprocess.Popen(
        [sys.executable, "-m", "benchmarks.zenoh_fanout", *args],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert process.stdout is not None
    line = process.stdout.readline()
    if line.strip() != "ready":
        process.kill()
        raise RuntimeError(f"{args[0]} did not start: {line!r}")
    return process


# ---------------------------------------------------------------- the publisher


def populated_fleet(size: int) -> Fleet:
    """A fleet as a real one looks: every vehicle with telemetry and an agent."""
    fleet = Fleet()
    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for sysid in range(1, size + 1):
        peer = ("127.0.0.1", 20000 + sysid)
        messages = [
            (1, mavlink.MAVLink_heartbeat_message(2, 12, custom, 3 << 16, 4, 3)),
            (191, mavlink.MAVLink_heartbeat_message(18, 8, custom, (1 << 16) | 0x0100, 4, 3)),
            (
                1,
                mavlink.MAVLink_global_position_int_message(
                    0, 473977420 + sysid * 100, 85455940, 490000, 2000, 0, 0, 0, 9000
                ),
            ),
            (1, mavlink.MAVLink_sys_status_message(0, 0, 0, 250, 15800, 500, 87, 0, 0, 0, 0, 0, 0)),
            (
                1,
                mavlink.MAVLink_gps_raw_int_message(
                    0, 3, 473977420, 85455940, 490000, 120, 150, 0, 0, 14
                ),
            ),
        ]
        for seq, (compid, message) in enumerate(messages):
            fleet.on_message(0, peer, sysid, compid, seq, message)
    return fleet


def measure(endpoint: str, vehicles: int, subscribers: int, seconds: float, rate: float) -> dict:
    fleet = populated_fleet(vehicles)
    listeners = _spawn("--role", "subscribers", endpoint, str(subscribers))
    publisher = FleetStatePublisher.open(endpoint, rate_hz=rate)
    try:
        time.sleep(1.0)  # let the router propagate the subscriptions
        deadline, sent = time.monotonic() + seconds, 0
        while time.monotonic() < deadline:
            if publisher.publish_fleet(fleet):
                sent += 1
            time.sleep(min(0.002, 1.0 / rate / 4))
        time.sleep(0.5)  # the last samples in flight
    finally:
        publisher.close()
        out, _ = listeners.communicate("", timeout=30)
    result = json.loads(out.strip().splitlines()[-1])
    latencies = sorted(v * 1e3 for v in result["latencies"])
    return {
        "vehicles": vehicles,
        "bytes": len(json.dumps(fleet_dict(fleet, fleet.clock(), 0), separators=(",", ":"))),
        "sent": sent,
        "delivered": sum(result["received"]),
        "expected": sent * subscribers,
        "p50": percentile(latencies, 50),
        "p95": percentile(latencies, 95),
        "p99": percentile(latencies, 99),
        "max": latencies[-1] if latencies else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--role", nargs="+", help=argparse.SUPPRESS)
    parser.add_argument("--subscribers", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=20.0, help="fleet samples per second")
    args = parser.parse_args(argv)
    if args.role:
        role, endpoint, *rest = args.role
        if role == "router":
            run_router(endpoint)
        else:
            run_subscribers(endpoint, int(rest[0]))
        return 0
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = _spawn("--role", "router", endpoint)
    rows = []
    try:
        for vehicles in FLEET_SIZES:
            rows.append(measure(endpoint, vehicles, args.subscribers, args.seconds, args.rate))
            print(rows[-1], flush=True)
    finally:
        router.communicate("", timeout=30)
    text = report(rows, args)
    print(text)
    out = ROOT / "benchmarks" / "results" / "zenoh_fanout.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return 0


def report(rows: list[dict], args: argparse.Namespace) -> str:
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    lines = [
        "# Fleet-state fan-out through a Zenoh router",
        "",
        f"`python3 -m benchmarks.zenoh_fanout --subscribers {args.subscribers} "
        f"--seconds {args.seconds:g} --rate {args.rate:g}`. Router, publisher and the "
        f"{args.subscribers} subscriber sessions are three processes on loopback TCP "
        "(eclipse-zenoh 1.10.2, client sessions, no multicast). The publisher is "
        "`gcs/state_publisher.py` sending `modquad/gcs/fleet` at the given rate (the ground "
        "station itself publishes at 4 Hz); latency runs from the moment the fleet is sampled "
        "(JSON encoding included) to each subscriber's callback, one value per sample per "
        "subscriber.",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores shared with other work "
        f"(load average {load} at the end); Python {platform.python_version()}.",
        "",
        "| vehicles | sample bytes | samples sent | delivered / expected | p50 ms | p95 ms | p99 ms | max ms |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['vehicles']} | {r['bytes']:,} | {r['sent']} | {r['delivered']} / "
            f"{r['expected']} | {r['p50']:.2f} | {r['p95']:.2f} | {r['p99']:.2f} | "
            f"{r['max']:.2f} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
