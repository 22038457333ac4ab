"""MAVLink telemetry logs (.tlog) written the way MAVProxy writes them.

Each record is an 8-byte big-endian timestamp (microseconds since the Unix epoch) followed by the
raw MAVLink packet, nothing else, so ``mavlogdump.py``, ``mavutil.mavlink_connection(path)``,
MAVProxy and QGroundControl read it. As in MAVProxy, the two low bits of the timestamp carry the
link number of a received packet and 3 for a sent one (mavutil reads them back as ``_link``);
that shifts a time by at most 3 µs. Received and sent packets go to the same file, in the order
they were handled.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

_TIMESTAMP = struct.Struct(">Q")
SENT_LINK_BITS = 3  # MAVProxy's mark for packets it sent
FLUSH_INTERVAL_S = 1.0


class TlogWriter:
    """Appends records; thread-safe (the intake thread logs received, callers log sent)."""

    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._file: BinaryIO = open(self.path, "ab")  # noqa: SIM115 - closed by close()
        self._clock = clock
        self._lock = threading.Lock()
        self._last_flush = 0.0
        self.records = 0

    def write(self, link: int, packet: bytes | bytearray, t: float | None = None) -> None:
        """Log one raw MAVLink packet heard on (or sent to) ``link``."""
        stamp = int((self._clock() if t is None else t) * 1e6) & ~3 | (link & 3)
        with self._lock:
            self._file.write(_TIMESTAMP.pack(stamp))
            self._file.write(packet)
            self.records += 1

    def write_sent(self, link: int, packet: bytes | bytearray) -> None:
        """Log one packet we sent (on any link), marked as MAVProxy marks its own."""
        self.write(SENT_LINK_BITS, packet)

    def flush(self) -> None:
        with self._lock:
            self._file.flush()

    def maybe_flush(self, now: float) -> None:
        """Flush at most once per FLUSH_INTERVAL_S (call from a periodic tick)."""
        if now - self._last_flush >= FLUSH_INTERVAL_S:
            self._last_flush = now
            self.flush()

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
