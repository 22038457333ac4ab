"""The ground station's event log: append-only JSON lines.

One JSON object per line with at least ``t`` (Unix time, s), ``kind`` and whatever fields the
event carries. Every line is flushed to the OS as it is written; phase changes, failures and
anything written with ``durable=True`` are also fsync'ed, so they survive a power cut. A crash
mid-write leaves at most a partial last line: the reader skips it and counts it, and a writer
reopening the file starts on a fresh line so the next event is never glued onto the fragment.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

# Kinds that mark a phase change or a failure: fsync'ed as written.
DURABLE_KINDS = frozenset(
    {"phase", "phase_change", "failure", "fault", "lost", "abort", "mission_start", "mission_end"}
)


class EventLog:
    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._clock = clock
        self._lock = threading.Lock()
        needs_newline = _ends_mid_line(self.path)
        self._file: TextIO = open(self.path, "a", encoding="utf-8")  # noqa: SIM115
        if needs_newline:
            self._file.write("\n")  # seal the fragment a crash left; the reader counts it
            self._file.flush()

    def record(self, kind: str, *, durable: bool = False, **fields: Any) -> dict[str, Any]:
        event = {"t": round(self._clock(), 6), "kind": kind, **fields}
        line = json.dumps(event, separators=(",", ":"), default=str) + "\n"
        with self._lock:
            self._file.write(line)
            self._file.flush()
            if durable or kind in DURABLE_KINDS:
                os.fsync(self._file.fileno())
        return event

    def sync(self) -> None:
        with self._lock:
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.flush()
                os.fsync(self._file.fileno())
                self._file.close()

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ends_mid_line(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() == 0:
                return False
            f.seek(-1, os.SEEK_END)
            return f.read(1) != b"\n"
    except FileNotFoundError:
        return False


@dataclass
class EventsRead:
    events: list[dict[str, Any]] = field(default_factory=list)
    partial_lines: int = 0  # a last line without its newline: a write cut short
    bad_lines: int = 0  # complete lines that are not a JSON object (e.g. a sealed fragment)


def read_events(path: str | Path) -> EventsRead:
    """All complete events of a log, skipping (and counting) torn or corrupt lines."""
    out = EventsRead()
    data = Path(path).read_bytes()
    lines = data.split(b"\n")
    if lines and lines[-1]:
        out.partial_lines = 1
    for raw in lines[:-1]:
        if not raw.strip():
            continue
        try:
            event = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError):
            out.bad_lines += 1
            continue
        if isinstance(event, dict) and "kind" in event:
            out.events.append(event)
        else:
            out.bad_lines += 1
    return out
