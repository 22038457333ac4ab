"""The ground station's model of the fleet, fed by every MAVLink message the links accept.

A vehicle is keyed by (link index, system id): system ids stop at 255, so a large fleet spans
several links, each its own id space. A vehicle is discovered by its first HEARTBEAT; its onboard
agent is component 191 of the same system. Per-message work is one list index and a few field
stores, because at 1,000 vehicles this runs ~31,000 times a second on one core; the 10 Hz
telemetry comes in through the links' fast path as payload tuples (see ``Fleet.fast_paths``).

``FleetSession`` (at the end) runs links, fleet, command sender, tlog and event log together in
one intake thread. Each of its handlers is guarded: an error from the tlog (a full disk), the
event log, a message handler, a listener or the Zenoh publisher is logged and counted
(``IntakeErrors``) and the intake goes on. If the intake stops anyway (an error outside the
guards, its thread gone, or a loop that no longer comes round), the session is *deaf*: it stops
its heartbeats for good, says so (a log line and an ``intake_stopped`` event) and
``intake_failure()`` names why, so the run stops the agents' heartbeats too and the fleet's
data-link failsafe takes over.

Time comes from an injectable clock (``time.monotonic`` by default) so tests can drive it.

Two clocks. The wall clock (that injectable one) times what the vehicles' and agents' programs
do on their own wall clocks: heartbeats (a vehicle lost after LOST_AFTER_S), command and upload
retries, the intake's own loop. The *vehicle clock* (``Fleet.vehicle_time``, read through
``VehicleTimer``) times how long the vehicles take to do something (an assembly step): it runs
on the time_boot_ms of the autopilots' telemetry, which a real PX4 counts at real time and the
simulator at its own pace (world time), so a step's timeout means as much flying on a
simulator slowed down, held or run at ``--speed max`` as on a real fleet.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from gcs.commands_rt import DEFAULT_ATTEMPTS, DEFAULT_INTERVAL_S, CommandSender
from gcs.events import EventLog
from gcs.link import LinkHub
from gcs.tlog import TlogWriter
from onboard.interfaces.datagram import FastHandler, MessageHandler, Peer
from onboard.interfaces.enums import AGENT_COMPONENT, px4_mode_name
from onboard.interfaces.phases import (
    LATCH_NAMES,
    NO_SEQ,
    WALL_TIMEOUT_FACTOR,
    DockState,
    ModeWord,
    PhaseKind,
)

_log = logging.getLogger(__name__)

LOST_AFTER_S = 3.0  # wall clock: heartbeats are sent on the vehicles' wall clocks
# A vehicle's time_boot_ms that goes back by more than this: it rebooted (or its clock
# wrapped): it is aligned again. Less: a late datagram (links reorder), ignored.
REBOOT_BACKSTEP_S = 1.0
STATUSTEXT_CHUNK_CHARS = 50  # MAVLink STATUSTEXT.text; longer texts come in chunks (id != 0)
SYSTEM_IDS = 256

_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID
_AUTOPILOT_PX4 = mavlink.MAV_AUTOPILOT_PX4
_TYPE_GCS = mavlink.MAV_TYPE_GCS
_STATUSTEXT = mavlink.MAVLINK_MSG_ID_STATUSTEXT
_NAMED_VALUE_INT = mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT
_LATCH_FACES = {name: face.value for face, name in LATCH_NAMES.items()}


def _wire_indices(message_type: type[mavlink.MAVLink_message], *names: str) -> tuple[int, ...]:
    """Positions of fields in a payload tuple, which is in wire (size-sorted) order."""
    return tuple(message_type.ordered_fieldnames.index(name) for name in names)


_GLOBAL_FIELDS = _wire_indices(
    mavlink.MAVLink_global_position_int_message, "time_boot_ms", "lat", "lon", "alt", "relative_alt"
)
_ATTITUDE_FIELDS = _wire_indices(
    mavlink.MAVLink_attitude_message, "time_boot_ms", "roll", "pitch", "yaw"
)
_LOCAL_FIELDS = _wire_indices(
    mavlink.MAVLink_local_position_ned_message, "time_boot_ms", "x", "y", "z"
)


def mode_name(autopilot: int, base_mode: int, custom_mode: int) -> str:
    if autopilot == _AUTOPILOT_PX4 and base_mode & _CUSTOM_MODE_ENABLED:
        return px4_mode_name(custom_mode)
    if base_mode & _CUSTOM_MODE_ENABLED:
        return f"custom(0x{custom_mode:08x})"
    return f"base(0x{base_mode:02x})"


def _enum_values(name: str) -> frozenset[int]:
    return frozenset(v for v, e in mavlink.enums[name].items() if not e.name.endswith("_ENUM_END"))


_HEARTBEAT_ENUMS = (
    ("type", _enum_values("MAV_TYPE")),
    ("autopilot", _enum_values("MAV_AUTOPILOT")),
    ("system_status", _enum_values("MAV_STATE")),
)


def plausible_heartbeat(msg: mavlink.MAVLink_message) -> bool:
    """A HEARTBEAT a real MAVLink system would send: mavlink_version 3 (set by the protocol) and
    type, autopilot and system status inside their enums. Anything else (garbage with a valid
    CRC) must neither create a vehicle nor change one."""
    return msg.mavlink_version == 3 and all(
        getattr(msg, name) in values for name, values in _HEARTBEAT_ENUMS
    )


def _severity_name(severity: int) -> str:
    entry = mavlink.enums["MAV_SEVERITY"].get(severity)
    return entry.name.removeprefix("MAV_SEVERITY_") if entry else str(severity)


def agent_mode_word(custom_mode: int) -> ModeWord | None:
    """The agent's status word from its heartbeat's custom_mode (onboard/interfaces/phases.py), if valid."""
    try:
        return ModeWord.decode(custom_mode)
    except ValueError:  # status or dock state outside the agent's enums
        return None


def agent_phase_name(custom_mode: int) -> str:
    """A short label of the agent phase, e.g. ``RUNNING #3 DOCK/ALIGN`` or ``IDLE``."""
    word = agent_mode_word(custom_mode)
    if word is None:
        return f"?0x{custom_mode:08x}"
    label = word.status.name
    if word.seq != NO_SEQ:
        try:
            kind = PhaseKind(word.kind).name
        except ValueError:
            kind = f"kind{word.kind}" if word.kind else ""
        label += f" #{word.seq} {kind}".rstrip()
    if word.dock is not DockState.IDLE:
        label += f"/{word.dock.name}"
    return label


@dataclass(slots=True)
class ComponentLink:
    """Link health of one MAVLink component, from its packet sequence numbers."""

    last_seq: int = -1
    received: int = 0
    lost: int = 0

    def count(self, seq: int) -> None:
        if self.last_seq >= 0:
            gap = (seq - self.last_seq - 1) & 0xFF
            # A gap above half the sequence space is a duplicate or reordered packet, not loss.
            if gap < 128:
                self.lost += gap
        self.last_seq = seq
        self.received += 1

    @property
    def loss_ratio(self) -> float:
        total = self.received + self.lost
        return self.lost / total if total else 0.0


@dataclass(slots=True)
class Agent:
    """The onboard agent (component 191) beside a vehicle's autopilot."""

    phase_code: int = 0
    phase: str = ""
    mode_word: ModeWord | None = None
    last_heartbeat: float = 0.0
    link: ComponentLink = field(default_factory=ComponentLink)
    # Its latch sensor (NAMED_VALUE_INT LATCH_*): face name -> the module latched there.
    latches: dict[str, int] = field(default_factory=dict)
    latches_at: float | None = None  # when a latch report last came


@dataclass(slots=True)
class Vehicle:
    link: int
    system_id: int
    peer: Peer
    discovered_at: float
    component_id: int = 0  # the autopilot's component id, once its heartbeat is seen
    mav_type: int = 0
    autopilot: int = _AUTOPILOT_INVALID
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    last_heartbeat: float = 0.0
    last_heard: float = 0.0
    lost: bool = False
    messages: int = 0
    message_rate: float = 0.0  # messages/s over the last rate window, all components
    # telemetry
    battery_voltage: float | None = None  # V
    battery_remaining: int | None = None  # %
    gps_fix_type: int = 0
    satellites: int | None = None
    lat: float | None = None  # deg
    lon: float | None = None
    alt_msl: float | None = None  # m
    relative_alt: float | None = None  # m
    boot_s: float | None = None  # the autopilot's clock (its telemetry's time_boot_ms), s
    boot_offset: float = 0.0  # boot_s + boot_offset: this vehicle's reading of the fleet's clock
    local_ned: tuple[float, float, float] | None = None
    attitude: tuple[float, float, float] | None = None  # roll, pitch, yaw (rad)
    landed_state: int = 0
    home: tuple[float, float, float] | None = None  # lat, lon (deg), alt (m)
    last_text: tuple[int, str] | None = None  # (MAV_SEVERITY, STATUSTEXT text)
    # MAVLink 2 STATUSTEXT chunks being put back together: (component, id) -> seq -> text.
    text_chunks: dict[tuple[int, int], dict[int, str]] = field(default_factory=dict)
    autopilot_link: ComponentLink = field(default_factory=ComponentLink)
    # Other components of the system (camera, gimbal...): each numbers its packets itself.
    component_links: dict[int, ComponentLink] = field(default_factory=dict)
    agent: Agent | None = None
    _rate_mark: tuple[float, int] = (0.0, 0)

    @property
    def key(self) -> tuple[int, int]:
        return self.link, self.system_id

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & _ARMED)

    @property
    def mode(self) -> str:
        if not self.component_id:
            return "-"
        return mode_name(self.autopilot, self.base_mode, self.custom_mode)

    def heartbeat_age(self, now: float) -> float:
        return now - self.last_heartbeat

    @property
    def loss_ratio(self) -> float:
        links = [self.autopilot_link, *self.component_links.values()]
        if self.agent is not None:
            links.append(self.agent.link)
        received = sum(c.received for c in links)
        lost = sum(c.lost for c in links)
        return lost / (received + lost) if received + lost else 0.0


@dataclass(frozen=True)
class FleetEvent:
    kind: str  # discovered | lost | regained | agent_discovered | phase | statustext
    vehicle: Vehicle
    detail: str = ""


class Fleet:
    """Vehicles by (link, system id), updated from the intake thread."""

    def __init__(
        self,
        clock: Callable[[], float] = time.monotonic,
        lost_after: float = LOST_AFTER_S,
        on_event: Callable[[FleetEvent], None] | None = None,
    ) -> None:
        self.clock = clock
        self.lost_after = lost_after
        self.on_event = on_event
        self._by_link: list[list[Vehicle | None]] = []
        self._order: list[Vehicle] = []
        # The vehicle clock (see the module doc), s; None until a vehicle reports its boot time.
        self.vehicle_time: float | None = None
        self.undiscovered_messages = 0  # telemetry from systems not yet seen in a heartbeat
        self.invalid_heartbeats = 0  # HEARTBEATs with values no real system sends: ignored
        self._handlers: dict[int, Callable[[Vehicle, int, mavlink.MAVLink_message], None]] = {
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_STATUSTEXT: self._statustext,
        }

    # -- queries ---------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._order)

    def __iter__(self) -> Iterator[Vehicle]:
        return iter(sorted(self._order, key=lambda v: v.key))

    def get(self, link: int, system_id: int) -> Vehicle | None:
        if link < len(self._by_link):
            return self._by_link[link][system_id]
        return None

    def addresses(self) -> set[tuple[int, Peer]]:
        """Every (link, peer address) a vehicle was last heard from."""
        return {(v.link, v.peer) for v in self._order}

    def peer_of(self, link: int, system_id: int) -> Peer | None:
        vehicle = self.get(link, system_id)
        return vehicle.peer if vehicle else None

    def timer(self) -> VehicleTimer:
        """A timer started now on the vehicle clock (see VehicleTimer)."""
        return VehicleTimer(self)

    # -- intake ----------------------------------------------------------------------------

    def on_message(
        self, link: int, peer: Peer, sysid: int, compid: int, seq: int, msg: mavlink.MAVLink_message
    ) -> None:
        """Update the fleet from one message (the LinkHub handler signature)."""
        msg_id = msg.get_msgId()  # not msg.id: BATTERY_STATUS has a field named id
        if msg_id == 0 and not plausible_heartbeat(msg):
            self.invalid_heartbeats += 1
            return
        if msg_id == 0 and self.get(link, sysid) is None:
            self._discover(link, peer, sysid, compid, msg)
        vehicle = self._note(link, peer, sysid, compid, seq)
        if vehicle is None:
            return
        if compid == AGENT_COMPONENT:
            if msg_id == 0:
                self._agent_heartbeat(vehicle, msg)
            elif msg_id == _STATUSTEXT:
                self._statustext(vehicle, compid, msg)
            elif msg_id == _NAMED_VALUE_INT:
                self._agent_value(vehicle, msg)
        elif msg_id == 0:
            self._heartbeat(vehicle, compid, msg)
        else:
            handler = self._handlers.get(msg_id)
            if handler is not None:
                handler(vehicle, compid, msg)

    def _note(self, link: int, peer: Peer, sysid: int, compid: int, seq: int) -> Vehicle | None:
        """Bookkeeping for any message: liveness, rate, sequence loss. None if undiscovered."""
        try:
            vehicle = self._by_link[link][sysid]
        except IndexError:
            vehicle = None
        if vehicle is None:
            self.undiscovered_messages += 1
            return None
        vehicle.last_heard = self.clock()
        vehicle.messages += 1
        if compid == AGENT_COMPONENT:
            agent = vehicle.agent
            if agent is None:
                agent = vehicle.agent = Agent()
                self._emit("agent_discovered", vehicle)
            agent.link.count(seq)
        elif compid == vehicle.component_id or not vehicle.component_id:
            vehicle.autopilot_link.count(seq)
            vehicle.peer = peer  # a vehicle may come back from another port after a restart
        else:
            other = vehicle.component_links.get(compid)
            if other is None:
                other = vehicle.component_links[compid] = ComponentLink()
            other.count(seq)
        return vehicle

    # Fast path (UdpLink.add_fast_path): high-rate telemetry as payload tuples in wire order,
    # without building message objects. Same effect as the object handlers below.

    def fast_paths(self) -> dict[type[mavlink.MAVLink_message], FastHandler]:
        return {
            mavlink.MAVLink_global_position_int_message: self._fast_global_position,
            mavlink.MAVLink_attitude_message: self._fast_attitude,
            mavlink.MAVLink_local_position_ned_message: self._fast_local_position,
        }

    def _fast_global_position(
        self, link: int, peer: Peer, sysid: int, compid: int, seq: int, values: tuple[Any, ...]
    ) -> None:
        v = self._note(link, peer, sysid, compid, seq)
        if v is not None and compid != AGENT_COMPONENT:
            boot, lat, lon, alt, rel = _GLOBAL_FIELDS
            self._boot_time(v, values[boot])
            v.lat = values[lat] * 1e-7
            v.lon = values[lon] * 1e-7
            v.alt_msl = values[alt] * 1e-3
            v.relative_alt = values[rel] * 1e-3

    def _fast_attitude(
        self, link: int, peer: Peer, sysid: int, compid: int, seq: int, values: tuple[Any, ...]
    ) -> None:
        v = self._note(link, peer, sysid, compid, seq)
        if v is not None and compid != AGENT_COMPONENT:
            boot, roll, pitch, yaw = _ATTITUDE_FIELDS
            self._boot_time(v, values[boot])
            v.attitude = (values[roll], values[pitch], values[yaw])

    def _fast_local_position(
        self, link: int, peer: Peer, sysid: int, compid: int, seq: int, values: tuple[Any, ...]
    ) -> None:
        v = self._note(link, peer, sysid, compid, seq)
        if v is not None and compid != AGENT_COMPONENT:
            boot, x, y, z = _LOCAL_FIELDS
            self._boot_time(v, values[boot])
            v.local_ned = (values[x], values[y], values[z])

    def _discover(
        self, link: int, peer: Peer, sysid: int, compid: int, msg: mavlink.MAVLink_message
    ) -> bool:
        if msg.type == _TYPE_GCS:  # another ground station is not a vehicle
            return False
        while len(self._by_link) <= link:
            self._by_link.append([None] * SYSTEM_IDS)
        now = self.clock()
        vehicle = Vehicle(link=link, system_id=sysid, peer=peer, discovered_at=now)
        vehicle.last_heartbeat = now
        vehicle._rate_mark = (now, 0)
        self._by_link[link][sysid] = vehicle
        self._order.append(vehicle)
        self._emit("discovered", vehicle, f"component {compid}")
        return True

    def _heartbeat(self, vehicle: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        if msg.autopilot == _AUTOPILOT_INVALID:
            return  # a camera, gimbal or other peripheral of this system
        vehicle.component_id = compid
        vehicle.mav_type = msg.type
        vehicle.autopilot = msg.autopilot
        vehicle.base_mode = msg.base_mode
        vehicle.custom_mode = msg.custom_mode
        vehicle.system_status = msg.system_status
        vehicle.last_heartbeat = vehicle.last_heard
        if vehicle.lost:
            vehicle.lost = False
            self._emit("regained", vehicle)

    def _agent_heartbeat(self, vehicle: Vehicle, msg: mavlink.MAVLink_message) -> None:
        agent = vehicle.agent
        assert agent is not None  # created by _note
        agent.last_heartbeat = vehicle.last_heard
        if not vehicle.component_id:  # heard only the agent so far: keep the vehicle alive
            vehicle.last_heartbeat = vehicle.last_heard
        if agent.phase_code != msg.custom_mode or not agent.phase:
            agent.phase_code = msg.custom_mode
            agent.mode_word = agent_mode_word(msg.custom_mode)
            agent.phase = agent_phase_name(msg.custom_mode)
            self._emit("phase", vehicle, agent.phase)

    def _agent_value(self, vehicle: Vehicle, msg: mavlink.MAVLink_message) -> None:
        face = _LATCH_FACES.get(msg.name)
        agent = vehicle.agent
        if face is None or agent is None:
            return
        if msg.value > 0:
            agent.latches[face] = int(msg.value)
        else:
            agent.latches.pop(face, None)
        agent.latches_at = vehicle.last_heard

    def _global_position(self, v: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        v.lat = msg.lat * 1e-7
        v.lon = msg.lon * 1e-7
        v.alt_msl = msg.alt * 1e-3
        v.relative_alt = msg.relative_alt * 1e-3
        self._boot_time(v, msg.time_boot_ms)

    def _local_position(self, v: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        v.local_ned = (msg.x, msg.y, msg.z)
        self._boot_time(v, msg.time_boot_ms)

    def _attitude(self, v: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        v.attitude = (msg.roll, msg.pitch, msg.yaw)
        self._boot_time(v, msg.time_boot_ms)

    def _boot_time(self, v: Vehicle, time_boot_ms: int) -> None:
        """Advance the vehicle clock by this vehicle's boot time. Each vehicle's boot time is
        aligned with the clock when first seen (and after a reboot); the clock is the furthest
        any vehicle has got, so one silent or rebooted vehicle does not stop it; it never goes
        back. On every telemetry message: the common case first, and short."""
        boot = time_boot_ms * 1e-3
        last = v.boot_s
        if last is not None and boot >= last:
            v.boot_s = boot
            reading = boot + v.boot_offset
            if reading > self.vehicle_time:  # type: ignore[operator]  # set with the first boot_s
                self.vehicle_time = reading
        elif last is None or boot < last - REBOOT_BACKSTEP_S:  # first sight, or rebooted
            clock = self.vehicle_time
            v.boot_s = boot
            v.boot_offset = 0.0 if clock is None else clock - boot
            if clock is None:
                self.vehicle_time = boot
        # else: a late datagram (links reorder), ignored

    def _sys_status(self, v: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        if msg.voltage_battery != 0xFFFF:
            v.battery_voltage = msg.voltage_battery * 1e-3
        if msg.battery_remaining >= 0:
            v.battery_remaining = msg.battery_remaining

    def _battery_status(self, v: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        if msg.battery_remaining >= 0:
            v.battery_remaining = msg.battery_remaining
        cells = [c for c in msg.voltages if c != 0xFFFF]
        if cells:
            v.battery_voltage = sum(cells) * 1e-3

    def _gps_raw(self, v: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        v.gps_fix_type = msg.fix_type
        v.satellites = None if msg.satellites_visible == 255 else msg.satellites_visible

    def _extended_sys_state(self, v: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        v.landed_state = msg.landed_state

    def _statustext(self, v: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else msg.text
        text_id = getattr(msg, "id", 0) or 0
        if text_id:
            # A chunked text (longer than 50 characters): it ends with a chunk shorter than 50.
            parts = v.text_chunks.setdefault((compid, text_id), {})
            parts[int(getattr(msg, "chunk_seq", 0))] = text
            if len(text) >= STATUSTEXT_CHUNK_CHARS:
                return
            del v.text_chunks[(compid, text_id)]
            if len(v.text_chunks) > 16:  # chunks whose ending was lost
                v.text_chunks.clear()
            text = "".join(parts[k] for k in sorted(parts))
        v.last_text = (msg.severity, text)
        who = "agent" if compid == AGENT_COMPONENT else f"component {compid}"
        self._emit("statustext", v, f"{who} [{_severity_name(msg.severity)}] {text}")

    def _home_position(self, v: Vehicle, compid: int, msg: mavlink.MAVLink_message) -> None:
        v.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    # -- periodic --------------------------------------------------------------------------

    def tick(self, now: float | None = None) -> list[Vehicle]:
        """Refresh message rates and mark silent vehicles lost; returns the newly lost ones."""
        now = self.clock() if now is None else now
        newly_lost = []
        for vehicle in self._order:
            mark_time, mark_count = vehicle._rate_mark
            window = now - mark_time
            # 1 s windows; a first estimate after 0.25 s so a new vehicle does not show 0.
            if window >= 1.0 or (window >= 0.25 and not vehicle.message_rate):
                vehicle.message_rate = (vehicle.messages - mark_count) / window
                vehicle._rate_mark = (now, vehicle.messages)
            if not vehicle.lost and now - vehicle.last_heartbeat > self.lost_after:
                vehicle.lost = True
                newly_lost.append(vehicle)
                self._emit(
                    "lost", vehicle, f"no heartbeat for {now - vehicle.last_heartbeat:.1f} s"
                )
        return newly_lost

    def _emit(self, kind: str, vehicle: Vehicle, detail: str = "") -> None:
        if self.on_event is not None:
            self.on_event(FleetEvent(kind, vehicle, detail))


class VehicleTimer:
    """Time since it started on the fleet's vehicle clock (`Fleet.vehicle_time`): how long the
    vehicles have been flying. It also runs at 1 / WALL_TIMEOUT_FACTOR of wall time at least, as
    the agents' phase timeouts do (onboard/mission_agent.py `_within`), so a simulator that
    stopped still ends the wait; and on wall time alone while no vehicle reports a boot time."""

    def __init__(self, fleet: Fleet) -> None:
        self._fleet = fleet
        self._wall_start = fleet.clock()
        self._start = fleet.vehicle_time

    def elapsed(self) -> float:
        wall = self._fleet.clock() - self._wall_start
        now = self._fleet.vehicle_time
        if now is None:
            return wall
        if self._start is None:
            self._start = now  # the first boot time came after the timer started
        return max(now - self._start, wall / WALL_TIMEOUT_FACTOR)


# -- running it: links + fleet + commands + logs in one intake thread -------------------------

TICK_INTERVAL_S = 0.25
HEARTBEAT_INTERVAL_S = 1.0
POLL_TIMEOUT_S = 0.02  # bounds command resend jitter when the links are quiet
# An intake that has not come round its loop (which waits at most POLL_TIMEOUT_S) for this
# long is deaf. Far above a vehicle's silence (LOST_AFTER_S): a busy two-core machine stalls the
# loop for seconds (3.2 s seen in the 41-module demo beside the test suite), and a false "deaf"
# stops the heartbeats of a healthy run; a loop that is really stuck is caught this late.
INTAKE_STALL_S = 20.0


class IntakeErrors:
    """Errors the intake survived, counted by where they happened ("tlog", "event log",
    "message handler", "listener", "zenoh", "tick"). The 1st, 10th, 100th... of each kind is
    logged (an OSError in one line, anything else with its traceback) and reported through
    ``on_report(where, count, error)``, so a handler that fails on every message cannot flood
    the log. Thread-safe: the tlog of sent frames is written from the senders' threads."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.on_report: Callable[[str, int, BaseException], None] | None = None
        self._lock = threading.Lock()

    def count(self, where: str, error: BaseException) -> None:
        with self._lock:
            n = self.counts[where] = self.counts.get(where, 0) + 1
        if str(n).rstrip("0") != "1":  # only 1, 10, 100, ...
            return
        # A full disk is the machine's state, one line says it; anything else is a bug: where.
        trace = None if isinstance(error, OSError) else error
        _log.error(
            "ground station intake: %s failed (%d so far), going on: %s", where, n, error,
            exc_info=trace,
        )  # fmt: skip
        if self.on_report is not None:
            try:
                self.on_report(where, n, error)
            except Exception:  # the report goes to the event log, which may be what fails
                _log.debug("could not record the intake error", exc_info=True)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def describe(self) -> str:
        """E.g. ``tlog 1,234, event log 2`` (empty when none)."""
        return ", ".join(f"{where} {n:,}" for where, n in sorted(self.counts.items()))


class FleetSession:
    """Open links, keep the fleet model current, send commands, write the tlog and events.

    Everything that touches received traffic runs in one intake thread; ``commands.send`` may be
    called from any thread. Errors of its handlers are counted in ``intake_errors``; whether the
    intake still takes MAVLink in, ``intake_failure()``.
    """

    def __init__(
        self,
        hub: LinkHub,
        tlog: TlogWriter | None = None,
        events: EventLog | None = None,
        lost_after: float = LOST_AFTER_S,
        clock: Callable[[], float] = time.monotonic,
        command_attempts: int = DEFAULT_ATTEMPTS,
        command_interval: float = DEFAULT_INTERVAL_S,
        send_heartbeats: bool = True,
    ) -> None:
        self.hub = hub
        self.send_heartbeats = send_heartbeats
        self.tlog = tlog
        self.events = events
        self.fleet = Fleet(clock=clock, lost_after=lost_after, on_event=self._on_fleet_event)
        self.commands = CommandSender(
            hub.send, self.fleet.peer_of, clock, command_attempts, command_interval
        )
        self.clock = clock
        # Optional fleet state + events on Zenoh (gcs.state_publisher.FleetStatePublisher);
        # set before start(). Publishes from the intake thread at each tick.
        self.publisher: Any = None
        self.intake_cpu_s = 0.0  # CPU time of the intake thread alone
        self.intake_wall_s = 0.0
        self.intake_errors = IntakeErrors()
        self.intake_errors.on_report = self._record_intake_error
        self._stop = threading.Event()
        self._listeners: dict[int, list[MessageHandler]] = {}
        self._thread: threading.Thread | None = None
        self._loop_at = 0.0  # time.monotonic() of the intake loop's last round
        self._deaf_reason: str | None = None
        self._deaf_lock = threading.Lock()
        for link in hub.links:
            for message_type, handler in self.fleet.fast_paths().items():
                link.add_fast_path(message_type, self._guard_fast(handler))
            if tlog is not None:
                link.on_received = self._tlog_received
                link.on_sent = self._tlog_sent

    @classmethod
    def open(
        cls,
        urls: list[str],
        tlog_path: str | None = None,
        events_path: str | EventLog | None = None,
    ) -> FleetSession:
        """A session on new links for `urls`, with a tlog and an event log where paths are
        given (or the event log, already open); `close()` ends all of them."""
        hub = LinkHub.open(urls)
        tlog = TlogWriter(tlog_path) if tlog_path else None
        events = EventLog(events_path) if isinstance(events_path, str) else events_path
        return cls(hub, tlog=tlog, events=events)

    def close(self) -> None:
        """Stop the intake, then close the links and the logs."""
        self.stop()
        self.hub.close()
        if self.tlog is not None:
            self._guarded("tlog", self.tlog.close)  # its last flush may meet a full disk
        if self.events is not None:
            self.events.close()
        if self.publisher is not None:
            self.publisher.close()

    def start(self) -> FleetSession:
        self._loop_at = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="gcs-intake", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.commands.cancel_all()
        if self.tlog is not None:
            self._guarded("tlog", self.tlog.flush)

    def __enter__(self) -> FleetSession:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def add_listener(self, message_id: int, listener: MessageHandler) -> None:
        """Also hand every message with this id (e.g. MISSION_ACK) to ``listener``, in the intake
        thread, after the fleet model has seen it. Not for the fast-path telemetry ids. May be
        called while the session runs (the intake picks the listener up on the next message)."""
        if any(message_id == t.id for t in self.fleet.fast_paths()):
            raise ValueError(f"message {message_id} takes the fast path; read it from the fleet")
        self._listeners.setdefault(message_id, []).append(listener)

    def intake_cpu_time(self) -> float:
        """CPU seconds the intake thread has used so far (readable from any thread)."""
        if self._thread is None or self._thread.ident is None or not self._thread.is_alive():
            return self.intake_cpu_s
        return time.clock_gettime(time.pthread_getcpuclockid(self._thread.ident))

    def intake_failure(self) -> str | None:
        """Why the intake no longer takes MAVLink in, None while it does (or before start and
        after stop). The first call that finds its thread gone or its loop stalled for
        INTAKE_STALL_S declares the session deaf (see the module doc); deaf is for good."""
        if self._deaf_reason is not None:
            return self._deaf_reason
        thread = self._thread
        if thread is None or self._stop.is_set():
            return None
        stalled = time.monotonic() - self._loop_at
        if not thread.is_alive():
            self._declare_deaf("the intake thread is gone")
        elif stalled > INTAKE_STALL_S:
            self._declare_deaf(f"the intake has not come round its loop for {stalled:.1f} s")
        return self._deaf_reason

    def _declare_deaf(self, reason: str) -> None:
        with self._deaf_lock:
            if self._deaf_reason is not None:
                return
            self._deaf_reason = reason
        _log.error(
            "ground station deaf: %s; its heartbeats stop, so the fleet's data-link failsafe "
            "takes over", reason,
        )  # fmt: skip
        if self.events is not None:
            try:
                self.events.record("intake_stopped", durable=True, reason=reason)
            except Exception:  # the event log may be what broke the intake
                _log.exception("could not record the intake's stop in the event log")

    def _record_intake_error(self, where: str, count: int, error: BaseException) -> None:
        if self.events is not None:
            self.events.record("intake_error", where=where, count=count, error=repr(error))

    # -- the intake's guards: each handler's error is counted, and the intake goes on ---------

    def _tlog_received(self, link: int, packet: bytes) -> None:
        try:
            self.tlog.write(link, packet)  # type: ignore[union-attr]
        except Exception as exc:  # e.g. OSError(ENOSPC): the log is lost, not the intake
            self.intake_errors.count("tlog", exc)

    def _tlog_sent(self, link: int, packet: bytes) -> None:
        try:
            self.tlog.write_sent(link, packet)  # type: ignore[union-attr]
        except Exception as exc:  # the frame went out; only its log entry is lost
            self.intake_errors.count("tlog", exc)

    def _guard_fast(self, handler: FastHandler) -> FastHandler:
        errors = self.intake_errors

        def guarded(
            link: int, peer: Peer, sysid: int, compid: int, seq: int, values: tuple[Any, ...]
        ) -> None:
            try:
                handler(link, peer, sysid, compid, seq, values)
            except Exception as exc:
                errors.count("message handler", exc)

        return guarded

    def _guarded(self, where: str, task: Callable[..., object], *args: Any) -> None:
        try:
            task(*args)
        except Exception as exc:
            self.intake_errors.count(where, exc)

    def wait_for(self, condition: Callable[[Fleet], bool], timeout: float) -> bool:
        """Poll ``condition(fleet)`` until true or ``timeout`` seconds pass."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition(self.fleet):
                return True
            time.sleep(0.02)
        return condition(self.fleet)

    def _run(self) -> None:
        try:
            self._intake()
        except BaseException as exc:  # outside the guards, or the thread killed: deaf
            _log.error("ground station intake stopped", exc_info=exc)
            self._declare_deaf(f"the intake stopped on {type(exc).__name__}: {exc}")
            return  # said, and the thread ends: nothing to re-raise to
        if not self._stop.is_set():
            self._declare_deaf("the intake ended without being stopped")

    def _intake(self) -> None:
        fleet_on_message = self.fleet.on_message
        commands = self.commands
        ack_id = mavlink.MAVLINK_MSG_ID_COMMAND_ACK
        errors = self.intake_errors
        listeners = self._listeners
        guarded = self._guarded

        def on_message(
            link: int, peer: Peer, sysid: int, compid: int, seq: int, msg: mavlink.MAVLink_message
        ) -> None:
            msg_id = msg.get_msgId()
            try:
                fleet_on_message(link, peer, sysid, compid, seq, msg)
                if msg_id == ack_id:
                    commands.on_message(link, peer, sysid, compid, seq, msg)
            except Exception as exc:  # free until raised (3.11): no cost per message
                errors.count("message handler", exc)
            for listener in listeners.get(msg_id, ()):
                try:
                    listener(link, peer, sysid, compid, seq, msg)
                except Exception as exc:
                    errors.count("listener", exc)

        cpu0, wall0 = time.thread_time(), time.monotonic()
        next_tick = next_heartbeat = 0.0
        while not self._stop.is_set():
            self.hub.poll(POLL_TIMEOUT_S, on_message)
            self._loop_at = time.monotonic()
            now = self.clock()
            guarded("tick", commands.tick, now)
            if now >= next_tick:
                next_tick = now + TICK_INTERVAL_S
                guarded("tick", self.fleet.tick, now)
                if self.publisher is not None:
                    guarded("zenoh", self.publisher.publish_fleet, self.fleet, now)
                if self.send_heartbeats and now >= next_heartbeat:
                    next_heartbeat = now + HEARTBEAT_INTERVAL_S
                    guarded("tick", self._heartbeat_all)
                if self.tlog is not None:
                    guarded("tlog", self.tlog.maybe_flush, now)
                self.intake_cpu_s = time.thread_time() - cpu0
                self.intake_wall_s = time.monotonic() - wall0
        self.intake_cpu_s = time.thread_time() - cpu0
        self.intake_wall_s = time.monotonic() - wall0

    def _heartbeat_all(self) -> None:
        """1 Hz GCS HEARTBEAT to every vehicle address, as QGC and MAVProxy do: PX4 counts the
        ground station as connected from the first one, and its data-link-loss failsafe
        (COM_DL_LOSS_T, NAV_DLL_ACT) fires when they stop: a deaf ground station sends none."""
        if self._deaf_reason is not None:
            return
        msg = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )
        for link, peer in self.fleet.addresses():
            self.hub.send(link, peer, msg)

    def _on_fleet_event(self, event: FleetEvent) -> None:
        if self.publisher is not None:
            self._guarded("zenoh", self.publisher.publish_event, event)
        if self.events is None:
            return
        v = event.vehicle
        # An error reported by a vehicle or agent is a failure record: to disk at once.
        error = event.kind == "statustext" and v.last_text is not None and v.last_text[0] <= 3
        try:
            self.events.record(
                event.kind,
                durable=error,
                link=v.link,
                sysid=v.system_id,
                peer=f"{v.peer[0]}:{v.peer[1]}",
                detail=event.detail,
            )
        except Exception as exc:  # e.g. a full disk: the record is lost, not the intake
            self.intake_errors.count("event log", exc)
