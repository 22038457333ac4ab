"""The ground station's event log: append-only JSON lines.

One JSON object per line with at least ``t`` (Unix time, s), ``kind`` and whatever fields the
event carries. Every line is written and flushed to the OS as it is recorded, so a crash of the
process loses nothing recorded. Phase changes, failures and anything recorded with
``durable=True`` are also fsync'ed, so they survive a power cut: by a background syncer thread,
because an fsync costs milliseconds (~4 ms here) and a barrier can change a thousand vehicles'
phases at once; the intake thread must not stall on the disk. Requests that pile up while an
fsync runs are covered by the next one. ``wait_durable()`` blocks until what was recorded so far
is on disk.

A crash mid-write leaves at most a partial last line: the reader skips it and counts it, and a
writer reopening the file starts on a fresh line so the next event is never glued onto it.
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

# Kinds that mark a phase change, a failure, or what `modquad-gcs resume` rebuilds a run from
# (the run's start, each mission set uploaded, each step and dock completed): fsync'ed as soon
# as written.
DURABLE_KINDS = frozenset(
    {
        *("phase", "phase_change", "failure", "fault", "lost", "abort"),
        *("mission_start", "missions", "step_done", "step_complete", "mission_end"),
    }
)


class EventLog:
    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._clock = clock
        self._lock = threading.Lock()  # guards the file object and the counters
        self._changed = threading.Condition(self._lock)
        needs_newline = _ends_mid_line(self.path)
        self._file: TextIO = open(self.path, "a", encoding="utf-8")  # noqa: SIM115
        if needs_newline:
            self._file.write("\n")  # seal the fragment a crash left; the reader counts it
            self._file.flush()
        self.written = 0  # lines recorded by this writer
        self.synced = 0  # of which known to be on disk
        self.sync_requests = 0
        self._wanted = 0  # lines that must reach the disk
        self._closing = False
        self._syncer = threading.Thread(target=self._sync_loop, name="events-fsync", daemon=True)
        self._syncer.start()

    def record(self, kind: str, *, durable: bool = False, **fields: Any) -> dict[str, Any]:
        event = {"t": round(self._clock(), 6), "kind": kind, **fields}
        line = json.dumps(event, separators=(",", ":"), default=str) + "\n"
        with self._lock:
            self._file.write(line)
            self._file.flush()
            self.written += 1
            if durable or kind in DURABLE_KINDS:
                self.sync_requests += 1
                self._wanted = self.written
                self._changed.notify_all()
        return event

    def wait_durable(self, timeout: float | None = None) -> bool:
        """Block until every line recorded so far is fsync'ed; False on timeout."""
        with self._lock:
            self._wanted = self.written
            self._changed.notify_all()
            return self._changed.wait_for(lambda: self.synced >= self._wanted, timeout)

    def _sync_loop(self) -> None:
        while True:
            with self._lock:
                self._changed.wait_for(lambda: self._wanted > self.synced or self._closing)
                if self._closing:
                    return
                upto = self.written
                fd = self._file.fileno()
            os.fsync(fd)  # outside the lock: writers go on while the disk works
            with self._lock:
                self.synced = max(self.synced, upto)
                self._changed.notify_all()

    def close(self) -> None:
        with self._lock:
            if self._closing:
                return
            self._closing = True
            self._changed.notify_all()
        self._syncer.join()
        self._file.flush()
        os.fsync(self._file.fileno())
        self.synced = self.written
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
