"""UDP MAVLink endpoints for the ground station.

One plain UDP socket per link, read with ``recvfrom`` so every datagram's peer address is known
(mavutil's ``udpin`` cannot tell two vehicles on one port apart). Each datagram is split into
frames here and every frame is decoded by pymavlink's ``MAVLink.decode`` (CRC, payload unpack).
A datagram is parsed on its own: a truncated frame at its end is counted and dropped, never glued
to the next datagram, which may come from another peer.

MAVLink 1 frames are accepted (decoded and delivered like MAVLink 2 ones) and counted in
``LinkStats.mavlink1``. Garbage bytes, bad-CRC frames, truncated frames and unknown message ids
are counted and skipped; no input stops the intake.

With a fleet key (`UdpLink.enable_signing`, onboard/signing.py) every frame sent is signed and
every frame received must be signed with that key and newer than its stream's last: unsigned,
badly signed and replayed frames are dropped and counted in ``LinkStats.signing``, on the fast
path too. MAVLink 1 frames cannot be signed and are dropped then.
"""

from __future__ import annotations

import logging
import selectors
import socket
import struct
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.signing import FleetKey, SigningCounts, Verifier, enable_signing
from planner.errors import InputError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 14550
DEFAULT_URL = f"udpin:{DEFAULT_HOST}:{DEFAULT_PORT}"

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190, what QGC and MAVProxy use

# Bursts from hundreds of vehicles overflow the default ~208 KB receive buffer (see the facts note).
RECEIVE_BUFFER_BYTES = 8 * 1024 * 1024
MAX_DATAGRAM = 65535
# Datagrams read per link per wake-up before yielding to the other links and to timers.
BATCH_DATAGRAMS = 512

_V2_MAGIC = mavlink.PROTOCOL_MARKER_V2  # 0xFD
_V1_MAGIC = mavlink.PROTOCOL_MARKER_V1  # 0xFE
_V2_HEADER = 10
_V1_HEADER = 6
_CHECKSUM = 2
_SIGNATURE = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_IFLAG_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_UNKNOWN = mavlink.MAVLink_unknown
_x25crc = mavlink.x25crc  # uses fastcrc (a pymavlink dependency) when present

Peer = tuple[str, int]
log = logging.getLogger("modquad.signing")
# handler(link index, peer address, system id, component id, sequence number, message)
MessageHandler = Callable[[int, Peer, int, int, int, mavlink.MAVLink_message], None]
# fast handler(link index, peer, system id, component id, sequence, payload tuple in wire order)
FastHandler = Callable[[int, Peer, int, int, int, tuple[Any, ...]], None]


@dataclass(frozen=True)
class _FastPath:
    crc_extra: bytes  # one byte, appended to the CRC input
    unpacker: struct.Struct
    handler: FastHandler


@dataclass(frozen=True)
class LinkSpec:
    """Where a link listens: ``udpin:HOST:PORT`` (port 0 picks a free port)."""

    host: str
    port: int

    @property
    def url(self) -> str:
        return f"udpin:{self.host}:{self.port}"


def parse_link_url(url: str) -> LinkSpec:
    """Parse ``udpin:HOST:PORT``, ``udp:HOST:PORT`` or ``udpin:PORT`` (host 127.0.0.1)."""
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in ("udpin", "udp"):
        raise InputError(f"bad link URL {url!r}: expected udpin:HOST:PORT, e.g. {DEFAULT_URL}")
    host, sep, port_text = rest.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise InputError(f"bad link URL {url!r}: port must be a number 0-65535")
    if not host:
        raise InputError(f"bad link URL {url!r}: empty host")
    try:
        socket.inet_aton(host)
    except OSError:
        raise InputError(f"bad link URL {url!r}: host must be an IPv4 address") from None
    return LinkSpec(host=host, port=int(port_text))


@dataclass
class LinkStats:
    """What a link has seen; every rejected byte lands in one of these counters."""

    datagrams: int = 0
    bytes: int = 0
    messages: int = 0  # decoded frames delivered to the handler (known message ids)
    mavlink1: int = 0  # of which MAVLink 1 frames
    bad_frames: int = 0  # CRC or payload failed to decode
    truncated: int = 0  # a frame header promised more bytes than the datagram held
    garbage_bytes: int = 0  # bytes skipped while hunting for a frame start
    unknown_ids: int = 0  # CRC unverifiable: message id not in our dialect
    sent: int = 0
    send_errors: int = 0
    signing: SigningCounts = field(default_factory=SigningCounts)  # refusals with a key set
    signed_without_key: int = 0  # signed frames heard by a link without a key (not checked)


@dataclass
class UdpLink:
    """One UDP endpoint: receives from any number of peers, sends to a peer by address."""

    spec: LinkSpec
    index: int = 0
    receive_buffer: int = RECEIVE_BUFFER_BYTES
    stats: LinkStats = field(default_factory=LinkStats)

    def __post_init__(self) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.receive_buffer)
            self._sock.bind((self.spec.host, self.spec.port))
        except OSError as exc:
            self._sock.close()
            raise InputError(f"cannot listen on {self.spec.url}: {exc.strerror or exc}") from None
        self._sock.setblocking(False)
        self._address: Peer = self._sock.getsockname()
        # Decoder and encoder: decode() keeps no stream state; the encoder owns our sequence.
        self.mav = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self._decoder = mavlink.MAVLink(None)
        self._verifier: Verifier | None = None
        self._send_lock = threading.Lock()
        self._fast: dict[int, _FastPath] = {}
        # Raw-frame hooks (link index, packet), e.g. the tlog: every accepted frame, every send.
        self.on_received: Callable[[int, bytes], None] | None = None
        self.on_sent: Callable[[int, bytes], None] | None = None

    def add_fast_path(
        self, message_type: type[mavlink.MAVLink_message], handler: FastHandler
    ) -> None:
        """Deliver MAVLink 2 frames of this type to ``handler`` as the unpacked payload tuple, in
        wire order (``message_type.ordered_fieldnames``), instead of a message object.

        The CRC (with CRC-extra) is checked and truncated payloads are zero-filled exactly as
        pymavlink's decode does; only the message object is not built, which is most of the
        decode cost. Meant for the few telemetry messages that arrive at 10 Hz per vehicle.
        """
        self._fast[message_type.id] = _FastPath(
            bytes([message_type.crc_extra]), message_type.unpacker, handler
        )

    def enable_signing(self, key: FleetKey) -> None:
        """Sign what this link sends; accept only frames signed with `key` (see module doc)."""
        name = f"gcs link {self.url}"
        link_id = self.index + 1
        enable_signing(self.mav, key, self.stats.signing, link_id, name)
        self._verifier = enable_signing(self._decoder, key, self.stats.signing, link_id, name)

    @property
    def signing(self) -> Verifier | None:
        """The signature check of incoming frames, None when the link is unsigned."""
        return self._verifier

    @property
    def address(self) -> Peer:
        """The bound (host, port); with port 0 in the URL, the port the OS picked."""
        return self._address

    @property
    def url(self) -> str:
        host, port = self.address
        return f"udpin:{host}:{port}"

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()

    # -- receiving -------------------------------------------------------------------------

    def read_available(self, handler: MessageHandler, limit: int = BATCH_DATAGRAMS) -> int:
        """Read up to ``limit`` queued datagrams without blocking; returns how many were read."""
        recvfrom = self._sock.recvfrom
        stats = self.stats
        count = 0
        while count < limit:
            try:
                data, peer = recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on a UDP socket
                continue
            count += 1
            stats.bytes += len(data)
            self.parse_datagram(data, peer, handler)
        stats.datagrams += count
        return count

    def parse_datagram(self, data: bytes, peer: Peer, handler: MessageHandler) -> None:
        """Split one datagram into frames, decode each and hand it over.

        After a bad or truncated frame, parsing resumes at the next start byte after that
        frame's first byte (its length byte may be the corrupt one); failures met while
        resynchronising inside the same corrupt region are not counted again.
        """
        stats = self.stats
        decode = self._decoder.decode
        verifier = self._verifier
        fast_paths = self._fast
        on_received = self.on_received
        end = len(data)
        i = 0
        resyncing = False
        while i < end:
            magic = data[i]
            if magic == _V2_MAGIC:
                header, length = _V2_HEADER, _V2_HEADER + _CHECKSUM
            elif magic == _V1_MAGIC:
                header, length = _V1_HEADER, _V1_HEADER + _CHECKSUM
            else:
                i = self._skip_garbage(data, i, counted=not resyncing)
                continue
            if i + header <= end:
                length += data[i + 1]
                if magic == _V2_MAGIC and data[i + 2] & _IFLAG_SIGNED:
                    length += _SIGNATURE
                    if verifier is None:
                        self._signed_without_key()
            if i + header > end or i + length > end:
                if not resyncing:
                    stats.truncated += 1
                resyncing = True
                i = self._skip_garbage(data, i + 1, counted=False)
                continue
            if magic == _V2_MAGIC and fast_paths:
                fast = fast_paths.get(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
                if fast is not None:
                    if self._fast_frame(data, i, length, peer, fast):
                        i += length
                        resyncing = False
                    else:
                        if not resyncing:
                            stats.bad_frames += 1
                        resyncing = True
                        i = self._skip_garbage(data, i + 1, counted=False)
                    continue
            frame = bytearray(data[i : i + length])
            refused = verifier.counts.rejected if verifier is not None else 0
            try:
                msg = decode(frame)
            except Exception:  # pymavlink raises more than MAVError on hostile bytes
                if verifier is not None and verifier.counts.rejected != refused:
                    i += length  # a whole frame, only not signed with our key: skip it
                    resyncing = False
                    continue
                if not resyncing:
                    stats.bad_frames += 1
                resyncing = True
                i = self._skip_garbage(data, i + 1, counted=False)
                continue
            i += length
            resyncing = False
            if type(msg) is _UNKNOWN:  # id outside our dialect: its CRC cannot be checked
                stats.unknown_ids += 1
                continue
            stats.messages += 1
            if on_received is not None:
                on_received(self.index, frame)
            if magic == _V2_MAGIC:
                handler(self.index, peer, frame[5], frame[6], frame[4], msg)
            else:
                stats.mavlink1 += 1
                handler(self.index, peer, frame[3], frame[4], frame[2], msg)

    def _fast_frame(self, data: bytes, i: int, length: int, peer: Peer, fast: _FastPath) -> bool:
        """Check and deliver one fast-path frame at ``data[i:i+length]``; False if corrupt."""
        payload_len = data[i + 1]
        crc_at = i + _V2_HEADER + payload_len
        crc = _x25crc(data[i + 1 : crc_at] + fast.crc_extra).crc
        if crc != data[crc_at] | data[crc_at + 1] << 8:
            return False
        verifier = self._verifier
        if verifier is not None and not verifier.verify_frame(data[i : i + length]):
            return True  # a sound frame, refused (and counted) by signing: skip it
        payload = data[i + _V2_HEADER : crc_at]
        size = fast.unpacker.size
        if payload_len < size:  # MAVLink 2 strips trailing zero bytes
            payload += bytes(size - payload_len)
        elif payload_len > size:  # extension fields newer than our dialect
            payload = payload[:size]
        self.stats.messages += 1
        if self.on_received is not None:
            self.on_received(self.index, data[i : i + length])
        fast.handler(
            self.index, peer, data[i + 5], data[i + 6], data[i + 4], fast.unpacker.unpack(payload)
        )
        return True

    def _signed_without_key(self) -> None:
        """Signing vehicles ignore an unsigned ground station: say so once per link."""
        self.stats.signed_without_key += 1
        if self.stats.signed_without_key == 1:
            log.warning(
                "%s: the vehicles sign their packets but no --key was given: "
                "they will ignore our commands",
                self.url,
            )

    def _skip_garbage(self, data: bytes, start: int, counted: bool = True) -> int:
        """Index of the next possible frame start at or after ``start`` (or the end)."""
        candidates = [p for p in (data.find(b"\xfd", start), data.find(b"\xfe", start)) if p >= 0]
        nxt = min(candidates) if candidates else len(data)
        if counted:
            self.stats.garbage_bytes += nxt - start
        return nxt

    # -- sending ---------------------------------------------------------------------------

    def send(self, peer: Peer, msg: mavlink.MAVLink_message) -> bytes:
        """Encode ``msg`` as MAVLink 2 from the ground station (signed when a key is set) and
        send it to ``peer``."""
        with self._send_lock:
            buf = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
            try:
                self._sock.sendto(buf, peer)
                self.stats.sent += 1
            except OSError:
                self.stats.send_errors += 1
        if self.on_sent is not None:
            self.on_sent(self.index, buf)
        return buf


class LinkHub:
    """Any number of links read by one intake thread through one selector."""

    def __init__(self, links: Sequence[UdpLink]) -> None:
        self.links = list(links)
        self._selector = selectors.DefaultSelector()
        for link in self.links:
            self._selector.register(link, selectors.EVENT_READ, link)

    @classmethod
    def open(cls, urls: Sequence[str], receive_buffer: int = RECEIVE_BUFFER_BYTES) -> LinkHub:
        """Open one link per URL; a bad URL or busy port raises InputError before any traffic."""
        specs = [parse_link_url(url) for url in urls]
        links: list[UdpLink] = []
        try:
            for index, spec in enumerate(specs):
                links.append(UdpLink(spec, index=index, receive_buffer=receive_buffer))
        except InputError:
            for link in links:
                link.close()
            raise
        return cls(links)

    def poll(self, timeout: float, handler: MessageHandler) -> int:
        """Wait up to ``timeout`` seconds for traffic, then drain what is queued."""
        count = 0
        for key, _ in self._selector.select(timeout):
            count += key.data.read_available(handler)
        return count

    def send(self, link: int, peer: Peer, msg: mavlink.MAVLink_message) -> bytes:
        return self.links[link].send(peer, msg)

    def enable_signing(self, key: FleetKey) -> None:
        """Every link signs with `key` and refuses what is not signed with it."""
        for link in self.links:
            link.enable_signing(key)

    def signing_counts(self) -> SigningCounts:
        """Refusals summed over the links (all zero when unsigned)."""
        total = SigningCounts()
        for link in self.links:
            c = link.stats.signing
            total.accepted += c.accepted
            total.unsigned += c.unsigned
            total.bad_signature += c.bad_signature
            total.replayed += c.replayed
        return total

    def close(self) -> None:
        self._selector.close()
        for link in self.links:
            link.close()

    def __enter__(self) -> LinkHub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
