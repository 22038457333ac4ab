"""The docking state machine around onboard/docking_control.py's controller: one DOCK phase,
from the search for the target tag through tracking, the blind final leg and back-offs, to the
latch (DOCKED) or too many attempts (FAILED).

Pure code (no I/O, no clock of its own): the agent feeds it the filtered camera measurement of
the target tag, the latch signal and the time, and sends the command it returns to the autopilot;
the benchmark runs the same objects in-process against the simulator's world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from onboard.docking_control import (
    HOVER,
    BodyVelocity,
    DockingConfig,
    DockingController,
    LineError,
    RelPose,
    clamp,
)
from onboard.interfaces.phases import DockState
from onboard.tag_filter import FilterConfig

# The tag filter as the docking loop uses it: it keeps predicting across the blind leg.
DOCKING_FILTER = FilterConfig(lost_timeout_s=1.5)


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
    # > 0: stay this far (m, face to face) from the face until `clear` (another docker of the
    # waiting part latches first: planner/multi_geometry.py close_in_after).
    hold_gap_m: float = 0.0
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
    _cleared: bool = False  # `clear` came: the hold gap no longer applies

    def __post_init__(self) -> None:
        self._controller = DockingController(self.config)

    @property
    def holding(self) -> bool:
        """True while the hold gap applies (set and not cleared yet)."""
        return self.hold_gap_m > 0.0 and not self._cleared

    def clear(self, now: float) -> None:
        """The dockers we wait for have latched: close in from the hold gap."""
        self._cleared = True
        if self.state is DockState.HOLD:
            self._enter(DockState.APPROACH, now)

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
            DockState.HOLD: self._track,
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
            right=t.right + clamp(lead * self._target_accel[0], c.max_feedforward_lead),
            up=t.up + clamp(lead * self._target_accel[1], c.max_feedforward_lead),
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
            clamp(self._integral[0] + err.cross * dt, limit),
            clamp(self._integral[1] + err.vertical * dt, limit),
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
        if not self.holding and self._ready_for_final(err):
            return self._enter_final(now, err)
        closing = self._aligned(err)
        gap = err.along - c.contact_m
        held = self.holding and gap <= self.hold_gap_m + c.hold_band_m
        self._enter(
            DockState.HOLD if held else DockState.APPROACH if closing else DockState.ALIGN, now
        )
        gain = self.gain
        led = self._led_target(now, err)
        command = ctl.command(self._ahead(err), closing, self._integral, led, fresh, gain)
        if self.holding:
            # No nearer than the hold gap (the target's own motion followed), still centring;
            # staged inside it (GPS), back out at the back-off speed.
            hold = self._target.forward + max(
                c.k_gap * gain * (gap - self.hold_gap_m), -c.backoff_speed
            )
            if command.forward > hold:
                command = err.body(hold, command.right, command.up, command.yaw_offset)
            return command
        if gap <= c.blind_m + 0.03:
            # At the blind-entry gap: hold the gap (the wind pushes both modules) and settle
            # until centred and steady; creep in only when aligned.
            target = c.blind_m - 0.01 if closing else c.blind_m + 0.02
            hold = c.k_gap * gain * (gap - target)
            forward = self._target.forward + clamp(hold, c.settle_speed)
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
