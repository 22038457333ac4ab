"""One simulated vehicle's autopilot: the facade over its MAVLink services.

Each `Autopilot` owns its MAVLink links (offboard API link and ground-station link) and the
vehicle state every service reads (mode, armed, home, parameters, battery, the GPS estimate),
and routes each incoming message to the service that speaks its protocol, the way MAVSDK
splits its plugins:

- `Commander` (commands.py): COMMAND_LONG/INT, arming, mode requests, TIMESYNC, PING;
- `Navigator` (navigator.py): the task flown in each mode, auto-disarm;
- `Mission` (mission.py): the mission protocol server and the mission's execution;
- `ParamServer` (param_server.py): the parameter protocol over sitl_mock/params.py;
- `Offboard` (offboard.py): SET_POSITION_TARGET_LOCAL_NED;
- `Failsafe` (failsafe.py): offboard loss, data link loss;
- `Telemetry` (telemetry.py): the streams per link and their messages.

Wire constants shared with the agent and the ground station are in wire.py. Everything it
reports about position comes from `World.estimate()` (GPS-based, noisy), never from the truth.

Frames: the world is ENU; MAVLink local frames are NED with the origin at this vehicle's home
(its first GPS position), like PX4 multi-vehicle SITL.

Clocks: vehicle behaviour (auto-disarm, waypoint hold times, battery, telemetry timestamps) runs
on sim time (`world.t`). The loss failsafes (offboard setpoints, GCS heartbeats) watch
wall-clock clients, so a stream counts as lost only after being silent on both clocks
(silence.py). Client protocols stay on wall time (`now`, time.monotonic): mission
retransmission and final-ACK spacing (mission.py) and telemetry scheduling (telemetry.py): the
clients' own timeouts, which they answer, are wall-clock.
"""

from __future__ import annotations

import random
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.enums import AUTOPILOT_COMPONENT
from sitl_mock.autopilot.commands import Commander
from sitl_mock.autopilot.failsafe import Failsafe
from sitl_mock.autopilot.frames import Vec3
from sitl_mock.autopilot.mission import Mission
from sitl_mock.autopilot.navigator import Navigator
from sitl_mock.autopilot.offboard import Offboard
from sitl_mock.autopilot.param_server import ParamServer
from sitl_mock.autopilot.sensors import Battery
from sitl_mock.autopilot.telemetry import (
    GCS_LINK_RATES,
    OFFBOARD_LINK_RATES,
    LinkState,
    StreamTable,
    Telemetry,
)
from sitl_mock.autopilot.wire import Mode
from sitl_mock.links import UdpLink
from sitl_mock.params import ParamStore
from sitl_mock.world import Estimate

if TYPE_CHECKING:
    from sitl_mock.world import World

Message = mavlink.MAVLink_message

ESTIMATE_MAX_AGE_S = 0.01  # GPS fixes come at 5 Hz: a 10 ms old estimate is as good as new
STATUSTEXT_MAX_BYTES = 200


class Autopilot:
    """PX4-like autopilot of vehicle `vid` (world id) speaking as MAVLink system `system_id`."""

    def __init__(
        self,
        vid: int,
        system_id: int,
        world: World,
        offboard_link: UdpLink | None,
        gcs_link: UdpLink | None,
        *,
        now: float,
        light: bool = False,
        rng: random.Random | None = None,
    ) -> None:
        self.vid = vid
        self.system_id = system_id
        self.world = world
        self.params = ParamStore({"MAV_SYS_ID": system_id})
        rng = rng or random.Random(vid)
        self.links: list[LinkState] = []
        if offboard_link is not None:
            rates = OFFBOARD_LINK_RATES
            self.links.append(
                LinkState(offboard_link, StreamTable(rates, now, rng.random()), light)
            )
        if gcs_link is not None:
            self.links.append(LinkState(gcs_link, StreamTable(GCS_LINK_RATES, now, rng.random())))
        self.mode = Mode.AUTO_LOITER  # PX4 without RC boots in Hold
        self.armed = False
        self.home: Estimate | None = None
        self.battery = Battery()
        self.errors = 0  # messages a handler failed on
        self._estimate_cache: tuple[float, Estimate] | None = None
        self._statustext_id = 0
        self.navigator = Navigator(self)
        self.mission = Mission(self)
        self.offboard = Offboard(self)
        self.failsafe = Failsafe(self)
        self.commander = Commander(self)
        self.param_server = ParamServer(self)
        self.telemetry = Telemetry(self)  # last: it streams the other services' messages
        self._handlers: dict[str, Callable[[LinkState, Message, float], None]] = {
            "HEARTBEAT": self.failsafe.on_heartbeat,
            "COMMAND_LONG": self.commander.on_command_long,
            "COMMAND_INT": self.commander.on_command_int,
            "PARAM_REQUEST_LIST": self.param_server.on_request_list,
            "PARAM_REQUEST_READ": self.param_server.on_request_read,
            "PARAM_SET": self.param_server.on_set,
            "MISSION_COUNT": self.mission.on_count,
            "MISSION_ITEM_INT": self.mission.on_item_int,
            "MISSION_REQUEST_LIST": self.mission.on_request_list,
            "MISSION_REQUEST_INT": self.mission.on_request_int,
            "MISSION_REQUEST": self.mission.on_request_int,
            "MISSION_CLEAR_ALL": self.mission.on_clear_all,
            "MISSION_SET_CURRENT": self.mission.on_set_current,
            "MISSION_ACK": self.mission.on_ack,
            "SET_POSITION_TARGET_LOCAL_NED": self.offboard.on_position_target,
            "TIMESYNC": self.commander.on_timesync,
            "PING": self.commander.on_ping,
        }
        self.navigator.idle_on_ground()

    # --- vehicle state -----------------------------------------------------------------------

    @property
    def time_boot_ms(self) -> int:
        return int(self.world.t * 1000) & 0xFFFFFFFF

    def estimate(self) -> Estimate:
        """The world's estimate, re-read when older than ESTIMATE_MAX_AGE_S of sim time."""
        t = self.world.t
        cache = self._estimate_cache
        if cache is None or not 0 <= t - cache[0] < ESTIMATE_MAX_AGE_S:
            cache = self._estimate_cache = (t, self.world.estimate(self.vid))
        return cache[1]

    def landed(self) -> bool:
        return self.world.landed(self.vid)

    def to_local_ned(self, x: float, y: float, z: float) -> Vec3:
        home = self.home or self.estimate()
        return (y - home.y, x - home.x, -(z - home.z))

    def from_local_ned(self, north: float, east: float, down: float) -> Vec3:
        home = self.home or self.estimate()
        return (home.x + east, home.y + north, home.z - down)

    def notify(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """STATUSTEXT on every link (PX4 sends its messages to all links).

        Texts over 50 bytes go out in chunks sharing a nonzero id (MAVLink 2 chunking)."""
        data = text.encode()[:STATUSTEXT_MAX_BYTES]
        chunks = [data[i : i + 50] for i in range(0, len(data), 50)] or [b""]
        text_id = 0
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
            text_id = self._statustext_id
        for seq, chunk in enumerate(chunks):
            message = mavlink.MAVLink_statustext_message(severity, chunk, text_id, seq)
            for state in self.links:
                state.link.send(message)

    def close(self) -> None:
        for state in self.links:
            state.link.close()

    # --- periodic work -----------------------------------------------------------------------

    def update(self, now: float, dt: float) -> None:
        """Called after physics steps (`now`: wall): vehicle behaviour on sim time, the loss
        failsafes on both clocks, mission retransmission on wall time."""
        if self.home is None:
            est = self.estimate()
            if est.fix_type >= 3:
                self.home = est
        failsafe, mission = self.failsafe, self.mission
        if not self.armed and failsafe.gcs_last_heartbeat is None and mission.upload is None:
            return  # the common idle case, kept cheap for big fleets
        if self.armed:  # a disarmed vehicle on the ground has nothing to steer
            self.battery.drain(dt)
            failsafe.update_offboard_loss(now)
            self.navigator.update(self.estimate())
            self.navigator.update_auto_disarm()
        if failsafe.gcs_last_heartbeat is not None:
            failsafe.update_datalink_loss(now)
        if mission.upload is not None:
            mission.update_upload(now)
        self.flush()

    def flush(self) -> None:
        """Send what the links have batched (PX4 also packs several messages per datagram)."""
        for state in self.links:
            state.link.flush()

    def tick_telemetry(self, now: float) -> None:
        self.telemetry.tick(now)
        self.flush()

    def next_due(self) -> float:
        """Wall time of the next telemetry message due on any link."""
        return self.telemetry.next_due()

    # --- incoming ----------------------------------------------------------------------------

    def handle(self, state: LinkState, messages: list[Message], now: float) -> None:
        for message in messages:
            if not self._addressed_to_me(message):
                continue
            handler = self._handlers.get(message.get_type())
            if handler is None:
                continue
            try:
                handler(state, message, now)
            except Exception as error:  # one bad message must never stop the fleet
                self.errors += 1
                print(
                    f"modquad-sitl: vehicle {self.vid}: {message.get_type()} ignored: {error!r}",
                    file=sys.stderr,
                    flush=True,
                )
        self.flush()

    def _addressed_to_me(self, message: Message) -> bool:
        target_system = getattr(message, "target_system", 0)
        if target_system not in (0, self.system_id):
            return False
        target_component = getattr(message, "target_component", 0)
        return target_component in (0, AUTOPILOT_COMPONENT)
