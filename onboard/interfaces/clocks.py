"""Timeouts that hold on a paced simulator and on hardware alike.

A timer of the flight (a phase, a docking step) is measured on the flight's clock: the
simulator's time (it may run slower than real time, stand still while it waits for a docking
camera, or run many times faster with `--speed max`), or on hardware the vehicles' own clock.
The software that has to act meanwhile (MAVSDK's commands, the ground station's messages, an
agent's wall-clock loops) needs wall time. So a `Deadline` expires only when BOTH clocks have
run for the timeout (no false timeout at high speed, none while the world stands), and in any case
after WALL_TIMEOUT_FACTOR times the timeout of wall time (a simulator that stopped).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from onboard.interfaces.phases import WALL_TIMEOUT_FACTOR


class Deadline:
    """`timeout_s` from now on the flight clock and on the wall clock."""

    def __init__(
        self,
        timeout_s: float,
        flight_clock: Callable[[], float] | None = None,
        wall_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.timeout_s = timeout_s
        self._flight_clock = flight_clock or wall_clock
        self._wall_clock = wall_clock
        self._flight_start = self._flight_clock()
        self._wall_start = wall_clock()

    def flight_elapsed(self) -> float:
        return self._flight_clock() - self._flight_start

    def wall_elapsed(self) -> float:
        return self._wall_clock() - self._wall_start

    def expired(self) -> bool:
        wall = self.wall_elapsed()
        both = self.flight_elapsed() > self.timeout_s and wall > self.timeout_s
        return both or wall > WALL_TIMEOUT_FACTOR * self.timeout_s
