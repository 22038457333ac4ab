"""Watch the fleet and its events over Zenoh: print what arrives, for a number of seconds.

The stack publishes under `modquad/` (docs/PROTOCOL.md, "Zenoh keys"): the simulator its world
truth and events (`modquad-sitl --zenoh`), each agent its state, the ground station the fleet
and its events (`modquad-gcs fleet --zenoh`). One subscriber takes them all. Events are printed
as they come, a state (sent many times a second) when it changed, at most once a second per
key. Try it beside a demo, or:

    modquad-sitl --vehicles 2 --zenoh tcp/127.0.0.1:7447 &
    modquad-gcs fleet --zenoh tcp/127.0.0.1:7447 &
    python3 examples/watch_fleet.py --zenoh tcp/127.0.0.1:7447 --seconds 10
"""

import argparse
import json
import queue
import time
from collections import Counter

from onboard.interfaces import enums as keys  # every Zenoh key of the stack
from onboard.interfaces.zenoh_session import open_session
from sitl_mock.bodies import WorldSnapshot


def describe(key: str, payload: bytes) -> str:
    if key == keys.WORLD_KEY:
        world = WorldSnapshot.from_bytes(payload)
        where = ", ".join(f"{m.id} at ({m.x:.1f}, {m.y:.1f}, {m.z:.1f})" for m in world.modules)
        return f"world t={world.t:.1f} s, structures {world.structures}: {where}"
    data = json.loads(payload)
    if key == keys.FLEET_KEY:
        vehicles = [
            f"vehicle {v['sysid']} {v['mode']} {'armed' if v['armed'] else 'disarmed'}"
            f" agent {(v['agent'] or {}).get('phase', '-')}"
            for v in data["vehicles"]
        ]
        return "fleet: " + ("; ".join(vehicles) or "no vehicle yet")
    if key == keys.FLEET_EVENTS_KEY:
        return f"gcs event: {data['kind']} vehicle {data['sysid']} {data['detail']}"
    if key == keys.WORLD_EVENTS_KEY:
        return f"sim event: {data.pop('type', '?')} {data}"
    if key.startswith("modquad/sim/latch/"):
        latched = {face: other for face, other in data["faces"].items() if other is not None}
        return f"latch sensor {data['id']}: {latched or 'nothing latched'}, master {data['master']}"
    if key.startswith("modquad/agent/") and key.endswith("/state"):
        phase = f"phase {data['seq']} {data['phase']}" if data["phase"] else "no mission"
        return f"agent {data['id']}: {data['status']} {phase}"
    return f"{key}: {data}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--zenoh", default="tcp/127.0.0.1:7447", help="endpoint to connect to")
    parser.add_argument("--seconds", type=float, default=10.0, help="how long to watch")
    args = parser.parse_args()

    arrived: queue.Queue[tuple[str, bytes]] = queue.Queue()  # Zenoh calls back on its threads
    session = open_session(connect=[args.zenoh], mode="client")
    subscriber = session.declare_subscriber(
        "modquad/**", lambda s: arrived.put((str(s.key_expr), s.payload.to_bytes()))
    )
    print(f"watching modquad/** on {args.zenoh} for {args.seconds:g} s", flush=True)
    counts: Counter[str] = Counter()
    printed: dict[str, tuple[float, str]] = {}  # key -> when and what was printed last
    deadline = time.monotonic() + args.seconds
    try:
        while (left := deadline - time.monotonic()) > 0:
            try:
                key, payload = arrived.get(timeout=left)
            except queue.Empty:
                break
            counts[key] += 1
            text, now = describe(key, payload), time.monotonic()
            last_time, last_text = printed.get(key, (float("-inf"), ""))
            is_event = key in (keys.FLEET_EVENTS_KEY, keys.WORLD_EVENTS_KEY)
            if is_event or (text != last_text and now - last_time >= 1.0):
                printed[key] = (now, text)
                print(text, flush=True)
    finally:
        subscriber.undeclare()
        session.close()
    print("received: " + ", ".join(f"{key} {n}" for key, n in sorted(counts.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
