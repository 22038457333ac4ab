"""Start `modquad-sitl` as a real subprocess on free ports, wait until it is ready, stop it.

Ports are found by binding: the offboard range base+1..base+N and the GCS port are all checked
free (UDP) just before the simulator starts, so tests running in parallel on one machine do not
collide.
"""

from __future__ import annotations

import contextlib
import os
import random
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from sitl_mock.sim import READY_PREFIX

ROOT = Path(__file__).resolve().parents[1]
READY_TIMEOUT_S = 20.0


def _udp_ports_free(ports: list[int]) -> bool:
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


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_block(count: int, rng: random.Random | None = None) -> int:
    """A base such that base+1..base+count are free UDP ports on 127.0.0.1."""
    rng = rng or random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 60000 - count)
        if _udp_ports_free(list(range(base + 1, base + count + 1))):
            return base
    raise RuntimeError(f"no block of {count} free UDP ports found")


@dataclass
class Sitl:
    """A running simulator and where to reach it."""

    process: subprocess.Popen[str]
    vehicles: int
    offboard_base: int
    gcs_port: int
    stderr_path: Path
    ready_line: str = ""
    extra_args: list[str] = field(default_factory=list)

    def offboard_port(self, vehicle: int) -> int:
        return self.offboard_base + vehicle

    def alive(self) -> bool:
        return self.process.poll() is None

    def stderr_text(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def stop(self, timeout: float = 10.0) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout)
        if self.process.stdout is not None:
            self.process.stdout.close()
        return self.process.returncode


def _wait_ready(process: subprocess.Popen[str], timeout: float) -> str:
    assert process.stdout is not None
    deadline = time.monotonic() + timeout
    fd = process.stdout.fileno()
    buffer = b""
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"modquad-sitl exited with {process.returncode} before ready")
        readable, _, _ = select.select([fd], [], [], 0.1)
        if not readable:
            continue
        chunk = os.read(fd, 4096)
        buffer += chunk
        for line in buffer.decode(errors="replace").splitlines():
            if line.startswith(READY_PREFIX):
                return line
    raise TimeoutError(f"modquad-sitl not ready within {timeout} s")


@contextlib.contextmanager
def running_sitl(vehicles: int, *args: str, offboard: bool = True) -> Iterator[Sitl]:
    """`modquad-sitl --vehicles N` on free ports; extra CLI args pass through."""
    for _ in range(5):
        base = free_port_block(vehicles + 1) if offboard else 0
        gcs = base + vehicles + 1 if offboard else free_udp_port()
        if _udp_ports_free([gcs]):
            break
    command = [
        sys.executable,
        "-m",
        "sitl_mock.sim",
        "--vehicles",
        str(vehicles),
        "--offboard-port-base",
        str(base),
        "--gcs-port",
        str(gcs),
        *args,
    ]
    with tempfile.NamedTemporaryFile("w", prefix="sitl-stderr-", delete=False) as err:
        stderr_path = Path(err.name)
    with open(stderr_path, "w") as stderr:
        process = subprocess.Popen(
            command, cwd=ROOT, stdout=subprocess.PIPE, stderr=stderr, text=True
        )
    sitl = Sitl(process, vehicles, base, gcs, stderr_path, extra_args=list(args))
    try:
        sitl.ready_line = _wait_ready(process, READY_TIMEOUT_S)
        yield sitl
    finally:
        sitl.stop()
        with contextlib.suppress(OSError):
            stderr_path.unlink()
