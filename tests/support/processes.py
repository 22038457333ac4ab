"""Child processes of a test: wait for the line a child prints when it is ready, stop a child.

Children that must take their own children down with them are started with the demo's
`Processes` (gcs/demo.py: each in its own process group, stopped together).
"""

from __future__ import annotations

import signal
import subprocess

from gcs.demo import wait_for_line

__all__ = ["stop_process", "wait_for_line"]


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
