"""Low-accuracy GPS for the simulated fleet, and ENU <-> latitude/longitude/altitude conversion.

Error model (per vehicle, per axis, seeded):

    reported = truth + sqrt(common) * shared_bias + sqrt(1 - common) * own_bias + white

- Receivers a few metres apart see the same satellites through the same atmosphere, so most of
  their error is shared (what differential GPS relies on); multipath and receiver noise are
  their own. ``common`` (``--gps-common``, default ``DEFAULT_COMMON_FRACTION`` = 0.75) is the
  shared fraction of the error variance: each vehicle's error still has std ``noise_m`` per
  axis, while two vehicles' errors differ by ``sqrt(2 * (1 - common)) * noise_m`` per axis
  (0.71 m at the defaults; 1.41 m with ``common`` = 0, fully independent receivers).
  ``shared_bias`` and each ``own_bias`` are independent processes of the kind below.

- Each bias drifts slowly: a first-order Gauss-Markov process ``g`` (time constant
  ``BIAS_TAU_S`` = 300 s) seen through a first-order low-pass (``BIAS_SMOOTH_S`` = 5 s, standing
  in for the autopilot's estimator), so the bias wanders smoothly at a few cm/s instead of jumping.
  Its stationary standard deviation per horizontal axis is exactly ``noise_m`` (the
  ``--gps-noise`` setting); vertically it is ``alt_noise_m`` (default ``0.5 * noise_m``: the
  estimator fuses a barometer, which holds altitude better than GPS does). Vehicles start with a
  bias drawn from the stationary distribution, so the spread is right from t = 0.
- ``white`` is small (``WHITE_RATIO`` = 1 % of the bias std) and resampled at the receiver rate
  (``FIX_RATE_HZ`` = 5 Hz), held in between: the autopilot's estimator smooths GPS jitter, and
  larger jumps would shake every position-holding vehicle by centimetres (undockable).
- The heading estimate has a constant compass bias per vehicle (std ``compass_noise_deg``;
  default 1 deg when ``noise_m > 0``, else 0).
- ``noise_m == 0`` gives the truth exactly (and compass bias 0 unless asked for).

Reported accuracies: ``eph_m`` = horizontal radial RMS error = sqrt(2) * per-axis std,
``epv_m`` = vertical std; both floored at 1 cm. Fix type is 3 (3D fix) throughout.

Coordinates: an equirectangular local plane around the origin, scaled by the WGS-84 radii of
curvature at the origin's latitude. Round trips are exact to float precision. Against exact
geodetic ENU (via ECEF) the horizontal error grows as d^2: about 1 mm at 100 m and 10 cm at 1 km
from the origin (measured at lat 47.4 deg); altitude is the origin's altitude plus ENU z, ignoring
the earth's curvature drop d^2 / 2R (0.8 mm at 100 m). The fleet flies within ~100 m.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_COMMON_FRACTION = 0.75
BIAS_TAU_S = 300.0
BIAS_SMOOTH_S = 5.0
WHITE_RATIO = 0.01
FIX_RATE_HZ = 5.0
FIX_TYPE_3D = 3
MIN_ACCURACY_M = 0.01

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def _radii(lat_deg: float) -> tuple[float, float]:
    """Meridian and prime-vertical radii of curvature (metres) at a latitude."""
    s = math.sin(math.radians(lat_deg))
    w = math.sqrt(1.0 - WGS84_E2 * s * s)
    return WGS84_A * (1.0 - WGS84_E2) / w**3, WGS84_A / w


def enu_to_geodetic(
    x: float, y: float, z: float, origin: tuple[float, float, float]
) -> tuple[float, float, float]:
    """ENU metres around ``origin`` (lat deg, lon deg, alt m AMSL) -> (lat deg, lon deg, alt m)."""
    lat0, lon0, alt0 = origin
    r_meridian, r_normal = _radii(lat0)
    lat = lat0 + math.degrees(y / r_meridian)
    lon = lon0 + math.degrees(x / (r_normal * math.cos(math.radians(lat0))))
    return lat, lon, alt0 + z


def geodetic_to_enu(
    lat: float, lon: float, alt: float, origin: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Inverse of :func:`enu_to_geodetic`."""
    lat0, lon0, alt0 = origin
    r_meridian, r_normal = _radii(lat0)
    y = math.radians(lat - lat0) * r_meridian
    dlon = (lon - lon0 + 180.0) % 360.0 - 180.0
    x = math.radians(dlon) * r_normal * math.cos(math.radians(lat0))
    return x, y, alt - alt0


class PerVehicleNormals:
    """Standard normal draws, one independent seeded stream per vehicle, served vectorised.

    Row i comes from ``default_rng([seed, stream, i + 1])`` whatever the fleet size, so a
    vehicle's noise does not change when vehicles are added. Draws are made in blocks to keep
    the per-step cost one array slice.
    """

    def __init__(self, n: int, dim: int, seed: int, stream: int, block: int = 512) -> None:
        self._rngs = [np.random.default_rng([seed, stream, i + 1]) for i in range(n)]
        self._dim = dim
        self._block = block
        self._buf = np.empty((n, 0, dim))
        self._pos = 0

    def next(self) -> np.ndarray:
        """The next (n, dim) array of independent standard normals."""
        if self._pos >= self._buf.shape[1]:
            self._buf = np.stack([r.standard_normal((self._block, self._dim)) for r in self._rngs])
            self._pos = 0
        out = self._buf[:, self._pos, :]
        self._pos += 1
        return out


class _DriftingBias:
    """Gauss-Markov biases (std ``sigma`` per axis, time constant ``BIAS_TAU_S``) seen through the
    estimator's low-pass (``BIAS_SMOOTH_S``): one row per receiver, from stationary start draws."""

    def __init__(self, sigma: np.ndarray, init: np.ndarray) -> None:
        # The low-pass shrinks the variance by T/(T+tau): drive g harder so the bias std is sigma.
        self._sigma_g = sigma * math.sqrt((BIAS_TAU_S + BIAS_SMOOTH_S) / BIAS_TAU_S)
        c = BIAS_TAU_S / (BIAS_TAU_S + BIAS_SMOOTH_S)  # stationary regression of b on g
        self.g = init[:, 0:3] * self._sigma_g
        self.b = c * self.g + init[:, 3:6] * self._sigma_g * math.sqrt(c * (1.0 - c))

    @property
    def rate(self) -> np.ndarray:
        return (self.g - self.b) / BIAS_SMOOTH_S

    def step(self, dt: float, z: np.ndarray) -> None:
        """Advance by ``dt`` with standard normals ``z`` ((rows, 3))."""
        decay = math.exp(-dt / BIAS_TAU_S)
        self.g = self.g * decay + z * (self._sigma_g * math.sqrt(1.0 - decay * decay))
        self.b += (self.g - self.b) * (1.0 - math.exp(-dt / BIAS_SMOOTH_S))


class GpsModel:
    """GPS/heading error state of ``n`` vehicles; :meth:`step` advances it.

    Read ``error`` ((n, 3) ENU metres to add to the truth), ``error_rate`` ((n, 3) m/s, the
    bias drift: what the reported velocity is off by), ``heading_bias`` ((n,) radians),
    ``satellites``, ``fix_type``, ``eph_m``, ``epv_m``. Do not modify the arrays.
    """

    error: np.ndarray
    error_rate: np.ndarray

    def __init__(
        self,
        n: int,
        *,
        noise_m: float,
        seed: int = 0,
        common: float = DEFAULT_COMMON_FRACTION,
        alt_noise_m: float | None = None,
        compass_noise_deg: float | None = None,
    ) -> None:
        if noise_m < 0:
            raise ValueError(f"GPS noise must be >= 0 m, got {noise_m}")
        if not 0.0 <= common <= 1.0:
            raise ValueError(f"the GPS error's shared fraction must be in [0, 1], got {common}")
        self.n = n
        alt_noise = 0.5 * noise_m if alt_noise_m is None else alt_noise_m
        compass = (1.0 if noise_m > 0 else 0.0) if compass_noise_deg is None else compass_noise_deg
        self.sigma = np.array([noise_m, noise_m, alt_noise], dtype=float)
        self._own_weight, self._shared_weight = math.sqrt(1.0 - common), math.sqrt(common)
        self._noise = PerVehicleNormals(n, 6, seed, stream=101)
        init = PerVehicleNormals(n, 7, seed, stream=102, block=1).next()
        self._own = _DriftingBias(self.sigma, init)
        # The shared part: one more receiver on streams of its own, whatever the fleet size.
        self._shared_noise = PerVehicleNormals(1, 3, seed, stream=105)
        shared_start = PerVehicleNormals(1, 6, seed, stream=104, block=1).next()
        self._shared = _DriftingBias(self.sigma, shared_start)
        self._white = np.zeros((n, 3))
        self._since_fix = math.inf
        self.heading_bias = init[:, 6] * math.radians(compass)
        sat_rng = np.random.default_rng([seed, 103])
        self.satellites = sat_rng.integers(9, 17, size=n)
        self.fix_type = FIX_TYPE_3D
        self.eph_m = max(MIN_ACCURACY_M, math.sqrt(2.0 * (1 + WHITE_RATIO**2)) * noise_m)
        self.epv_m = max(MIN_ACCURACY_M, math.sqrt(1 + WHITE_RATIO**2) * alt_noise)
        self._resample_white()

    def _refresh(self) -> None:
        # Cached per step: estimates are read far more often than the model steps.
        own, shared = self._own_weight, self._shared_weight
        self.error = own * self._own.b + shared * self._shared.b + self._white
        self.error_rate = own * self._own.rate + shared * self._shared.rate

    def step(self, dt: float) -> None:
        z = self._noise.next()
        self._own.step(dt, z[:, 0:3])
        self._shared.step(dt, self._shared_noise.next())
        self._since_fix += dt
        if self._since_fix >= 1.0 / FIX_RATE_HZ:
            self._white = z[:, 3:6] * (self.sigma * WHITE_RATIO)
            self._since_fix = 0.0
        self._refresh()

    def _resample_white(self) -> None:
        self._white = self._noise.next()[:, 3:6] * (self.sigma * WHITE_RATIO)
        self._since_fix = 0.0
        self._refresh()
