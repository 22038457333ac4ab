"""The agent's DOCK phase: camera frames -> tag filter -> onboard/docking.py `DockingSession`
-> body velocity setpoints, until the latch holds. A mixin of `Agent` (onboard/mission_agent.py)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from typing import Any

from onboard.autopilot import VelocitySetpoint
from onboard.camera_publisher import CameraPublisher
from onboard.docking import DOCKING_FILTER, DockingSession, DockStatus
from onboard.docking_control import BodyVelocity, to_rel_pose
from onboard.flight_phases import FlightPhases, PhaseFailed
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import Dock, DockState
from onboard.interfaces.sensors import Clock, Frame, FrameSource

log = logging.getLogger("modquad-agent")


class DockPhase(FlightPhases):
    """DOCK by camera, on the frame clock (simulated or monotonic)."""

    dock_status: DockStatus | None
    seq: int
    cleared: set[int]  # DOCK seqs cleared to close in past their hold gap (CLEAR_COMMAND)
    zenoh: Any  # the agent's Zenoh session, if any (its camera frames go out on it)
    _camera: FrameSource | None
    _detector: Any
    _last_frame_time: float

    async def _do_dock(self, phase: Dock) -> None:
        camera = self._camera
        if self._detector is None or camera is None:
            raise PhaseFailed("no camera (--camera)")
        if self.latch is None:
            raise PhaseFailed("no latch signal (--latch-sensor; in simulation --zenoh)")
        await self._ensure_offboard()
        from onboard.tag_filter import TagFilter
        from onboard.vision import FaceTracker

        session = DockingSession(max_attempts=phase.max_attempts, hold_gap_m=phase.hold_gap_m)
        seq = self.seq
        tag_filter = TagFilter(DOCKING_FILTER)
        tracker = FaceTracker(self._detector, phase.tag_module, phase.tag_face)
        self.dock_status = None
        # What the camera saw, for the run's recording (best effort, 2 Hz: never for control).
        frames = CameraPublisher(self.zenoh, self.id) if self.zenoh is not None else None
        camera.start()
        try:
            while True:
                frame, now = await self._next_frame(camera)
                detection = None
                if frame is not None:
                    with contextlib.suppress(ValueError):  # degenerate corners: no detection
                        detection = await asyncio.to_thread(tracker.find, frame.image)
                if detection is not None:
                    tag_filter.update(now, detection.relative)
                if frames is not None and frame is not None and frames.due():
                    frames.publish_detection(frame.image, now, detection)
                pose = to_rel_pose(tag_filter.estimate(now), detection)
                if session.holding and seq in self.cleared:
                    session.clear(now)
                status = session.step(
                    now,
                    pose,
                    self.latch.latched(Face.FRONT),
                    detection is not None,
                    self._body_velocity(),
                )
                before = self.dock_status
                if before is None or (before.state, before.attempts) != (
                    status.state,
                    status.attempts,
                ):
                    retry = status.state in (DockState.BACKOFF, DockState.FAILED) or (
                        before is not None and status.attempts > before.attempts
                    )
                    level = logging.WARNING if retry else logging.INFO
                    log.log(level, "agent %d dock: %s", self.id, status.describe())
                self.dock_status = status
                if session.state is DockState.DOCKED:
                    break
                if session.state is DockState.FAILED:
                    raise PhaseFailed(f"docking onto {phase.tag_module}: {status.reason}")
                self._command_body(status.command)
                await self.autopilot.setpoint_out()  # before the next frame is asked for
        finally:
            if frames is not None:
                frames.close()
            camera.stop()
            if self.dock_status is not None and self.dock_status.state is not DockState.DOCKED:
                self._hover()
        # Snapped: the waiting structure's master commands us now.
        self.passive = True
        await self.autopilot.go_passive()
        self.latch.check_partner(Face.FRONT, phase.tag_module)

    async def _next_frame(self, camera: FrameSource) -> tuple[Frame | None, float]:
        """The next new frame (None if none came) and the docking loop's time for it. On the
        simulator's clock that is the frame's simulated time stamp, so rates and timeouts match
        the simulator's physics even when it runs slower than real time (the newest stamp while
        no frame comes: the loop's time stands still); on hardware the monotonic clock."""
        frame = await asyncio.to_thread(camera.read)
        if camera.clock is not Clock.SIMULATED:
            return frame, frame.time_s if frame is not None else time.monotonic()
        if frame is not None:
            self._last_frame_time = max(self._last_frame_time, frame.time_s)
        return frame, self._last_frame_time

    def _body_velocity(self) -> BodyVelocity | None:
        """The autopilot's velocity estimate in our body frame (forward, right, up)."""
        t = self.autopilot.telemetry
        north, east, down = t.north_m_s, t.east_m_s, t.down_m_s
        if math.isnan(north) or math.isnan(east) or math.isnan(down):
            return None
        h = math.radians(self._heading())
        return BodyVelocity(
            forward=north * math.cos(h) + east * math.sin(h),
            right=-north * math.sin(h) + east * math.cos(h),
            up=-down,
        )

    def _command_body(self, cmd: BodyVelocity) -> None:
        h = math.radians(self._heading())
        north = cmd.forward * math.cos(h) - cmd.right * math.sin(h)
        east = cmd.forward * math.sin(h) + cmd.right * math.cos(h)
        yaw = (self._heading() - math.degrees(cmd.yaw_offset)) % 360.0
        self.autopilot.set_velocity(VelocitySetpoint(north, east, -cmd.up, yaw))
