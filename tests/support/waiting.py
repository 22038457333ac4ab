"""Waiting in a test for a condition, with a timeout (never a bare sleep-and-hope)."""

from __future__ import annotations

import time
from collections.abc import Callable

WAIT_S = 5.0  # long enough for a loaded two-core machine to deliver a few local datagrams
POLL_S = 0.01


def wait_until(condition: Callable[[], object], timeout_s: float = WAIT_S) -> bool:
    """True as soon as `condition()` is; False if it still is not after `timeout_s` (it is
    checked once more at the deadline)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(POLL_S)
    return bool(condition())


def wait_for(condition: Callable[[], object], what: str, timeout_s: float = WAIT_S) -> None:
    """Return once `condition()` is true; AssertionError naming `what` after `timeout_s`."""
    if not wait_until(condition, timeout_s):
        raise AssertionError(f"timed out waiting for {what}")
