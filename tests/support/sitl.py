"""Start `modquad-sitl` as a real subprocess on free ports, wait until it is ready, stop it.

`running_sitl` runs one on its own; `start_sitl` starts one among a test's other children
(gcs/demo.py `Processes`) and waits for its ready line.

Ports are found by binding: the offboard range base+1..base+N and the GCS port are all checked
free (UDP) just before the simulator starts, so tests running in parallel on one machine do not
collide.
"""

from __future__ import annotations

import contextlib
import math
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from gcs.demo import SITL_READY_TIMEOUT_S, Child, Processes
from sitl_mock.sim import READY_PREFIX
from tests.support.ports import free_udp_block, free_udp_port, udp_ports_free
from tests.support.processes import stop_process, wait_for_line

ROOT = Path(__file__).resolve().parents[2]  # the repository: the simulator's working directory
READY_TIMEOUT_S = 20.0
# A simulator whose vehicles start docked (run by path: it needs only the product on sys.path).
DOCKED_SITL = Path(__file__).with_name("docked_sitl.py")
# Camera-docking flights run the simulator at `--speed max` (FLIGHT_SPEED): the docking cameras
# pace its clock (sitl_mock/pacing.py), so a dock is the same on a busy machine as on a quiet
# one, and the rest of the flight runs at up to 4x real time (sitl_mock/sim.py MAX_UNPACED_SPEED).
FLIGHT_SPEED = math.inf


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
        code = stop_process(self.process, signal.SIGINT, timeout)
        if self.process.stdout is not None:
            self.process.stdout.close()
        return code


def wait_sitl_ready(
    process: subprocess.Popen, timeout: float = READY_TIMEOUT_S, log_path: Path | None = None
) -> str:
    """The simulator's ready line (it prints it once every link is open)."""
    return wait_for_line(process, READY_PREFIX, timeout, "modquad-sitl", log_path)


def start_sitl(
    processes: Processes, command: list[str], timeout: float = SITL_READY_TIMEOUT_S
) -> Child:
    """A simulator command (`sitl_command`, or one with the same ready line) started as the
    child "sitl" of `processes`, once it is ready."""
    sitl = processes.start("sitl", command, stdout=subprocess.PIPE)
    wait_sitl_ready(sitl.process, timeout, sitl.log_path)
    return sitl


@contextlib.contextmanager
def running_sitl(vehicles: int, *args: str, offboard: bool = True) -> Iterator[Sitl]:
    """`modquad-sitl --vehicles N` on free ports; extra CLI args pass through."""
    for _ in range(5):
        base = free_udp_block(vehicles + 1) if offboard else 0
        gcs = base + vehicles + 1 if offboard else free_udp_port()
        if udp_ports_free([gcs]):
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
        sitl.ready_line = wait_sitl_ready(process)
        yield sitl
    finally:
        sitl.stop()
        with contextlib.suppress(OSError):
            stderr_path.unlink()
