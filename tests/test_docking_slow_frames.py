"""The docking loop with slow, late frames, as 16 agents docking at once on two cores get them
(hourglass41, step 1: frames 0.07-0.25 s apart in simulated time, each acting up to a frame
later). Pure: a DockingSession against a small plant; no processes, no rendering."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from onboard.docking import DockingSession
from onboard.docking_control import BodyVelocity, DockingConfig, RelPose
from onboard.interfaces.phases import DockState

PLANT_DT = 1.0 / 120.0
AUTOPILOT_LAG_S = 0.25
NEAR_TAG_LOST_M = 0.027  # the near marker overfills the image closer than this
CONTACT_M = 0.01


@dataclass
class Flight:
    """How a dock ended: the lateral offset at contact (m; None if none) and the back-offs."""

    contact_lateral: float | None
    near_backoffs: int
    states: list[DockState] = field(default_factory=list)


def _in_view(lateral: float, distance: float) -> bool:
    """The near marker (4 cm with its margin) whole in a 90-degree view, not overfilling it."""
    return distance > NEAR_TAG_LOST_M and abs(lateral) + 0.02 < distance


def _fly(session: DockingSession, interval_s: float, latency_s: float, drift: float) -> Flight:
    """Dock from 0.4 m, 2 cm off the line, onto a target swaying sideways (peak `drift` m/s,
    2.5 s period, as a hovering module in wind). Frames every `interval_s` (+-30 %, a fixed
    pattern), each frame's command acting `latency_s` later; our velocity follows it with the
    autopilot's lag. The camera is perfect while the tag is in view."""
    ours_v = [0.0, 0.0]  # right, forward
    lateral, distance, t = 0.02, 0.40, 0.0
    next_frame, frames = 0.0, 0
    pending: list[tuple[float, BodyVelocity]] = []
    command = BodyVelocity()
    backoffs, last = 0, None
    flight = Flight(None, 0)
    while t < 90.0:
        target_v = drift * math.sin(2 * math.pi * t / 2.5)
        if t >= next_frame:
            seen = _in_view(lateral, distance)
            rate = target_v - ours_v[0]
            pose = RelPose(lateral, 0.0, distance, 0.0, rate, 0.0, -ours_v[1]) if seen else None
            measured = BodyVelocity(forward=ours_v[1], right=ours_v[0])
            status = session.step(t, pose, distance <= CONTACT_M, seen, measured)
            if status.state is DockState.BACKOFF and last is not DockState.BACKOFF:
                backoffs += status.reason == "tag lost near the face"
            last = status.state
            flight.states.append(status.state)
            if session.done:
                break
            pending.append((t + latency_s, status.command))
            frames += 1
            next_frame = t + interval_s * (1.0 + 0.3 * math.sin(frames * 2.1))
        while pending and pending[0][0] <= t:
            command = pending.pop(0)[1]
        a = 1.0 - math.exp(-PLANT_DT / AUTOPILOT_LAG_S)
        ours_v[0] += a * (command.right - ours_v[0])
        ours_v[1] += a * (command.forward - ours_v[1])
        lateral += (target_v - ours_v[0]) * PLANT_DT
        distance -= ours_v[1] * PLANT_DT
        t += PLANT_DT
        if distance <= CONTACT_M and flight.contact_lateral is None:
            flight.contact_lateral = lateral
    flight.near_backoffs = backoffs
    return flight


@pytest.mark.parametrize(
    ("interval_s", "latency_s", "drift"),
    [(0.15, 0.15, 0.0), (0.2, 0.2, 0.015), (0.25, 0.15, 0.015)],
)
def test_slow_late_frames_still_dock_without_backing_off_near_the_face(
    interval_s: float, latency_s: float, drift: float
) -> None:
    """At the frame rates measured in the demo the loop lowers its gains and still meets the
    face inside the magnets' 10 mm window; with 30 Hz gains it rang sideways until the tag
    left the view at the face, backed off, and never docked."""
    flight = _fly(DockingSession(), interval_s, latency_s, drift)
    assert flight.contact_lateral is not None, flight.states[-1]
    assert abs(flight.contact_lateral) < 0.008
    assert flight.near_backoffs == 0


def test_the_loop_measures_the_frame_interval_and_keeps_full_gains_at_30_hz() -> None:
    session = DockingSession()
    for k in range(60):
        session.step(k / 30.0, RelPose(0.01, 0.0, 1.0, 0.0), latched=False, fresh=True)
    assert session.gain == 1.0
    assert session.frame_interval_s == pytest.approx(1 / 30, rel=0.01)
    for k in range(1, 20):
        session.step(2.0 + 0.2 * k, RelPose(0.01, 0.0, 1.0, 0.0), latched=False, fresh=True)
    assert session.frame_interval_s == pytest.approx(0.2, rel=0.05)
    assert session.gain < 0.4
    # The same frame again (a stalled simulator) is not a frame interval.
    session.step(5.8, RelPose(0.01, 0.0, 1.0, 0.0), latched=False, fresh=True)
    assert session.frame_interval_s == pytest.approx(0.2, rel=0.05)


def test_a_tag_is_not_called_lost_within_a_few_frame_intervals() -> None:
    """Near the face a missed detection at 4 frames a second is 0.25 s: not yet lost; with
    no detection for four intervals it is."""
    session = DockingSession()
    near = RelPose(0.0, 0.0, 0.2, 0.0)
    t = 0.0
    for _ in range(10):
        session.step(t, near, latched=False, fresh=True)
        t += 0.25
    session.step(t + 0.25, near, latched=False, fresh=False)  # two frames without the tag
    assert session.state is not DockState.BACKOFF
    session.step(t + 1.1, None, latched=False, fresh=False)
    assert session.state is DockState.BACKOFF
    assert DockingConfig().lost_after(0.2, 0.25) == pytest.approx(1.0)
