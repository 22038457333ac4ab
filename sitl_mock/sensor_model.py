"""The simulated camera's sensor: per-frame exposure and brightness jitter and Gaussian pixel
noise, seeded, so a run is reproducible."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class SensorModel:
    """Per-frame sensor effects. Seeded, so a run is reproducible."""

    noise_sigma: float = 3.0  # grey levels, Gaussian, independent per pixel
    exposure_jitter: float = 0.08  # std of the per-frame gain around 1
    brightness_jitter: float = 6.0  # std of the per-frame offset, grey levels
    seed: int = 0


class SensorNoise:
    """Applies a SensorModel to clean frames of one size, from its own seeded generator."""

    def __init__(self, sensor: SensorModel, width: int, height: int) -> None:
        self.sensor = sensor
        self.height = height
        self._rng = np.random.default_rng(sensor.seed)
        self._noise = self._make_noise_pool(width)

    def _make_noise_pool(self, width: int) -> np.ndarray | None:
        if self.sensor.noise_sigma <= 0:
            return None
        pool = self._rng.normal(0.0, self.sensor.noise_sigma, size=(2 * self.height, width))
        return np.rint(pool).astype(np.int16)

    def apply(self, frame: np.ndarray) -> np.ndarray:
        s = self.sensor
        gain = float(np.clip(self._rng.normal(1.0, s.exposure_jitter), 0.5, 1.5))
        offset = float(self._rng.normal(0.0, s.brightness_jitter))
        if gain != 1.0 or offset != 0.0:
            frame = cv2.convertScaleAbs(frame, alpha=gain, beta=offset)
        if self._noise is not None:
            row = int(self._rng.integers(0, self.height))
            frame = cv2.add(frame, self._noise[row : row + self.height], dtype=cv2.CV_8U)
        return frame
