"""The mission: PX4's mission protocol server (upload, download, clear, set current) and the
execution of the stored mission in AUTO.MISSION, item by item, through the navigator.

Uploads are re-requested on wall time (clients are wall-time programs); waypoint hold times run
on sim time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.autopilot.frames import Vec3, yaw_ned_to_enu
from sitl_mock.autopilot.navigator import Task
from sitl_mock.autopilot.wire import Mode
from sitl_mock.gps import geodetic_to_enu
from sitl_mock.links import UdpLink
from sitl_mock.world import Estimate

if TYPE_CHECKING:
    from sitl_mock.autopilot.telemetry import LinkState
    from sitl_mock.autopilot.vehicle import Autopilot

Message = mavlink.MAVLink_message

MISSION_MAX_ITEMS = 1000
# Wall clock, not sim: the uploading client (MAVSDK, the ground station) times its own replies
# on the wall clock; re-requesting on sim time would flood it at --speed max and stall the
# upload while the paced world is held.
MISSION_REREQUEST_S = 0.25  # PX4's retransmission timeout
MISSION_MAX_RETRIES = 10
MISSION_FINAL_ACK_REPEATS = 3
MISSION_FINAL_ACK_SPACING_S = 0.1  # wall clock, for the same reason
SUPPORTED_MISSION_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_MISSION,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
}
_RELATIVE_ALT_FRAMES = (
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
)

_ITEM_FIELDS = ("frame", "command", "current", "autocontinue", "param1", "param2", "param3")
_ITEM_FIELDS += ("param4", "x", "y", "z")


@dataclass
class MissionUpload:
    link: UdpLink
    partner: tuple[int, int]
    count: int
    items: list[dict[str, Any]] = field(default_factory=list)
    last_request: float = 0.0
    retries: int = 0


def _partner(message: Message) -> tuple[int, int]:
    return message.get_srcSystem(), message.get_srcComponent()


def _ack(partner: tuple[int, int], result: int) -> Message:
    return mavlink.MAVLink_mission_ack_message(partner[0], partner[1], result, 0)


class Mission:
    """The stored mission, its transfers and its progress."""

    def __init__(self, vehicle: Autopilot) -> None:
        self.vehicle = vehicle
        self.items: list[dict[str, Any]] = []
        self.current = 0
        self.done = False
        self.upload: MissionUpload | None = None
        self._hold_until: float | None = None
        self._reached_sent = -1

    def current_message(self) -> Message:
        """MISSION_CURRENT: the current item and the mission's state."""
        mode = self.vehicle.mode
        if not self.items:
            state = mavlink.MISSION_STATE_NO_MISSION
        elif self.done:
            state = mavlink.MISSION_STATE_COMPLETE
        elif mode is Mode.AUTO_MISSION:
            state = mavlink.MISSION_STATE_ACTIVE
        elif self.current > 0:
            state = mavlink.MISSION_STATE_PAUSED
        else:
            state = mavlink.MISSION_STATE_NOT_STARTED
        in_mission = 1 if mode is Mode.AUTO_MISSION else 0
        return mavlink.MAVLink_mission_current_message(
            self.current, len(self.items), state, in_mission
        )

    # --- protocol ----------------------------------------------------------------------------

    def on_count(self, state: LinkState, message: Message, now: float) -> None:
        partner = _partner(message)
        if message.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            state.link.send(_ack(partner, mavlink.MAV_MISSION_UNSUPPORTED))
            return
        count = message.count
        if count > MISSION_MAX_ITEMS:
            state.link.send(_ack(partner, mavlink.MAV_MISSION_NO_SPACE))
            return
        if count == 0:
            self._store([])
            state.link.send(_ack(partner, mavlink.MAV_MISSION_ACCEPTED))
            return
        self.upload = MissionUpload(state.link, partner, count, last_request=now)
        self._request_item(now)

    def _request_item(self, now: float) -> None:
        upload = self.upload
        assert upload is not None
        seq = len(upload.items)
        upload.link.send(mavlink.MAVLink_mission_request_int_message(*upload.partner, seq, 0))
        upload.last_request = now

    def on_item_int(self, state: LinkState, message: Message, now: float) -> None:
        upload = self.upload
        partner = _partner(message)
        if upload is None or upload.partner != partner or message.mission_type != 0:
            return  # stray or duplicate (e.g. a late retransmission): PX4 ignores it too
        expected = len(upload.items)
        if message.seq >= upload.count:
            state.link.send(_ack(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE))
            return
        if message.seq != expected:
            return  # out of order: the re-request timer asks again for `expected`
        if message.frame not in SUPPORTED_MISSION_FRAMES:
            self.upload = None
            state.link.send(_ack(partner, mavlink.MAV_MISSION_UNSUPPORTED_FRAME))
            return
        upload.items.append({name: getattr(message, name) for name in _ITEM_FIELDS})
        upload.retries = 0
        if len(upload.items) < upload.count:
            self._request_item(now)
            return
        self.upload = None
        self._store(upload.items)
        ack_message = _ack(partner, mavlink.MAV_MISSION_ACCEPTED)
        state.link.send(ack_message)
        # A lost final ACK reads as a failed upload to MAVSDK: repeat it, as PX4 effectively does.
        for i in range(1, MISSION_FINAL_ACK_REPEATS):
            due = now + i * MISSION_FINAL_ACK_SPACING_S
            self.vehicle.telemetry.send_later(due, state.link, ack_message)

    def update_upload(self, now: float) -> None:
        """Re-request the awaited item, or give the upload up after MISSION_MAX_RETRIES."""
        upload = self.upload
        if upload is None or now - upload.last_request < MISSION_REREQUEST_S:
            return
        upload.retries += 1
        if upload.retries > MISSION_MAX_RETRIES:
            self.upload = None
            upload.link.send(_ack(upload.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED))
            return
        self._request_item(now)

    def _store(self, items: list[dict[str, Any]]) -> None:
        vehicle = self.vehicle
        self.items = list(items)
        self.current = 0
        self.done = False
        self._reached_sent = -1
        if vehicle.mode is Mode.AUTO_MISSION and vehicle.armed:
            if items:
                self.start_item()
            else:
                vehicle.navigator.set_mode(Mode.AUTO_LOITER)

    def on_request_list(self, state: LinkState, message: Message, now: float) -> None:
        count = len(self.items) if message.mission_type == 0 else 0
        state.link.send(
            mavlink.MAVLink_mission_count_message(*_partner(message), count, message.mission_type)
        )

    def on_request_int(self, state: LinkState, message: Message, now: float) -> None:
        partner = _partner(message)
        if message.mission_type != 0 or not 0 <= message.seq < len(self.items):
            state.link.send(_ack(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE))
            return
        item = self.items[message.seq]
        fields = [item[name] for name in _ITEM_FIELDS]
        reply = mavlink.MAVLink_mission_item_int_message(*partner, message.seq, *fields, 0)
        state.link.send(reply)

    def on_ack(self, state: LinkState, message: Message, now: float) -> None:
        return  # end of a download; nothing to release

    def on_clear_all(self, state: LinkState, message: Message, now: float) -> None:
        partner = _partner(message)
        if message.mission_type not in (0, mavlink.MAV_MISSION_TYPE_ALL):
            state.link.send(_ack(partner, mavlink.MAV_MISSION_UNSUPPORTED))
            return
        self.upload = None
        self._store([])
        state.link.send(_ack(partner, mavlink.MAV_MISSION_ACCEPTED))

    def on_set_current(self, state: LinkState, message: Message, now: float) -> None:
        if 0 <= message.seq < len(self.items):
            self.jump_to(message.seq)
        state.link.send(self.current_message())

    # --- execution ---------------------------------------------------------------------------

    def resume(self) -> None:
        """AUTO.MISSION entered (armed): fly the current item."""
        self.done = False
        self._hold_until = None
        self.start_item()

    def jump_to(self, seq: int) -> None:
        vehicle = self.vehicle
        self.current = seq
        self.done = False
        self._hold_until = None
        if vehicle.mode is Mode.AUTO_MISSION and vehicle.armed:
            self.start_item()

    def _item_position(self, item: dict[str, Any]) -> Vec3:
        vehicle = self.vehicle
        est = vehicle.estimate()
        assert vehicle.home is not None
        origin = vehicle.world.origin
        if item["x"] == 0 and item["y"] == 0:
            x, y = est.x, est.y
        else:
            x, y, _ = geodetic_to_enu(item["x"] / 1e7, item["y"] / 1e7, 0.0, origin)
        alt = item["z"]
        if not math.isfinite(alt):
            z = est.z
        elif item["frame"] in _RELATIVE_ALT_FRAMES:
            z = vehicle.home.z + alt
        else:
            z = alt - origin[2]
        return x, y, z

    def start_item(self) -> None:
        """Set the navigator task for the current mission item."""
        vehicle = self.vehicle
        if not vehicle.armed or self.current >= len(self.items):
            return
        navigator = vehicle.navigator
        params = vehicle.params
        item = self.items[self.current]
        command = item["command"]
        est = vehicle.estimate()
        assert vehicle.home is not None
        flying_item = command in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF)
        if flying_item and vehicle.landed():
            # PX4 takes off first when a mission starts on the ground.
            z = self._item_position(item)[2]
            if command == mavlink.MAV_CMD_NAV_WAYPOINT:
                z = max(z, vehicle.home.z + params["MIS_TAKEOFF_ALT"])
            navigator.fly(Task.TAKEOFF, (est.x, est.y, z))
        elif command == mavlink.MAV_CMD_NAV_WAYPOINT:
            if math.isfinite(item["param4"]):
                navigator.yaw_target = yaw_ned_to_enu(math.radians(item["param4"]))
            navigator.fly(Task.GOTO, self._item_position(item))
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            navigator.fly(Task.GOTO, (est.x, est.y, self._item_position(item)[2]))
        elif command == mavlink.MAV_CMD_NAV_LAND:
            x, y, _ = self._item_position(item)
            navigator.fly(Task.LAND, (x, y, est.z))
        elif command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            navigator.task = Task.RTL_CLIMB
        elif command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if item["param2"] > 0:
                navigator.speed_override = min(item["param2"], params["MPC_XY_VEL_MAX"])
            self._advance()
        else:
            self._advance()  # other DO_/condition items: accepted, not acted on

    def update(self, est: Estimate) -> None:
        """Progress in AUTO.MISSION: report reached items, hold, go on to the next."""
        if self.done or self.current >= len(self.items):
            return
        vehicle = self.vehicle
        navigator = vehicle.navigator
        if navigator.task is Task.TAKEOFF:
            return  # the takeoff before the first item; the navigator resumes the item
        item = self.items[self.current]
        command = item["command"]
        if command in (mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            if vehicle.landed():
                self._report_reached()
                self.done = True
            return
        if command not in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF):
            return
        target = navigator.target
        radius = item["param2"] if item["param2"] > 0 else vehicle.params["NAV_ACC_RAD"]
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            reached = est.z >= target[2] - 0.5
        else:
            horizontal = math.hypot(target[0] - est.x, target[1] - est.y)
            reached = horizontal <= radius and abs(target[2] - est.z) <= max(1.0, radius / 2)
        if not reached:
            return
        t = vehicle.world.t
        if self._hold_until is None:
            self._report_reached()
            hold = item["param1"] if command == mavlink.MAV_CMD_NAV_WAYPOINT else 0.0
            self._hold_until = t + max(0.0, hold)
        if t >= self._hold_until:
            self._hold_until = None
            self._advance()

    def _report_reached(self) -> None:
        if self._reached_sent != self.current:
            self._reached_sent = self.current
            for state in self.vehicle.links:
                state.link.send(mavlink.MAVLink_mission_item_reached_message(self.current))

    def _advance(self) -> None:
        if self.current + 1 >= len(self.items):
            self.done = True
            self.vehicle.notify("Mission finished, loitering")
            self.vehicle.navigator.hold_here()
            return
        self.current += 1
        self.start_item()
