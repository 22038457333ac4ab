"""The agent's flight phases (all but DOCK, in onboard/dock_phase.py) and its motion helpers:
a mixin of `Agent` (onboard/mission_agent.py), which holds the state they use."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from onboard.autopilot import VelocitySetpoint
from onboard.interfaces.enums import SLIDE_SPEED_MS, TAKE_COMMAND, UNDOCK_COMMAND, UNDOCK_PARTIAL
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import (
    Dock,
    DockedInto,
    Hold,
    Land,
    Lead,
    Phase,
    Ride,
    Stage,
    Takeoff,
    Undock,
    global_to_offset,
)

if TYPE_CHECKING:
    from onboard.agent_sensors import Latches
    from onboard.autopilot import Autopilot
    from onboard.gcs_link import GcsLink

log = logging.getLogger("modquad-agent")
STAGE_GAIN = 0.8  # 1/s
STAGE_MAX_SPEED = 1.5  # m/s
STAGE_SETTLED_S = 1.0  # inside the acceptance radius, square and at altitude this long
POSITION_WAIT_S = 0.25  # the longest a loop that flies by the position waits for the next one
ALT_GAIN = 1.0  # 1/s


class PhaseFailed(RuntimeError):
    """A phase that cannot complete; its message goes to the ground station."""


class FlightPhases:
    """The phases that fly by the autopilot's estimate (GPS, altitude, heading) and the latches."""

    id: int
    autopilot: Autopilot
    gcs: GcsLink
    latch: Latches | None
    phases: list[Phase]
    seq: int
    passive: bool
    _hold_heading: float | None
    _progress: str

    # -- motion helpers

    def _phase_clock(self) -> Callable[[], float]:
        """Phases run on the flight's clock: the vehicle's (the time_boot_ms of its positions,
        ten a second while a phase runs; in SITL the simulator's time), else the simulator's
        as the latch sensor stamps it (about once a second), else monotonic. A simulator
        slowed down by a busy machine then gets its phases as much simulated time as at full
        speed (a STAGE of hourglass41 timed out after 120 wall seconds at 0.4x real time), and
        one at --speed 4 not four times as much."""
        vehicle = self.autopilot.vehicle_clock()
        simulated = None if self.latch is None else self.latch.simulated_time()
        return vehicle or simulated or time.monotonic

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
        await self.autopilot.ensure_offboard()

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
            await ap.next_position(POSITION_WAIT_S)
        self._hover(self._heading())
        await ap.start_offboard()

    async def _do_stage(self, phase: Stage) -> None:
        if self._dock_ahead_made():
            return
        await self._ensure_offboard()
        await self._command_own_structure()
        t = self.autopilot.telemetry
        clock = self._phase_clock()  # settled for a second of flying, at any --speed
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
                if settled_since is None:
                    settled_since = clock()
                if clock() - settled_since >= STAGE_SETTLED_S:
                    break
            else:
                settled_since = None
            # One look per position: the vehicle's rate, on the vehicle's clock (a loop on
            # wall time saw four times fewer samples of the flight at --speed 4).
            await self.autopilot.next_position(POSITION_WAIT_S)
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
        # On the phase clock: a hold is flying time (the simulator's, which may be paced).
        clock = self._phase_clock()
        start = clock()
        while clock() - start < phase.duration_s:
            await self.autopilot.next_position(min(POSITION_WAIT_S, phase.duration_s))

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
            t = self.autopilot.telemetry
            start = (t.latitude_deg, t.longitude_deg)
            self.autopilot.set_velocity(
                VelocitySetpoint(speed * math.cos(away), speed * math.sin(away), 0.0, heading)
            )
            # By distance, as LEAD slides: a wall-clock sleep flew 4x too far at 4x real time.
            while (
                gone := math.hypot(*global_to_offset(*start, t.latitude_deg, t.longitude_deg))
            ) < phase.retreat_m:
                self._progress = f"{gone:.2f} of {phase.retreat_m:g} m retreated"
                await self.autopilot.next_position(POSITION_WAIT_S)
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
                await self.autopilot.next_position(POSITION_WAIT_S)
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
                await self.autopilot.next_position(POSITION_WAIT_S)
        self._hover(heading)

    async def _do_land(self, phase: Land) -> None:
        ap = self.autopilot
        await ap.land()
        self.passive = False
        while ap.telemetry.in_air:
            await asyncio.sleep(0.1)
