"""The docking controller and state machine (pure), on synthetic tag measurements, and one
seeded docking flown in-process against the simulator's world with the real camera pipeline."""

from __future__ import annotations

import math

import pytest

from gcs.staging import DOCK_TIMEOUT_S
from onboard.docking import DockingSession
from onboard.docking_control import (
    BodyVelocity,
    DockingConfig,
    DockingController,
    LineError,
    RelPose,
)
from onboard.interfaces.phases import DockState


def pose(lateral=0.0, vertical=0.0, distance=1.0, yaw_deg=0.0) -> RelPose:
    return RelPose(lateral, vertical, distance, math.radians(yaw_deg))


def test_controller_centres_the_tag_and_squares_up_before_closing() -> None:
    ctl = DockingController()
    err = LineError.from_pose(pose(lateral=0.2, vertical=-0.1, distance=1.0, yaw_deg=10.0))
    assert not ctl.aligned(err)
    cmd = ctl.command(err, closing=ctl.aligned(err))
    assert cmd.forward == 0.0  # misaligned: no closing
    assert cmd.right > 0 and cmd.up < 0  # towards the tag: right and down
    assert cmd.yaw_offset > 0  # counter-clockwise, as the tag's yaw says


def test_approach_speed_falls_as_the_gap_closes_and_the_blind_leg_stays_below_capture() -> None:
    ctl = DockingController()
    seen = [ctl.approach_speed(d) for d in (2.0, 1.0, 0.6, 0.4, 0.3, 0.25)]
    assert seen == sorted(seen, reverse=True) and seen[-1] < seen[0] / 3
    # The blind leg is brisk (wind drift grows with time) but below the 0.3 m/s the
    # simulator's magnets accept.
    assert ctl.approach_speed(0.1) < 0.3


def test_aligned_pose_closes_in_then_flies_the_blind_leg_and_docks_on_latch() -> None:
    session = DockingSession()
    t = 0.0
    status = session.step(t, pose(distance=1.0), latched=False)
    assert status.state is DockState.APPROACH and status.command.forward > 0
    for distance in (0.6, 0.4, 0.25, 0.2, 0.1, 0.06, 0.045, 0.04):
        t += 0.1
        status = session.step(t, pose(distance=distance), latched=False)
    assert status.state is DockState.FINAL
    t += 0.1
    status = session.step(t, None, latched=False, fresh=False)  # near tag overfills the image
    assert status.state is DockState.FINAL and 0 < status.command.forward < 0.3
    status = session.step(t + 0.1, None, latched=True, fresh=False)
    assert status.state is DockState.DOCKED and session.done


def _pressed_sideways(measured: BodyVelocity | None) -> float:
    """A docker pressed against a neighbour beside its approach (the corner of an L): the tag
    stays 1 mm to its right whatever it commands. Returns the last sideways command."""
    session = DockingSession()
    status = None
    for k in range(150):  # 5 s of frames
        status = session.step(k / 30, pose(lateral=0.001, distance=0.3), False, True, measured)
    assert status is not None and status.state in (DockState.ALIGN, DockState.APPROACH)
    return status.command.right


def test_blocked_sideways_the_docker_does_not_push_ever_harder() -> None:
    # The modelled own velocity alone reads "we move as commanded, the tag does not drift
    # away, so the face moves with us": a push that grows to the feed-forward limit.
    assert _pressed_sideways(None) > 0.25
    # Bounded by the autopilot's estimate (not moving), the push stays small.
    assert 0 < _pressed_sideways(BodyVelocity()) < 0.15


def test_tag_lost_at_the_face_backs_off_a_little_without_using_an_attempt() -> None:
    session = DockingSession()
    session.step(0.0, pose(lateral=0.02, distance=0.25), latched=False)  # not centred yet
    status = session.step(1.0, None, latched=False, fresh=False)
    assert status.state is DockState.BACKOFF and status.attempts == 1
    assert status.reason == "tag lost near the face"


def test_a_far_tag_may_flicker_and_lost_far_away_is_searched_for_from_there() -> None:
    session = DockingSession()
    session.step(0.0, pose(distance=4.0), latched=False)
    # 1 s without a fresh frame at 4 m (a 16 px tag decodes in about half the frames): still
    # tracked, on the filter's prediction.
    status = session.step(1.0, pose(distance=4.0), latched=False, fresh=False)
    assert status.state in (DockState.ALIGN, DockState.APPROACH)
    # Gone for 3 s: search from here (backing off would make the tag smaller still), and it
    # costs no attempt.
    status = session.step(3.0, None, latched=False, fresh=False)
    assert status.state is DockState.SEARCH and status.attempts == 1
    assert status.command.forward == 0.0 and status.reason == "tag lost far away"


def test_far_away_the_funnel_lets_us_close_in_while_still_off_the_line() -> None:
    ctl = DockingController()
    off_line = LineError.from_pose(pose(lateral=0.5, distance=4.0, yaw_deg=5.0))
    assert ctl.aligned(off_line)  # closes in: the tag grows and steadies
    near = LineError.from_pose(pose(lateral=0.05, distance=1.0, yaw_deg=3.0))
    assert not ctl.aligned(near)  # near the face the funnel is tight


def test_far_away_we_turn_toward_the_tag_on_fresh_frames_and_hold_the_heading_between() -> None:
    ctl = DockingController()
    far = LineError.from_pose(pose(lateral=0.5, distance=4.0, yaw_deg=30.0))  # yaw: noise
    seen = ctl.command(far, closing=ctl.aligned(far), fresh=True)
    assert seen.yaw_offset == pytest.approx(-math.atan2(0.5, 4.0))  # right, toward the tag
    assert seen.right == 0.0
    predicted = ctl.command(far, closing=ctl.aligned(far), fresh=False)
    assert predicted.yaw_offset == 0.0


def test_lost_tag_backs_off_then_reacquires() -> None:
    session = DockingSession()
    session.step(0.0, pose(distance=0.8), latched=False)
    status = session.step(1.0, None, latched=False, fresh=False)  # gone for 1 s at 0.8 m
    assert status.state is DockState.BACKOFF and status.attempts == 2
    assert status.command.forward < 0  # back along the approach line
    assert "lost" in status.reason
    status = session.step(2.5, pose(distance=1.2), latched=False)  # seen again, far enough
    assert status.state in (DockState.ALIGN, DockState.APPROACH)


def test_no_tag_at_all_sweeps_searches_again_and_finally_fails() -> None:
    config = DockingConfig()
    session = DockingSession(max_attempts=2, config=config)
    yaw_offsets = []
    t = 0.0
    while t < config.search_timeout_s - 0.1:
        yaw_offsets.append(session.step(t, None, latched=False, fresh=False).command.yaw_offset)
        t += 0.1
    assert max(yaw_offsets) > 0 > min(yaw_offsets)  # looked both ways
    status = session.step(t + 0.2, None, latched=False, fresh=False)
    assert status.state is DockState.SEARCH and status.attempts == 2  # from the next point
    t += 0.2
    while not session.done and t < 60:
        t += 0.1
        status = session.step(t, None, latched=False, fresh=False)
    assert status.state is DockState.FAILED
    assert "gave up after 2 tries" in status.reason
    assert status.command.speed == 0.0  # hover while reporting


def test_no_latch_at_the_face_retries() -> None:
    config = DockingConfig()
    session = DockingSession(config=config)
    session.step(0.0, pose(distance=0.04), latched=False)  # centred, square: blind leg
    assert session.state is DockState.FINAL
    t = 0.0
    while session.state is not DockState.BACKOFF and t < 20:
        t += 0.1
        session.step(t, None, latched=False, fresh=False)
    assert session.state is DockState.BACKOFF
    assert session.reason == "no latch at the face"


@pytest.mark.slow
def test_one_seeded_docking_in_process_snaps_within_the_capture_window() -> None:
    import benchmarks.docking as bench  # OpenCV and the renderer: only for this test

    trial = bench.run_trial(4, "pair")  # GPS noise 1 m and wind on; seeded, so repeatable
    assert trial.success, trial.reason
    assert trial.lateral_mm <= 10 and trial.vertical_mm <= 10 and trial.yaw_deg <= 2


def test_each_search_after_a_failed_one_looks_at_another_height() -> None:
    """GPS altitude is metre-level: a tag not found by the yaw sweep may be above or below."""
    config = DockingConfig()
    session = DockingSession(max_attempts=8, config=config)
    t, height, heights = 0.0, 0.0, {}
    while not session.done and t < 400:
        status = session.step(t, None, latched=False, fresh=False)
        height += status.command.up * 0.1
        heights[status.attempts] = round(height, 1)
        t += 0.1
    assert session.state is DockState.FAILED and session.reason.startswith("tag not in view")
    for wanted in (0.6, -0.6, 1.2, -1.0):  # above and below, then twice as far
        assert any(abs(h - wanted) <= 0.15 for h in heights.values()), (wanted, heights)


def test_a_tag_never_seen_is_searched_for_back_and_in_then_to_both_sides() -> None:
    """GPS staging leaves the tag too close to be in view (even behind us) or too far to
    decode: the next searches alternate backing off and closing in, farther each time, then
    look from either side (a neighbour beside the face hides it from one)."""
    session = DockingSession(max_attempts=8)
    t, moved, states = 0.0, {}, set()
    while not session.done and t < 400:
        status = session.step(t, None, latched=False, fresh=False)
        states.add(status.state)
        forward, right = moved.get(status.attempts, (0.0, 0.0))
        moved[status.attempts] = (
            forward + status.command.forward * 0.1,
            right + status.command.right * 0.1,
        )
        t += 0.1
    assert session.reason == "tag not in view; gave up after 8 tries"
    assert DockState.BACKOFF not in states  # the search points replace the back-off
    at, track = 0.0, []
    for attempt in sorted(moved):
        at += moved[attempt][0]
        track.append(round(at, 1))
    assert track[1] < 0 < track[2] and track[3] < track[1] and track[4] > track[2]  # widening
    assert max(track) == pytest.approx(2.2, abs=0.1)  # >= 1.1 m short of where GPS puts the face
    assert min(track) == pytest.approx(-2.6, abs=0.1)
    assert moved[7][1] > 1.5 and moved[8][1] < -3.0  # then to one side, then the other
    assert t < DOCK_TIMEOUT_S  # all 8 searches fit in the ground station's DOCK phase


def test_after_a_sighting_searches_stay_on_the_line() -> None:
    """Once the tag was seen, a search looks again from where the loop lost it (after a
    back-off), at another height: it never drives blind toward the face or sideways."""
    session = DockingSession(max_attempts=3)
    session.step(0.0, pose(lateral=0.05, distance=1.0), latched=False, fresh=True)
    t, states = 0.1, set()
    while not session.done and t < 200:
        status = session.step(t, None, latched=False, fresh=False)
        states.add(status.state)
        if status.state is DockState.SEARCH:
            assert status.command.forward == 0.0 and status.command.right == 0.0
        t += 0.1
    assert session.state is DockState.FAILED and DockState.BACKOFF in states


def _dock_onto_swinging_target(
    config: DockingConfig, phase: float, speed: float, period_s: float
) -> float:
    """Fly a session against a small plant: our velocity follows the command with the
    autopilot's 0.25 s lag, the waiting structure swings sideways as wind makes it (peak
    `speed` m/s), the camera is perfect until the near tag overfills the image (27 mm).
    Returns the lateral offset (m) when the faces touch."""
    session = DockingSession(config=config)
    lag, dt = 0.25, 1.0 / 30.0
    ours = [0.0, 0.0]  # lateral position (right), velocity
    forward_v, distance = 0.0, 0.30
    target = [0.0, 0.0]
    for i in range(30 * 30):
        t = i * dt
        target[1] = speed * math.sin(2 * math.pi * t / period_s + phase)
        lateral, rate = target[0] - ours[0], target[1] - ours[1]
        seen = distance > 0.027
        relative = RelPose(lateral, 0.0, distance, 0.0, rate, 0.0, -forward_v) if seen else None
        measured = BodyVelocity(forward=forward_v, right=ours[1])
        status = session.step(t, relative, latched=distance <= 0.01, fresh=seen, measured=measured)
        if distance <= 0.01:
            return lateral
        a = 1.0 - math.exp(-dt / lag)
        ours[1] += a * (status.command.right - ours[1])
        forward_v += a * (status.command.forward - forward_v)
        ours[0] += ours[1] * dt
        target[0] += target[1] * dt
        distance -= forward_v * dt
    raise AssertionError(f"no contact: {status.describe()}")


def test_a_swinging_target_is_met_within_millimetres_by_leading_the_autopilots_lag() -> None:
    """The waiting structure's wind-driven swing changes its speed in the last 0.3 s before
    contact, and our velocity follows a setpoint 0.25 s late: feeding forward the target's
    velocity one lag ahead meets the face where it will be, not where it was."""
    phases = [k * math.pi / 4 for k in range(8)]
    led = [abs(_dock_onto_swinging_target(DockingConfig(), p, 0.03, 2.0)) for p in phases]
    trailing_config = DockingConfig(feedforward_lead_s=0.0)
    trailing = [abs(_dock_onto_swinging_target(trailing_config, p, 0.03, 2.0)) for p in phases]
    rms = [math.sqrt(sum(x * x for x in xs) / len(xs)) for xs in (led, trailing)]
    assert max(led) < 0.002 < max(trailing)
    assert rms[0] < 0.5 * rms[1]
    # A swing of 6 cm/s: without the lead the offset never settles inside the final leg's
    # 2.5 mm; with it every phase docks.
    assert (
        max(abs(_dock_onto_swinging_target(DockingConfig(), p, 0.06, 2.5)) for p in phases) < 0.0025
    )


def _fly_straight(session: DockingSession, distance: float, seconds: float, t: float = 0.0):
    """Frames at 30 Hz of a tag dead ahead, `distance` following the forward commands."""
    status = None
    for _ in range(round(seconds * 30)):
        status = session.step(t, pose(distance=distance), latched=False)
        distance -= status.command.forward / 30
        t += 1 / 30
    assert status is not None
    return status, distance, t


def _states_until_final(session: DockingSession, distance: float, t: float, seconds: float):
    """The docking states flown straight in until FINAL (or `seconds` of frames)."""
    states = set()
    for _ in range(round(seconds * 30)):
        status, distance, t = _fly_straight(session, distance, 1 / 30, t)
        states.add(status.state)
        if status.state is DockState.FINAL:
            break
    return states


def test_a_held_docker_waits_at_its_hold_gap_until_cleared_then_closes_in() -> None:
    """A multi-dock's later docker (gcs/missions.py close-in order) stays at its hold gap while
    the one beside it latches; cleared, it closes in and flies its blind leg."""
    session = DockingSession(hold_gap_m=0.6)
    status, distance, t = _fly_straight(session, 2.0, 40.0)
    assert status.state is DockState.HOLD and session.holding
    assert 0.58 <= distance - 0.01 <= 0.62, distance  # the gap, face to face
    assert abs(status.command.forward) < 0.01
    session.clear(t)
    assert not session.holding
    states = _states_until_final(session, distance, t, 20.0)
    assert DockState.FINAL in states and DockState.HOLD not in states, states


def test_a_docker_cleared_before_it_gets_there_never_holds() -> None:
    session = DockingSession(hold_gap_m=0.6)
    session.clear(0.0)  # the dockers it waits for latched while it was still staging
    states = _states_until_final(session, 2.0, 0.0, 60.0)
    assert DockState.FINAL in states and DockState.HOLD not in states, states


def test_a_held_docker_staged_inside_its_hold_gap_backs_out_to_it() -> None:
    session = DockingSession(hold_gap_m=0.6)
    status = session.step(0.0, pose(distance=0.3), latched=False)
    assert -0.3 <= status.command.forward < -0.1  # out, at about the back-off speed
    status, distance, _ = _fly_straight(session, 0.3, 20.0)
    assert status.state is DockState.HOLD and 0.58 <= distance - 0.01 <= 0.62, distance
