"""The ground station's side of the agent exchange (onboard/interfaces/phases.py, docs/PROTOCOL.md):
mission upload with read-back, and the agent commands (start phase, hold, continue, abort).

Rides on a running ``FleetSession`` (its links, intake thread and tlog): listeners pick the
mission-protocol messages of component 191 out of the intake and queue them per agent. The agent
answers from its own UDP port, which may differ from its autopilot's, so the agent's address is
learnt from its HEARTBEAT and agent commands go through a ``CommandSender`` of their own whose
peer lookup is that address (the session's sender routes to the autopilot).

Loss: the agent re-requests a missing item every 0.25 s (as PX4 does); we resend MISSION_COUNT
when no request comes, the last item when its ACK is lost (the agent answers a duplicate last
item with the ACK again), and retry the read-back per item. After the upload every item is read
back and compared field by field (as float32, the wire format); a mismatch uploads again. The
read-back asks for every missing item at once (up to READ_WINDOW), round after round.

Sized for 30% loss each way with 100 +- 50 ms delay (tests/test_lossy_links.py): one exchange
then succeeds with p = 0.49, so MAX_RESENDS silences in a row (6 s: the agent is gone) happen
with p = 0.51^12 = 3e-4, and the same holds for agent commands (AGENT_COMMAND_ATTEMPTS).
"""

from __future__ import annotations

import queue
import struct
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from gcs.commands_rt import DEFAULT_INTERVAL_S, CommandResult, CommandSender
from gcs.fleet import FleetSession
from onboard.interfaces.datagram import Peer
from onboard.interfaces.enums import ABORT_COMMAND, AGENT_COMPONENT, CLEAR_COMMAND
from onboard.interfaces.phases import MISSION_TYPE, MissionItemFields, Phase, encode_phase

AgentKey = tuple[int, int]  # (link index, system id)

_MISSION_IDS = (
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST,
    mavlink.MAVLINK_MSG_ID_MISSION_ACK,
    mavlink.MAVLINK_MSG_ID_MISSION_COUNT,
    mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT,
)
# Wall clock: the mission protocol is between programs (the agent answers on its wall clock),
# and a round trip takes network time, not flying time.
REPLY_TIMEOUT_S = 0.5  # no answer this long: resend (a round trip is <= 0.3 s at 150 ms)
MAX_RESENDS = 12  # silences in a row before the agent counts as gone
VERIFY_ATTEMPTS = 3
TICK_S = 0.02
READ_WINDOW = 16  # read-back: items requested at once
AGENT_COMMAND_ATTEMPTS = 12  # sends of one command, DEFAULT_INTERVAL_S apart
# How long a caller waits for a command's future: it resolves (ACK or timeout) within this.
COMMAND_WAIT_S = AGENT_COMMAND_ATTEMPTS * DEFAULT_INTERVAL_S + 1.0
# The agent gave up waiting for an item (its link is lossy, not broken): upload again.
_RETRYABLE = {mavlink.MAV_MISSION_OPERATION_CANCELLED}
# Everything else the agent sends (MISSION_CURRENT and, docking, its dock reports at 4 Hz):
# signs of life between heartbeats. All of them: with signing, a burst reordered by jitter
# loses its overtaken packets as replays, so any one type alone may be missing for seconds.
_LIFE_IDS = (
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
    mavlink.MAVLINK_MSG_ID_MISSION_ITEM_REACHED,
    mavlink.MAVLINK_MSG_ID_STATUSTEXT,
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT,
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
    mavlink.MAVLINK_MSG_ID_DEBUG_VECT,
)


@dataclass(frozen=True)
class UploadResult:
    ok: bool
    attempts: int  # uploads tried
    resends: int  # messages sent again after a silence
    reason: str = ""
    retryable: bool = False  # the failure may pass on its own (e.g. the agent timed out)


def _f32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


def same_item(a: MissionItemFields, b: MissionItemFields) -> bool:
    """Equal as they travel: params and z are float32 on the wire."""
    floats = ("param1", "param2", "param3", "param4", "z")
    for name in ("command", "frame", "x", "y", "autocontinue", "mission_type"):
        if getattr(a, name) != getattr(b, name):
            return False
    return all(_f32(getattr(a, n)) == _f32(getattr(b, n)) for n in floats)


class AgentLink:
    """Mission protocol and commands toward every onboard agent heard by a session."""

    def __init__(self, session: FleetSession) -> None:
        self.session = session
        self._peers: dict[AgentKey, Peer] = {}
        self._heard: dict[AgentKey, float] = {}
        self._queues: dict[AgentKey, queue.Queue[Any]] = {}
        self._lock = threading.Lock()
        self.commands = CommandSender(
            session.hub.send, self.peer_of, session.clock, AGENT_COMMAND_ATTEMPTS
        )
        session.add_listener(mavlink.MAVLINK_MSG_ID_HEARTBEAT, self._on_heartbeat)
        for message_id in _LIFE_IDS:
            session.add_listener(message_id, self._on_life)
        session.add_listener(mavlink.MAVLINK_MSG_ID_COMMAND_ACK, self._on_ack)
        for message_id in _MISSION_IDS:
            session.add_listener(message_id, self._on_mission)
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick, name="agent-commands", daemon=True)
        self._ticker.start()

    def close(self) -> None:
        self._stop.set()
        self._ticker.join(timeout=2.0)
        self.commands.cancel_all()

    # -- intake (intake thread) ------------------------------------------------------------

    def _on_heartbeat(
        self, link: int, peer: Peer, sysid: int, compid: int, seq: int, msg: Any
    ) -> None:
        if compid == AGENT_COMPONENT:
            self._peers[(link, sysid)] = peer
            self._heard[(link, sysid)] = self.session.clock()

    def _on_life(self, link: int, peer: Peer, sysid: int, compid: int, seq: int, msg: Any) -> None:
        if compid == AGENT_COMPONENT:  # also an address: `abort` finds agents whose beats were lost
            self._peers[(link, sysid)] = peer
            self._heard[(link, sysid)] = self.session.clock()

    def _on_ack(self, link: int, peer: Peer, sysid: int, compid: int, seq: int, msg: Any) -> None:
        if compid == AGENT_COMPONENT:
            self._heard[(link, sysid)] = self.session.clock()
            self.commands.on_message(link, peer, sysid, compid, seq, msg)

    def _on_mission(
        self, link: int, peer: Peer, sysid: int, compid: int, seq: int, msg: Any
    ) -> None:
        if compid != AGENT_COMPONENT or getattr(msg, "mission_type", MISSION_TYPE) != MISSION_TYPE:
            return
        self._heard[(link, sysid)] = self.session.clock()
        self._queue((link, sysid)).put(msg)

    def _tick(self) -> None:
        while not self._stop.wait(TICK_S):
            self.commands.tick()

    # -- queries ---------------------------------------------------------------------------

    def peer_of(self, link: int, sysid: int) -> Peer | None:
        return self._peers.get((link, sysid))

    def last_heard(self, key: AgentKey) -> float | None:
        """When the agent last sent anything (session clock): heartbeats come at 1 Hz, its
        MISSION_CURRENT at 4 Hz, so a lossy link does not look like a silent agent."""
        return self._heard.get(key)

    def agents(self) -> list[AgentKey]:
        return sorted(self._peers)

    def _queue(self, key: AgentKey) -> queue.Queue[Any]:
        with self._lock:
            q = self._queues.get(key)
            if q is None:
                q = self._queues[key] = queue.Queue()
            return q

    def _drain(self, key: AgentKey) -> None:
        q = self._queue(key)
        while not q.empty():
            q.get_nowait()

    def _send(self, key: AgentKey, msg: Any) -> None:
        peer = self.peer_of(*key)
        if peer is None:
            raise ConnectionError(f"agent {key[1]} on link {key[0]} not heard yet")
        self.session.hub.send(key[0], peer, msg)

    def _wait(self, key: AgentKey, timeout: float) -> Any | None:
        try:
            return self._queue(key).get(timeout=timeout)
        except queue.Empty:
            return None

    # -- mission protocol (caller's thread; one operation per agent at a time) --------------

    def upload(self, key: AgentKey, items: Sequence[MissionItemFields]) -> UploadResult:
        """MISSION_COUNT, then the items as requested, until the agent's MISSION_ACK."""
        _link, sysid = key
        self._drain(key)
        count = mavlink.MAVLink_mission_count_message(
            sysid, AGENT_COMPONENT, len(items), MISSION_TYPE
        )
        self._send(key, count)
        last_sent: Any = count
        resends = silences = 0
        while True:
            msg = self._wait(key, REPLY_TIMEOUT_S)
            if msg is None:
                if silences >= MAX_RESENDS:
                    return UploadResult(False, 1, resends, "no answer from the agent")
                resends += 1
                silences += 1
                self._send(key, last_sent)
                continue
            silences = 0
            kind = msg.get_type()
            if kind == "MISSION_ACK":
                if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                    return UploadResult(True, 1, resends)
                if last_sent is count and msg.type == mavlink.MAV_MISSION_OPERATION_CANCELLED:
                    continue  # the end of an earlier, abandoned transfer
                name = (
                    mavlink.enums["MAV_MISSION_RESULT"][msg.type].name
                    if msg.type in mavlink.enums["MAV_MISSION_RESULT"]
                    else str(msg.type)
                )
                return UploadResult(
                    False, 1, resends, f"agent rejected the mission: {name}", msg.type in _RETRYABLE
                )
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                if not 0 <= msg.seq < len(items):
                    continue
                last_sent = items[msg.seq].to_message(sysid, AGENT_COMPONENT, msg.seq)
                self._send(key, last_sent)

    def read_back(self, key: AgentKey) -> list[MissionItemFields] | None:
        """The agent's mission, item by item (MISSION_REQUEST_LIST / REQUEST_INT), or None."""
        _link, sysid = key
        self._drain(key)
        request = mavlink.MAVLink_mission_request_list_message(sysid, AGENT_COMPONENT, MISSION_TYPE)
        count = self._exchange(key, request, lambda m: m.get_type() == "MISSION_COUNT")
        if count is None:
            return None
        items = self._request_items(key, count.count)
        if items is None:
            return None
        ack = mavlink.MAVLink_mission_ack_message(
            sysid, AGENT_COMPONENT, mavlink.MAV_MISSION_ACCEPTED, MISSION_TYPE
        )
        self._send(key, ack)
        return items

    def _request_items(self, key: AgentKey, count: int) -> list[MissionItemFields] | None:
        """Items 0..count-1: every missing one (READ_WINDOW at a time) is requested each round,
        not one after the other, so a lossy link costs rounds, not round trips per item; None
        after MAX_RESENDS rounds in a row that brought nothing."""
        sysid = key[1]
        items: dict[int, MissionItemFields] = {}
        silences = 0
        while len(items) < count:
            missing = [seq for seq in range(count) if seq not in items][:READ_WINDOW]
            for seq in missing:
                ask = mavlink.MAVLink_mission_request_int_message(
                    sysid, AGENT_COMPONENT, seq, MISSION_TYPE
                )
                self._send(key, ask)
            before = len(items)
            deadline = time.monotonic() + REPLY_TIMEOUT_S
            while len(items) < before + len(missing) and (left := deadline - time.monotonic()) > 0:
                reply = self._wait(key, left)
                is_item = reply is not None and reply.get_type() == "MISSION_ITEM_INT"
                if is_item and 0 <= reply.seq < count:  # duplicates overwrite their equals
                    items[reply.seq] = MissionItemFields.from_message(reply)
            silences = silences + 1 if len(items) == before else 0
            if silences >= MAX_RESENDS:
                return None
        return [items[seq] for seq in range(count)]

    def _exchange(self, key: AgentKey, msg: Any, wanted: Any) -> Any | None:
        for _ in range(MAX_RESENDS):
            self._send(key, msg)
            deadline = time.monotonic() + REPLY_TIMEOUT_S
            while (left := deadline - time.monotonic()) > 0:
                reply = self._wait(key, left)
                if reply is not None and wanted(reply):
                    return reply
        return None

    def upload_verified(self, key: AgentKey, phases: Sequence[Phase]) -> UploadResult:
        """Upload, read back, compare; again on a mismatch, up to VERIFY_ATTEMPTS times."""
        items = [encode_phase(p) for p in phases]
        resends = 0
        reason = ""
        for attempt in range(1, VERIFY_ATTEMPTS + 1):
            result = self.upload(key, items)
            resends += result.resends
            if not result.ok:
                reason = result.reason
                if not result.retryable:
                    return UploadResult(False, attempt, resends, reason)
                continue
            back = self.read_back(key)
            if back is None:
                reason = "read-back got no answer"
                continue
            if len(back) == len(items) and all(map(same_item, back, items)):
                return UploadResult(True, attempt, resends)
            reason = f"read-back differs ({len(back)} items, {len(items)} sent)"
        return UploadResult(False, VERIFY_ATTEMPTS, resends, reason)

    # -- commands --------------------------------------------------------------------------

    def command(
        self, key: AgentKey, command: int, params: Sequence[float] = ()
    ) -> Future[CommandResult]:
        return self.commands.send(key[0], key[1], AGENT_COMPONENT, command, params)

    def start_phase(self, key: AgentKey, seq: int) -> Future[CommandResult]:
        """The barrier: "start phase seq"."""
        return self.command(key, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, [seq])

    def clear_to_close(self, key: AgentKey, seq: int) -> Future[CommandResult]:
        """DOCK phase `seq` may close in past its hold gap (the agent's CLEAR_COMMAND)."""
        return self.command(key, CLEAR_COMMAND, [seq])

    def hold(self, key: AgentKey) -> Future[CommandResult]:
        return self.command(key, mavlink.MAV_CMD_DO_PAUSE_CONTINUE, [0])

    def abort(self, key: AgentKey) -> Future[CommandResult]:
        """Hold, then land (the agent's ABORT_COMMAND)."""
        return self.command(key, ABORT_COMMAND)
