"""Free ports on 127.0.0.1 for the processes a run starts (the demo, the live view, tests)."""

from __future__ import annotations

import random
import socket
from pathlib import Path


def udp_ports_free(ports: list[int]) -> bool:
    sockets = []
    try:
        for port in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sockets.append(s)
            s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        for s in sockets:
            s.close()


def free_udp_block(count: int) -> int:
    """A base such that base+1..base+count are free UDP ports on 127.0.0.1, below the kernel's
    ephemeral range: the block is bound later (each agent binds its own), and meanwhile any
    socket bound to port 0 (the simulator's own links) could be given one from that range."""
    low = min(_ephemeral_low(), 60000)
    if low - count <= 10000:
        raise RuntimeError(f"no room for {count} UDP ports below the ephemeral range ({low})")
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(10000, low - count)
        if udp_ports_free(list(range(base + 1, base + count + 1))):
            return base
    raise RuntimeError(f"no block of {count} free UDP ports")


def _ephemeral_low() -> int:
    """The lowest port the kernel hands out for port 0 (Linux; else the IANA range)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 49152


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
