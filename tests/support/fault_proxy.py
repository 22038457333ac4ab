"""A seeded UDP fault proxy between the ground station and the fleet (a test tool).

The ground station listens (``udpin``) and every vehicle and agent sends to it, and it answers
each datagram's sender address. The proxy listens where the fleet sends, and for every fleet
peer it hears it opens one upstream socket of its own toward the ground station, so the ground
station still sees one distinct peer per vehicle/agent; what the ground station sends to that
upstream socket goes back to the matching fleet peer. Each direction has its own faults
(``FaultSpec``): loss, delay with jitter, duplication, reordering and corruption (bit flips).

Seeded: each direction draws from its own numpy Generator (spawned from one seed), in packet
order, so the same packets through a proxy with the same seed meet the same fate (which packets
are lost, duplicated, corrupted, and their delays), whatever the other direction does.

One thread (selectors + a heap of packets due), ``stop()`` closes every socket. Counters in
``stats["up"]`` (fleet to ground station) and ``stats["down"]``.

    python3 -m tests.support.fault_proxy --listen 127.0.0.1:14551 --forward 127.0.0.1:14550 \\
        --loss 0.3 --delay 0.1 --jitter 0.05 --seed 1
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import math
import selectors
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

Address = tuple[str, int]
HOST = "127.0.0.1"
MAX_DATAGRAM = 65535
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024  # a fleet's burst must not be lost before our faults
IDLE_WAIT_S = 0.05  # longest select() wait: bounds how late stop() is noticed
UP, DOWN = "up", "down"  # fleet -> ground station, ground station -> fleet


@dataclass(frozen=True)
class FaultSpec:
    """What happens to the datagrams of one direction (probabilities are per datagram)."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0  # delay is uniform in delay_s +- jitter_s (as netem), never < 0
    duplicate: float = 0.0  # a second copy, with its own delay
    reorder: float = 0.0  # held back an extra reorder_s, so later datagrams overtake it
    reorder_s: float = 0.05
    corrupt: float = 0.0  # 1 to corrupt_bits random bits flipped
    corrupt_bits: int = 3

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
        for name in ("delay_s", "jitter_s", "reorder_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        if self.corrupt_bits < 1:
            raise ValueError(f"corrupt_bits must be >= 1, got {self.corrupt_bits}")


CLEAN = FaultSpec()


@dataclass
class DirectionStats:
    received: int = 0  # datagrams that reached the proxy
    sent: int = 0  # datagrams sent on (copies included)
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    send_errors: int = 0


@dataclass
class _Direction:
    spec: FaultSpec
    rng: np.random.Generator
    stats: DirectionStats = field(default_factory=DirectionStats)

    def fates(self, data: bytes) -> list[tuple[float, bytes]]:
        """(delay, bytes) of each copy to send; empty if the datagram is lost."""
        spec, rng, stats = self.spec, self.rng, self.stats
        stats.received += 1
        # Every draw happens for every datagram, so one fault's probability does not shift
        # the random stream of the others (same seed, same fate for the same datagram).
        lost, dup, reorder, corrupt = rng.random(4) < (
            spec.loss,
            spec.duplicate,
            spec.reorder,
            spec.corrupt,
        )
        delays = spec.delay_s + spec.jitter_s * (2.0 * rng.random(2) - 1.0)
        flips = int(rng.integers(1, spec.corrupt_bits + 1))
        bits = rng.integers(0, 8 * max(1, len(data)), size=flips)
        if lost:
            stats.dropped += 1
            return []
        if corrupt and data:
            stats.corrupted += 1
            data = _flip(data, bits)
        first = max(0.0, float(delays[0]))
        if reorder:
            stats.reordered += 1
            first += spec.reorder_s
        copies = [(first, data)]
        if dup:
            stats.duplicated += 1
            copies.append((max(0.0, float(delays[1])), data))
        return copies


def _flip(data: bytes, bits: np.ndarray) -> bytes:
    out = bytearray(data)
    for bit in bits:
        out[int(bit) // 8] ^= 1 << (int(bit) % 8)
    if out == data:  # the same bit drawn twice flipped back: flip one for sure
        out[int(bits[0]) // 8] ^= 1 << (int(bits[0]) % 8)
    return bytes(out)


def _udp_socket(address: Address) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        sock.bind(address)
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    return sock


class FaultProxy:
    """Listens on ``listen`` for the fleet, forwards to the ground station at ``forward``."""

    def __init__(
        self,
        forward: Address,
        up: FaultSpec = CLEAN,
        down: FaultSpec = CLEAN,
        seed: int = 0,
        listen: Address = (HOST, 0),
    ) -> None:
        self._forward = forward
        up_seed, down_seed = np.random.SeedSequence(seed).spawn(2)
        self._directions = {
            UP: _Direction(up, np.random.default_rng(up_seed)),
            DOWN: _Direction(down, np.random.default_rng(down_seed)),
        }
        self._listen = _udp_socket(listen)
        self.address: Address = self._listen.getsockname()
        self._upstream: dict[Address, socket.socket] = {}  # fleet peer -> its socket to the GCS
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listen, selectors.EVENT_READ, None)
        self._due: list[tuple[float, int, socket.socket, Address, bytes, str]] = []
        self._order = itertools.count()
        self._in_flight = 0  # copies scheduled and not yet sent (or failed to send)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-proxy", daemon=True)
        self._closed = False

    # -- control ---------------------------------------------------------------------------

    @property
    def port(self) -> int:
        return self.address[1]

    @property
    def stats(self) -> dict[str, DirectionStats]:
        return {name: d.stats for name, d in self._directions.items()}

    @property
    def idle(self) -> bool:
        """Nothing queued: every datagram read so far has been sent on or dropped."""
        return self._in_flight == 0

    @property
    def peers(self) -> int:
        """Fleet peers heard so far (one upstream socket each)."""
        return len(self._upstream)

    def retarget(self, forward: Address) -> None:
        """Forward to another ground station from now on (the same fleet peers keep their
        upstream sockets, so the new one sees them as before)."""
        with self._lock:
            self._forward = forward

    def start(self) -> FaultProxy:
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop forwarding and close every socket (idempotent); queued datagrams are dropped."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        if self._closed:
            return
        self._closed = True
        self._selector.close()
        self._listen.close()
        for sock in self._upstream.values():
            sock.close()

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the thread ------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            wait = IDLE_WAIT_S if not self._due else min(IDLE_WAIT_S, self._due[0][0] - now)
            for key, _ in self._selector.select(max(0.0, wait)):
                self._read(key.fileobj, key.data)  # type: ignore[arg-type]
            self._send_due(time.monotonic())

    def _read(self, sock: socket.socket, fleet_peer: Address | None) -> None:
        for _ in range(256):  # then serve timers and the other sockets
            try:
                data, sender = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from an earlier send: not a datagram
                continue
            if fleet_peer is None:  # from the fleet, toward the ground station
                out = self._upstream_for(sender)
                with self._lock:
                    target = self._forward
                self._schedule(UP, out, target, data)
            else:  # the ground station's answer to this fleet peer
                self._schedule(DOWN, self._listen, fleet_peer, data)

    def _upstream_for(self, fleet_peer: Address) -> socket.socket:
        sock = self._upstream.get(fleet_peer)
        if sock is None:
            sock = self._upstream[fleet_peer] = _udp_socket((HOST, 0))
            self._selector.register(sock, selectors.EVENT_READ, fleet_peer)
        return sock

    def _schedule(self, direction: str, sock: socket.socket, to: Address, data: bytes) -> None:
        now = time.monotonic()
        for delay, copy in self._directions[direction].fates(data):
            self._in_flight += 1
            heapq.heappush(self._due, (now + delay, next(self._order), sock, to, copy, direction))

    def _send_due(self, now: float) -> None:
        while self._due and self._due[0][0] <= now:
            _, _, sock, to, data, direction = heapq.heappop(self._due)
            stats = self._directions[direction].stats
            try:
                sock.sendto(data, to)
                stats.sent += 1
            except OSError:
                stats.send_errors += 1
            self._in_flight -= 1


# ---------------------------------------------------------------- command line


def _address(text: str) -> Address:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    if host not in ("", HOST):
        raise argparse.ArgumentTypeError(f"the proxy serves {HOST} only, got {host!r}")
    return HOST, int(port)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fault_proxy", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", type=_address, required=True, help="where the fleet sends")
    p.add_argument("--forward", type=_address, required=True, help="the ground station")
    p.add_argument("--loss", type=float, default=0.0)
    p.add_argument("--delay", type=float, default=0.0, help="seconds")
    p.add_argument("--jitter", type=float, default=0.0, help="seconds (+-)")
    p.add_argument("--duplicate", type=float, default=0.0)
    p.add_argument("--reorder", type=float, default=0.0)
    p.add_argument("--corrupt", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        spec = FaultSpec(
            loss=args.loss,
            delay_s=args.delay,
            jitter_s=args.jitter,
            duplicate=args.duplicate,
            reorder=args.reorder,
            corrupt=args.corrupt,
        )
        proxy = FaultProxy(args.forward, spec, spec, args.seed, listen=args.listen)
    except (ValueError, OSError) as exc:
        print(f"fault_proxy: error: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with proxy:
        print(f"fault_proxy: {proxy.address[0]}:{proxy.port} -> {args.forward[1]}", flush=True)
        done.wait()
    for name, stats in proxy.stats.items():
        print(f"fault_proxy {name}: {stats}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
