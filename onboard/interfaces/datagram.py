"""The one per-datagram MAVLink parser: the ground station's links (gcs/link.py), the agent's
link (onboard/gcs_link.py) and the simulator's vehicle links (sitl_mock/links.py) all use it.

A UDP datagram is parsed on its own: split into frames here, each decoded by pymavlink's
``MAVLink.decode`` (CRC with CRC-extra, signature, payload unpack). A truncated frame at its
end is counted and dropped, never glued to the next datagram, which may come from another peer
(mavutil's stream parsing lost ~49 of 50 commands that each followed a 5-byte garbage datagram).
After a bad or truncated frame, parsing resumes at the next start byte after that frame's first
byte (its length byte may be the corrupt one); failures met while resynchronising inside the
same corrupt region are not counted again. Garbage bytes, bad-CRC frames, frames with unknown
incompatibility flags, truncated frames and unknown message ids are counted (`ParseStats`) and
skipped; no input stops the parser.

MAVLink 1 frames are decoded and delivered unless the parser refuses them (`mavlink1=False`);
either way they are counted. With signing on the decoder (onboard/interfaces/signing.py
`enable_signing`, `DatagramParser.verifier`) every frame must be signed with the key for the
link's own link id and be fresh: refusals (unsigned, bad signature, replayed, wrong link, clock
behind) are counted in `ParseStats.signing`, not as corruption, and the refused frame is
skipped whole; MAVLink 1 frames cannot be signed.

A fast path (`add_fast_path`) hands the few high-rate telemetry messages over as payload tuples
in wire order, the CRC checked but no message object built (most of the decode cost): the
ground station's intake handles 1,000 vehicles with it (benchmarks/gcs.py).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.signing import SigningCounts, Verifier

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
# handler(link index, peer address, system id, component id, sequence number, message)
MessageHandler = Callable[[int, Peer, int, int, int, mavlink.MAVLink_message], None]
# fast handler(link index, peer, system id, component id, sequence, payload tuple in wire order)
FastHandler = Callable[[int, Peer, int, int, int, tuple[Any, ...]], None]


@dataclass
class ParseStats:
    """What a parser has seen; every rejected byte lands in one of these counters."""

    messages: int = 0  # decoded frames delivered to the handler (known message ids)
    mavlink1: int = 0  # MAVLink 1 frames (delivered, or refused with mavlink1=False)
    bad_frames: int = 0  # CRC, incompatibility flags or payload failed to decode
    truncated: int = 0  # a frame header promised more bytes than the datagram held
    garbage_bytes: int = 0  # bytes skipped while hunting for a frame start
    unknown_ids: int = 0  # CRC unverifiable: message id not in our dialect
    signing: SigningCounts = field(default_factory=SigningCounts)  # refusals with a key set
    signed_without_key: int = 0  # signed frames heard without a key (not checked)


@dataclass(frozen=True)
class _FastPath:
    crc_extra: bytes  # one byte, appended to the CRC input
    unpacker: struct.Struct
    handler: FastHandler


class DatagramParser:
    """Parses datagrams into frames for one link.

    `decoder`: the pymavlink MAVLink object that decodes (and checks signatures, once signing
    is enabled on it); it keeps no stream state, so it may be the link's encoder too. `index`
    is handed to the handler first (the ground station's many links share one handler).
    `on_received(index, frame)` sees every frame delivered; `on_signed_without_key()` is called
    for each signed frame heard while no key is set."""

    def __init__(
        self,
        decoder: Any = None,
        stats: ParseStats | None = None,
        *,
        index: int = 0,
        mavlink1: bool = True,
    ) -> None:
        self.decoder = decoder if decoder is not None else mavlink.MAVLink(None)
        self.stats = stats if stats is not None else ParseStats()
        self.index = index
        self.mavlink1 = mavlink1
        self.verifier: Verifier | None = None
        self.on_received: Callable[[int, bytes], None] | None = None
        self.on_signed_without_key: Callable[[], None] | None = None
        self._fast: dict[int, _FastPath] = {}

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

    def messages(self, data: bytes, peer: Peer = ("", 0)) -> list[mavlink.MAVLink_message]:
        """The messages of one datagram, as a list (for links that handle them in a batch)."""
        found: list[mavlink.MAVLink_message] = []
        self.parse(data, peer, lambda _i, _p, _s, _c, _q, msg: found.append(msg))
        return found

    def parse(self, data: bytes, peer: Peer, handler: MessageHandler) -> None:
        """Split one datagram into frames, decode each and hand it over (see module doc)."""
        stats = self.stats
        decode = self.decoder.decode
        verifier = self.verifier
        fast_paths = self._fast
        on_received = self.on_received
        index = self.index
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
            flags_ok = True
            if i + header <= end:
                length += data[i + 1]
                if magic == _V2_MAGIC:
                    flags = data[i + 2]
                    flags_ok = not flags & ~_IFLAG_SIGNED  # unknown flags: cannot be read
                    if flags & _IFLAG_SIGNED:
                        length += _SIGNATURE
                        if verifier is None:
                            self._signed_without_key()
            if i + header > end or i + length > end:
                if not resyncing:
                    stats.truncated += 1
                resyncing = True
                i = self._skip_garbage(data, i + 1, counted=False)
                continue
            if not flags_ok:
                if not resyncing:
                    stats.bad_frames += 1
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
            if magic == _V2_MAGIC:
                stats.messages += 1
                if on_received is not None:
                    on_received(index, frame)
                handler(index, peer, frame[5], frame[6], frame[4], msg)
                continue
            stats.mavlink1 += 1
            if not self.mavlink1:
                continue
            stats.messages += 1
            if on_received is not None:
                on_received(index, frame)
            handler(index, peer, frame[3], frame[4], frame[2], msg)

    def _fast_frame(self, data: bytes, i: int, length: int, peer: Peer, fast: _FastPath) -> bool:
        """Check and deliver one fast-path frame at ``data[i:i+length]``; False if corrupt."""
        payload_len = data[i + 1]
        crc_at = i + _V2_HEADER + payload_len
        crc = _x25crc(data[i + 1 : crc_at] + fast.crc_extra).crc
        if crc != data[crc_at] | data[crc_at + 1] << 8:
            return False
        verifier = self.verifier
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
        self.stats.signed_without_key += 1
        if self.on_signed_without_key is not None:
            self.on_signed_without_key()

    def _skip_garbage(self, data: bytes, start: int, counted: bool = True) -> int:
        """Index of the next possible frame start at or after ``start`` (or the end)."""
        candidates = [p for p in (data.find(b"\xfd", start), data.find(b"\xfe", start)) if p >= 0]
        nxt = min(candidates) if candidates else len(data)
        if counted:
            self.stats.garbage_bytes += nxt - start
        return nxt
