"""Child processes of a test: wait for the line a child prints when it is ready, stop a child,
keep a core busy beside a flight.

Children that must take their own children down with them are started with the demo's
`Processes` (gcs/demo.py: each in its own process group, stopped together).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from gcs.demo import wait_for_line

__all__ = ["busy_core", "kill_demo", "stop_process", "wait_for_line"]


def stop_process(
    process: subprocess.Popen, first: signal.Signals = signal.SIGTERM, timeout: float = 10.0
) -> int:
    """Send `first` to a running `process`, then SIGKILL if it has not exited within
    `timeout`; its exit code."""
    if process.poll() is None:
        process.send_signal(first)
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout)
    return process.returncode


def kill_demo(demo: subprocess.Popen, pids_file: Path) -> None:
    """A `modquad-gcs demo` that did not stop on its own: SIGKILL it and the process group of
    every child its pids file names (they run in groups of their own and would outlive it)."""
    if demo.poll() is None:
        demo.kill()
        demo.wait()
    lines = pids_file.read_text().splitlines() if pids_file.exists() else []
    for line in lines:
        with contextlib.suppress(ProcessLookupError, PermissionError, ValueError):
            os.killpg(int(line.split()[0]), signal.SIGKILL)


@contextlib.contextmanager
def busy_core(on: bool = True) -> Iterator[None]:
    """A pure-Python busy loop (one core's worth of load) for the duration; nothing if not
    `on`. It is killed on the way out, whatever happens inside, and ends by itself once its
    parent is gone (a benchmark killed by a signal left one spinning for 40 minutes)."""
    if not on:
        yield
        return
    spin = f"import os\nwhile os.getppid() == {os.getpid()}: pass"
    loop = subprocess.Popen([sys.executable, "-c", spin])
    try:
        yield
    finally:
        loop.kill()
        loop.wait()
