"""The sensors the world does not model: the battery and the attitude a multirotor would show."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sitl_mock.world import World

GRAVITY = 9.81
BATTERY_DRAIN_PER_S = 0.001  # armed; PX4 SITL's battery also stops at a floor
BATTERY_FLOOR = 0.5


class Battery:
    """A 4S 5000 mAh pack that drains while armed, down to BATTERY_FLOOR."""

    def __init__(self) -> None:
        self.level = 1.0  # fraction of a full charge

    def drain(self, dt: float) -> None:
        """`dt` seconds of sim time armed."""
        self.level = max(BATTERY_FLOOR, self.level - BATTERY_DRAIN_PER_S * dt)

    def ensure_floor(self) -> None:
        self.level = max(self.level, BATTERY_FLOOR)

    def readings(self, armed: bool) -> tuple[int, int, int]:
        """(pack millivolts, centiamps, percent remaining)."""
        cell = 3.5 + 0.7 * self.level  # 4S LiPo, linear enough for a mock
        current = 1500 if armed else 50  # centiamps
        return int(cell * 4 * 1000), current, round(self.level * 100)

    def consumed_mah(self) -> int:
        return int((1.0 - self.level) * 5000)


class Attitude:
    """Roll/pitch from the acceleration (a multirotor tilts to accelerate), and the yaw rate."""

    def __init__(self, world: World, vid: int) -> None:
        self._world = world
        self._vid = vid
        self.tilt = (0.0, 0.0)  # roll, pitch (FRD), radians
        self.yaw_rate = 0.0  # ENU, rad/s
        self._last_truth_v = (0.0, 0.0, 0.0)
        self._last_yaw = 0.0
        self._last_sim_t = world.t

    def update(self, armed: bool) -> None:
        world = self._world
        t = world.t
        dt = t - self._last_sim_t
        if dt <= 0:
            return
        if not armed and world.landed(self._vid):
            self.tilt, self.yaw_rate, self._last_sim_t = (0.0, 0.0), 0.0, t
            return
        truth = world.truth(self._vid)
        self.yaw_rate = math.remainder(truth.yaw - self._last_yaw, math.tau) / dt
        self._last_yaw = truth.yaw
        v = (truth.vx, truth.vy, truth.vz)
        ax = (v[0] - self._last_truth_v[0]) / dt
        ay = (v[1] - self._last_truth_v[1]) / dt
        self._last_truth_v = v
        self._last_sim_t = t
        forward = ax * math.cos(truth.yaw) + ay * math.sin(truth.yaw)
        left = -ax * math.sin(truth.yaw) + ay * math.cos(truth.yaw)
        pitch = -math.atan2(forward, GRAVITY)  # nose down to accelerate forward (FRD pitch)
        roll = -math.atan2(left, GRAVITY)  # right side down to accelerate right
        alpha = min(1.0, dt / 0.1)
        self.tilt = (
            self.tilt[0] + alpha * (roll - self.tilt[0]),
            self.tilt[1] + alpha * (pitch - self.tilt[1]),
        )
