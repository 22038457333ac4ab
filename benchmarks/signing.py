"""What MAVLink 2 signing costs the ground station: per-frame receive and send time, unsigned vs
signed with the fleet key (onboard/interfaces/signing.py).

    python3 -m benchmarks.signing [--frames 50000]     # table + benchmarks/results/signing.md

Receive: `gcs.link.UdpLink.parse_datagram` on pre-encoded one-frame datagrams (no socket), with
the fleet model's fast paths registered as in a FleetSession: GLOBAL_POSITION_INT takes the fast
path (CRC + unpack, plus the signature check when signed), SYS_STATUS the full pymavlink decode.
Send: `MAVLink_message.pack` of a COMMAND_LONG. CPU time of this process (the machine is
shared, wall time is not), best of RUNS runs, unsigned and signed runs interleaved.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from gcs.fleet import Fleet
from gcs.link import LinkSpec, UdpLink
from onboard.interfaces.signing import FleetKey, enable_signing, new_key

ROOT = Path(__file__).resolve().parents[1]


RUNS = 5


def _encoder(key: FleetKey | None, sysid: int, compid: int) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        enable_signing(mav, key, link_id=1)
    return mav


def _frames(key: FleetKey | None, count: int, kind: str) -> list[bytes]:
    mav = _encoder(key, 5, 1)
    frames = []
    for i in range(count):
        if kind == "GLOBAL_POSITION_INT":
            msg = mav.global_position_int_encode(i, 475000000, 85000000, 0, 2000, 0, 0, 0, 0)
        else:
            msg = mav.sys_status_encode(0, 0, 0, 0, 12000, 0, 50, 0, 0, 0, 0, 0, 0)
        frames.append(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return frames


def _interleaved(measure: Callable[[FleetKey | None], float], key: FleetKey) -> tuple[float, float]:
    """Best (unsigned, signed) of RUNS alternating runs, so load changes hit both alike."""
    plain, signed = [], []
    for _ in range(RUNS):
        plain.append(measure(None))
        signed.append(measure(key))
    return min(plain), min(signed)


def receive_us(key: FleetKey | None, count: int, kind: str) -> float:
    def run() -> float:
        frames = _frames(key, count, kind)  # fresh timestamps: a rerun would be a replay
        link = UdpLink(LinkSpec("127.0.0.1", 0))
        try:
            for message_type, handler in Fleet().fast_paths().items():
                link.add_fast_path(message_type, handler)
            if key is not None:
                link.enable_signing(key)
            peer = ("127.0.0.1", 1)
            t0 = time.process_time()
            for frame in frames:
                link.parse_datagram(frame, peer, lambda *_: None)
            elapsed = time.process_time() - t0
            assert link.stats.messages == count, link.stats
            return elapsed / count * 1e6
        finally:
            link.close()

    return run()


def send_us(key: FleetKey | None, count: int) -> float:
    mav = _encoder(key, 255, 190)
    msg = mavlink.MAVLink_command_long_message(5, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)

    def run() -> float:
        t0 = time.process_time()
        for _ in range(count):
            msg.pack(mav)
        return (time.process_time() - t0) / count * 1e6

    return run()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50000)
    args = parser.parse_args(argv)
    key = new_key()
    rows = []
    for kind, path in (("GLOBAL_POSITION_INT", "fast path"), ("SYS_STATUS", "pymavlink decode")):
        plain, signed = _interleaved(lambda k, kind=kind: receive_us(k, args.frames, kind), key)
        rows.append((f"receive {kind} ({path})", plain, signed))
    plain, signed = _interleaved(lambda k: send_us(k, args.frames), key)
    rows.append(("send COMMAND_LONG (pack)", plain, signed))
    lines = [
        "# MAVLink signing cost (benchmarks/signing.py)",
        "",
        f"{args.frames} frames per run, CPU time, best of {RUNS} interleaved runs, shared 2-core machine.",
        "",
        "| operation | unsigned µs/frame | signed µs/frame | added µs |",
        "|---|---:|---:|---:|",
        *(f"| {name} | {a:.2f} | {b:.2f} | {b - a:+.2f} |" for name, a, b in rows),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    out = ROOT / "benchmarks" / "results" / "signing.md"
    out.write_text(text, encoding="utf-8")
    print(f"written to {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
