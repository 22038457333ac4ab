"""When a client's stream was last heard, on the simulated and the wall clock.

A stream (MAVSDK's setpoints, a ground station's heartbeats) counts as lost only when it has been
silent for the timeout on BOTH clocks. The senders are wall-clock programs: at `--speed max` the
world runs many times faster than they send, so a sim-only timer would fire on a healthy client;
while the paced world is held, a wall-only timer would fire although no physics happened. A dead
client is silent on both and is caught either way (at the later of the two).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class LastHeard:
    wall: float = -math.inf  # time.monotonic()
    sim: float = -math.inf  # world.t

    def heard(self, wall: float, sim: float) -> None:
        self.wall, self.sim = wall, sim

    def silent_for(self, timeout_s: float, wall: float, sim: float) -> bool:
        return wall - self.wall > timeout_s and sim - self.sim > timeout_s
