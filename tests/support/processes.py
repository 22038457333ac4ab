"""Child processes of a test: wait for the line a child prints when it is ready, stop a child.

Children that must take their own children down with them are started with the demo's
`Processes` (gcs/demo.py: each in its own process group, stopped together).
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import time
from pathlib import Path

LOG_TAIL_CHARS = 300  # of a child's log, quoted when it exits before it is ready


def wait_for_line(
    process: subprocess.Popen,
    prefix: str,
    timeout: float,
    name: str,
    log_path: Path | None = None,
) -> str:
    """The first line `process` writes to its stdout (a pipe) that starts with `prefix`.

    RuntimeError if it exits first (quoting the end of its log at `log_path`), TimeoutError if
    no such line comes within `timeout` seconds."""
    assert process.stdout is not None, f"{name}: stdout is not a pipe"
    fd = process.stdout.fileno()
    deadline = time.monotonic() + timeout
    buffer = b""
    while time.monotonic() < deadline:
        if process.poll() is not None:
            log = ""
            if log_path is not None:
                log = ": " + log_path.read_text(errors="replace").strip()[-LOG_TAIL_CHARS:]
            raise RuntimeError(f"{name} exited with {process.returncode} before ready{log}")
        readable, _, _ = select.select([fd], [], [], 0.1)
        if not readable:
            continue
        buffer += os.read(fd, 4096)
        for line in buffer.decode(errors="replace").splitlines():
            if line.startswith(prefix):
                return line
    raise TimeoutError(f"{name} not ready within {timeout:g} s")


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
