"""The agent's MAVLink component toward the ground station (pymavlink).

The agent is component MAV_COMP_ID_ONBOARD_COMPUTER (191) of its vehicle's system (system id =
module id). It receives its phased mission through the standard mission protocol (upload,
download, clear), the barrier's "start phase k" (MAV_CMD_DO_SET_MISSION_CURRENT or
MISSION_SET_CURRENT) and the hold / land / abort commands, and reports its progress. What the
messages mean is defined in onboard/interfaces/phases.py and docs/PROTOCOL.md; this module only moves them.

With a fleet key (onboard/interfaces/signing.py) everything sent is signed and every frame not
signed with that key for this link (unsigned, badly signed, replayed, signed for another
ground-station link) is dropped before it is looked at; the refusals are counted
(`signing_counts`), logged, reported to the ground station as a STATUSTEXT at most every
REPORT_EVERY_S, and logged once more at close. The signing link id is the ground-station link
number + 1 (`link_number`, 0: the ground station's first --link); the signing time is the
process's (`SigningClock.for_key`: stored beside the key file, shared by hosted agents).

Single-threaded: the owner calls `poll()` when the socket (`fileno()`) is readable, every
~50 ms while `timers_pending` (an upload's re-requests) and about once a second otherwise (the
rate-limited refusal reports); the sockets never block.
"""

from __future__ import annotations

import ipaddress
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

os.environ.setdefault("MAVLINK20", "1")  # before mavutil picks its dialect: speak MAVLink 2

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.datagram import DatagramParser, ParseStats
from onboard.interfaces.enums import AGENT_COMPONENT
from onboard.interfaces.phases import (
    DOCK_ERR_NAME,
    DOCK_STATE_NAME,
    DOCK_TRY_NAME,
    DOCK_YAW_NAME,
    LATCH_NAMES,
    MISSION_TYPE,
    MissionItemFields,
    ModeWord,
    Phase,
    PhaseItemError,
    decode_item,
)
from onboard.interfaces.signing import (
    REPORT_EVERY_S,
    FleetKey,
    SigningClock,
    SigningCounts,
    Verifier,
    enable_signing,
)

MAX_ITEMS = 200  # seq must fit the 8 bits it has in the HEARTBEAT mode word
REQUEST_RETRY_S = 0.25  # re-request a missing item this often (PX4 does the same)
REQUEST_RETRIES = 12  # then give the upload up (3 s of silence)
STATUSTEXT_CHUNK = 50
COMMAND_REPEAT_S = 10.0  # a resent command is a duplicate this long (the GCS resends for 6 s)


class LinkUrlError(ValueError):
    """A --gcs URL we cannot use."""


def parse_gcs_url(url: str) -> str:
    """Validate `udpout:IP:PORT` / `udpin:IP:PORT` and return the pymavlink device string."""
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in ("udpout", "udpin"):
        raise LinkUrlError(
            f"--gcs {url!r}: expected udpout:IP:PORT (send to the ground station) or udpin:IP:PORT"
        )
    rest = rest.removeprefix("//")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise LinkUrlError(f"--gcs {url!r}: expected {scheme}:IP:PORT")
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        raise LinkUrlError(f"--gcs {url!r}: {host!r} is not an IPv4 address") from None
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise LinkUrlError(f"--gcs {url!r}: port must be 1..65535")
    return f"{scheme}:{host}:{int(port_text)}"


def _bind_toward(sock: socket.socket, destination: tuple[str, int]) -> None:
    """Bind an unbound UDP socket to the one local address that routes to `destination`
    (127.0.0.1 for a ground station on loopback). Left unbound, the first send would bind it to
    0.0.0.0, and the agent would listen on every interface of the vehicle."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.connect(destination)  # UDP connect sends nothing: it only picks the route
        local = probe.getsockname()[0]
    sock.bind((local, 0))


class AgentHandler(Protocol):
    """What the agent decides; the link only carries the question and the answer."""

    def accept_mission(self, phases: list[Phase]) -> str | None:
        """Take a new mission; None if accepted, else why not (one line)."""

    def clear_mission(self) -> str | None: ...

    def start_phase(self, seq: int) -> tuple[int, str | None]:
        """The barrier: start phase `seq`. Returns (MAV_RESULT, reason for a refusal)."""

    def command(self, command: int, params: tuple[float, ...]) -> tuple[int, str | None]:
        """hold / continue / land / abort. Returns (MAV_RESULT, reason for a refusal)."""


@dataclass
class _Upload:
    peer: tuple[int, int]
    count: int
    items: list[MissionItemFields] = field(default_factory=list)
    phases: list[Phase] = field(default_factory=list)
    last_request: float = 0.0
    retries: int = 0

    @property
    def expected(self) -> int:
        return len(self.items)


class GcsLink:
    """MAVLink component 191 of system `system_id`, talking to the ground station."""

    def __init__(
        self,
        device: str,
        system_id: int,
        handler: AgentHandler,
        clock: Callable[[], float] = time.monotonic,
        key: FleetKey | None = None,
        signing_clock: SigningClock | None = None,
        link_number: int = 0,
    ) -> None:
        self.system_id = system_id
        self.handler = handler
        self.clock = clock
        self.conn: Any = mavutil.mavlink_connection(
            device, source_system=system_id, source_component=AGENT_COMPONENT, dialect="common"
        )
        if device.startswith("udpout:"):
            _bind_toward(self.conn.port, self.conn.destination_addr)
        self.mav: Any = self.conn.mav
        self.signing_counts = SigningCounts()
        self._verifier: Verifier | None = None
        if key is not None:
            name = f"agent {system_id} gcs link"
            if signing_clock is None:
                signing_clock = SigningClock.for_key(key)
            link_id = link_number + 1
            self._verifier = enable_signing(
                self.mav, key, self.signing_counts, link_id, name, signing_clock
            )
        # Each datagram on its own (the stack's one parser): a truncated or garbage frame at its
        # end is dropped, not left to swallow the next datagram's valid frames (mavutil's stream
        # parsing lost ~49 of 50 commands that each followed a 5-byte garbage datagram).
        self._parser = DatagramParser(self.mav, ParseStats(signing=self.signing_counts))
        self._parser.verifier = self._verifier
        self._signing_reported = -float("inf")
        self.items: list[MissionItemFields] = []  # the accepted mission, verbatim, for download
        self._upload: _Upload | None = None
        self._boot = clock()
        self._text_id = 0
        self._last_command: tuple[Any, int, float] | None = None  # (sender+command, result, t)
        self.errors = 0  # messages whose handling raised (a bug: logged, then ignored)

    def fileno(self) -> int:
        """The socket to watch for readability (then call `poll`)."""
        return self.conn.port.fileno()

    @property
    def timers_pending(self) -> bool:
        """Whether `poll` has a retry due soon (an upload in progress re-requests every
        REQUEST_RETRY_S): the caller then polls at least that often; otherwise only readable
        datagrams (and a slow tick for the rate-limited refusal reports) need a poll."""
        return self._upload is not None

    # ------------------------------------------------------------------ receive

    def poll(self, max_datagrams: int = 200) -> None:
        """Handle every message waiting on the socket, then any due retry."""
        for _ in range(max_datagrams):
            data = self.conn.recv()  # one datagram ("" when none); udpin: remembers the sender
            if not data:
                break
            for msg in self._parser.messages(data):
                try:
                    # Parsing bypasses mavutil's recv_msg: run its hooks as it would (the
                    # lost-ground-station failsafe listens there).
                    for hook in self.conn.message_hooks:
                        hook(self.conn, msg)
                    self._handle(msg)
                except Exception as error:  # one hostile message must never make us deaf
                    self.errors += 1
                    print(f"modquad-agent: message ignored: {error!r}", file=sys.stderr, flush=True)
        self._retry_upload()
        self._report_refusals()

    def _report_refusals(self) -> None:
        """Tell the ground station what signing refused (first time at once, then rate-limited)."""
        if self._verifier is None or self.clock() - self._signing_reported < REPORT_EVERY_S:
            return
        report = self._verifier.take_report()
        if report is not None:
            self._signing_reported = self.clock()
            self.statustext(report, mavlink.MAV_SEVERITY_WARNING)

    def _for_us(self, msg: Any) -> bool:
        return (
            getattr(msg, "target_system", None) == self.system_id
            and getattr(msg, "target_component", None) == AGENT_COMPONENT
        )

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA" or not self._for_us(msg):
            return
        if getattr(msg, "mission_type", MISSION_TYPE) != MISSION_TYPE and kind.startswith(
            "MISSION_"
        ):
            self._mission_ack(msg, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        handler = self._HANDLERS.get(kind)
        if handler is not None:
            handler(self, msg)

    def _peer(self, msg: Any) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    # -- upload

    def _on_count(self, msg: Any) -> None:
        if msg.count == 0:
            self._on_clear(msg)
            return
        if msg.count > MAX_ITEMS:
            self._reject(msg, mavlink.MAV_MISSION_NO_SPACE, f"mission of {msg.count} > {MAX_ITEMS}")
            return
        upload = self._upload
        if upload is not None and upload.peer == self._peer(msg) and upload.count == msg.count:
            self._request_next()  # a resent COUNT (our request was late or lost): go on
            return
        self._upload = _Upload(self._peer(msg), msg.count)
        self._request_next()

    def _on_item_int(self, msg: Any) -> None:
        upload = self._upload
        if upload is None or self._peer(msg) != upload.peer:
            if msg.seq == len(self.items) - 1 and self.items:
                self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)  # our final ACK was lost
            else:  # we gave this transfer up and that ACK was lost: say so again
                self._mission_ack(msg, mavlink.MAV_MISSION_OPERATION_CANCELLED)
            return
        if msg.seq < upload.expected:
            return  # a late duplicate (we re-request every 0.25 s, a lossy link may be slower)
        if msg.seq != upload.expected:
            self._upload = None
            self._reject(
                msg,
                mavlink.MAV_MISSION_INVALID_SEQUENCE,
                f"item seq {msg.seq} out of order (expected {upload.expected})",
            )
            return
        item = MissionItemFields.from_message(msg)
        try:
            phase = decode_item(item)
        except PhaseItemError as exc:
            self._upload = None
            self._reject(msg, exc.result, f"item {msg.seq}: {exc}")
            return
        upload.items.append(item)
        upload.phases.append(phase)
        upload.retries = 0
        if upload.expected < upload.count:
            self._request_next()
            return
        self._upload = None
        reason = self.handler.accept_mission(upload.phases)
        if reason is not None:
            self._reject(msg, mavlink.MAV_MISSION_DENIED, reason)
            return
        self.items = upload.items
        self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)

    def _on_item_float(self, msg: Any) -> None:
        if self._upload is not None:
            self._upload = None
            self._reject(msg, mavlink.MAV_MISSION_UNSUPPORTED, "send MISSION_ITEM_INT items")

    def _request_next(self) -> None:
        upload = self._upload
        assert upload is not None
        upload.last_request = self.clock()
        self.mav.mission_request_int_send(*upload.peer, upload.expected, MISSION_TYPE)

    def _retry_upload(self) -> None:
        upload = self._upload
        if upload is None or self.clock() - upload.last_request < REQUEST_RETRY_S:
            return
        upload.retries += 1
        if upload.retries > REQUEST_RETRIES:
            self._upload = None
            self.statustext(
                f"mission upload timed out waiting for item {upload.expected}",
                mavlink.MAV_SEVERITY_WARNING,
            )
            self.mav.mission_ack_send(
                *upload.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED, MISSION_TYPE
            )
            return
        self._request_next()

    # -- download, clear, set current

    def _on_request_list(self, msg: Any) -> None:
        self.mav.mission_count_send(*self._peer(msg), len(self.items), MISSION_TYPE)

    def _on_request(self, msg: Any) -> None:
        if not 0 <= msg.seq < len(self.items):
            self._reject(
                msg,
                mavlink.MAV_MISSION_INVALID_SEQUENCE,
                f"no item {msg.seq} (mission has {len(self.items)})",
            )
            return
        item = self.items[msg.seq]
        self.mav.send(item.to_message(*self._peer(msg), msg.seq))

    def _on_clear(self, msg: Any) -> None:
        self._upload = None
        reason = self.handler.clear_mission()
        if reason is not None:
            self._reject(msg, mavlink.MAV_MISSION_DENIED, reason)
            return
        self.items = []
        self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)

    def _on_set_current(self, msg: Any) -> None:
        _result, reason = self.handler.start_phase(msg.seq)
        if reason:
            self.statustext(reason, mavlink.MAV_SEVERITY_WARNING)

    def _on_command_long(self, msg: Any) -> None:
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        # A resend (confirmation > 0) of the command just run means its ACK was lost: answer
        # again, do not run it twice (a second abort would restart the hold before landing).
        key = (self._peer(msg), msg.command, params)
        last = self._last_command
        repeat = last is not None and last[0] == key and self.clock() - last[2] < COMMAND_REPEAT_S
        if msg.confirmation > 0 and last is not None and repeat:
            self.mav.command_ack_send(msg.command, last[1], 0, 0, *self._peer(msg))
            return
        if msg.command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = params[0]
            if not math.isfinite(seq) or seq != int(seq):  # int(NaN) would raise
                result, reason = mavlink.MAV_RESULT_DENIED, f"start: seq {seq:g} not an integer"
            else:
                result, reason = self.handler.start_phase(int(seq))
        else:
            result, reason = self.handler.command(msg.command, params)
        self._last_command = (key, result, self.clock())
        self.mav.command_ack_send(msg.command, result, 0, 0, *self._peer(msg))
        if reason:
            self.statustext(reason, mavlink.MAV_SEVERITY_WARNING)

    _HANDLERS: ClassVar[dict[str, Callable[[GcsLink, Any], None]]] = {
        "MISSION_COUNT": _on_count,
        "MISSION_ITEM_INT": _on_item_int,
        "MISSION_ITEM": _on_item_float,
        "MISSION_REQUEST_LIST": _on_request_list,
        "MISSION_REQUEST_INT": _on_request,
        "MISSION_REQUEST": _on_request,
        "MISSION_CLEAR_ALL": _on_clear,
        "MISSION_SET_CURRENT": _on_set_current,
        "COMMAND_LONG": _on_command_long,
    }

    def _mission_ack(self, msg: Any, result: int) -> None:
        self.mav.mission_ack_send(*self._peer(msg), result, MISSION_TYPE)

    def _reject(self, msg: Any, result: int, reason: str) -> None:
        """MISSION_ACK with an error, and a STATUSTEXT saying why."""
        self._mission_ack(msg, result)
        self.statustext(f"mission rejected: {reason}", mavlink.MAV_SEVERITY_ERROR)

    # ------------------------------------------------------------------ send

    def time_boot_ms(self) -> int:
        return int((self.clock() - self._boot) * 1000) & 0xFFFFFFFF

    def send_heartbeat(self, word: ModeWord, system_status: int) -> None:
        self.mav.heartbeat_send(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink.MAV_AUTOPILOT_INVALID,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            word.encode(),
            system_status,
        )

    def send_progress(self, seq: int, total: int, mission_state: int) -> None:
        self.mav.mission_current_send(seq, total, mission_state, 0)

    def send_item_reached(self, seq: int) -> None:
        self.mav.mission_item_reached_send(seq)

    def send_dock(
        self,
        state: int,
        attempts: int,
        error: tuple[float, float, float] | None,
        yaw_deg: float | None,
    ) -> None:
        t = self.time_boot_ms()
        self.mav.named_value_int_send(t, DOCK_STATE_NAME.encode(), state)
        self.mav.named_value_int_send(t, DOCK_TRY_NAME.encode(), attempts)
        if error is not None:
            self.mav.debug_vect_send(DOCK_ERR_NAME.encode(), t * 1000, *error)
        if yaw_deg is not None:
            self.mav.named_value_float_send(t, DOCK_YAW_NAME.encode(), yaw_deg)

    def send_latches(self, latches: Mapping[str, int]) -> None:
        """Every face's latch, by face name: the module latched there, 0 when open."""
        t = self.time_boot_ms()
        for face, name in LATCH_NAMES.items():
            self.mav.named_value_int_send(t, name.encode(), latches.get(face.value, 0))

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """One STATUSTEXT, or MAVLink 2 chunks (id != 0) when longer than 50 characters."""
        data = text.encode("utf-8", "replace")
        if len(data) <= STATUSTEXT_CHUNK:
            self.mav.statustext_send(severity, data, 0, 0)
            return
        self._text_id = self._text_id % 0xFFFF + 1
        chunks = [data[i : i + STATUSTEXT_CHUNK] for i in range(0, len(data), STATUSTEXT_CHUNK)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK:
            chunks.append(b"")  # an exact multiple needs an empty chunk to say "the end"
        for n, chunk in enumerate(chunks):
            self.mav.statustext_send(severity, chunk, self._text_id, n)

    def close(self) -> None:
        if self._verifier is not None:
            counts = self._verifier.counts
            if counts.rejected or counts.unsent:  # the totals, at exit
                name = self._verifier.name
                print(f"modquad-agent: {name}: {counts.describe()}", file=sys.stderr, flush=True)
            self._verifier.clock.close()
        self.conn.close()
