"""The world's motion: each structure's rigid-body state, its flight controller, wind, truth.

Part of :class:`sitl_mock.world.World` (which owns one :class:`Motion`); frames and units as
there. Structure state lives on the structure's MASTER row (member rows mirror their truth);
the setpoints are per module (a member's are stored and ignored until it is a master again).

Dynamics (per structure, numpy-vectorised over the fleet; internal step <= ``MAX_SUBSTEP_S`` 10 ms)
    setpoint   ``MotionTarget`` per axis: a position (tracked by a P loop on the master's GPS
               ESTIMATE, velocity feed-forward added if given) or else a velocity (tracked on
               true velocity) or else hold (the estimate when that axis became unset; at start
               and on arming, where the module is). NaN (or inf) components mean "not set" on
               that axis, so mixed position/velocity setpoints (velocity horizontally, altitude
               held) work. Yaw likewise: yaw (P on the
               compass estimate) + yaw_rate feed-forward, or yaw_rate alone, or hold.
    position   ``KP_XY`` = ``KP_Z`` = 1.0 /s -> velocity setpoint, clipped to ``MAX_SPEED_XY``
               2.0 m/s horizontal (norm) and ``MAX_SPEED_Z`` 1.0 m/s vertical.
    velocity   PI on true velocity: ``KV`` 4.0 /s, ``KI`` 2.0 /s^2 (integrating velocity
               errors < 0.1 m/s, or < 0.5 m/s once the setpoint has stayed within 2 cm/s for
               1 s: wind, not a speed change; clipped to 1 m/s^2) -> acceleration clipped to
               ``MAX_ACCEL_XY`` 3.0 m/s^2 (norm) and ``MAX_ACCEL_Z`` 3.0 m/s^2. The same limits
               for any structure size (every module brings its own thrust).
    yaw        ``KYAW`` 2.0 /s -> yaw rate clipped to ``MAX_YAW_RATE`` 60 deg/s and to
               ``MAX_TIP_SPEED`` 1.0 m/s at the structure's outermost corner (big structures turn
               slower), reached with ``MAX_YAW_ACCEL`` 180 deg/s^2. Structures turn about their
               master.
    wind       per structure, an Ornstein-Uhlenbeck acceleration disturbance (``WIND_ACCEL_STD``
               0.2 m/s^2 horizontal per axis, a third of it vertically, correlation time
               ``WIND_TAU_S`` 2 s), seeded per vehicle; ``wind=`` a number sets the std instead,
               ``wind=False`` turns it off. Left alone it would push a module at ~0.4 m/s; the
               velocity loop holds a hovering module to ~3 cm/s and ~3 cm std (peaks ~0.1 m/s,
               ~0.1 m), measured with GPS noise 0. GPS drift on top moves the estimate-held
               position by ~2-3 cm/s (see gps.py).
    ground     armed and landed: stays on the ground until an explicit vertical setpoint
               (position or velocity on z) asks for more than ``LIFTOFF_SPEED`` 0.2 m/s up (so
               GPS drift under a hold never lifts a module).
               Touching z = 0 stops the structure: ``landed`` is true. Disarmed (the master's
               state counts for a structure): free fall under gravity, horizontal drag, stops on
               the ground.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sitl_mock.gps import GpsModel, PerVehicleNormals
from sitl_mock.world_structures import Structures

KP_XY = 1.0
KP_Z = 1.0
MAX_SPEED_XY = 2.0
MAX_SPEED_Z = 1.0
KV = 4.0
KI = 2.0
MAX_INTEGRATOR = 1.0
INTEGRATE_BELOW = 0.1  # m/s velocity error
# Under a setpoint that has not moved (by more than STEADY_SETPOINT_TOL) for STEADY_SETPOINT_S,
# errors up to STEADY_INTEGRATE_BELOW are integrated too: that is wind, not a transient.
STEADY_SETPOINT_S = 1.0
STEADY_SETPOINT_TOL = 0.02
STEADY_INTEGRATE_BELOW = 0.5
MAX_ACCEL_XY = 3.0
MAX_ACCEL_Z = 3.0
KYAW = 2.0
MAX_YAW_RATE = math.radians(60.0)
MAX_YAW_ACCEL = math.radians(180.0)
MAX_TIP_SPEED = 1.0
LIFTOFF_SPEED = 0.2
GRAVITY = 9.81
DISARMED_DRAG = 0.5  # 1/s, horizontal damping of a falling body
WIND_ACCEL_STD = 0.2
WIND_VERTICAL_RATIO = 1.0 / 3.0
WIND_TAU_S = 2.0
MAX_SUBSTEP_S = 0.01

_GAINS = np.array([KP_XY, KP_XY, KP_Z])


@dataclass(frozen=True)
class MotionTarget:
    """One autopilot setpoint in ENU. ``None`` (or a NaN component) means "not set"."""

    position: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] | None = None
    yaw: float | None = None
    yaw_rate: float | None = None


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """Rows of an (n, 2) array scaled down to at most ``limit`` in Euclidean norm."""
    norm = np.hypot(v[:, 0], v[:, 1])
    scale = np.minimum(1.0, limit / np.maximum(norm, 1e-12))
    return v * scale[:, None]


class Motion:
    """Rigid-body state per structure (on master rows), setpoints per module, and the truth.

    The attributes are numpy arrays over module rows (vehicle id - 1), read and written by the
    world's contact pass and structure changes as well as by :meth:`step`.
    """

    def __init__(self, start: np.ndarray, gps: GpsModel, wind: bool | float, seed: int) -> None:
        n = len(start)
        self.n = n
        self.gps = gps
        # Structure state, meaningful on master rows (other rows mirror the truth).
        self.pos = np.zeros((n, 3))
        self.pos[:, :2] = start[:, :2]
        self.vel = np.zeros((n, 3))
        self.yaw = start[:, 2].copy()
        self.yaw_rate = np.zeros(n)
        self.integ = np.zeros((n, 3))
        self.vsp = np.zeros((n, 3))
        self.vsp_ref = np.zeros((n, 3))  # the setpoint the steadiness timer measures from
        self.vsp_steady_s = np.zeros((n, 3))
        self.landed = np.ones(n, dtype=bool)
        self.max_yaw_rate = np.full(n, MAX_YAW_RATE)
        # Per-module autopilot state.
        self.armed = np.zeros(n, dtype=bool)
        self.pos_sp = np.full((n, 3), np.nan)
        self.vel_sp = np.full((n, 3), np.nan)
        self.hold = np.zeros((n, 3))
        self.yaw_sp = np.full(n, np.nan)
        self.yaw_rate_sp = np.full(n, np.nan)
        self.hold_yaw = np.zeros(n)
        self._last_target: list[MotionTarget | None] = [None] * n  # as last stored by command
        # Derived from the above by _refresh_reference (per command, not per step).
        self.pos_ref = np.zeros((n, 3))
        self.pos_axis = np.ones((n, 3), dtype=bool)
        self.vel_ff = np.zeros((n, 3))
        self.explicit_z = np.zeros(n, dtype=bool)
        self.yaw_ref = np.zeros(n)
        self.yaw_axis = np.ones(n, dtype=bool)
        self.yaw_rate_ff = np.zeros(n)
        # Truth per module.
        self.tpos = self.pos.copy()
        self.tvel = np.zeros((n, 3))
        self.tyaw = self.yaw.copy()
        # Disturbances.
        strength = WIND_ACCEL_STD if wind is True else float(wind)
        if strength < 0:
            raise ValueError(f"wind strength must be >= 0 m/s^2, got {wind}")
        self.wind_on = strength > 0
        self.wind = np.zeros((n, 3))
        self._wind_std = strength * np.array([1.0, 1.0, WIND_VERTICAL_RATIO])
        self._wind_noise = PerVehicleNormals(n, 3, seed, stream=201)
        if self.wind_on:
            self.wind = PerVehicleNormals(n, 3, seed, stream=202, block=1).next() * self._wind_std
        for i in range(n):
            self.hold_here(i)

    # ----------------------------------------------------------------- setpoints
    def set_armed(self, i: int, armed: bool) -> None:
        if armed and not self.armed[i] and self.is_hold(i):
            self.hold_here(i)
        self.armed[i] = armed

    def command(self, i: int, target: MotionTarget) -> None:
        """Store row i's latest setpoint (acted on if it is a master)."""
        # MAVSDK re-sends a setpoint at 20 Hz of wall time: with 100 vehicles, storing the
        # same setpoints again was half the simulator's time.
        if target == self._last_target[i]:
            return
        self._last_target[i] = target
        pos, vel = _vector_or_nan(target.position), _vector_or_nan(target.velocity)
        yaw = _finite_or_nan(target.yaw)
        yaw_rate = _finite_or_nan(target.yaw_rate)
        # An axis left unset holds where it was when it became unset (not re-captured each time).
        was_set = ~(np.isnan(self.pos_sp[i]) & np.isnan(self.vel_sp[i]))
        capture = was_set & np.isnan(pos) & np.isnan(vel)
        self.hold[i] = np.where(capture, self.tpos[i] + self.gps.error[i], self.hold[i])
        yaw_was_set = not (np.isnan(self.yaw_sp[i]) and np.isnan(self.yaw_rate_sp[i]))
        if yaw_was_set and np.isnan(yaw) and np.isnan(yaw_rate):
            self.hold_yaw[i] = self.tyaw[i] + self.gps.heading_bias[i]
        self.pos_sp[i], self.vel_sp[i] = pos, vel
        self.yaw_sp[i], self.yaw_rate_sp[i] = yaw, yaw_rate
        self._refresh_reference(i)

    def is_hold(self, i: int) -> bool:
        return bool(np.isnan(self.pos_sp[i]).all() and np.isnan(self.vel_sp[i]).all())

    def hold_here(self, i: int) -> None:
        self._last_target[i] = None
        self.pos_sp[i] = np.nan
        self.vel_sp[i] = np.nan
        self.yaw_sp[i] = np.nan
        self.yaw_rate_sp[i] = np.nan
        self.hold[i] = self.tpos[i] + self.gps.error[i]
        self.hold_yaw[i] = self.tyaw[i] + self.gps.heading_bias[i]
        self._refresh_reference(i)

    def _refresh_reference(self, i: int) -> None:
        """Per axis: position reference (setpoint, else hold if no velocity) and feed-forward."""
        pos, vel = self.pos_sp[i], self.vel_sp[i]
        self.pos_ref[i] = np.where(
            np.isnan(pos), np.where(np.isnan(vel), self.hold[i], np.nan), pos
        )
        self.pos_axis[i] = ~np.isnan(self.pos_ref[i])
        self.vel_ff[i] = np.nan_to_num(vel)
        self.explicit_z[i] = not (np.isnan(pos[2]) and np.isnan(vel[2]))
        yaw, rate = self.yaw_sp[i], self.yaw_rate_sp[i]
        self.yaw_axis[i] = not (np.isnan(yaw) and not np.isnan(rate))
        self.yaw_ref[i] = self.hold_yaw[i] if np.isnan(yaw) else yaw
        self.yaw_rate_ff[i] = 0.0 if np.isnan(rate) else rate

    # ----------------------------------------------------------------- structure changes
    def hand_over(self, new: int, old: int) -> None:
        """Row ``new`` becomes the master row of (part of) ``old``'s structure, where it is now,
        and holds there until its autopilot's next command."""
        self.pos[new], self.vel[new] = self.tpos[new], self.tvel[new]
        self.yaw[new], self.yaw_rate[new] = self.tyaw[new], self.yaw_rate[old]
        self.integ[new], self.vsp[new] = self.integ[old], self.vsp[old]
        self.landed[new] = self.landed[old]
        self.wind[new] = self.wind[old]

    def limit_yaw_rate(self, master: int, reach_m: float) -> None:
        """The structure's outermost corner, ``reach_m`` from its master, turns at most at
        ``MAX_TIP_SPEED``."""
        self.max_yaw_rate[master] = min(MAX_YAW_RATE, MAX_TIP_SPEED / reach_m)

    # ----------------------------------------------------------------- dynamics
    def step(self, h: float) -> None:
        """One internal step of ``h`` seconds: wind, then every structure's dynamics."""
        if self.wind_on:
            self._step_wind(h)
        self._step_dynamics(h)

    def _step_wind(self, h: float) -> None:
        decay = math.exp(-h / WIND_TAU_S)
        kick = self._wind_noise.next() * (self._wind_std * math.sqrt(1.0 - decay * decay))
        self.wind = self.wind * decay + kick

    def _velocity_setpoint(self) -> np.ndarray:
        est = self.pos + self.gps.error
        correction = _GAINS * (self.pos_ref - est)
        vsp = np.where(self.pos_axis, correction, 0.0) + self.vel_ff
        vsp[:, :2] = _clip_norm(vsp[:, :2], MAX_SPEED_XY)
        vsp[:, 2] = np.minimum(np.maximum(vsp[:, 2], -MAX_SPEED_Z), MAX_SPEED_Z)
        return vsp

    def _yaw_rate_setpoint(self) -> np.ndarray:
        est = self.yaw + self.gps.heading_bias
        correction = KYAW * wrap_angle(self.yaw_ref - est)
        rate = np.where(self.yaw_axis, correction, 0.0) + self.yaw_rate_ff
        return np.minimum(np.maximum(rate, -self.max_yaw_rate), self.max_yaw_rate)

    def _step_dynamics(self, h: float) -> None:
        armed = self.armed.copy()  # rows are masters' own flags
        vsp = self._velocity_setpoint()
        self.vsp = vsp
        err = vsp - self.vel
        acc = KV * err + self.integ
        # Conditional integration (anti-windup): the integrator only learns the steady errors
        # that wind leaves, not the transients of a speed change (that would overshoot).
        moved = np.abs(vsp - self.vsp_ref) > STEADY_SETPOINT_TOL
        self.vsp_ref = np.where(moved, vsp, self.vsp_ref)
        self.vsp_steady_s = np.where(moved, 0.0, self.vsp_steady_s + h)
        steady = self.vsp_steady_s >= STEADY_SETPOINT_S
        free = (np.abs(err) < INTEGRATE_BELOW) | (steady & (np.abs(err) < STEADY_INTEGRATE_BELOW))
        integ = self.integ + free * (KI * h) * err
        self.integ = np.minimum(np.maximum(integ, -MAX_INTEGRATOR), MAX_INTEGRATOR)
        acc[:, :2] = _clip_norm(acc[:, :2], MAX_ACCEL_XY)
        acc[:, 2] = np.minimum(np.maximum(acc[:, 2], -MAX_ACCEL_Z), MAX_ACCEL_Z)
        if self.wind_on:
            acc += self.wind
        falling = np.zeros((self.n, 3))
        falling[:, :2] = -DISARMED_DRAG * self.vel[:, :2]
        falling[:, 2] = -GRAVITY
        acc = np.where(armed[:, None], acc, falling)
        grounded = self.landed & ~(armed & self.explicit_z & (vsp[:, 2] > LIFTOFF_SPEED))
        acc[grounded] = 0.0
        self.vel[grounded] = 0.0
        self.integ[grounded] = 0.0
        self.vel += acc * h
        self.pos += self.vel * h
        touch = self.pos[:, 2] <= 0.0
        self.pos[touch, 2] = 0.0
        self.vel[touch] = 0.0
        self.landed = touch
        # Yaw: rate-limited and acceleration-limited, frozen on the ground or when disarmed.
        rate_sp = np.where(armed & ~touch, self._yaw_rate_setpoint(), 0.0)
        step = np.clip(rate_sp - self.yaw_rate, -MAX_YAW_ACCEL * h, MAX_YAW_ACCEL * h)
        self.yaw_rate = np.where(armed & ~touch, self.yaw_rate + step, 0.0)
        self.yaw = wrap_angle(self.yaw + self.yaw_rate * h)

    def update_truth(self, structures: Structures, width: float) -> None:
        """Every module's true pose and velocity from its master's state and its grid cell."""
        m = structures.master
        yaw = self.yaw[m]
        c, s = np.cos(yaw), np.sin(yaw)
        ox = structures.cell[:, 0] * width
        oy = structures.cell[:, 1] * width
        rx, ry = c * ox - s * oy, s * ox + c * oy
        self.tpos[:, 0] = self.pos[m, 0] + rx
        self.tpos[:, 1] = self.pos[m, 1] + ry
        self.tpos[:, 2] = self.pos[m, 2]
        w = self.yaw_rate[m]
        self.tvel[:, 0] = self.vel[m, 0] - w * ry
        self.tvel[:, 1] = self.vel[m, 1] + w * rx
        self.tvel[:, 2] = self.vel[m, 2]
        self.tyaw = wrap_angle(yaw + structures.quarter * (np.pi / 2))
        # Member rows mirror their truth so a split can start from them.
        members = m != np.arange(self.n)
        self.pos[members] = self.tpos[members]
        self.vel[members] = self.tvel[members]
        self.yaw[members] = self.tyaw[members]


def _vector_or_nan(v: Sequence[float] | None) -> np.ndarray:
    if v is None:
        return np.full(3, np.nan)
    arr = np.array(v, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"expected an (x, y, z) triple, got {v!r}")
    arr[~np.isfinite(arr)] = np.nan  # inf is as unusable as NaN: that axis is unset
    return arr


def _finite_or_nan(value: float | None) -> float:
    return float(value) if value is not None and math.isfinite(value) else math.nan
