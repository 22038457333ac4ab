"""MAVLink telemetry logs (.tlog) written the way MAVProxy writes them, and the links beside them.

Each record is an 8-byte big-endian timestamp (microseconds since the Unix epoch) followed by the
raw MAVLink packet, nothing else, so ``mavlogdump.py``, ``mavutil.mavlink_connection(path)``,
MAVProxy and QGroundControl read it. The timestamp's two low bits are MAVProxy's direction mark
(mavutil reads them back as ``_link``): 0 for a packet received, 3 for one we sent; that shifts a
time by at most 3 µs. They do not name the link (two bits cannot, with four links or more):
the sidecar file ``PATH.links`` does, one entry per record (``links_path``, ``read_tlog``).
Received and sent packets go to the same file, in the order they were handled.

Signed frames are logged with their 6-byte signature zeroed: the signed flag, the link id and
the signing timestamp stay (which frames were signed, and when), but no logged frame is one a
receiver holding the key would accept, so a log folder is no corpus to replay (docs/SECURITY.md).
"""

from __future__ import annotations

import os
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from pymavlink.dialects.v20 import common as mavlink

_TIMESTAMP = struct.Struct(">Q")
SENT_LINK_BITS = 3  # MAVProxy's mark for packets it sent
RECEIVED_LINK_BITS = 0
FLUSH_INTERVAL_S = 1.0

# The sidecar: this magic, then per tlog record its offset in the tlog, link and direction.
LINKS_MAGIC = b"MQLINKS1"
_LINK_ENTRY = struct.Struct(">QHB")
MAX_LINK = 0xFFFF

_V2_MAGIC = mavlink.PROTOCOL_MARKER_V2
_V1_MAGIC = mavlink.PROTOCOL_MARKER_V1
_V2_FRAME_OVERHEAD = mavlink.HEADER_LEN_V2 + 2  # header, then the payload, then the CRC
_V1_FRAME_OVERHEAD = mavlink.HEADER_LEN_V1 + 2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIGNATURE_BLOCK = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # link id, 6-byte timestamp, signature
SIGNATURE_BYTES = 6
_NO_SIGNATURE = bytes(SIGNATURE_BYTES)


def links_path(tlog: str | Path) -> Path:
    """The sidecar naming the link of each record of the tlog at `tlog`."""
    return Path(f"{tlog}.links")


def without_signature(packet: bytes | bytearray) -> bytes | bytearray:
    """`packet` with its signature zeroed if it is a signed MAVLink 2 frame, else unchanged."""
    size = len(packet)
    if (
        size > 2
        and packet[2] & _SIGNED
        and packet[0] == _V2_MAGIC
        and size == _V2_FRAME_OVERHEAD + packet[1] + _SIGNATURE_BLOCK
    ):
        return packet[: size - SIGNATURE_BYTES] + _NO_SIGNATURE
    return packet


class TlogWriter:
    """Appends records to the tlog and their links to its sidecar; thread-safe (the intake thread
    logs received, callers log sent)."""

    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._file: BinaryIO = open(self.path, "ab")  # noqa: SIM115 - closed by close()
        try:
            self._links: BinaryIO = open(links_path(self.path), "ab")  # noqa: SIM115
        except BaseException:
            self._file.close()
            raise
        if os.fstat(self._links.fileno()).st_size == 0:
            self._links.write(LINKS_MAGIC)
        # Offsets in the sidecar are where each record starts in the tlog, appends included.
        self._offset = os.fstat(self._file.fileno()).st_size
        self._clock = clock
        self._lock = threading.Lock()
        self._last_flush = 0.0
        self.records = 0

    def write(
        self, link: int, packet: bytes | bytearray, t: float | None = None, sent: bool = False
    ) -> None:
        """Log one raw MAVLink packet heard on (`sent`: sent on) ``link``."""
        if not 0 <= link <= MAX_LINK:
            raise ValueError(f"link {link}: the tlog's sidecar holds links 0..{MAX_LINK}")
        mark = SENT_LINK_BITS if sent else RECEIVED_LINK_BITS
        stamp = int((self._clock() if t is None else t) * 1e6) & ~3 | mark
        record = _TIMESTAMP.pack(stamp) + without_signature(packet)
        with self._lock:
            offset = self._offset
            self._offset = offset + len(record)
            self._file.write(record)
            self._links.write(_LINK_ENTRY.pack(offset, link, sent))
            self.records += 1

    def write_sent(self, link: int, packet: bytes | bytearray) -> None:
        """Log one packet we sent on ``link``, marked as MAVProxy marks its own."""
        self.write(link, packet, sent=True)

    def flush(self) -> None:
        with self._lock:
            self._file.flush()
            self._links.flush()

    def maybe_flush(self, now: float) -> None:
        """Flush at most once per FLUSH_INTERVAL_S (call from a periodic tick)."""
        if now - self._last_flush >= FLUSH_INTERVAL_S:
            self._last_flush = now
            self.flush()

    def close(self) -> None:
        with self._lock:
            for file in (self._file, self._links):
                if not file.closed:
                    file.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------ reading back


@dataclass(frozen=True)
class TlogRecord:
    offset: int  # where the record starts in the tlog
    t: float  # Unix seconds (the direction mark cleared)
    packet: bytes  # the raw frame, signature zeroed
    link: int | None  # None: no sidecar entry (a tlog another program wrote)
    sent: bool  # we sent it (the timestamp's MAVProxy mark)


def read_links(tlog: str | Path) -> Iterator[tuple[int, int]]:
    """(record offset, link) for each entry of the tlog's sidecar, in order (none if it has no
    sidecar). A torn last entry is ignored; a file that is not a sidecar is a ValueError."""
    try:
        file = open(links_path(tlog), "rb")  # noqa: SIM115 - closed below, also when abandoned
    except FileNotFoundError:
        return
    with file:
        if file.read(len(LINKS_MAGIC)) != LINKS_MAGIC:
            raise ValueError(f"{links_path(tlog)}: not a tlog links file")
        while len(entry := file.read(_LINK_ENTRY.size)) == _LINK_ENTRY.size:
            offset, link, _sent = _LINK_ENTRY.unpack(entry)
            yield offset, link


def _frame_length(header: bytes) -> int | None:
    """The length of the MAVLink frame that starts with these 3 bytes, or None if none does."""
    if len(header) < 3:
        return None
    if header[0] == _V2_MAGIC:
        signed = _SIGNATURE_BLOCK if header[2] & _SIGNED else 0
        return _V2_FRAME_OVERHEAD + header[1] + signed
    if header[0] == _V1_MAGIC:
        return _V1_FRAME_OVERHEAD + header[1]
    return None


def read_tlog(path: str | Path) -> Iterator[TlogRecord]:
    """Every record of a tlog this module wrote, with its link and direction, in order, read as
    a stream (a long run's tlog need not fit in memory); stops at the first record that is not
    a whole MAVLink frame (a torn end)."""
    links = read_links(path)
    pending = next(links, None)
    with open(path, "rb") as file:
        offset = 0
        while len(stamp_bytes := file.read(_TIMESTAMP.size)) == _TIMESTAMP.size:
            header = file.read(3)
            length = _frame_length(header)
            if length is None:
                return
            packet = header + file.read(length - len(header))
            if len(packet) != length:
                return
            while pending is not None and pending[0] < offset:  # entries of records skipped
                pending = next(links, None)
            link = pending[1] if pending is not None and pending[0] == offset else None
            (stamp,) = _TIMESTAMP.unpack(stamp_bytes)
            yield TlogRecord(offset, (stamp & ~3) / 1e6, packet, link, stamp & 3 == SENT_LINK_BITS)
            offset += _TIMESTAMP.size + length
