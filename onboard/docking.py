"""The docking controller and its state machine: relative tag pose in, velocity command out.

Pure code (no I/O, no clock of its own): the agent feeds it the filtered camera measurement of
the target tag, the latch signal and the time, and sends the command it returns to the autopilot;
the benchmark runs the same objects in-process against the simulator's world.

Control (onboard/vision.py conventions): centre the tag (lateral, vertical) and turn square to
the face (yaw); only when those errors are inside a funnel that narrows with the gap does it
close the distance, with the speed falling as the gap closes and a final approach slower than
the magnets' capture speed.
Far away it steers on the face's far marker, in the last ~0.3 m on its near marker at the face
centre (onboard/interfaces/calibration.py); only the last ~2 cm, where even that overfills the image, are
flown blind: on the line, square, slow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

from onboard.interfaces.phases import DockState
from onboard.tag_filter import FilterConfig, FilteredPose

# The tag filter as the docking loop uses it: it keeps predicting across the blind leg.
DOCKING_FILTER = FilterConfig(lost_timeout_s=1.5)


@dataclass(frozen=True)
class RelPose:
    """The target tag relative to our camera (same fields as onboard.vision.RelativePose)."""

    lateral_m: float
    vertical_m: float
    distance_m: float
    yaw_rad: float
    lateral_rate: float = 0.0  # m/s, from the tag filter (0 if unknown)
    vertical_rate: float = 0.0
    distance_rate: float = 0.0


def to_rel_pose(filtered: FilteredPose | None, detection: Any = None) -> RelPose | None:
    """The controller's input: position from this frame's detection when there is one
    (millimetre-good and without the filter's lag), yaw and rates from the tag filter (a
    single frame's yaw is degree-noisy); the filter's prediction between frames."""
    if filtered is None:
        return None
    p, v = filtered.pose, filtered.velocity
    m = p if detection is None else detection.relative
    return RelPose(m.lateral_m, m.vertical_m, m.distance_m, p.yaw_rad, v[0], v[1], v[2])


@dataclass(frozen=True)
class BodyVelocity:
    """A command in our body frame: forward, right, up (m/s) and a yaw change to aim for
    (radians, counter-clockwise positive like ENU yaw; the agent adds it to the current yaw)."""

    forward: float = 0.0
    right: float = 0.0
    up: float = 0.0
    yaw_offset: float = 0.0

    @property
    def speed(self) -> float:
        return math.sqrt(self.forward**2 + self.right**2 + self.up**2)


HOVER = BodyVelocity()


@dataclass(frozen=True)
class LineError:
    """What the controller zeroes: the gap to the face along the optical axis (m), the lateral
    offset (m, + = tag right of the axis), the vertical offset (m, + = tag above) and the yaw to
    turn to be square to the face (rad, + = counter-clockwise). With the tag centred and the
    camera square, we are on the approach line. (Steering on the cross-track error computed
    through the yaw would feed the yaw's degree-level noise into the lateral loop: 2 deg at 1 m
    is 3.5 cm; the tag's image position is good to a millimetre.)"""

    along: float
    cross: float
    vertical: float
    yaw: float
    cross_rate: float = 0.0
    vertical_rate: float = 0.0
    along_rate: float = 0.0

    @classmethod
    def from_pose(cls, pose: RelPose) -> LineError:
        return cls(
            along=pose.distance_m,
            cross=pose.lateral_m,
            vertical=pose.vertical_m,
            yaw=pose.yaw_rad,
            cross_rate=pose.lateral_rate,
            vertical_rate=pose.vertical_rate,
            along_rate=pose.distance_rate,
        )

    def target_velocity(self, own: BodyVelocity, limit: float, along_limit: float) -> BodyVelocity:
        """The face's own velocity in our body frame: ours plus the tag's relative rates.
        Steering on it is what keeps up with a drifting waiting module: a drift of 0.1 m/s
        would otherwise cost ~2 cm of lag at our gains."""
        return BodyVelocity(
            forward=_clamp(own.forward + self.along_rate, along_limit),
            right=_clamp(own.right + self.cross_rate, limit),
            up=_clamp(own.up + self.vertical_rate, limit),
        )

    def body(self, along_speed: float, cross_speed: float, up: float, yaw: float) -> BodyVelocity:
        return BodyVelocity(forward=along_speed, right=cross_speed, up=up, yaw_offset=yaw)


@dataclass(frozen=True)
class DockingConfig:
    """Gains and limits. Speeds must stay below the simulator's capture closing speed at the
    end (sitl_mock.world: the magnets catch only slow, aligned contacts)."""

    k_cross: float = 6.0  # 1/s
    k_vertical: float = 6.0  # 1/s
    kd_cross: float = 0.3  # s: damping on the filter's rate of the lateral/vertical offsets
    ki_cross: float = 3.0  # 1/s^2: integral on the lateral/vertical offsets (wind)
    max_integral_m_s: float = 0.05  # clamp of the integral's (m*s) contribution
    k_yaw: float = 1.0  # fraction of the yaw error commanded per step (autopilot yaw loop)
    # Near the face every yaw correction swings the camera sideways (it sits 0.25 m ahead of
    # the turning axis: 4 mm per degree), so the yaw gain fades to this fraction at contact.
    k_yaw_at_face: float = 0.25
    yaw_fade_m: float = 0.15
    k_along: float = 0.45  # 1/s: approach speed per metre of gap
    max_speed: float = 0.6  # m/s, any axis
    max_feedforward: float = 0.3  # m/s: the largest sideways target drift we follow
    # Along the axis less: the blind leg's speed plus this stays below the capture speed.
    max_along_feedforward: float = 0.08
    autopilot_lag_s: float = 0.25  # time constant of the autopilot's velocity loop
    # Lateral/vertical feed-forward of the target's velocity as it will be one autopilot lag
    # from now (its rate of change, smoothed, times the lag): our velocity reaches a setpoint
    # only that late, and in the last 0.3 s before contact a wind-driven structure's drift
    # changes by ~15 mm/s, ours more; trailing it cost ~2.5 mm rms at the snap. Only within
    # lead_within_m, where the millimetres at the snap are decided and the near marker gives
    # a rate of change that is more than noise (out to 1.5 m it also amplified the jump at
    # the far-to-near marker switch: a 1.6 deg snap in 100 trials).
    feedforward_lead_s: float = 0.25
    target_accel_tau_s: float = 0.1  # smoothing of the target velocity's rate of change
    max_feedforward_lead: float = 0.1  # m/s
    lead_fresh_s: float = 0.07  # the lead only while the last measurement is this recent
    lead_within_m: float = 0.35
    # The modelled velocity stays within this of the autopilot's own estimate (GPS-aided, a
    # few cm/s of bias): pressed against a neighbour we do not move as commanded, and the
    # model alone would read that as the target drifting with us, a push that grows.
    own_velocity_band: float = 0.06
    max_cross_speed: float = 0.3
    approach_min_speed: float = 0.1  # m/s: the slowest useful approach outside the blind zone
    final_speed: float = 0.2  # m/s: blind final approach; + feed-forward < 0.3 m/s capture
    blind_m: float = 0.035  # the near tag is lost at ~0.027 m: start the blind leg while seen
    final_cross_tol_m: float = 0.0025  # to start the blind leg
    final_vertical_tol_m: float = 0.003
    final_yaw_tol_rad: float = math.radians(0.8)
    final_rate_tol: float = 0.015  # m/s of lateral/vertical drift
    settle_speed: float = 0.05  # m/s: gap-holding speed limit at the blind-entry gap
    k_gap: float = 2.0  # 1/s: gap hold there
    contact_m: float = 0.01  # gap at which the faces touch (camera sits in the front face)
    # Funnel: the alignment needed to keep closing shrinks with the gap.
    cross_tol_m: float = 0.003
    cross_tol_per_m: float = 0.03
    vertical_tol_m: float = 0.004
    vertical_tol_per_m: float = 0.03
    yaw_tol_rad: float = math.radians(0.8)
    yaw_tol_per_m: float = math.radians(2.0)
    # Far from the face (GPS staging leaves 2-6 m and metres off the line) the funnel opens
    # wide: closing in is what makes the small, flaky far tag big and steady. Near (below
    # far_m) it is the tight funnel above.
    far_m: float = 1.5
    far_cross_per_m: float = 0.3  # extra cross tolerance per metre beyond far_m
    far_yaw_per_m: float = math.radians(4.0)
    # Further still (a tag of <= 40 px: its face yaw is noise of tens of degrees) we pursue the
    # tag: turn to centre its bearing and close in while it is within pursuit_bearing.
    pursuit_m: float = 2.5
    pursuit_bearing: float = math.radians(10.0)
    # Lost tag / retries.
    lost_after_s: float = 0.4  # no fresh measurement for this long = lost (outside blind zone)
    # ... plus this per metre beyond far_m: a far tag (10-16 px) decodes in about half the frames
    lost_after_per_m: float = 0.5
    max_far_losses: int = 6  # per attempt: a loss beyond far_m re-searches here, no back-off
    backoff_speed: float = 0.25
    backoff_m: float = 0.6
    backoff_max_s: float = 6.0
    near_m: float = 0.35  # a tag lost closer than this is "near the face"
    near_backoff_m: float = 0.25
    max_near_losses: int = 4  # per attempt; then a near loss counts as a failed attempt
    search_timeout_s: float = 7.0  # no tag after a full sweep: search from the next point
    # Where each attempt searches from while the tag has not been seen in this phase,
    # relative to the staging pose: (forward along the staged heading, right, up), m. Staging
    # leaves the face 3.3 m +- 2.8 m ahead and up to 2.8 m off the line (two vehicles' GPS
    # errors, 2 sigma; altitude is metre-level too). Too close and off the line, the tag is
    # outside the view (or even behind us, past the tag module): back off; too far (beyond
    # ~5 m, under 13 px) it rarely decodes: close in (>= 1.1 m short of where GPS puts the
    # face). So: alternately back and in, farther each time, at other heights; then to either
    # side (off the line a neighbour beside the face, docking into a corner, hides it).
    search_points_m: tuple[tuple[float, float, float], ...] = (
        (0.0, 0.0, 0.0), (-0.8, 0.0, 0.6), (1.2, 0.0, -0.6), (-1.6, 0.0, 1.2),
        (2.2, 0.0, -1.0), (-2.6, 0.0, 0.0), (1.2, 2.0, 0.0), (1.2, -2.0, 0.0),
    )  # fmt: skip
    # Once the tag has been seen, a search after a back-off looks from where the loop lost it,
    # each attempt at another height (m, + up, from the staging height).
    search_heights_m: tuple[float, ...] = (0.0, 0.6, -0.6, 1.2, -1.0, 0.0)
    search_climb_speed: float = 0.3
    search_move_speed: float = 0.3
    sweep_pause_s: float = 0.5
    sweep_turn_s: float = 1.5  # each leg of the sweep (about 40 deg at the autopilot's yaw gain)
    sweep_offset: float = 0.25  # rad of yaw offset commanded while sweeping
    contact_timeout_s: float = 3.0  # at the face without a latch this long: retry
    blind_margin: float = 1.6  # blind leg may last this much longer than gap / speed
    # Slow or late frames. The gains above hold for frames 1/30 s apart that act at once (the
    # benchmark). In the demo, 16 agents rendering at once on two cores got frames 0.07-0.25 s
    # apart in simulated time, each acting up to a frame later (the simulator steps in bursts
    # when starved): the lateral loop rang to 5-28 cm at the face and lost the tag there. So
    # the loop's delay is taken as delay_per_frame frame intervals (measured: a running
    # estimate that rises at once and falls slowly), and beyond full_gain_delay_s the loop's
    # gains fall as 1/delay (the integral's as its square), keeping its phase margin.
    delay_per_frame: float = 1.5  # half a frame of sample-and-hold plus a frame of latency
    full_gain_delay_s: float = 0.1
    min_gain: float = 0.12
    frame_interval_rise: float = 0.5  # per frame, toward a longer interval
    frame_interval_fall: float = 0.05  # per frame, toward a shorter one
    max_frame_interval_s: float = 1.0  # longer gaps are a stalled stream, not a frame rate
    lost_after_frames: float = 4.0  # never call the tag lost within this many frame intervals
    # Slow frames: the blind leg starts on the offsets predicted at contact (see
    # DockingSession._ready_for_final), with these bounds on the offsets and rates now.
    slow_final_rate_tol: float = 0.05  # m/s
    slow_final_cross_m: float = 0.006
    slow_final_at_contact_m: float = 0.003

    def funnel(self, along: float) -> tuple[float, float, float]:
        gap = max(along, 0.0)
        far = max(along - self.far_m, 0.0)
        return (
            self.cross_tol_m + self.cross_tol_per_m * gap + self.far_cross_per_m * far,
            self.vertical_tol_m + self.vertical_tol_per_m * gap + self.far_cross_per_m * far,
            self.yaw_tol_rad + self.yaw_tol_per_m * gap + self.far_yaw_per_m * far,
        )

    def lost_after(self, along: float, frame_interval_s: float = 0.0) -> float:
        """How long without a fresh measurement counts as lost, at this gap and frame rate."""
        at_gap = self.lost_after_s + self.lost_after_per_m * max(along - self.far_m, 0.0)
        return max(at_gap, self.lost_after_frames * frame_interval_s)

    def gain_scale(self, frame_interval_s: float) -> float:
        """The fraction of the nominal loop gains to use at this frame interval (1 at 30 Hz)."""
        delay = self.delay_per_frame * frame_interval_s
        return max(self.min_gain, min(1.0, self.full_gain_delay_s / max(delay, 1e-9)))


def _moved_on(err: LineError, seconds: float) -> LineError:
    """`err` with its offsets run on at their rates for `seconds` (where a late command acts)."""
    return replace(
        err,
        cross=err.cross + err.cross_rate * seconds,
        vertical=err.vertical + err.vertical_rate * seconds,
    )


def _toward(distance: float, speed: float, elapsed: float) -> float:
    """Velocity that covers `distance` at `speed`, then stops (zero after distance / speed)."""
    return math.copysign(speed, distance) if elapsed < abs(distance) / speed else 0.0


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


class DockingController:
    """Stateless control law: line error in, body velocity out."""

    def __init__(self, config: DockingConfig | None = None) -> None:
        self.config = config or DockingConfig()

    def aligned(self, err: LineError, min_offset_tol: float = 0.0) -> bool:
        """Inside the funnel (far away: bearing to the tag); `min_offset_tol` widens its narrow
        end for the offsets (slow frames: DockingSession._aligned)."""
        if err.along > self.config.pursuit_m:
            return abs(math.atan2(err.cross, err.along)) <= self.config.pursuit_bearing
        cross_tol, vertical_tol, yaw_tol = self.config.funnel(err.along)
        return (
            abs(err.cross) <= max(cross_tol, min_offset_tol)
            and abs(err.vertical) <= max(vertical_tol, min_offset_tol)
            and abs(err.yaw) <= yaw_tol
        )

    def approach_speed(self, along: float, gain: float = 1.0) -> float:
        """Closing speed at this gap; with slow frames (`gain` < 1) the floor falls with the
        gains: 0.1 m/s acting 0.3 s late overshot the blind-entry gap into the zone where the
        near tag overfills the image."""
        c = self.config
        gap = along - c.contact_m
        if gap <= c.blind_m:
            return c.final_speed
        return min(c.max_speed, max(c.approach_min_speed * gain, c.k_along * gap))

    def lateral(
        self,
        err: LineError,
        integral: tuple[float, float] = (0.0, 0.0),
        target: BodyVelocity = HOVER,
        gain: float = 1.0,
    ) -> tuple[float, float]:
        """PID on the tag's image position plus the target's own velocity: (right, up) speeds
        that centre it. `integral` is the caller's running integral of (cross, vertical)
        errors: it cancels what the feed-forward misses (its bias, the wind's steady push).
        `gain` scales the loop for slow frames (DockingConfig.gain_scale)."""
        c = self.config
        kp, kd, ki = c.k_cross * gain, c.kd_cross * gain, c.ki_cross * gain * gain
        right = kp * err.cross + kd * err.cross_rate + ki * integral[0]
        kv = c.k_vertical * gain
        up = kv * err.vertical + kd * err.vertical_rate + ki * integral[1]
        return (
            _clamp(target.right + right, c.max_cross_speed),
            _clamp(target.up + up, c.max_cross_speed),
        )

    def command(
        self,
        err: LineError,
        closing: bool,
        integral: tuple[float, float] = (0.0, 0.0),
        target: BodyVelocity = HOVER,
        fresh: bool = True,
        gain: float = 1.0,
    ) -> BodyVelocity:
        """Steer onto the line and keep pace with the target; close the gap only when
        `closing` (aligned enough). Far away, pursue the tag instead (see pursuit_m): turn
        toward it on fresh measurements only, and hold the heading between them (the filter's
        prediction does not know our turn: steering on it overshoots into a swing)."""
        right, up = self.lateral(err, integral, target, gain)
        along = target.forward + (self.approach_speed(err.along, gain) if closing else 0.0)
        if err.along > self.config.pursuit_m:
            turn = -math.atan2(err.cross, err.along) * gain if fresh else 0.0
            return err.body(along, 0.0, up, turn)
        return err.body(along, right, up, self.yaw_gain(err.along) * gain * err.yaw)

    def yaw_gain(self, along: float) -> float:
        c = self.config
        fade = min(max((along - c.contact_m) / c.yaw_fade_m, 0.0), 1.0)
        return c.k_yaw * (c.k_yaw_at_face + (1.0 - c.k_yaw_at_face) * fade)

    def ready_for_final(self, err: LineError) -> bool:
        """Tight enough to fly the blind last centimetres: centred, square and steady."""
        c = self.config
        return (
            err.along - c.contact_m <= c.blind_m
            and abs(err.cross) <= c.final_cross_tol_m
            and abs(err.vertical) <= c.final_vertical_tol_m
            and abs(err.yaw) <= c.final_yaw_tol_rad
            and abs(err.cross_rate) <= c.final_rate_tol
            and abs(err.vertical_rate) <= c.final_rate_tol
        )


@dataclass
class DockStatus:
    state: DockState
    attempts: int
    error: LineError | None
    command: BodyVelocity
    reason: str = ""
    frame_interval_s: float = math.nan  # the session's running estimate

    def describe(self) -> str:
        """One log line: state, attempt, the last measured offsets, why (if a back-off)."""
        e = self.error
        seen = (
            "no tag yet"
            if e is None
            else f"gap {e.along:.3f} m, cross {e.cross * 1000:+.1f} mm, "
            f"vertical {e.vertical * 1000:+.1f} mm, yaw {math.degrees(e.yaw):+.2f} deg"
        )
        why = f" ({self.reason})" if self.reason else ""
        frames = (
            f", frames {self.frame_interval_s:.2f} s apart"
            if math.isfinite(self.frame_interval_s)
            else ""
        )
        return f"{self.state.name} attempt {self.attempts}: {seen}{frames}{why}"


@dataclass
class DockingSession:
    """One DOCK phase: the state machine around the controller.

    step(now, pose, latched, fresh): `pose` is the tag filter's estimate of the target tag at
    `now` (a prediction between frames, None once the filter lost the track), `fresh` says a
    measurement arrived this frame, `latched` is the contact signal. No fresh measurement for
    `lost_after_s` outside the blind leg -> back off along the approach line and reacquire; each
    back-off uses one attempt; more than `max_attempts` -> FAILED (hover and report).
    """

    max_attempts: int = 3
    config: DockingConfig = field(default_factory=DockingConfig)
    state: DockState = DockState.SEARCH
    attempts: int = 1
    reason: str = ""
    _controller: DockingController = field(init=False)
    _started: float | None = None
    _state_since: float = 0.0
    _last_fresh: float | None = None
    _last_error: LineError | None = None
    _blind_deadline: float = 0.0
    _backoff_until: float = 0.0
    _integral: tuple[float, float] = (0.0, 0.0)
    _last_step: float | None = None
    _near_losses: int = 0
    _far_losses: int = 0
    _target: BodyVelocity = HOVER  # the face's velocity in our body frame (feed-forward)
    _target_accel: tuple[float, float] = (0.0, 0.0)  # its rate of change (right, up), m/s^2
    _target_seen: tuple[float, BodyVelocity] | None = None  # (time, target) at the last frame
    _own: BodyVelocity = HOVER  # our velocity, modelled from our commands
    _final_lateral: tuple[float, float] = (0.0, 0.0)  # (right, up) held on the blind leg
    # Where our searches have taken us from the staging pose (forward, right, up), and this
    # search's move planned when it started.
    _search_at: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _search_move: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _search_planned_at: float | None = None
    _frame_interval: float = 1.0 / 30.0  # running estimate (DockingConfig.delay_per_frame)

    def __post_init__(self) -> None:
        self._controller = DockingController(self.config)

    @property
    def frame_interval_s(self) -> float:
        return self._frame_interval

    @property
    def late_s(self) -> float:
        """How much later than at 30 Hz our commands act (DockingConfig.delay_per_frame)."""
        c = self.config
        return max(c.delay_per_frame * self._frame_interval - c.full_gain_delay_s, 0.0)

    def _ahead(self, err: LineError) -> LineError:
        """The line error where the command will act: this frame's, moved on by its rate for
        the extra delay of slow frames (none at 30 Hz)."""
        late = self.late_s
        return _moved_on(err, late) if late > 0.0 else err

    @property
    def gain(self) -> float:
        """The loop gains' fraction for the frame rate we get (DockingConfig.gain_scale)."""
        return self.config.gain_scale(self._frame_interval)

    def _learn_frame_interval(self, dt: float) -> None:
        """Rises at once toward a longer interval, falls slowly: the gains must be low enough
        for the worst of the recent frames, not their average."""
        c = self.config
        if dt <= 1e-6:
            return  # the same frame again: no time passed
        dt = min(dt, c.max_frame_interval_s)
        rate = c.frame_interval_rise if dt > self._frame_interval else c.frame_interval_fall
        self._frame_interval += rate * (dt - self._frame_interval)

    @property
    def done(self) -> bool:
        return self.state in (DockState.DOCKED, DockState.FAILED)

    def _enter(self, state: DockState, now: float, reason: str = "") -> None:
        self.state = state
        self._state_since = now
        if reason:
            self.reason = reason

    def step(
        self,
        now: float,
        pose: RelPose | None,
        latched: bool,
        fresh: bool = True,
        measured: BodyVelocity | None = None,
    ) -> DockStatus:
        """One camera frame. `measured`: the autopilot's velocity estimate in our body frame
        (bounds the modelled own velocity), None if unknown."""
        if self._started is None:
            self._started = self._state_since = now
        if latched and self.state is not DockState.FAILED:
            self._enter(DockState.DOCKED, now)
        if self.done:
            return self._status(HOVER)
        err = LineError.from_pose(pose) if pose is not None else None
        since = 0.0 if self._last_step is None else max(now - self._last_step, 0.0)
        self._learn_frame_interval(since)
        dt = min(since, 0.2)
        self._last_step = now
        if err is not None:
            self._last_error = err
            if fresh:
                # Between frames the filter predicts a constant rate and our own modelled
                # velocity follows our commands: the target recomputed from them would follow
                # our commands too (a push that grows while the tag is out of view).
                c = self.config
                self._target = err.target_velocity(
                    self._own, c.max_feedforward, c.max_along_feedforward
                )
            if fresh:
                self._last_fresh = now
                self._learn_target_accel(now)
                if self.state is not DockState.FINAL:
                    self._integrate(err, dt)
        if self.state in (DockState.SEARCH, DockState.BACKOFF):
            self._integral = (0.0, 0.0)
            self._target_accel, self._target_seen = (0.0, 0.0), None
        handler = {
            DockState.SEARCH: self._search,
            DockState.ALIGN: self._track,
            DockState.APPROACH: self._track,
            DockState.FINAL: self._final,
            DockState.CONTACT: self._contact,
            DockState.BACKOFF: self._backoff,
        }[self.state]
        command = handler(now, err, fresh and err is not None)
        self._follow_own_velocity(command, dt, measured)
        return self._status(command)

    def internals(self) -> dict[str, float]:
        """The loop's hidden state, for traces (benchmarks/docking.py --trace): our modelled
        velocity and the target's in our body frame (m/s), the target's lateral rate of
        change (m/s^2) and the lateral/vertical integral (m*s)."""
        return {
            "own_right": self._own.right,
            "own_forward": self._own.forward,
            "target_right": self._target.right,
            "target_accel_right": self._target_accel[0],
            "integral_cross": self._integral[0],
            "integral_vertical": self._integral[1],
        }

    def _learn_target_accel(self, now: float) -> None:
        """The target velocity's rate of change (right, up), from fresh frames only (between
        them the filter's constant-velocity prediction adds nothing), smoothed."""
        seen, self._target_seen = self._target_seen, (now, self._target)
        if seen is None or now <= seen[0]:
            return
        h = now - seen[0]
        b = 1.0 - math.exp(-h / self.config.target_accel_tau_s)
        a, before, target = self._target_accel, seen[1], self._target
        self._target_accel = (
            a[0] + b * ((target.right - before.right) / h - a[0]),
            a[1] + b * ((target.up - before.up) / h - a[1]),
        )

    def _led_target(self, now: float, err: LineError) -> BodyVelocity:
        """The target's velocity one autopilot lag ahead, laterally and vertically (see
        DockingConfig.feedforward_lead_s); as it is now beyond lead_within_m or when the last
        measurement is more than a frame or two old (a lead on a stale rate of change runs
        away: the tag lost at the face for 0.4 s took it to 0.1 m/s, a 7 mm miss)."""
        c, t = self.config, self._target
        stale = self._last_fresh is None or now - self._last_fresh > c.lead_fresh_s
        # Frames farther apart than that: every one is "fresh", but a rate of change taken
        # over them (with our own commands acting late) is noise the lead would amplify.
        slow = self._frame_interval > c.lead_fresh_s
        if err.along > c.lead_within_m or stale or slow:
            return t
        lead = c.feedforward_lead_s
        return BodyVelocity(
            forward=t.forward,
            right=t.right + _clamp(lead * self._target_accel[0], c.max_feedforward_lead),
            up=t.up + _clamp(lead * self._target_accel[1], c.max_feedforward_lead),
        )

    def _follow_own_velocity(
        self, command: BodyVelocity, dt: float, measured: BodyVelocity | None
    ) -> None:
        """Our velocity as the autopilot's velocity loop makes it follow our commands (a
        first-order lag), kept near the autopilot's estimate. Why not that estimate alone:
        GPS-aided, its slow bias of a few cm/s would become a steady push into (or away from)
        the face."""
        a = 1.0 - math.exp(-dt / self.config.autopilot_lag_s) if dt > 0 else 0.0
        own = self._own
        model = (
            own.forward + a * (command.forward - own.forward),
            own.right + a * (command.right - own.right),
            own.up + a * (command.up - own.up),
        )
        if measured is not None:
            # With slow or late frames the model runs ahead of the vehicle (our commands act
            # late), and the target velocity estimated from it would follow our own commands:
            # trust the autopilot's estimate more (a tighter band) as the gains fall.
            band = self.config.own_velocity_band * self.gain**2
            seen = (measured.forward, measured.right, measured.up)
            model = tuple(min(max(m, s - band), s + band) for m, s in zip(model, seen, strict=True))
        self._own = BodyVelocity(forward=model[0], right=model[1], up=model[2])

    def _integrate(self, err: LineError, dt: float) -> None:
        limit = self.config.max_integral_m_s
        self._integral = (
            _clamp(self._integral[0] + err.cross * dt, limit),
            _clamp(self._integral[1] + err.vertical * dt, limit),
        )

    def _status(self, command: BodyVelocity) -> DockStatus:
        return DockStatus(
            self.state, self.attempts, self._last_error, command, self.reason, self._frame_interval
        )

    # -- states

    def _search(self, now: float, err: LineError | None, fresh: bool) -> BodyVelocity:
        if fresh and err is not None:
            self._enter(DockState.ALIGN, now)
            return self._track(now, err, fresh)
        c = self.config
        forward, right, up = self._search_plan()
        move_s = max(
            math.hypot(forward, right) / c.search_move_speed, abs(up) / c.search_climb_speed
        )
        elapsed = now - self._state_since
        if elapsed < move_s:
            level = _toward(math.hypot(forward, right), c.search_move_speed, elapsed)
            scale = level / max(math.hypot(forward, right), 1e-9)
            return BodyVelocity(
                forward=forward * scale,
                right=right * scale,
                up=_toward(up, c.search_climb_speed, elapsed),
            )
        if elapsed - move_s > c.search_timeout_s:
            if self._last_error is None:  # never seen: the next point, no back-off
                self._count_attempt(now, "tag not in view")
                if self.state is not DockState.FAILED:
                    self._enter(DockState.SEARCH, now)
            else:
                self._start_backoff(now, "tag not in view")
            return HOVER
        return BodyVelocity(yaw_offset=self._sweep(elapsed - move_s))

    def _search_plan(self) -> tuple[float, float, float]:
        """This search's move (forward, right, up), m, planned when it starts (see
        search_points_m)."""
        if self._search_planned_at != self._state_since:
            self._search_planned_at = self._state_since
            points = self.config.search_points_m
            point = points[min(self.attempts - 1, len(points) - 1)]
            at = self._search_at
            if self._last_error is not None:
                # Seen before: the loop had brought us toward its line; after the back-off,
                # look again from there, at another height.
                heights = self.config.search_heights_m
                point = (at[0], at[1], heights[min(self.attempts - 1, len(heights) - 1)])
            self._search_move = (point[0] - at[0], point[1] - at[1], point[2] - at[2])
            self._search_at = point
        return self._search_move

    def _sweep(self, elapsed: float) -> float:
        """Look around for the tag (GPS staging can leave it off-axis): left, right, back."""
        c = self.config
        turn = c.sweep_turn_s
        if elapsed < c.sweep_pause_s:
            return 0.0
        t = elapsed - c.sweep_pause_s
        if t < turn:
            return c.sweep_offset
        if t < 3 * turn:
            return -c.sweep_offset
        if t < 4 * turn:
            return c.sweep_offset
        return 0.0

    def _track(self, now: float, err: LineError | None, fresh: bool) -> BodyVelocity:
        c = self.config
        last = self._last_error
        interval = self._frame_interval
        lost_after = c.lost_after(last.along if last is not None else 0.0, interval)
        if self._last_fresh is None or now - self._last_fresh > lost_after or err is None:
            near = last is not None and last.along - c.contact_m < c.near_m
            far = last is not None and last.along > c.far_m
            if near and self._near_losses < c.max_near_losses:
                # Lost at the face (the tag overfills the image when we drift): a short
                # back-off to see it whole again; not a failed attempt.
                self._near_losses += 1
                self._start_backoff(now, "tag lost near the face", counts=False)
            elif far and self._far_losses < c.max_far_losses:
                # Lost far away (a small tag flickers, or a turn took it out of view): backing
                # off would make it smaller still; look for it again from here.
                self._far_losses += 1
                self._enter(DockState.SEARCH, now, "tag lost far away")
                return HOVER
            else:
                self._start_backoff(now, "tag lost")
            return self._backoff(now, None, False)
        ctl = self._controller
        if self._ready_for_final(err):
            return self._enter_final(now, err)
        closing = self._aligned(err)
        self._enter(DockState.APPROACH if closing else DockState.ALIGN, now)
        gain = self.gain
        led = self._led_target(now, err)
        command = ctl.command(self._ahead(err), closing, self._integral, led, fresh, gain)
        gap = err.along - c.contact_m
        if gap <= c.blind_m + 0.03:
            # At the blind-entry gap: hold the gap (the wind pushes both modules) and settle
            # until centred and steady; creep in only when aligned.
            target = c.blind_m - 0.01 if closing else c.blind_m + 0.02
            hold = c.k_gap * gain * (gap - target)
            forward = self._target.forward + _clamp(hold, c.settle_speed)
            command = err.body(forward, command.right, command.up, command.yaw_offset)
        return command

    def _aligned(self, err: LineError) -> bool:
        """Inside the funnel; with slow frames its narrow end is slow_final_cross_m wide (the
        loop trails a swaying target by more than the 3 mm of 30 Hz frames)."""
        floor = self.config.slow_final_cross_m if self.late_s > 0.0 else 0.0
        return self._controller.aligned(err, floor)

    def _ready_for_final(self, err: LineError) -> bool:
        """At 30 Hz: centred, square and steady now (DockingController.ready_for_final). With
        slow or late frames a swaying target is never that steady at our gains (the loop
        trails its sway by a few mm/s): then go when the offsets, run on at their rates to
        when we will touch (our late start plus the blind leg), are inside the tolerances."""
        late = self.late_s
        if late <= 0.0:
            return self._controller.ready_for_final(err)
        c = self.config
        gap = err.along - c.contact_m
        at_contact = _moved_on(err, late + max(gap, 0.0) / c.final_speed)
        steady = max(abs(err.cross_rate), abs(err.vertical_rate)) <= c.slow_final_rate_tol
        near = abs(err.cross) <= c.slow_final_cross_m and abs(err.vertical) <= c.slow_final_cross_m
        on_line = (
            abs(at_contact.cross) <= c.slow_final_at_contact_m
            and abs(at_contact.vertical) <= c.slow_final_at_contact_m
        )
        square = abs(err.yaw) <= c.final_yaw_tol_rad
        return gap <= c.blind_m and steady and near and on_line and square

    def _enter_final(self, now: float, err: LineError) -> BodyVelocity:
        c = self.config
        gap = max(err.along - c.contact_m, 0.0)
        self._blind_deadline = now + c.blind_margin * gap / c.final_speed + 0.3
        self._enter(DockState.FINAL, now)
        return self._final(now, err, True)

    def _final(self, now: float, err: LineError | None, fresh: bool) -> BodyVelocity:
        c = self.config
        if now > self._blind_deadline:
            self._enter(DockState.CONTACT, now)
            return self._contact(now, None, False)
        if fresh and err is not None and err.along - c.contact_m > c.blind_m * 1.5:
            # Seen again well behind where the blind leg started: we drifted back; re-track.
            self._enter(DockState.ALIGN, now)
            return self._track(now, err, fresh)
        # Straight on at the final speed, steering on real measurements while the near tag still
        # fits the image, never on the filter's prediction (its constant-velocity model does
        # not know our own corrections: steering on it runs away); blind, the last lateral
        # command (feed-forward and integral included) is held.
        if fresh and err is not None:
            self._final_lateral = self._controller.lateral(
                self._ahead(err), self._integral, self._led_target(now, err), self.gain
            )
        right, up = self._final_lateral
        return BodyVelocity(forward=c.final_speed + self._target.forward, right=right, up=up)

    def _contact(self, now: float, err: LineError | None, fresh: bool) -> BodyVelocity:
        c = self.config
        if now - self._state_since > c.contact_timeout_s:
            self._start_backoff(now, "no latch at the face")
            return self._backoff(now, None, False)
        return BodyVelocity(forward=c.final_speed * 0.3)  # lean on the face, gently

    def _count_attempt(self, now: float, reason: str) -> None:
        """One more attempt used; FAILED once they are all used."""
        self.attempts += 1
        self._near_losses = self._far_losses = 0
        if self.attempts > self.max_attempts:
            self._enter(DockState.FAILED, now, f"{reason}; gave up after {self.max_attempts} tries")
        else:
            self.reason = reason

    def _start_backoff(self, now: float, reason: str, counts: bool = True) -> None:
        c = self.config
        if counts:
            self._count_attempt(now, reason)
            if self.state is DockState.FAILED:
                return
        distance = c.backoff_m if counts else c.near_backoff_m
        self._backoff_until = now + min(c.backoff_max_s, distance / c.backoff_speed)
        self._enter(DockState.BACKOFF, now, reason)

    def _backoff(self, now: float, err: LineError | None, fresh: bool) -> BodyVelocity:
        if self.state is DockState.FAILED:
            return HOVER
        c = self.config
        min_backoff = 0.3 * (c.near_backoff_m / c.backoff_speed)
        far_enough = err is not None and err.along - c.contact_m > c.blind_m * 1.5
        if fresh and far_enough and now - self._state_since > min_backoff:
            self._enter(DockState.ALIGN, now)
            return self._track(now, err, fresh)
        if now > self._backoff_until:
            self._enter(DockState.SEARCH, now)
            return HOVER
        # Straight back along the camera axis (the approach line when we were aligned),
        # still centring on the tag if we see it.
        if err is not None:
            right, up = self._controller.lateral(err, gain=self.gain)
            return BodyVelocity(forward=-c.backoff_speed, right=right, up=up)
        return BodyVelocity(forward=-c.backoff_speed)
