"""The onboard agent of one module: its mission state, its answers to the ground station
(onboard/gcs_link.py AgentHandler), the phase runner with its timeouts, and the report loops.
The phases themselves: onboard/flight_phases.py and onboard/dock_phase.py; the command line and
the hosting of several agents per process: onboard/agent.py."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.agent_sensors import Latches, latch_sensor_name, open_camera
from onboard.autopilot import Autopilot, AutopilotError
from onboard.dock_phase import DockPhase
from onboard.docking import DockStatus
from onboard.failsafe import FailsafeDriver, config_from_args
from onboard.flight_phases import PhaseFailed
from onboard.gcs_link import GcsLink, parse_gcs_url
from onboard.interfaces.clocks import Deadline
from onboard.interfaces.enums import ABORT_COMMAND, CLEAR_COMMAND
from onboard.interfaces.phases import (
    NO_SEQ,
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
)
from onboard.interfaces.sensors import FrameSource, SensorContext, open_latch_sensor
from onboard.interfaces.signing import load_key
from onboard.state_publisher import StatePublisher
from onboard.ticks import sleep_to_next_tick

log = logging.getLogger("modquad-agent")
REPORT_HZ = 4.0
ABORT_HOLD_S = 2.0
CONNECT_WAIT_S = 30.0
GCS_TICK_S = 0.05  # the link's timers while it has some pending; messages are read as they arrive
# A phase (or the landing) is commanding the vehicle: full-rate telemetry; between phases the
# agent reads none of it (onboard/autopilot.py IDLE_HZ).
ACTIVE_STATUSES = (AgentStatus.RUNNING, AgentStatus.LANDING)
GCS_IDLE_TICK_S = 1.0  # no timer pending: only the rate-limited refusal reports need a tick


class Agent(DockPhase):
    """Mission state + phase execution; answers the ground station through GcsLink. The phases
    themselves are the mixins FlightPhases and DockPhase."""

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
        self.cleared: set[int] = set()  # DOCK seqs the ground station cleared to close in
        self.status = AgentStatus.IDLE
        self.dock_status: DockStatus | None = None
        self.passive = False
        self._phase_task: asyncio.Task[None] | None = None
        self.autopilot_connected = False
        self.vehicle_ready = False  # it reported position, home and armable once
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
        self.cleared = set()
        self._set_status(AgentStatus.PASSIVE if self.passive else AgentStatus.WAITING)
        self.gcs.statustext(f"mission of {len(phases)} phases accepted")
        return None

    def clear_mission(self) -> str | None:
        if self.status in (AgentStatus.RUNNING, AgentStatus.LANDING):
            return f"busy ({self.status.name} phase {self.seq}): hold first"
        self.phases, self.seq = [], NO_SEQ
        self.cleared = set()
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
        if (
            isinstance(self.phases[seq], Takeoff)
            and not self.vehicle_ready
            and not self.autopilot.telemetry.in_air
        ):
            # Not flying before it could: a take-off would wait for it, on the flight's time.
            return (
                mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
                "start: vehicle not ready yet (position, home, armable)",
            )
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
        if command == CLEAR_COMMAND:
            return self._clear_to_close(params[0] if params else math.nan)
        return mavlink.MAV_RESULT_UNSUPPORTED, None

    def _clear_to_close(self, seq: float) -> tuple[int, str | None]:
        """CLEAR_COMMAND: DOCK phase `seq` may close in past its hold gap (now, or when it gets
        there: the dockers it waits for may latch before it has even staged)."""
        if not (math.isfinite(seq) and seq == int(seq) and 0 <= seq < len(self.phases)):
            return mavlink.MAV_RESULT_DENIED, f"clear: no phase {seq:g}"
        if not isinstance(self.phases[int(seq)], Dock):
            return mavlink.MAV_RESULT_DENIED, f"clear: phase {int(seq)} is not a DOCK"
        self.cleared.add(int(seq))
        return mavlink.MAV_RESULT_ACCEPTED, None

    # ------------------------------------------------------------------ execution

    def _set_status(self, status: AgentStatus, reason: str | None = None) -> None:
        """The new status said in a STATUSTEXT, then `reason` (an ERROR: the text a ground
        station shows with FAILED is the last one before it), then in a heartbeat at once: the
        ground station's step barrier waits on it, and the next 1 Hz beat can be a wall second
        away (four simulated seconds at --speed 4)."""
        if status is not self.status:
            self.status = status
            self.autopilot.set_active(status in ACTIVE_STATUSES)
            phase = (
                self.phases[self.seq].kind.name
                if self.phases and self.seq < len(self.phases)
                else "-"
            )
            self.gcs.statustext(f"agent {self.id}: {status.name} phase {self.seq} {phase}")
            if reason is not None:
                self.gcs.statustext(reason, mavlink.MAV_SEVERITY_ERROR)
            self.send_heartbeat()
        elif reason is not None:
            self.gcs.statustext(reason, mavlink.MAV_SEVERITY_ERROR)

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
        await self.autopilot.rate_applied()
        if hold_s > 0 and not self.passive:
            self._hover()
            await asyncio.sleep(hold_s)
        try:
            await self._do_land(Land())
        except (AutopilotError, PhaseFailed) as exc:
            self.gcs.statustext(f"land failed: {exc}", mavlink.MAV_SEVERITY_CRITICAL)

    async def _execute(self) -> None:
        """Run phases from self.seq while they autocontinue."""
        await self.autopilot.rate_applied()  # the phase reads position at the default rate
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

    async def _within(self, work: Any, timeout_s: float) -> None:
        """Await `work`; TimeoutError once `timeout_s` has passed on the phase clock and on
        the wall clock (onboard/interfaces/clocks.py Deadline)."""
        task = asyncio.ensure_future(work)
        deadline = Deadline(timeout_s, self._phase_clock())
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=min(0.5, timeout_s))
                if done:
                    return task.result()
                if deadline.expired():
                    raise TimeoutError
        finally:
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task

    def _fail(self, reason: str) -> None:
        self._set_status(AgentStatus.FAILED, reason)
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
        (upload re-requests every 0.25 s) every GCS_TICK_S while it has some pending, else
        every GCS_IDLE_TICK_S. Polling every 20 ms instead cost an idle agent more than all its
        other loops together, and a 50 ms tick with nothing pending a third of what was left."""
        assert self._loop is not None
        fd = self.gcs.fileno()
        wake = asyncio.Event()  # a datagram started an upload: tick fast from now on

        def on_readable() -> None:
            self.gcs.poll()
            if self.gcs.timers_pending:
                wake.set()

        self._loop.add_reader(fd, on_readable)
        try:
            while True:
                self.gcs.poll()
                if self.gcs.timers_pending:
                    await asyncio.sleep(GCS_TICK_S)
                    continue
                wake.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(wake.wait(), GCS_IDLE_TICK_S)
        finally:
            self._loop.remove_reader(fd)

    def send_heartbeat(self) -> None:
        critical = self.status is AgentStatus.FAILED
        system_status = mavlink.MAV_STATE_CRITICAL if critical else mavlink.MAV_STATE_ACTIVE
        self.gcs.send_heartbeat(self.mode_word(), system_status)

    async def report_loop(self) -> None:
        n = 0
        while True:
            if n % int(REPORT_HZ) == 0:
                self.send_heartbeat()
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
            await sleep_to_next_tick(1.0 / REPORT_HZ)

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
        """Wait for the autopilot as long as it takes (the ground station sees us meanwhile),
        then for its vehicle to be ready to fly: a take-off is started only then."""
        while True:
            try:
                await self.autopilot.connect(CONNECT_WAIT_S)
            except AutopilotError as exc:
                self.gcs.statustext(f"agent {self.id}: {exc}; still waiting")
                await self.autopilot.close()
                continue
            self.autopilot_connected = True
            self.autopilot.set_active(self.status in ACTIVE_STATUSES)
            self.gcs.statustext(f"agent {self.id}: autopilot connected")
            break
        while not self.vehicle_ready:
            try:
                await self.autopilot.wait_ready(CONNECT_WAIT_S)
            except AutopilotError as exc:
                self.gcs.statustext(f"agent {self.id}: {exc}; still waiting")
                continue
            self.vehicle_ready = True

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
