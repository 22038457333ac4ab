"""Paced simulated time: the world's clock waits for the simulated cameras that are in use.

As in PX4/Gazebo lockstep, time advances only as far as the participants that matter allow; here
those are the camera docking loops. An agent whose `--camera sim` is started (one DOCK phase)
reports over Zenoh (`pace_key(id)`, PACE_KEY_FORMAT in onboard/interfaces/enums.py), each time it
asks for a frame, the world time of the frame it has acted on and its camera's frame period:
`{"t": 12.34, "period": 0.0333}` (`"t": null` before its first frame), and `{"release": true}` when
the camera stops. The simulator (sitl_mock/sim.py) then steps the world no further than the next
frame time of the slowest reporter, `next_frame_time(t, period)`: t + period rounded up to the
PACE_GRID_S grid, so every held frame falls on the same grid whatever the load and at most
1 / PACE_GRID_S snapshots per simulated second are published for the cameras. Agents that only
hover report nothing and hold nothing.

Why it cannot deadlock: the world waits only for reporters heard within `grace_s` of wall time;
the frame a reporter waits for is published as soon as the world reaches it (and again at the
publisher's wall rate while the world stands, so a dropped sample is repeated); the camera never
waits for the world longer than five frame periods (sitl_mock/camera.py) and then asks again, which
is a new report. A reporter that stops reporting (killed, hung) is dropped after `grace_s`, and
that is logged.
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from onboard.interfaces.enums import PACE_KEY_ALL, SIM_KEY_PREFIX, pace_key

PACE_GRID_S = 0.02  # held frames fall on this grid of world time (a multiple of every physics step)
DEFAULT_GRACE_S = 5.0  # wall time a silent reporter keeps holding the world
MAX_PERIOD_S = 1.0  # a reported frame period above this is refused (a camera under 1 fps)
_EPS = 1e-6
_PACE_PREFIX = f"{SIM_KEY_PREFIX}/pace/"


def next_frame_time(frame_time_s: float, period_s: float) -> float:
    """The world time a camera whose agent acted on the frame at `frame_time_s` takes its next
    frame at: one period later, rounded up to the PACE_GRID_S grid."""
    return math.ceil((frame_time_s + period_s - _EPS) / PACE_GRID_S) * PACE_GRID_S


class PaceReporter:
    """The agent's side: a simulated camera's reports to the simulator's clock."""

    def __init__(self, session: Any, module_id: int) -> None:
        self._publisher = session.declare_publisher(
            pace_key(module_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )

    def acted(self, frame_time_s: float | None, period_s: float) -> None:
        """The agent has acted on the frame at `frame_time_s` (None: no frame yet) and asks for
        the next one, `period_s` later."""
        self._publisher.put(json.dumps({"t": frame_time_s, "period": period_s}).encode())

    def release(self) -> None:
        """The camera stopped: the world need not wait for it any more."""
        self._publisher.put(b'{"release":true}')

    def close(self) -> None:
        self._publisher.undeclare()


@dataclass
class _Holder:
    next_frame_s: float
    heard_at: float  # wall time of its latest report


class Pacer:
    """The simulator's side: who holds the world, up to when, and how long it waited on whom.

    Reports arrive on a Zenoh thread; `hold` (called by the simulator's loop) takes them in.
    `wakeup` is a socket the simulator's selector watches: it becomes readable when a report
    arrives, so a held world steps on at once instead of at its next poll.
    """

    def __init__(
        self,
        session: Any,
        vehicles: int,
        grace_s: float = DEFAULT_GRACE_S,
        clock: Callable[[], float] = time.monotonic,
        log: Callable[[str], None] = lambda line: None,
    ) -> None:
        self._vehicles = vehicles
        self._grace_s = grace_s
        self._clock = clock
        self._log = log
        self._holders: dict[int, _Holder] = {}
        self._inbox: list[tuple[int, dict[str, Any], float]] = []
        self._lock = threading.Lock()
        self._refused: set[str] = set()  # keys already warned about, to warn once each
        self.dropped: list[int] = []  # reporters given up after the grace period, in order
        self.waited_s = 0.0  # wall time the world stood still for cameras
        self.waited_on: Counter[int] = Counter()  # ... per module that held it
        self.wakeup, self._wake_writer = socket.socketpair()
        self.wakeup.setblocking(False)
        self._wake_writer.setblocking(False)
        self._subscriber = session.declare_subscriber(PACE_KEY_ALL, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        report = _parse_report(key, sample.payload.to_bytes(), self._vehicles)
        if isinstance(report, str):
            if key not in self._refused:  # once per key: a faulty sender cannot flood the log
                self._refused.add(key)
                self._log(f"pacing: ignoring a report on {key}: {report}")
            return
        with self._lock:
            self._inbox.append((*report, self._clock()))
        with contextlib.suppress(OSError):  # BlockingIOError: a wake-up is already pending
            self._wake_writer.send(b"\0")

    def drain_wakeup(self) -> None:
        with contextlib.suppress(OSError):  # BlockingIOError: drained
            while self.wakeup.recv(4096):
                pass

    def hold(self, world_t: float) -> float:
        """The world time the world may step up to (infinite when no camera holds it)."""
        now = self._clock()
        with self._lock:
            inbox, self._inbox = self._inbox, []
        for module_id, report, heard_at in inbox:
            self._take(module_id, report, heard_at, world_t)
        for module_id, holder in list(self._holders.items()):
            if now - holder.heard_at > self._grace_s:
                del self._holders[module_id]
                self.dropped.append(module_id)
                self._log(
                    f"pacing: module {module_id} has not reported for {self._grace_s:g} s "
                    "(killed or hung?): the world no longer waits for it"
                )
        return min((h.next_frame_s for h in self._holders.values()), default=math.inf)

    def _take(
        self, module_id: int, report: dict[str, Any], heard_at: float, world_t: float
    ) -> None:
        if report.get("release"):
            self._holders.pop(module_id, None)
            return
        period = report["period"]
        frame_t = report["t"]
        # Before its first frame a camera takes whatever the world shows now.
        next_frame = next_frame_time(world_t if frame_t is None else frame_t, period)
        holder = self._holders.get(module_id)
        if holder is None:
            if module_id in self.dropped:
                self._log(f"pacing: module {module_id} reports again: the world waits for it")
            self._holders[module_id] = _Holder(next_frame, heard_at)
        elif frame_t is None:
            holder.heard_at = heard_at  # still waiting for its first frame: keep its place
        else:
            # max: a report overtaken by a later one must not pull the hold back
            holder.next_frame_s = max(holder.next_frame_s, next_frame)
            holder.heard_at = heard_at

    def limiting(self) -> int | None:
        """The module whose camera the world is waiting for (the earliest next frame)."""
        if not self._holders:
            return None
        return min(self._holders, key=lambda m: (self._holders[m].next_frame_s, m))

    def note_wait(self, wall_s: float, module_id: int | None = None) -> None:
        """The world stood `wall_s` of wall time at its hold, for `module_id` (by default the
        one limiting now)."""
        if module_id is None:
            module_id = self.limiting()
        if module_id is None or wall_s <= 0:
            return
        self.waited_s += wall_s
        self.waited_on[module_id] += wall_s

    @property
    def holding(self) -> int:
        return len(self._holders)

    def summary(self, top: int = 3) -> str:
        """`waited 12.3 s for cameras (module 4 5.1 s, ...)`."""
        if not self.waited_on:
            return "waited 0 s for cameras"
        worst = ", ".join(f"module {m} {s:.1f} s" for m, s in self.waited_on.most_common(top))
        return f"waited {self.waited_s:.1f} s for cameras ({worst})"

    def stats(self) -> dict[str, Any]:
        """For the world snapshot's `extra`: what a demo's report shows."""
        return {
            "waited_s": round(self.waited_s, 3),
            "waited_on": {str(m): round(s, 3) for m, s in self.waited_on.most_common(5)},
            "holding": len(self._holders),
            "dropped": list(self.dropped),
        }

    def close(self) -> None:
        self._subscriber.undeclare()
        self.wakeup.close()
        self._wake_writer.close()


def _parse_report(key: str, payload: bytes, vehicles: int) -> tuple[int, dict[str, Any]] | str:
    """(module id, report) or why it is refused."""
    tail = key[len(_PACE_PREFIX) :] if key.startswith(_PACE_PREFIX) else ""
    if not tail.isdigit() or not 1 <= int(tail) <= vehicles:
        return f"not a module of this simulator (1..{vehicles})"
    try:
        report = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return "not JSON"
    if not isinstance(report, dict):
        return "not a JSON object"
    if report.get("release") is True:
        return int(tail), {"release": True}
    t, period = report.get("t"), report.get("period")
    if t is not None and not (
        isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t) and t >= 0
    ):
        return f"bad frame time {t!r}"
    if not (
        isinstance(period, int | float)
        and not isinstance(period, bool)
        and 0 < period <= MAX_PERIOD_S
    ):
        return f"bad frame period {period!r} (0 < period <= {MAX_PERIOD_S:g} s)"
    return int(tail), {"t": None if t is None else float(t), "period": float(period)}
