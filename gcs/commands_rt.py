"""COMMAND_LONG sender with ACK matching, retries and result futures.

A command goes to (link, system id, component id) at the peer address the fleet last heard that
system from. Its COMMAND_ACK is matched by (link, system id, command id) and, when the target
component is not 0 (broadcast), by component id. MAVProxy sends once; over UDP we resend with
``confirmation`` incremented (by default every 0.5 s, 5 sends in all) until an ACK arrives.
MAV_RESULT_IN_PROGRESS keeps the command open (progress recorded) without further resends.

Only one command with a given id may be in flight to one target at a time: the protocol cannot
tell their ACKs apart, so a second one fails at once with CommandInFlightError.

``send`` may be called from any thread; ``on_message`` and ``tick`` run in the intake thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.datagram import Peer
from onboard.interfaces.enums import GCS_COMPONENT, GCS_SYSTEM_ID

_log = logging.getLogger(__name__)

# Wall clock, like every timer of this module: a command's answer comes from the receiver's
# MAVLink stack, a program on its own wall clock, whatever pace the vehicles fly at.
DEFAULT_ATTEMPTS = 5
DEFAULT_INTERVAL_S = 0.5
_ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK
_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
# While the vehicle reports progress, give up only after this long without news.
IN_PROGRESS_TIMEOUT_S = 5.0

Sender = Callable[[int, Peer, mavlink.MAVLink_message], object]
PeerLookup = Callable[[int, int], Peer | None]


def _same_target(a: int, b: int) -> bool:
    """Component ids that an ACK could not tell apart (0 is a broadcast to all)."""
    return a == b or a == 0 or b == 0


class CommandInFlightError(RuntimeError):
    """The same command is already waiting for an ACK from the same target."""


class NoRouteError(RuntimeError):
    """The target system has not been heard on that link, so there is no address to send to."""


def result_name(result: int | None) -> str:
    if result is None:
        return "TIMEOUT"
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry else f"RESULT_{result}"


@dataclass(frozen=True)
class CommandTarget:
    link: int
    system_id: int
    component_id: int


@dataclass(frozen=True)
class CommandResult:
    target: CommandTarget
    command: int
    result: int | None  # MAV_RESULT, or None when no ACK came
    attempts: int
    rtt_s: float | None  # first send to final ACK
    progress: int | None = None
    result_param2: int = 0

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    @property
    def timed_out(self) -> bool:
        return self.result is None

    @property
    def name(self) -> str:
        return result_name(self.result)


@dataclass
class _Pending:
    target: CommandTarget
    command: int
    params: tuple[float, ...]
    peer: Peer
    future: Future[CommandResult]
    first_sent: float
    deadline: float
    attempts: int = 1
    progress: int | None = None
    in_progress: bool = False  # the vehicle said IN_PROGRESS: it has the command, stop resending
    callbacks: list[Callable[[CommandResult], None]] = field(default_factory=list)


class CommandSender:
    def __init__(
        self,
        send: Sender,
        peer_of: PeerLookup,
        clock: Callable[[], float] = time.monotonic,
        attempts: int = DEFAULT_ATTEMPTS,
        interval: float = DEFAULT_INTERVAL_S,
    ) -> None:
        self._send = send
        self._peer_of = peer_of
        self.clock = clock
        self.attempts = attempts
        self.interval = interval
        self._pending: dict[tuple[int, int, int], list[_Pending]] = {}
        self._lock = threading.Lock()
        self.unmatched_acks = 0
        self.sent = 0

    def send(
        self,
        link: int,
        system_id: int,
        component_id: int,
        command: int,
        params: Sequence[float] = (),
        callback: Callable[[CommandResult], None] | None = None,
    ) -> Future[CommandResult]:
        """Send COMMAND_LONG; the future resolves with the ACK, or with result None on timeout."""
        values = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        if len(values) != 7:
            raise ValueError("COMMAND_LONG takes at most 7 parameters")
        target = CommandTarget(link, system_id, component_id)
        future: Future[CommandResult] = Future()
        peer = self._peer_of(link, system_id)
        if peer is None:
            future.set_exception(NoRouteError(f"system {system_id} not heard on link {link}"))
            return future
        key = (link, system_id, command)
        now = self.clock()
        with self._lock:
            waiting = self._pending.setdefault(key, [])
            if any(_same_target(p.target.component_id, component_id) for p in waiting):
                future.set_exception(
                    CommandInFlightError(f"command {command} already in flight to {target}")
                )
                return future
            pending = _Pending(target, command, values, peer, future, now, now + self.interval)
            if callback is not None:
                pending.callbacks.append(callback)
            waiting.append(pending)
        self._transmit(pending, confirmation=0)
        return future

    def _transmit(self, pending: _Pending, confirmation: int) -> None:
        t = pending.target
        msg = mavlink.MAVLink_command_long_message(
            t.system_id, t.component_id, pending.command, confirmation, *pending.params
        )
        self._send(t.link, pending.peer, msg)
        self.sent += 1

    def in_flight(self) -> int:
        with self._lock:
            return sum(len(v) for v in self._pending.values())

    # -- intake thread ---------------------------------------------------------------------

    def on_message(
        self, link: int, peer: Peer, sysid: int, compid: int, seq: int, msg: mavlink.MAVLink_message
    ) -> None:
        if msg.get_msgId() != _ACK:
            return
        # An ACK addressed to another ground station is not ours (0 = not filled in: accept).
        if msg.target_system not in (0, GCS_SYSTEM_ID) or msg.target_component not in (
            0,
            GCS_COMPONENT,
        ):
            return
        now = self.clock()
        with self._lock:
            waiting = self._pending.get((link, sysid, msg.command))
            match = None
            for pending in waiting or ():
                if pending.target.component_id in (0, compid):
                    match = pending
                    break
            if match is None:
                self.unmatched_acks += 1
                return
            if msg.result == _IN_PROGRESS:
                match.progress = msg.progress
                match.deadline = now + IN_PROGRESS_TIMEOUT_S
                match.in_progress = True
                return
            self._remove(match)
        self._complete(match, msg.result, now - match.first_sent, msg.result_param2)

    def tick(self, now: float | None = None) -> None:
        """Resend or time out commands whose ACK is overdue."""
        if not self._pending:
            return
        now = self.clock() if now is None else now
        resend: list[tuple[_Pending, int]] = []
        expired: list[_Pending] = []
        with self._lock:
            for waiting in self._pending.values():
                for pending in waiting:
                    if now < pending.deadline:
                        continue
                    if pending.attempts < self.attempts and not pending.in_progress:
                        resend.append((pending, pending.attempts))
                        pending.attempts += 1
                        pending.deadline = now + self.interval
                    else:
                        expired.append(pending)
            for pending in expired:
                self._remove(pending)
        for pending, confirmation in resend:
            self._transmit(pending, confirmation)
        for pending in expired:
            self._complete(pending, None, None, 0)

    def cancel_all(self) -> None:
        """Time out everything still waiting (e.g. at shutdown)."""
        with self._lock:
            everything = [p for waiting in self._pending.values() for p in waiting]
            self._pending.clear()
        for pending in everything:
            self._complete(pending, None, None, 0)

    def _remove(self, pending: _Pending) -> None:
        key = (pending.target.link, pending.target.system_id, pending.command)
        waiting = self._pending[key]
        waiting.remove(pending)
        if not waiting:
            del self._pending[key]

    def _complete(
        self, pending: _Pending, result: int | None, rtt: float | None, param2: int
    ) -> None:
        outcome = CommandResult(
            pending.target, pending.command, result, pending.attempts, rtt, pending.progress, param2
        )
        for callback in pending.callbacks:
            try:
                callback(outcome)
            except Exception:  # a caller's bug must not stop the intake thread
                _log.exception("command result callback failed")
        pending.future.set_result(outcome)
