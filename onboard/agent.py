"""`modquad-agent`: the onboard agent beside one module's autopilot.

It is the only thing that commands its autopilot during an assembly (MAVSDK: onboard/autopilot.py),
receives its phased mission from the ground station (MAVLink component 191: onboard/gcs_link.py,
phases in onboard/interfaces/phases.py), executes the phases (docking by camera: onboard/docking.py) and
publishes its state on Zenoh (onboard/state_publisher.py). Exchange: docs/PROTOCOL.md.

    modquad-agent --id I --autopilot udpin://127.0.0.1:14541 --gcs udpout:127.0.0.1:14550
                  [--camera sim|DEVICE] [--latch-sensor NAME] [--config CALIBRATION.json]
                  [--zenoh tcp/127.0.0.1:7447]

The camera and the latch sensor are chosen by name through the interfaces of
onboard/interfaces/sensors.py (entry points; the simulator registers `sim`); the agent imports
nothing of the simulator.

Simulation only: `--id A-B` hosts agents A..B in this one process (one Python interpreter, one
asyncio loop, one Zenoh session), so a big simulated fleet fits on a small machine. Each is still
its own agent on the wire: MAVLink component 191 of system i with its own ground-station socket,
its own MAVSDK instance on its own autopilot link (agent i listens on the --autopilot port +
i - A) and its own Zenoh keys. --gcs is one URL for all or a comma-separated list, one per id.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.autopilot import (
    Autopilot,
    AutopilotError,
    AutopilotUrlError,
    VelocitySetpoint,
    check_autopilot_url,
)
from onboard.docking import (
    DOCKING_FILTER,
    BodyVelocity,
    DockingSession,
    DockStatus,
    to_rel_pose,
)
from onboard.failsafe import FailsafeDriver, add_failsafe_arguments, config_from_args
from onboard.gcs_link import GcsLink, LinkUrlError, parse_gcs_url
from onboard.interfaces.bindings import INSECURE_FLAG, INSECURE_HELP, check_link_exposure
from onboard.interfaces.enums import (
    ABORT_COMMAND,
    SLIDE_SPEED_MS,
    TAKE_COMMAND,
    UNDOCK_COMMAND,
    UNDOCK_PARTIAL,
)
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import (
    NO_SEQ,
    UNPLANNED_DOCK,
    WALL_TIMEOUT_FACTOR,
    AgentStatus,
    Dock,
    DockedInto,
    DockState,
    Hold,
    Land,
    Lead,
    ModeWord,
    Phase,
    Ride,
    Stage,
    Takeoff,
    Undock,
    describe,
    global_to_offset,
)
from onboard.interfaces.sensors import (
    CAMERA_GROUP,
    Clock,
    Frame,
    FrameSource,
    LatchSensor,
    SensorContext,
    open_latch_sensor,
    registered,
)
from onboard.interfaces.signing import load_key
from onboard.state_publisher import StatePublisher

log = logging.getLogger("modquad-agent")
EXIT_BAD_INPUT = 2
NO_LATCH_SENSOR = "none"  # --latch-sensor none: fly without one (no DOCK, no DOCKED_INTO)
SIM_SENSORS = "sim"  # the simulator's camera and latch sensor (sitl_mock/sensors.py)
REPORT_HZ = 4.0
STAGE_GAIN = 0.8  # 1/s
STAGE_MAX_SPEED = 1.5  # m/s
ALT_GAIN = 1.0  # 1/s
ABORT_HOLD_S = 2.0
CONNECT_WAIT_S = 30.0
GCS_TICK_S = 0.05  # the link's timers; messages are read as they arrive
EXECUTOR_THREADS = 3  # per agent: a camera read, a tag detection and a MAVSDK call at once


class PhaseFailed(RuntimeError):
    """A phase that cannot complete; its message goes to the ground station."""


class Latches:
    """The agent's view of its latch sensor (onboard/interfaces/sensors.py LatchSensor): which
    face holds which module, and the checks the phases make on it."""

    def __init__(self, sensor: LatchSensor) -> None:
        self.sensor = sensor

    def _faces(self) -> Mapping[Face, int]:
        state = self.sensor.state()
        return {} if state is None else state.faces

    @property
    def heard(self) -> bool:
        """A sample has come: the latches are known."""
        return self.sensor.state() is not None

    @property
    def master(self) -> int | None:
        state = self.sensor.state()
        return None if state is None else state.master

    def simulated_time(self) -> Callable[[], float] | None:
        """The simulator's clock as of the latest sample, when the sensor runs on it and has
        been heard; else None."""
        if self.sensor.clock is not Clock.SIMULATED or not self.heard:
            return None
        sensor = self.sensor

        def now() -> float:
            state = sensor.state()
            return 0.0 if state is None else state.time_s

        return now

    def faces(self) -> dict[str, int]:
        """A copy of the latches: face name -> the module latched there."""
        return {face.value: other for face, other in self._faces().items()}

    def latched(self, face: Face | None = None) -> bool:
        faces = self._faces()
        return bool(faces) if face is None else face in faces

    def check_partner(self, face: Face, planned: int) -> None:
        """PhaseFailed if `face` is latched to another module than the `planned` one: a part
        passing by bumped us, or a docker missed its own face. The structure is then not the
        plan's, and only the operator can decide what to undo."""
        partner = self._faces().get(face)
        if partner is not None and partner != planned:
            raise PhaseFailed(
                f"{UNPLANNED_DOCK}: our {face.value} face latched to module {partner}, "
                f"not to {planned} as planned"
            )

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.sensor.close()


class Agent:
    """Mission state + phase execution; answers the ground station through GcsLink."""

    def __init__(self, args: argparse.Namespace, zenoh: Any = None) -> None:
        """`zenoh`: a session shared with other agents hosted in this process (else --zenoh
        opens one of our own)."""
        self.id: int = args.id
        self.args = args
        self.autopilot = Autopilot(args.autopilot)
        key = load_key(args.key) if args.key else None  # signs the ground-station link
        self.gcs = GcsLink(parse_gcs_url(args.gcs), self.id, self, key=key)
        self.failsafe = FailsafeDriver(self, config_from_args(args))  # lost ground station
        self._last_frame_time = 0.0  # the newest simulated frame time (Clock.SIMULATED)
        self.phases: list[Phase] = []
        self.seq = NO_SEQ
        self.status = AgentStatus.IDLE
        self.dock_status: DockStatus | None = None
        self.passive = False
        self._phase_task: asyncio.Task[None] | None = None
        self.autopilot_connected = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._hold_heading: float | None = None
        self._progress = ""  # where the running phase stands (told with a timeout)
        self.zenoh: Any = zenoh
        self._owns_zenoh = zenoh is None
        self.latch: Latches | None = None
        self.publisher: StatePublisher | None = None
        self._camera: FrameSource | None = None
        self._detector: Any = None
        self._calibration: Any = None

    # ------------------------------------------------------------------ AgentHandler

    def accept_mission(self, phases: list[Phase]) -> str | None:
        if self.status in (AgentStatus.RUNNING, AgentStatus.LANDING):
            return f"busy ({self.status.name} phase {self.seq}): hold first"
        self.phases = phases
        self.seq = 0
        self._set_status(AgentStatus.PASSIVE if self.passive else AgentStatus.WAITING)
        self.gcs.statustext(f"mission of {len(phases)} phases accepted")
        return None

    def clear_mission(self) -> str | None:
        if self.status in (AgentStatus.RUNNING, AgentStatus.LANDING):
            return f"busy ({self.status.name} phase {self.seq}): hold first"
        self.phases, self.seq = [], NO_SEQ
        self._set_status(AgentStatus.IDLE)
        return None

    def start_phase(self, seq: int) -> tuple[int, str | None]:
        if not self.phases:
            return mavlink.MAV_RESULT_DENIED, "start: no mission"
        if not 0 <= seq < len(self.phases):
            return mavlink.MAV_RESULT_DENIED, f"start: no phase {seq} (0..{len(self.phases) - 1})"
        if self.status is AgentStatus.RUNNING:
            if seq == self.seq:
                return mavlink.MAV_RESULT_ACCEPTED, None  # a retry whose ACK was lost
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, f"start {seq}: busy with {self.seq}"
        if self.status is AgentStatus.LANDING:
            return mavlink.MAV_RESULT_DENIED, "start: landing"
        if not self.autopilot_connected:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "start: autopilot not connected yet"
        self.seq = seq
        self._run_current()
        return mavlink.MAV_RESULT_ACCEPTED, None

    def command(self, command: int, params: tuple[float, ...]) -> tuple[int, str | None]:
        if command == mavlink.MAV_CMD_DO_PAUSE_CONTINUE:
            if params[0] == 0:
                self._interrupt()
                self._set_status(AgentStatus.HELD)
                self._hover()
                return mavlink.MAV_RESULT_ACCEPTED, None
            if self.status is AgentStatus.HELD and self.phases:
                self._run_current()
                return mavlink.MAV_RESULT_ACCEPTED, None
            return mavlink.MAV_RESULT_DENIED, "continue: not held"
        if command == mavlink.MAV_CMD_NAV_LAND:
            self._land(0.0)
            return mavlink.MAV_RESULT_ACCEPTED, None
        if command == ABORT_COMMAND:
            self._land(ABORT_HOLD_S)
            return mavlink.MAV_RESULT_ACCEPTED, None
        return mavlink.MAV_RESULT_UNSUPPORTED, None

    # ------------------------------------------------------------------ execution

    def _set_status(self, status: AgentStatus) -> None:
        if status is not self.status:
            self.status = status
            phase = (
                self.phases[self.seq].kind.name
                if self.phases and self.seq < len(self.phases)
                else "-"
            )
            self.gcs.statustext(f"agent {self.id}: {status.name} phase {self.seq} {phase}")

    def _interrupt(self) -> None:
        if self._phase_task is not None and not self._phase_task.done():
            self._phase_task.cancel()
        self._phase_task = None

    def _run_current(self) -> None:
        self._interrupt()
        self._set_status(AgentStatus.RUNNING)
        assert self._loop is not None
        self._phase_task = self._loop.create_task(self._execute())

    def _land(self, hold_s: float) -> None:
        self._interrupt()
        self._set_status(AgentStatus.LANDING)
        assert self._loop is not None
        self._phase_task = self._loop.create_task(self._land_after(hold_s))

    async def _land_after(self, hold_s: float) -> None:
        if hold_s > 0 and not self.passive:
            self._hover()
            await asyncio.sleep(hold_s)
        try:
            await self._do_land(Land())
        except (AutopilotError, PhaseFailed) as exc:
            self.gcs.statustext(f"land failed: {exc}", mavlink.MAV_SEVERITY_CRITICAL)

    async def _execute(self) -> None:
        """Run phases from self.seq while they autocontinue."""
        while True:
            phase = self.phases[self.seq]
            self.gcs.statustext(f"phase {self.seq} start: {describe(phase)}")
            try:
                await self._within(self._run(phase), phase.effective_timeout_s)
            except TimeoutError:
                where = f" ({self._progress})" if self._progress else ""
                self._fail(
                    f"phase {self.seq} {phase.kind.name} timed out after "
                    f"{phase.effective_timeout_s:g} s{where}"
                )
                return
            except (PhaseFailed, AutopilotError) as exc:
                self._fail(f"phase {self.seq} {phase.kind.name} failed: {exc}")
                return
            self.gcs.send_item_reached(self.seq)
            self.gcs.statustext(f"phase {self.seq} {phase.kind.name} done")
            if self.seq + 1 >= len(self.phases):
                self._set_status(AgentStatus.DONE)
                return
            self.seq += 1
            if self.phases[self.seq].barrier:
                self._set_status(AgentStatus.PASSIVE if self.passive else AgentStatus.WAITING)
                return

    def _phase_clock(self) -> Callable[[], float]:
        """Phase timeouts run on the simulator's clock when it is known (its latch sensor
        stamps every sample, at least once a second): a simulator slowed down by a busy
        machine then gets its phases as much simulated time as at full speed (a STAGE of
        hourglass41 timed out after 120 wall seconds at 0.4x real time). Else monotonic."""
        simulated = None if self.latch is None else self.latch.simulated_time()
        return simulated or time.monotonic

    async def _within(self, work: Any, timeout_s: float) -> None:
        """Await `work`; TimeoutError after `timeout_s` on the phase clock, or after
        WALL_TIMEOUT_FACTOR times that in wall time (a simulator that stopped)."""
        task = asyncio.ensure_future(work)
        clock = self._phase_clock()
        start, wall_start = clock(), time.monotonic()
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=min(0.5, timeout_s))
                if done:
                    return task.result()
                if clock() - start > timeout_s or (
                    time.monotonic() - wall_start > WALL_TIMEOUT_FACTOR * timeout_s
                ):
                    raise TimeoutError
        finally:
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task

    def _fail(self, reason: str) -> None:
        # The reason goes out last: it is the text a ground station shows with the FAILED state.
        self._set_status(AgentStatus.FAILED)
        self.gcs.statustext(reason, mavlink.MAV_SEVERITY_ERROR)
        log.error("agent %d: %s", self.id, reason)
        if not self.passive:
            self._hover()

    async def _run(self, phase: Phase) -> None:
        self._progress = ""
        runner = {
            Takeoff: self._do_takeoff,
            Stage: self._do_stage,
            Hold: self._do_hold,
            Dock: self._do_dock,
            DockedInto: self._do_docked_into,
            Ride: self._do_ride,
            Undock: self._do_undock,
            Land: self._do_land,
            Lead: self._do_lead,
        }[type(phase)]
        await runner(phase)  # type: ignore[operator]

    # -- motion helpers

    def _heading(self) -> float:
        return self.autopilot.heading_or_zero()

    def _hover(self, heading: float | None = None) -> None:
        """Zero velocity (tracked by the vehicle; no chasing of GPS noise), heading held."""
        if heading is not None:
            self._hold_heading = heading
        elif self._hold_heading is None or self.passive:
            self._hold_heading = self._heading()
        self.passive = False
        self.autopilot.set_velocity(VelocitySetpoint(yaw_deg=self._hold_heading))

    async def _ensure_offboard(self) -> None:
        from mavsdk.asyncio.plugins.telemetry import FlightMode

        if self.autopilot.telemetry.flight_mode != FlightMode.OFFBOARD:
            self._hover(self._heading())
            await self.autopilot.start_offboard()

    async def _command_own_structure(self) -> None:
        """Take command of the structure we are in when another member commands it. Staging
        moves the whole structure, and the simulator moves a structure by its master only;
        which member that is after a dock is the simulator's choice (the side it saw wait),
        which can differ from the plan's. Then our setpoints were ignored: a docked pair's
        STAGE timed out 5.5 m from its place (hourglass41, step 2)."""
        latch = self.latch
        if latch is None or not latch.latched() or latch.master in (None, self.id):
            return
        log.info("agent %d: taking command of our structure from %s", self.id, latch.master)
        result = await self.autopilot.command_long(TAKE_COMMAND, [])
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise PhaseFailed(f"vehicle refused to take command (result {result})")

    # -- phases

    async def _do_takeoff(self, phase: Takeoff) -> None:
        ap = self.autopilot
        if not ap.telemetry.in_air:
            await ap.wait_ready(20.0)
            await ap.arm()
            await ap.takeoff(phase.altitude_m)
        while ap.telemetry.relative_altitude_m < phase.altitude_m - 0.3:
            await asyncio.sleep(0.1)
        self._hover(self._heading())
        await ap.start_offboard()

    async def _do_stage(self, phase: Stage) -> None:
        if self._dock_ahead_made():
            return
        await self._ensure_offboard()
        await self._command_own_structure()
        t = self.autopilot.telemetry
        settled_since: float | None = None
        while not self._dock_ahead_made():
            east, north = global_to_offset(
                t.latitude_deg, t.longitude_deg, phase.latitude_deg, phase.longitude_deg
            )
            dist = math.hypot(east, north)
            scale = min(1.0, STAGE_MAX_SPEED / max(STAGE_GAIN * dist, 1e-9))
            up = ALT_GAIN * (phase.altitude_m - t.relative_altitude_m)
            self.autopilot.set_velocity(
                VelocitySetpoint(
                    north=STAGE_GAIN * north * scale,
                    east=STAGE_GAIN * east * scale,
                    down=-max(-1.0, min(1.0, up)),
                    yaw_deg=phase.heading_deg,
                )
            )
            heading_err = abs((t.heading_deg - phase.heading_deg + 180) % 360 - 180)
            mode = getattr(t.flight_mode, "name", t.flight_mode)
            self._progress = (
                f"{dist:.2f} m from the place, heading off {heading_err:.1f} deg, altitude off "
                f"{phase.altitude_m - t.relative_altitude_m:+.2f} m, mode {mode}"
            )
            if dist < phase.acceptance_radius_m and heading_err < 3.0 and abs(up) < 0.3:
                settled_since = settled_since or time.monotonic()
                if time.monotonic() - settled_since > 1.0:
                    break
            else:
                settled_since = None
            await asyncio.sleep(0.05)
        self._hover(phase.heading_deg)

    def _dock_ahead(self) -> Dock | None:
        """The DOCK that the current STAGE phase (and any STAGE after it) leads to, if any."""
        for phase in self.phases[self.seq + 1 :]:
            if phase.barrier:
                return None
            if isinstance(phase, Dock):
                return phase
            if not isinstance(phase, Stage):
                return None
        return None

    def _dock_ahead_made(self) -> bool:
        """True if the DOCK this STAGE leads to has happened already: our front face is
        latched to its tag module (another module there is an unplanned dock: PhaseFailed).
        A hold can stop an approach centimetres from the face, and the magnets catch while
        we hover, or the GPS-guided stage back to the stand-off drives us onto it. The
        simulator then gives the pair to the waiting side's master and ignores our
        setpoints: a re-staged docker's STAGE timed out 1.6 m from its place (the t5 spare
        test). There is nothing left to stage for, and the DOCK sees the latch at once."""
        dock = self._dock_ahead()
        latch = self.latch
        if dock is None or latch is None or not latch.latched(Face.FRONT):
            return False
        latch.check_partner(Face.FRONT, dock.tag_module)
        self.gcs.statustext(f"phase {self.seq} STAGE: already docked onto {dock.tag_module}")
        return True

    async def _do_hold(self, phase: Hold) -> None:
        if not self.passive:
            self._hover()
        await asyncio.sleep(phase.duration_s)

    async def _do_ride(self, phase: Ride) -> None:
        self.passive = True
        await self.autopilot.go_passive()

    async def _do_docked_into(self, phase: DockedInto) -> None:
        if not self.passive:
            self._hover()
        if self.latch is None:
            raise PhaseFailed("no latch signal (--latch-sensor; in simulation --zenoh)")
        while not self.latch.latched(phase.face):
            await asyncio.sleep(0.05)
        self.latch.check_partner(phase.face, phase.docking_master)

    async def _do_undock(self, phase: Undock) -> None:
        result = await self.autopilot.command_long(
            UNDOCK_COMMAND, [float(phase.face.quarter), UNDOCK_PARTIAL]
        )
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise PhaseFailed(f"vehicle refused undock of {phase.face.value} (result {result})")
        if phase.retreat_m > 0:
            self.passive = False
            await self._ensure_offboard()
            speed = 0.2
            away = (
                math.radians(self._heading())
                + math.pi
                + math.radians(-math.degrees(phase.face.yaw_offset))
            )
            heading = self._heading()
            self.autopilot.set_velocity(
                VelocitySetpoint(speed * math.cos(away), speed * math.sin(away), 0.0, heading)
            )
            await asyncio.sleep(phase.retreat_m / speed)
            self._hover(heading)

    async def _do_lead(self, phase: Lead) -> None:
        heading = self._heading()
        self._hover(heading)  # streaming before the hand-over, so the structure hovers on
        await self.autopilot.start_offboard()
        result = await self.autopilot.command_long(TAKE_COMMAND, [])
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise PhaseFailed(f"vehicle refused to take command (result {result})")
        t = self.autopilot.telemetry
        if phase.rise_m > 0:
            top = t.relative_altitude_m + phase.rise_m
            self.autopilot.set_velocity(VelocitySetpoint(0.0, 0.0, -SLIDE_SPEED_MS, heading))
            while t.relative_altitude_m < top:
                await asyncio.sleep(0.05)
        if phase.slide_m > 0:
            start = (t.latitude_deg, t.longitude_deg)
            b = math.radians(phase.bearing_deg)
            self.autopilot.set_velocity(
                VelocitySetpoint(
                    SLIDE_SPEED_MS * math.cos(b), SLIDE_SPEED_MS * math.sin(b), 0.0, heading
                )
            )
            while math.hypot(*global_to_offset(*start, t.latitude_deg, t.longitude_deg)) < (
                phase.slide_m
            ):
                await asyncio.sleep(0.05)
        self._hover(heading)

    async def _do_land(self, phase: Land) -> None:
        ap = self.autopilot
        await ap.land()
        self.passive = False
        while ap.telemetry.in_air:
            await asyncio.sleep(0.1)

    async def _do_dock(self, phase: Dock) -> None:
        camera = self._camera
        if self._detector is None or camera is None:
            raise PhaseFailed("no camera (--camera)")
        if self.latch is None:
            raise PhaseFailed("no latch signal (--latch-sensor; in simulation --zenoh)")
        await self._ensure_offboard()
        from onboard.tag_filter import TagFilter
        from onboard.vision import FaceTracker

        session = DockingSession(max_attempts=phase.max_attempts)
        tag_filter = TagFilter(DOCKING_FILTER)
        tracker = FaceTracker(self._detector, phase.tag_module, phase.tag_face)
        self.dock_status = None
        camera.start()
        self.autopilot.follow_velocity(True)
        try:
            while True:
                frame, now = await self._next_frame(camera)
                detection = None
                if frame is not None:
                    with contextlib.suppress(ValueError):  # degenerate corners: no detection
                        detection = await asyncio.to_thread(tracker.find, frame.image)
                if detection is not None:
                    tag_filter.update(now, detection.relative)
                pose = to_rel_pose(tag_filter.estimate(now), detection)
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
        finally:
            self.autopilot.follow_velocity(False)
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

    # ------------------------------------------------------------------ loops

    def mode_word(self) -> ModeWord:
        kind = self.phases[self.seq].kind if self.phases and self.seq < len(self.phases) else 0
        dock = self.dock_status.state if self.dock_status is not None else DockState.IDLE
        return ModeWord(self.seq, int(kind), self.status, dock)

    def mission_state(self) -> int:
        return {
            AgentStatus.IDLE: mavlink.MISSION_STATE_NO_MISSION,
            AgentStatus.WAITING: mavlink.MISSION_STATE_PAUSED,
            AgentStatus.PASSIVE: mavlink.MISSION_STATE_PAUSED,
            AgentStatus.RUNNING: mavlink.MISSION_STATE_ACTIVE,
            AgentStatus.DONE: mavlink.MISSION_STATE_COMPLETE,
            AgentStatus.FAILED: mavlink.MISSION_STATE_PAUSED,
            AgentStatus.HELD: mavlink.MISSION_STATE_PAUSED,
            AgentStatus.LANDING: mavlink.MISSION_STATE_ACTIVE,
        }[self.status]

    async def gcs_loop(self) -> None:
        """Read the ground-station socket when it is readable; tick for the link's timers
        (upload re-requests every 0.25 s, refusal reports). Polling every 20 ms instead cost an
        idle agent more than all its other loops together."""
        assert self._loop is not None
        fd = self.gcs.fileno()
        self._loop.add_reader(fd, self.gcs.poll)
        try:
            while True:
                self.gcs.poll()
                await asyncio.sleep(GCS_TICK_S)
        finally:
            self._loop.remove_reader(fd)

    async def report_loop(self) -> None:
        n = 0
        while True:
            if n % int(REPORT_HZ) == 0:
                system_status = (
                    mavlink.MAV_STATE_CRITICAL
                    if self.status is AgentStatus.FAILED
                    else mavlink.MAV_STATE_ACTIVE
                )
                self.gcs.send_heartbeat(self.mode_word(), system_status)
                if self.latch is not None and self.latch.heard:
                    self.gcs.send_latches(self.latch.faces())
            if self.phases:
                self.gcs.send_progress(
                    self.seq if self.seq != NO_SEQ else 0, len(self.phases), self.mission_state()
                )
            ds = self.dock_status
            if ds is not None:
                err = ds.error
                self.gcs.send_dock(
                    int(ds.state),
                    ds.attempts,
                    None if err is None else (err.cross, err.vertical, err.along),
                    None if err is None else math.degrees(err.yaw),
                )
            if self.publisher is not None:
                self.publisher.publish(self)
            n += 1
            await asyncio.sleep(1.0 / REPORT_HZ)

    def open_side_channels(self) -> None:
        """Zenoh (state publishing), the latch sensor and the camera, when asked for."""
        if self.args.zenoh:
            from onboard.interfaces.zenoh_session import open_session

            if self.zenoh is None:
                self.zenoh = open_session(connect=[self.args.zenoh], mode="client")
            self.publisher = StatePublisher(self.zenoh, self.id)
        latch_sensor = latch_sensor_name(self.args)
        if latch_sensor is None and not self.args.camera:
            return
        from onboard.interfaces.calibration import default_calibration, load_calibration

        self._calibration = (
            load_calibration(self.args.config) if self.args.config else default_calibration()
        )
        context = SensorContext(self.id, self.zenoh, self._calibration, self.args.camera or "")
        if latch_sensor is not None:
            self.latch = Latches(open_latch_sensor(latch_sensor, context))
        if self.args.camera:
            from onboard.vision import TagDetector

            self._camera = open_camera(self.args.camera, context)
            self._detector = TagDetector(self._calibration)

    async def run(self, stop: asyncio.Event) -> None:
        self._loop = asyncio.get_running_loop()
        tasks = [
            asyncio.create_task(self.gcs_loop()),
            asyncio.create_task(self.report_loop()),
            asyncio.create_task(self._connect()),
            asyncio.create_task(self.failsafe.run()),
        ]
        try:
            await stop.wait()
        finally:
            self._interrupt()
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await asyncio.wait_for(task, 2.0)
            await self.autopilot.close()

    async def _connect(self) -> None:
        """Wait for the autopilot as long as it takes (the ground station sees us meanwhile)."""
        while True:
            try:
                await self.autopilot.connect(CONNECT_WAIT_S)
            except AutopilotError as exc:
                self.gcs.statustext(f"agent {self.id}: {exc}; still waiting")
                await self.autopilot.close()
                continue
            self.autopilot_connected = True
            self.gcs.statustext(f"agent {self.id}: autopilot connected")
            return

    def close(self) -> None:
        if self._camera is not None:
            with contextlib.suppress(Exception):
                self._camera.close()
        if self.latch is not None:
            self.latch.close()
        if self.publisher is not None:
            self.publisher.close()
        if self.zenoh is not None and self._owns_zenoh:
            with contextlib.suppress(Exception):
                self.zenoh.close()
        self.gcs.close()


# ---------------------------------------------------------------- command line


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        # `--opt=--`: argparse drops the "--" and hands the option an empty list instead
        if action.nargs is None and action.option_strings and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected one argument")
        return super()._get_values(action, arg_strings)


def _module_id(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 255:
        raise argparse.ArgumentTypeError(f"module id must be 1..255, got {text!r}")
    return int(text)


def _module_ids(text: str) -> list[int]:
    """`I` or `A-B` (A <= B): the agents this process hosts."""
    first, sep, last = text.partition("-")
    ids = [_module_id(first)] if not sep else list(range(_module_id(first), _module_id(last) + 1))
    if not ids:
        raise argparse.ArgumentTypeError(f"empty id range {text!r} (expected A-B with A <= B)")
    return ids


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="modquad-agent", description="ModQuad-Vi onboard agent (one per module).")
    p.add_argument(
        "--id",
        type=_module_ids,
        required=True,
        help="module id = MAVLink system id; A-B hosts agents A..B in this process (simulation)",
    )
    p.add_argument(
        "--autopilot",
        required=True,
        help="MAVSDK URL, e.g. udpin://127.0.0.1:14541 (with --id A-B: agent A's, then +1 each)",
    )
    p.add_argument(
        "--gcs",
        required=True,
        help="ground station, e.g. udpout:127.0.0.1:14550 (with --id A-B: one, or one per id "
        "separated by commas)",
    )
    p.add_argument(
        "--camera",
        help=f'a registered camera ("{SIM_SENSORS}": the simulator\'s, needs --zenoh) or an OpenCV '
        "device (0, /dev/video0) with --config",
    )
    p.add_argument(
        "--latch-sensor",
        metavar="NAME",
        help=f'a registered latch sensor, or "{NO_LATCH_SENSOR}" (default: "{SIM_SENSORS}", the '
        "simulator's, when --zenoh is given, else none)",
    )
    p.add_argument("--config", help="camera/tag calibration JSON (default: the bundled one)")
    p.add_argument("--zenoh", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--key", metavar="FILE", help="fleet key: sign the ground-station link")
    p.add_argument(INSECURE_FLAG, action="store_true", help=INSECURE_HELP)
    add_failsafe_arguments(p)
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def open_camera(name: str, context: SensorContext) -> FrameSource:
    """The camera registered as `name`, else the OpenCV device `name` (a number, a path or a
    URL); ValueError for a bare name nobody registered (e.g. `sim` when the entry points are
    not installed: `pip install -e .`), which OpenCV would open as a camera without frames."""
    cameras = registered(CAMERA_GROUP)
    factory = cameras.get(name)
    if factory is not None:
        return factory(context)
    if not (name.isdigit() or any(mark in name for mark in "/.:")):
        known = ", ".join(cameras) or "none"
        raise ValueError(
            f"--camera {name!r}: no camera registered by that name (registered: {known}); "
            "a device is a number or a path, e.g. 0 or /dev/video0"
        )
    from onboard.opencv_camera import OpenCvCamera  # cv2's capture only for a real camera

    return OpenCvCamera(name)


def latch_sensor_name(args: argparse.Namespace) -> str | None:
    """The latch sensor to open: --latch-sensor, by default the simulator's when --zenoh is
    given (its latch samples come over Zenoh); None for none."""
    name = args.latch_sensor or (SIM_SENSORS if args.zenoh else NO_LATCH_SENSOR)
    return None if name == NO_LATCH_SENSOR else name


def _autopilot_url(url: str, offset: int) -> str:
    """The autopilot URL of the agent `offset` places after the first: the port + offset."""
    if offset == 0:
        return check_autopilot_url(url)
    scheme, _, rest = check_autopilot_url(url).partition("://")
    host, sep, port = rest.rpartition(":")
    if scheme not in ("udpin", "udpout", "tcpin", "tcpout") or not sep:
        raise AutopilotUrlError(f"--autopilot {url!r}: several agents need a UDP or TCP URL")
    return check_autopilot_url(f"{scheme}://{host}:{int(port) + offset}")


def hosted_args(args: argparse.Namespace) -> list[argparse.Namespace]:
    """One namespace per hosted agent (its id, autopilot URL and ground-station URL), checked:
    AutopilotUrlError, LinkUrlError or ValueError for the first bad one (an unsigned link other
    machines can reach without --insecure included)."""
    ids: list[int] = args.id
    gcs_urls = args.gcs.split(",")
    if len(gcs_urls) not in (1, len(ids)):
        raise ValueError(
            f"--gcs: {len(gcs_urls)} URLs for {len(ids)} agents (give 1 or {len(ids)})"
        )
    if len(ids) > 1 and args.camera not in (None, SIM_SENSORS):
        raise ValueError(
            f"--id A-B (several agents in one process) is for simulation: --camera {SIM_SENSORS}"
        )
    hosted = []
    for k, module_id in enumerate(ids):
        gcs = gcs_urls[k if len(gcs_urls) > 1 else 0]
        host = parse_gcs_url(gcs).split(":")[1]
        # udpin listens on host; udpout binds the address that routes to host: off loopback,
        # either socket takes datagrams from whoever reaches it.
        check_link_exposure(f"--gcs {gcs}", host, args.key, args.insecure)
        one = argparse.Namespace(**vars(args))
        one.id, one.autopilot, one.gcs = module_id, _autopilot_url(args.autopilot, k), gcs
        hosted.append(one)
    return hosted


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        hosted = hosted_args(args)
        if args.key:
            load_key(args.key)  # missing, open to others or malformed: one line, exit 2
    except (AutopilotUrlError, LinkUrlError, ValueError) as exc:
        print(f"modquad-agent: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s modquad-agent %(levelname)s %(message)s",
    )
    agents: list[Agent] = []
    shared_zenoh: Any = None
    try:
        if len(hosted) > 1 and args.zenoh:
            from onboard.interfaces.zenoh_session import open_session

            shared_zenoh = open_session(connect=[args.zenoh], mode="client")
        for one in hosted:
            agents.append(Agent(one, zenoh=shared_zenoh))
            agents[-1].open_side_channels()
    except Exception as exc:  # calibration file, camera, zenoh, sockets: one line
        print(f"modquad-agent: error: {exc}", file=sys.stderr)
        _close_all(agents, shared_zenoh)
        return EXIT_BAD_INPUT
    for agent in agents:
        print(
            f"modquad-agent {agent.id}: ready (autopilot {agent.args.autopilot}, "
            f"gcs {agent.args.gcs})",
            flush=True,
        )
    try:
        return asyncio.run(_serve(agents))
    except AutopilotError as exc:
        print(f"modquad-agent: error: {exc}", file=sys.stderr)
        return 1
    finally:
        _close_all(agents, shared_zenoh)


def _close_all(agents: list[Agent], shared_zenoh: Any) -> None:
    for agent in agents:
        agent.close()
    if shared_zenoh is not None:
        with contextlib.suppress(Exception):
            shared_zenoh.close()


async def _serve(agents: list[Agent]) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    # Each agent keeps blocking calls in the default executor (camera reads that wait for the
    # next frame, tag detection, MAVSDK calls); its default size (CPUs + 4) made agents hosted
    # together wait for each other's frames.
    loop.set_default_executor(ThreadPoolExecutor(max_workers=4 + EXECUTOR_THREADS * len(agents)))
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await asyncio.gather(*(agent.run(stop) for agent in agents))
    return 0


if __name__ == "__main__":
    sys.exit(main())
