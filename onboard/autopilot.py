"""The agent's hold on its autopilot, through MAVSDK 4.x (asyncio layer): connect, health, arm,
take off, offboard velocity + yaw that never stalls, land, and raw commands.

Every await on MAVSDK is bounded (MAVSDK calls can hang; see docs/notes on MAVSDK 4.1).

The offboard stream: MAVSDK itself re-sends the latest setpoint at 20 Hz from its own C++ thread
(measured: one `set_velocity_ned` call gives 20 SET_POSITION_TARGET_LOCAL_NED a second), whatever
the Python side is doing. Our stream task hands MAVSDK each new setpoint at once and re-asserts
the current one every KEEPALIVE_S, or every KEEPALIVE_IN_OFFBOARD_S while the vehicle is in
offboard (MAVSDK stops its stream when the vehicle leaves offboard; the change of mode wakes the
stream task and the re-assertion starts it again), and restarts offboard mode if the vehicle
left it without being asked to. Re-sending every setpoint ourselves at 20 Hz as well doubled the traffic.

Telemetry: only what the agent reads is subscribed: GLOBAL_POSITION_INT itself (position,
altitude, heading, velocity, and the vehicle's time_boot_ms: one consistent sample, stamped with
the vehicle's clock, which is the simulator's in SITL; `vehicle_clock`), in-air and flight mode.
After connecting the agent asks the vehicle (MAV_CMD_SET_MESSAGE_INTERVAL, as any MAVLink client
may) to send the 30 Hz streams nobody here reads (ATTITUDE, LOCAL_POSITION_NED) at TRIMMED_HZ.
While no phase runs (`set_active(False)`: idle on the ground, waiting or hovering at a barrier)
GLOBAL_POSITION_INT (position, heading, velocity) and EXTENDED_SYS_STATE (in-air, for the
failsafe) come at IDLE_HZ; a phase gets the vehicle's default rates back (PX4's onboard link:
10 and 2 Hz) before it starts.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkMessage
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

KEEPALIVE_S = 0.25  # re-assert the current setpoint this often (PX4's COM_OF_LOSS_T: 1 s)
# ... and this often while the vehicle reports OFFBOARD: MAVSDK is streaming it then (it stops
# only when the vehicle leaves offboard, and a change of flight mode wakes the stream task).
KEEPALIVE_IN_OFFBOARD_S = 1.0
TRIMMED_HZ = 1.0
# The agent reads its position from GLOBAL_POSITION_INT; these two (30 Hz on PX4's onboard
# link) feed only MAVSDK's attitude and local-position telemetry, which the agent never reads,
# and GPS_RAW_INT (5 Hz) only the GPS-info ones: each message costs MAVSDK's receive thread
# (the largest part of an idle agent's cost once the Python side was trimmed).
UNREAD_STREAMS = (
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
)
# Between phases nothing reads these but a hold's heading and the failsafe's in-air (5 s
# timeout): each message is a wake-up of MAVSDK's receive thread and of the asyncio loop.
SLOWED_WHEN_IDLE = (
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
)
IDLE_HZ = 1.0
RATE_CHANGE_TIMEOUT_S = 1.0  # a phase waits this long at most for the fast position stream
CALL_TIMEOUT_S = 3.0  # any single MAVSDK call (its own retries take up to 2 s)
COMMAND_TIMEOUT_S = 4.0  # a raw COMMAND_LONG through MavlinkDirect
# close() waits this long for MAVSDK calls still in their threads before destroying MAVSDK
CLOSE_WAIT_S = COMMAND_TIMEOUT_S + 1.0
PRE_STREAM_S = 0.1  # setpoints streamed before offboard start (the vehicle needs some first)
OFFBOARD_START_ATTEMPTS = 3  # a refused start (too few setpoints yet) is tried again
NO_HEADING = 65535  # GLOBAL_POSITION_INT.hdg when the vehicle does not know its heading
REBOOT_STEP_S = 1.0  # time_boot_ms this far back: the vehicle rebooted (less: reordered)
SETPOINT_OUT_TIMEOUT_S = 0.2  # the longest a docking loop waits for its command to go out


class AutopilotUrlError(ValueError):
    """An --autopilot URL that MAVSDK would reject or silently misuse."""


class AutopilotError(RuntimeError):
    """The autopilot refused or did not answer."""


def check_autopilot_url(url: str) -> str:
    """Reject the MAVSDK URL traps with one line; return the URL unchanged when fine."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        raise AutopilotUrlError(
            f"--autopilot {url!r}: expected SCHEME://..., e.g. udpin://127.0.0.1:14541"
        )
    if scheme == "udp":
        raise AutopilotUrlError(
            f"--autopilot {url!r}: udp:// is deprecated and SENDS instead of listening "
            "(never connects); use udpin://IP:PORT"
        )
    if scheme in ("udpin", "udpout", "tcpin", "tcpout"):
        host, sep, port = rest.rpartition(":")
        if not sep or not host:
            raise AutopilotUrlError(
                f"--autopilot {url!r}: no network interface supplied; use {scheme}://IP:PORT "
                "(e.g. 0.0.0.0 or 127.0.0.1)"
            )
        if not all(part.isdigit() and int(part) < 256 for part in host.split(".")) or (
            host.count(".") != 3
        ):
            raise AutopilotUrlError(
                f"--autopilot {url!r}: {host!r} is not an IPv4 address (MAVSDK resolves no names)"
            )
        if not port.isdigit() or not 1 <= int(port) <= 65535:
            raise AutopilotUrlError(f"--autopilot {url!r}: port must be 1..65535")
        return url
    if scheme == "serial":
        device, sep, baud = rest.rpartition(":")
        if not sep or not device.startswith("/") or not baud.isdigit():
            raise AutopilotUrlError(
                f"--autopilot {url!r}: expected serial:///dev/DEVICE:BAUD, e.g. serial:///dev/ttyUSB0:921600"
            )
        return url
    raise AutopilotUrlError(
        f"--autopilot {url!r}: unknown scheme {scheme!r} (udpin, udpout, tcpin, tcpout, serial)"
    )


@dataclass
class Telemetry:
    """The latest values, kept current by subscriptions (NaN until the first message)."""

    latitude_deg: float = math.nan
    longitude_deg: float = math.nan
    absolute_altitude_m: float = math.nan
    relative_altitude_m: float = math.nan
    heading_deg: float = math.nan
    north_m_s: float = math.nan  # velocity estimate, m/s
    east_m_s: float = math.nan
    down_m_s: float = math.nan
    in_air: bool = False
    flight_mode: FlightMode = FlightMode.UNKNOWN
    # The vehicle's clock at the last position (its time_boot_ms, s, kept from going back
    # across a reboot): real time on hardware, the simulator's time in SITL.
    vehicle_time_s: float = math.nan

    @property
    def has_position(self) -> bool:
        return not math.isnan(self.latitude_deg) and not math.isnan(self.heading_deg)


@dataclass(frozen=True)
class VelocitySetpoint:
    north: float = 0.0
    east: float = 0.0
    down: float = 0.0
    yaw_deg: float = 0.0  # compass heading to hold (0 = north, clockwise)


class Autopilot:
    """One vehicle through MAVSDK."""

    def __init__(self, url: str) -> None:
        self.url = check_autopilot_url(url)
        self.telemetry = Telemetry()
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None
        self.action: ActionAsync | None = None
        self.offboard: OffboardAsync | None = None
        self._direct: MavlinkDirectAsync | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._calls: set[asyncio.Future[Any]] = set()  # MAVSDK calls whose thread may still run
        self._telemetry_plugin: Any = None
        self._setpoint: VelocitySetpoint | None = None  # None: not streaming (passive/landing)
        self._setpoint_changed = asyncio.Event()
        self._sent_setpoint: VelocitySetpoint | None = None  # the last one handed to MAVSDK
        self._setpoint_out = asyncio.Event()  # set when _setpoint has been handed to MAVSDK
        self._offboard_wanted = False
        self.setpoints_sent = 0
        self.max_setpoint_gap_s = 0.0
        self._last_sent = 0.0
        # A phase runs (or the owner never said otherwise): position at the vehicle's default
        # rate. Applied: what the vehicle was last told (True: its default; None: unknown).
        self._active_wanted = True
        self._active_applied: bool | None = True
        self._rate_task: asyncio.Task[None] | None = None
        self._position_seen = asyncio.Event()  # set (and replaced) at each new position
        self._boot_time_s = -math.inf  # the last time_boot_ms, s
        self._boot_offset_s = 0.0  # added to it: the vehicle clock never goes back

    # ------------------------------------------------------------------ connection

    async def connect(self, timeout_s: float = 30.0) -> None:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self._mavsdk = Mavsdk(config)
        await self._bounded(self._mavsdk.add_any_connection(self.url), f"connect {self.url}")
        system = await asyncio.wait_for(self._mavsdk.first_autopilot(timeout_s), timeout_s + 2)
        if system is None:
            raise AutopilotError(f"no autopilot heartbeat on {self.url} within {timeout_s:g} s")
        self._system = system
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self._direct = MavlinkDirectAsync(system)
        telemetry = TelemetryAsync(system)
        positions = self._direct.subscribe_message("GLOBAL_POSITION_INT")
        self._tasks = [
            asyncio.create_task(self._follow(positions, self._on_position)),
            asyncio.create_task(self._follow(telemetry.subscribe_in_air(), self._on_in_air)),
            asyncio.create_task(self._follow(telemetry.subscribe_flight_mode(), self._on_mode)),
            asyncio.create_task(self._stream()),
            asyncio.create_task(self._trim_streams()),
        ]
        self._telemetry_plugin = telemetry
        if self._active_applied is not True:
            self._active_applied = None  # a reconnect after a change: tell the vehicle again
        self._apply_rate_soon()

    async def _trim_streams(self) -> None:
        """Ask for the unread 30 Hz streams at TRIMMED_HZ (best effort: a vehicle that refuses
        just keeps sending them)."""
        for msg_id in UNREAD_STREAMS:
            try:
                result = await self.command_long(
                    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, 1e6 / TRIMMED_HZ]
                )
            except AutopilotError as exc:
                log.info("message %d interval not set: %s", msg_id, exc)
                continue
            if result != mavlink.MAV_RESULT_ACCEPTED:
                log.info("message %d interval refused (result %d)", msg_id, result)

    def set_active(self, active: bool) -> None:
        """A phase runs (True, the default) or not (False): position at the vehicle's default
        rate, or at IDLE_HZ (SLOWED_WHEN_IDLE). Applied in the background (await
        `rate_applied` to be sure), also across reconnects."""
        self._active_wanted = active
        self._apply_rate_soon()

    async def rate_applied(self) -> None:
        """Until the last `set_active` reached the vehicle (bounded; best effort)."""
        task = self._rate_task
        if task is not None and not task.done():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(task), RATE_CHANGE_TIMEOUT_S)

    def _apply_rate_soon(self) -> None:
        if self._direct is None or (self._rate_task is not None and not self._rate_task.done()):
            return  # not connected yet (connect applies it), or the running task will
        task = asyncio.get_running_loop().create_task(self._apply_rate())
        self._rate_task = task
        self._tasks.append(task)
        task.add_done_callback(self._forget_task)

    def _forget_task(self, task: asyncio.Task[None]) -> None:
        if task in self._tasks:
            self._tasks.remove(task)

    async def _apply_rate(self) -> None:
        while self._active_applied is not self._active_wanted:
            active = self._active_wanted
            interval_us = 0.0 if active else 1e6 / IDLE_HZ  # 0: the default rate
            for msg_id in SLOWED_WHEN_IDLE:
                try:
                    result = await self.command_long(
                        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, interval_us]
                    )
                except AutopilotError as exc:
                    log.info("message %d rate not set: %s", msg_id, exc)
                    self._active_applied = None  # unknown: the next set_active tries again
                    return
                if result != mavlink.MAV_RESULT_ACCEPTED:
                    log.info("message %d rate refused (result %d)", msg_id, result)
            self._active_applied = active

    async def _follow(self, stream: Any, apply: Any) -> None:
        with contextlib.suppress(asyncio.CancelledError):
            async for value in stream:
                apply(value)

    def _on_position(self, message: MavlinkMessage) -> None:
        """A GLOBAL_POSITION_INT of the autopilot (MAVLink units: degE7, mm, cm/s, cdeg, ms)."""
        if message.component_id != mavlink.MAV_COMP_ID_AUTOPILOT1:
            return
        try:
            f = json.loads(message.fields_json)
            boot_s = f["time_boot_ms"] / 1000.0
            values = (
                f["lat"] * 1e-7,
                f["lon"] * 1e-7,
                f["alt"] * 1e-3,
                f["relative_alt"] * 1e-3,
                math.nan if f["hdg"] == NO_HEADING else f["hdg"] * 1e-2,
                f["vx"] * 1e-2,
                f["vy"] * 1e-2,
                f["vz"] * 1e-2,
            )
        except (ValueError, KeyError, TypeError):
            log.warning("GLOBAL_POSITION_INT not understood: %.200s", message.fields_json)
            return
        if boot_s < self._boot_time_s - REBOOT_STEP_S:  # rebooted: its clock started again
            self._boot_offset_s = self.telemetry.vehicle_time_s - boot_s
        elif boot_s < self._boot_time_s:
            return  # an older sample, overtaken on the way
        self._boot_time_s = boot_s
        t = self.telemetry
        (
            t.latitude_deg,
            t.longitude_deg,
            t.absolute_altitude_m,
            t.relative_altitude_m,
            t.heading_deg,
            t.north_m_s,
            t.east_m_s,
            t.down_m_s,
        ) = values
        t.vehicle_time_s = boot_s + self._boot_offset_s
        seen, self._position_seen = self._position_seen, asyncio.Event()
        seen.set()

    async def next_position(self, timeout_s: float) -> bool:
        """Until the next position arrives (True) or `timeout_s` of wall time passed (False):
        the loops that fly by the position look once per sample, at whatever rate and on
        whatever clock the vehicle sends them."""
        seen = self._position_seen
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(seen.wait(), timeout_s)
        return seen.is_set()

    def vehicle_clock(self) -> Callable[[], float] | None:
        """The vehicle's clock (s) as of its last position, once one came (None before): the
        flight's time, which in SITL is the simulator's, whatever its pace."""
        if math.isnan(self.telemetry.vehicle_time_s):
            return None
        return lambda: self.telemetry.vehicle_time_s

    def _on_in_air(self, in_air: bool) -> None:
        self.telemetry.in_air = in_air

    def _on_mode(self, mode: Any) -> None:
        if mode != self.telemetry.flight_mode:
            self._setpoint_changed.set()  # re-assert at once (left offboard: MAVSDK stopped)
        self.telemetry.flight_mode = mode

    async def wait_ready(self, timeout_s: float = 20.0) -> None:
        """Until the vehicle reports a global position and heading, and says it can arm."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.telemetry.has_position:
                health = await self._bounded(self._telemetry_plugin.health(), "health")
                if (
                    health.is_global_position_ok
                    and health.is_home_position_ok
                    and health.is_armable
                ):
                    return
            await asyncio.sleep(0.2)
        raise AutopilotError(f"vehicle not ready (position, home, armable) in {timeout_s:g} s")

    # ------------------------------------------------------------------ flying

    async def arm(self) -> None:
        assert self.action is not None
        await self._bounded(self.action.arm(), "arm")

    async def takeoff(self, altitude_m: float) -> None:
        assert self.action is not None
        await self._bounded(self.action.set_takeoff_altitude(altitude_m), "set takeoff altitude")
        await self._bounded(self.action.takeoff(), "takeoff")

    async def land(self) -> None:
        assert self.action is not None
        await self.stop_offboard()
        await self._bounded(self.action.land(), "land")

    async def hold_mode(self) -> None:
        assert self.action is not None
        await self._bounded(self.action.hold(), "hold")

    def set_velocity(self, setpoint: VelocitySetpoint) -> None:
        """The setpoint streamed from now on (handed to MAVSDK at once if it changed)."""
        if setpoint != self._setpoint:
            self._setpoint = setpoint
            self._setpoint_out.clear()
            self._setpoint_changed.set()

    async def setpoint_out(self, timeout_s: float = SETPOINT_OUT_TIMEOUT_S) -> bool:
        """Wait (at most `timeout_s`) until the current setpoint has been handed to MAVSDK,
        which sends it at once; True if it has. The docking loop asks for its next frame only
        then, so the command for a frame is on its way before the next one is looked at (on a
        paced simulator, before the world moves on: sitl_mock/pacing.py)."""
        if self._setpoint is None or self._setpoint == self._sent_setpoint:
            return True
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._setpoint_out.wait(), timeout_s)
        return self._setpoint == self._sent_setpoint

    async def go_passive(self) -> None:
        """Passive: send no setpoints (our structure's master commands the vehicle). MAVSDK
        re-sends the last setpoint at 20 Hz until offboard is stopped, so stop it (the vehicle
        holds): a docker's last approach setpoint, 0.2 m/s forward, went on flying a merged
        structure away once the simulator made that vehicle its master."""
        self._setpoint = None
        self._offboard_wanted = False
        if self.offboard is not None and self.telemetry.flight_mode == FlightMode.OFFBOARD:
            with contextlib.suppress(AutopilotError):
                await self._bounded(self.offboard.stop(), "offboard stop")

    async def start_offboard(self) -> None:
        """Stream the current setpoint (hover if none), then switch to offboard."""
        assert self.offboard is not None
        if self._setpoint is None:
            self._setpoint = VelocitySetpoint(yaw_deg=self.heading_or_zero())
            self._setpoint_changed.set()  # the stream task waits for a first setpoint
        await self.setpoint_out()  # handed to MAVSDK, which streams it from now on
        for attempt in range(1, OFFBOARD_START_ATTEMPTS + 1):
            await asyncio.sleep(PRE_STREAM_S * attempt)  # a few of MAVSDK's 20 Hz sends
            try:
                await self._bounded(self.offboard.start(), "offboard start")
                break
            except AutopilotError:
                if attempt == OFFBOARD_START_ATTEMPTS:
                    raise
        self._offboard_wanted = True

    async def ensure_offboard(self) -> None:
        """Offboard from now on, and kept: the stream re-enters it whenever the vehicle leaves.
        Telemetry can still say OFFBOARD when the vehicle has just left it (a passive member
        that undocks becomes its own master with no stream and falls to HOLD): then a retreat
        waited in HOLD, 0.07 of its 1 m, until its phase timed out (a busy core)."""
        if self.telemetry.flight_mode != FlightMode.OFFBOARD:
            await self.start_offboard()
            return
        if self._setpoint is None:
            self.set_velocity(VelocitySetpoint(yaw_deg=self.heading_or_zero()))
        self._offboard_wanted = True

    async def stop_offboard(self) -> None:
        was_wanted = self._offboard_wanted
        self._offboard_wanted = False
        self._setpoint = None
        if was_wanted and self.offboard is not None:
            with contextlib.suppress(AutopilotError):
                await self._bounded(self.offboard.stop(), "offboard stop")

    def heading_or_zero(self) -> float:
        h = self.telemetry.heading_deg
        return 0.0 if math.isnan(h) else h

    async def _stream(self) -> None:
        """Hand MAVSDK each new setpoint at once and re-assert it every KEEPALIVE_S, or every
        KEEPALIVE_IN_OFFBOARD_S while the vehicle is in offboard (MAVSDK streams it at 20 Hz in
        between); re-enter offboard if the vehicle left it. With no
        setpoint (on the ground, passive, landing) it sleeps until one is set."""
        left_offboard_since: float | None = None
        while True:
            if self._setpoint is None:
                await self._setpoint_changed.wait()
            else:
                in_offboard = self.telemetry.flight_mode == FlightMode.OFFBOARD
                keepalive = KEEPALIVE_IN_OFFBOARD_S if in_offboard else KEEPALIVE_S
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._setpoint_changed.wait(), keepalive)
            self._setpoint_changed.clear()
            setpoint = self._setpoint
            if setpoint is None or self.offboard is None:
                self._last_sent = 0.0
                continue
            await self._send_setpoint(setpoint)
            left_offboard_since = await self._keep_offboard(left_offboard_since)

    async def _send_setpoint(self, setpoint: VelocitySetpoint) -> None:
        assert self.offboard is not None
        try:
            await asyncio.wait_for(
                self._call(
                    self.offboard.set_velocity_ned(
                        VelocityNedYaw(
                            setpoint.north, setpoint.east, setpoint.down, setpoint.yaw_deg
                        )
                    )
                ),
                0.5,
            )
        except (TimeoutError, Exception) as exc:  # keep streaming whatever happens
            log.warning("setpoint not sent: %s", exc)
            return
        now = time.monotonic()
        if self._last_sent:
            self.max_setpoint_gap_s = max(self.max_setpoint_gap_s, now - self._last_sent)
        self._last_sent = now
        self.setpoints_sent += 1
        self._sent_setpoint = setpoint
        if setpoint == self._setpoint:
            self._setpoint_out.set()

    async def _keep_offboard(self, since: float | None) -> float | None:
        if not self._offboard_wanted or self.telemetry.flight_mode == FlightMode.OFFBOARD:
            return None
        now = time.monotonic()
        if since is None:
            return now
        if now - since > 1.0 and self.offboard is not None:
            log.warning("vehicle left offboard (%s): restarting it", self.telemetry.flight_mode)
            try:
                await asyncio.wait_for(self._call(self.offboard.start()), 1.0)
            except (TimeoutError, Exception) as exc:
                log.warning("offboard restart failed: %s", exc)
            return now
        return since

    async def command_long(
        self, command: int, params: list[float], target_component: int = 1
    ) -> int:
        """A raw COMMAND_LONG to the autopilot; the MAV_RESULT of its COMMAND_ACK."""
        assert self._direct is not None and self._system is not None
        sysid = await self._call(self._system.get_system_id())
        padded = [*params, *[0.0] * (7 - len(params))]
        fields = {
            "target_system": sysid,
            "target_component": target_component,
            "command": command,
            "confirmation": 0,
            **{f"param{i + 1}": float(v) for i, v in enumerate(padded)},
        }
        msg = MavlinkMessage(
            message_name="COMMAND_LONG",
            system_id=0,
            component_id=0,
            target_system_id=sysid,
            target_component_id=target_component,
            fields_json=json.dumps(fields),
        )
        ack = await self._bounded(
            self._direct.send_command(msg), f"command {command}", COMMAND_TIMEOUT_S
        )
        try:
            return int(json.loads(ack.fields_json)["result"])
        except (ValueError, KeyError, TypeError):
            raise AutopilotError(f"command {command}: no COMMAND_ACK") from None

    async def _bounded(
        self, call: Awaitable[Any], what: str, timeout: float = CALL_TIMEOUT_S
    ) -> Any:
        """A MAVSDK call (kept track of: `_call`) given `timeout`; its failure as AutopilotError."""
        try:
            return await asyncio.wait_for(self._call(call), timeout)
        except TimeoutError:
            raise AutopilotError(f"{what}: no answer within {timeout:g} s") from None
        except Exception as exc:  # MAVSDK raises its own error types per plugin
            if isinstance(exc, AutopilotError | asyncio.CancelledError):
                raise
            raise AutopilotError(f"{what}: {exc}") from None

    def _call(self, call: Awaitable[Any]) -> asyncio.Future[Any]:
        """A MAVSDK call, kept track of until it returns. MAVSDK runs each call in a thread of
        the loop's executor, which a caller that times out or is cancelled leaves running;
        destroyed under it, the call never returns, and the process's exit waits for that
        thread forever. The caller gets a shield: giving up does not cancel the call."""
        task = asyncio.ensure_future(call)
        self._calls.add(task)
        task.add_done_callback(self._call_done)
        return asyncio.shield(task)

    def _call_done(self, task: asyncio.Future[Any]) -> None:
        self._calls.discard(task)
        if not task.cancelled():
            task.exception()  # retrieved here: a caller that gave up no longer waits for it

    async def close(self) -> None:
        tasks, self._tasks = self._tasks, []  # done callbacks may remove from the list meanwhile
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(task, 1.0)
        if self._calls:  # not under a call still inside it (see _call)
            await asyncio.wait(set(self._calls), timeout=CLOSE_WAIT_S)
        if self._mavsdk is not None:
            if self._calls:
                log.warning(
                    "%d MAVSDK calls did not return: MAVSDK left as it is", len(self._calls)
                )
            else:
                self._mavsdk.destroy()
            self._mavsdk = None
