"""A constant-velocity Kalman filter on a tag's relative pose (what the docking loop steers on).

State: lateral, vertical, distance (m), yaw (rad) of the tracked tag relative to the camera
(onboard/vision.py RelativePose conventions), and their rates. Time stamps are the caller's
clock in seconds (simulated time from CAP_PROP_POS_MSEC in simulation, monotonic on hardware).

- `update(t, pose)` predicts to t and corrects with one measurement, unless the measurement is
  an outlier: its innovation's Mahalanobis distance above the chi-square gate is rejected. After
  `max_consecutive_rejections` rejections in a row the filter re-initialises on the new
  measurement (the target really moved, e.g. the detector switched tags).
- The track is lost when no measurement was accepted for `lost_timeout_s`; `estimate(t)` is
  then None and the next measurement starts a new track.
- One filter tracks one tag; the caller picks which tag's detections to feed it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.vision import RelativePose

DIM = 4  # lateral, vertical, distance, yaw
CHI2_4DOF_999 = 18.47  # 99.9 % quantile of chi-square with 4 degrees of freedom


@dataclass(frozen=True)
class FilterConfig:
    # Measurement noise (one sigma) at 1 m; lateral/vertical/yaw grow linearly with distance,
    # range with its square, as for a pinhole camera and a fixed-size tag.
    measurement_sigma: tuple[float, float, float, float] = (0.003, 0.003, 0.006, math.radians(2))
    # White-noise acceleration spectral density per axis ((m/s^2)^2/Hz; (rad/s^2)^2/Hz for yaw).
    process_noise: tuple[float, float, float, float] = (0.05, 0.05, 0.05, 0.05)
    initial_velocity_sigma: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 1.0)
    gate: float = CHI2_4DOF_999
    max_consecutive_rejections: int = 5
    lost_timeout_s: float = 0.5


@dataclass(frozen=True)
class FilteredPose:
    t: float
    pose: RelativePose
    velocity: tuple[float, float, float, float]  # d/dt of lateral, vertical, distance, yaw
    sigma: tuple[float, float, float, float]  # one-sigma uncertainty of the pose components


def wrap_angle(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class TagFilter:
    def __init__(self, config: FilterConfig | None = None) -> None:
        self.config = config or FilterConfig()
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None  # [pose(4), rates(4)]
        self._p = np.zeros((2 * DIM, 2 * DIM))
        self._t = 0.0
        self._last_accepted_t = -math.inf
        self.consecutive_rejections = 0
        self.rejected = 0
        self.accepted = 0

    # -- queries ---------------------------------------------------------------------------

    @property
    def initialised(self) -> bool:
        return self._x is not None

    def is_lost(self, t: float) -> bool:
        return self._x is None or t - self._last_accepted_t > self.config.lost_timeout_s

    def estimate(self, t: float | None = None) -> FilteredPose | None:
        """The pose predicted to t (default: the last update's time); None when lost."""
        if self._x is None:
            return None
        t = self._t if t is None else t
        if self.is_lost(t):
            return None
        x, p = self._predicted(max(t, self._t))
        sigma = np.sqrt(np.diag(p)[:DIM])
        pose = RelativePose(float(x[0]), float(x[1]), float(x[2]), wrap_angle(float(x[3])))
        return FilteredPose(
            t=t,
            pose=pose,
            velocity=tuple(float(v) for v in x[DIM:]),  # type: ignore[arg-type]
            sigma=tuple(float(s) for s in sigma),  # type: ignore[arg-type]
        )

    # -- steps -----------------------------------------------------------------------------

    def predict(self, t: float) -> FilteredPose | None:
        """Advance the state to t (never backwards) and return the estimate there."""
        if self._x is not None and t > self._t:
            self._x, self._p = self._predicted(t)
            self._t = t
        return self.estimate(t)

    def update(self, t: float, measurement: RelativePose) -> bool:
        """Fuse one measurement taken at t. False when it was rejected (outlier or stale)."""
        z = measurement.as_array()
        if self._x is None or self.is_lost(t):
            self._initialise(t, z)
            return True
        if t < self._t:
            return False  # older than the state: out-of-order frames are dropped
        x, p = self._predicted(t)
        r = self._measurement_noise(z[2])
        innovation = z - x[:DIM]
        innovation[3] = wrap_angle(innovation[3])
        s = p[:DIM, :DIM] + r
        distance2 = float(innovation @ np.linalg.solve(s, innovation))
        self._x, self._p, self._t = x, p, t
        if distance2 > self.config.gate:
            self.rejected += 1
            self.consecutive_rejections += 1
            if self.consecutive_rejections >= self.config.max_consecutive_rejections:
                self._initialise(t, z)
            return False
        gain = p[:, :DIM] @ np.linalg.inv(s)
        self._x = x + gain @ innovation
        self._x[3] = wrap_angle(self._x[3])
        identity_minus = np.eye(2 * DIM) - gain @ np.hstack([np.eye(DIM), np.zeros((DIM, DIM))])
        # Joseph form keeps the covariance symmetric and positive under rounding.
        self._p = identity_minus @ p @ identity_minus.T + gain @ r @ gain.T
        self._accept(t)
        return True

    # -- internals -------------------------------------------------------------------------

    def _initialise(self, t: float, z: np.ndarray) -> None:
        cfg = self.config
        self._x = np.concatenate([z, np.zeros(DIM)])
        self._p = np.diag(
            np.concatenate(
                [np.diag(self._measurement_noise(z[2])), np.square(cfg.initial_velocity_sigma)]
            )
        )
        self._t = t
        self._accept(t)

    def _accept(self, t: float) -> None:
        self._last_accepted_t = t
        self.consecutive_rejections = 0
        self.accepted += 1

    def _measurement_noise(self, distance: float) -> np.ndarray:
        d = max(abs(float(distance)), 0.2)
        lateral, vertical, rng, yaw = self.config.measurement_sigma
        return np.diag(np.square([lateral * d, vertical * d, rng * d * d, yaw * d]))

    def _predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        assert self._x is not None
        dt = t - self._t
        if dt <= 0:
            return self._x.copy(), self._p.copy()
        f = np.eye(2 * DIM)
        f[:DIM, DIM:] = dt * np.eye(DIM)
        q_axis = np.array(self.config.process_noise)
        q = np.zeros((2 * DIM, 2 * DIM))
        q[:DIM, :DIM] = np.diag(q_axis * dt**3 / 3)
        q[:DIM, DIM:] = q[DIM:, :DIM] = np.diag(q_axis * dt**2 / 2)
        q[DIM:, DIM:] = np.diag(q_axis * dt)
        return f @ self._x, f @ self._p @ f.T + q
