"""The ground station's event log: append-only JSON lines, written ahead of the commands.

One JSON object per line with at least ``t`` (Unix time, s), ``kind`` and whatever fields the
event carries. Every line is written and flushed to the OS as it is recorded, so a crash of the
process loses nothing recorded. Phase changes, failures and anything recorded with
``durable=True`` are also fsync'ed, so they survive a power cut: by a background syncer thread,
because an fsync costs milliseconds (~4 ms here) and a barrier can change a thousand vehicles'
phases at once; the intake thread must not stall on the disk. Requests that pile up while an
fsync runs are covered by the next one. ``wait_durable()`` blocks until what was recorded so far
is on disk: the run calls it before every command that depends on a record (write-ahead:
gcs/run_context.py `RunContext.make_durable`). The folder is fsync'ed when the log is opened, so
a new log's name survives a power cut too.

A failed write or fsync is sticky (`failure`): the disk may have dropped what it had, so the
log is never trusted again. `record` never raises (the intake thread records too) and
`wait_durable` raises `EventLogFailed`; the run stops there with the reason.

One owner: the log is locked (flock, exclusive, non-blocking) for as long as it is open, and its
holder (pid, host, since) is written beside it in ``PATH.owner``; a second ground station gets
`EventLogBusy` naming the holder. `modquad-gcs abort` appends without the lock (`exclusive=False`):
landing everything never waits for a hung owner.

A crash mid-write leaves at most a partial last line: the reader reports it (`EventsRead.partial_lines`),
and a writer reopening the file seals it with a newline and records `SEALED_KIND` right after it,
so the next event is never glued onto it and a reader can tell that fragment (a write cut short)
from damage (`EventsRead.damaged`: a line that may have held a durable record).
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from planner.errors import InputError

_log = logging.getLogger(__name__)

# Kinds that mark a phase change, a failure, or what `modquad-gcs resume` rebuilds a run from
# (the run's start, each mission set uploaded, each step and dock completed): fsync'ed as soon
# as written.
DURABLE_KINDS = frozenset(
    {
        *("phase", "phase_change", "failure", "fault", "lost", "abort"),
        *("mission_start", "missions", "step_done", "step_complete", "mission_end"),
    }
)
# Recorded by a writer that found the log ending mid-line, right after the newline that seals
# the fragment: the line before it is a write a crash cut short, not a damaged record.
SEALED_KIND = "sealed_partial_line"
OWNER_SUFFIX = ".owner"


class EventLogBusy(InputError):
    """Another ground station holds the log (the message names it)."""


class EventLogFailed(RuntimeError):
    """A write or an fsync of the log failed: what it holds may not be on disk."""


class EventLog:
    def __init__(
        self,
        path: str | Path,
        clock: Callable[[], float] = time.time,
        *,
        exclusive: bool = True,
        fsync: Callable[[int], None] | None = None,
    ) -> None:
        """Open `path` for appending (created if missing). `exclusive`: hold its lock until
        closed (EventLogBusy if another writer has it). `fsync`: the disk's (tests slow it
        down or make it fail). InputError if the log cannot be opened, locked or made
        durable."""
        self.path = Path(path)
        self._clock = clock
        self._fsync = fsync if fsync is not None else os.fsync
        self._lock = threading.Lock()  # guards the file object and the counters
        self._changed = threading.Condition(self._lock)
        self.written = 0  # lines recorded by this writer
        self.synced = 0  # of which known to be on disk
        self.sync_requests = 0
        self.failure: str | None = None  # the first write or fsync that failed (sticky)
        self.lost = 0  # records a failed write may not have kept
        self._wanted = 0  # lines that must reach the disk
        self._closing = False
        self._owner: Path | None = None
        try:
            self._file: TextIO = open(self.path, "a", encoding="utf-8")  # noqa: SIM115
        except OSError as exc:
            raise InputError(f"{self.path}: cannot open the event log: {_why(exc)}") from None
        try:
            if exclusive:
                self._take_ownership()
            self._fsync_folder()
            fragment = _partial_tail_bytes(self.path)
        except BaseException:
            self._file.close()
            raise
        if fragment:
            self._file.write("\n")  # seal the fragment a crash left, and say so right after it
            self.record(SEALED_KIND, bytes=fragment)
        self._syncer = threading.Thread(target=self._sync_loop, name="events-fsync", daemon=True)
        self._syncer.start()

    # -- one owner -----------------------------------------------------------------------------

    def _take_ownership(self) -> None:
        try:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise EventLogBusy(
                f"{self.path}: the event log is held by another ground station "
                f"({holder_of(self.path)}); stop that one first (a hung one too: kill it, its "
                "vehicles hold on their failsafe), then run again"
            ) from None
        except OSError as exc:
            raise InputError(f"{self.path}: cannot lock the event log: {_why(exc)}") from None
        owner = self.path.with_name(self.path.name + OWNER_SUFFIX)
        since = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        text = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": since})
        partial = owner.with_name(owner.name + ".tmp")
        try:
            partial.write_text(text + "\n", encoding="utf-8")
            os.replace(partial, owner)
        except OSError as exc:
            raise InputError(f"{owner}: cannot write the log's owner: {_why(exc)}") from None
        self._owner = owner

    def _fsync_folder(self) -> None:
        """The log's (and its owner file's) folder entry on disk: a new log survives a power
        cut under its name."""
        try:
            folder = os.open(self.path.parent, os.O_RDONLY | os.O_DIRECTORY)
            try:
                self._fsync(folder)
            finally:
                os.close(folder)
        except OSError as exc:
            raise InputError(
                f"{self.path.parent}: cannot make the event log durable (fsync of its folder: "
                f"{_why(exc)})"
            ) from None

    # -- writing -------------------------------------------------------------------------------

    def record(self, kind: str, *, durable: bool = False, **fields: Any) -> dict[str, Any]:
        """Append one event (never raises: a failed write is `failure`, seen at the next
        `wait_durable`)."""
        event = {"t": round(self._clock(), 6), "kind": kind, **fields}
        line = json.dumps(event, separators=(",", ":"), default=str) + "\n"
        with self._lock:
            try:
                self._file.write(line)
                self._file.flush()
            except (OSError, ValueError) as exc:  # ValueError: written after close()
                self.lost += 1
                self._failed(f"cannot write {self.path}: {_why(exc)}")
                return event
            self.written += 1
            if durable or kind in DURABLE_KINDS:
                self.sync_requests += 1
                self._wanted = self.written
                self._changed.notify_all()
        return event

    def wait_durable(self, timeout: float | None = None) -> bool:
        """Block until every line recorded so far is fsync'ed; False on timeout.
        EventLogFailed if a write or an fsync failed (now or before)."""
        with self._lock:
            self._wanted = self.written
            self._changed.notify_all()
            done = self._changed.wait_for(
                lambda: self.synced >= self._wanted or self.failure is not None, timeout
            )
            if self.failure is not None:
                raise EventLogFailed(self.failure)
            return done

    def _failed(self, reason: str) -> None:
        """The first failure sticks (lock held)."""
        if self.failure is None:
            self.failure = reason
            _log.error("event log: %s: nothing more it records can be trusted", reason)
        self._changed.notify_all()

    def _sync_loop(self) -> None:
        while True:
            with self._lock:
                self._changed.wait_for(
                    lambda: (self._wanted > self.synced and self.failure is None) or self._closing
                )
                if self._closing:
                    return
                upto = self.written
                fd = self._file.fileno()
            try:
                self._fsync(fd)  # outside the lock: writers go on while the disk works
            except OSError as exc:
                # Never retried: after a failed fsync the kernel may have dropped the pages.
                with self._lock:
                    self._failed(f"fsync of {self.path} failed: {_why(exc)}")
                return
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
        with self._lock:
            try:
                self._file.flush()
                if self.failure is None:
                    self._fsync(self._file.fileno())
                    self.synced = self.written
            except OSError as exc:
                self._failed(f"closing {self.path}: {_why(exc)}")
            if self._owner is not None:
                with contextlib.suppress(OSError):
                    self._owner.unlink()
            with contextlib.suppress(OSError):
                self._file.close()  # releases the lock

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def holder_of(path: str | Path) -> str:
    """Who holds the log, as its owner file says ("unknown holder" without one)."""
    owner = Path(path)
    owner = owner.with_name(owner.name + OWNER_SUFFIX)
    try:
        data = json.loads(owner.read_text(encoding="utf-8"))
        return f"pid {int(data['pid'])} on {data['host']}, since {data['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return f"unknown holder: no readable {owner.name}"


def _why(exc: BaseException) -> str:
    return (exc.strerror if isinstance(exc, OSError) and exc.strerror else None) or str(exc)


def _partial_tail_bytes(path: Path) -> int:
    """The length of the last line if it has no newline (a write cut short), else 0."""
    with open(path, "rb") as f:
        size = f.seek(0, os.SEEK_END)
        tail = 0
        while tail < size:
            step = min(4096, size - tail)
            f.seek(size - tail - step)
            chunk = f.read(step)
            newline = chunk.rfind(b"\n")
            if newline >= 0:
                return tail + step - newline - 1
            tail += step
        return tail


# -- reading ------------------------------------------------------------------------------------


@dataclass
class EventsRead:
    events: list[dict[str, Any]] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)  # each event's line number (1-based)
    partial_lines: int = 0  # a last line without its newline: a write cut short
    partial_bytes: int = 0
    bad_lines: int = 0  # complete lines that are not an event (sealed fragments included)
    sealed: list[int] = field(default_factory=list)  # of which fragments a writer sealed
    # the other bad lines: (line number, what is wrong); each may have held a durable record
    damaged: list[tuple[int, str]] = field(default_factory=list)


def read_events(path: str | Path) -> EventsRead:
    """Every complete event of a log; the partial last line, the sealed fragments and the
    damaged lines reported, not returned."""
    out = EventsRead()
    data = Path(path).read_bytes()
    lines = data.split(b"\n")
    if lines and lines[-1]:
        out.partial_lines, out.partial_bytes = 1, len(lines[-1])
    bad: list[tuple[int, str]] = []
    for number, raw in enumerate(lines[:-1], start=1):
        if not raw.strip():
            continue
        why = None
        try:
            event = json.loads(raw)
        except UnicodeDecodeError:
            why = "not UTF-8 text"
        except json.JSONDecodeError as exc:
            why = f"not JSON ({exc.msg} at column {exc.colno})"
        else:
            if not isinstance(event, dict):
                why = f"a JSON {type(event).__name__}, not an event object"
            elif not isinstance(event.get("kind"), str):
                why = "an object without a `kind` string"
        if why is not None:
            bad.append((number, why))
            continue
        if event["kind"] == SEALED_KIND and bad and bad[-1][0] == number - 1:
            out.sealed.append(bad.pop()[0])
        out.events.append(event)
        out.lines.append(number)
    out.bad_lines = len(bad) + len(out.sealed)
    out.damaged = bad
    return out
