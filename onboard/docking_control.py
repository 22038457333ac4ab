"""The docking controller: relative tag pose in, body velocity command out (stateless).

Pure code (no I/O, no clock): onboard/docking.py `DockingSession` runs it as one DOCK phase.
Control (onboard/vision.py conventions): centre the tag (lateral, vertical) and turn square to
the face (yaw); only when those errors are inside a funnel that narrows with the gap does it
close the distance, with the speed falling as the gap closes and a final approach slower than
the magnets' capture speed.
Far away it steers on the face's far marker, in the last ~0.3 m on its near marker at the face
centre (onboard/interfaces/calibration.py); only the last ~2 cm, where even that overfills the
image, are flown blind: on the line, square, slow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from onboard.tag_filter import FilteredPose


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
            forward=clamp(own.forward + self.along_rate, along_limit),
            right=clamp(own.right + self.cross_rate, limit),
            up=clamp(own.up + self.vertical_rate, limit),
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
    k_gap: float = 2.0  # 1/s: gap hold there (and at a DOCK's hold gap)
    hold_band_m: float = 0.05  # within this of a DOCK's hold gap we report HOLD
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


def clamp(value: float, limit: float) -> float:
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
            clamp(target.right + right, c.max_cross_speed),
            clamp(target.up + up, c.max_cross_speed),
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
