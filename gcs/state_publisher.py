"""The ground station's fleet state and events on Zenoh, for dashboards and other hosts.

Keys (docs/PROTOCOL.md, Zenoh table; defined in onboard/interfaces/enums.py):

- ``FLEET_KEY`` (``modquad/gcs/fleet``): one JSON object per sample, at most ``rate_hz``
  (default 4, the fleet's tick) per second: ``{"t": unix s, "seq": n, "vehicles": [...]}``, one
  entry per vehicle in (link, system id) order, with the fields of ``vehicle_dict``. Congestion
  control DROP: a slow subscriber never stalls the ground station's MAVLink intake; the next
  sample carries the whole state again.
- ``FLEET_EVENTS_KEY`` (``modquad/gcs/events``): one JSON object per fleet event (discovered, lost,
  regained, agent_discovered, phase, statustext): ``{"t", "kind", "link", "sysid", "detail"}``,
  reliable (BLOCK): events are few and each matters. A BLOCK put waits for a slow subscriber
  (up to Zenoh's 5 s ``wait_before_close``), so it never runs in the intake thread: the intake
  hands each event to a bounded queue (EVENT_QUEUE_LENGTH) that a thread of its own drains;
  an event that finds the queue full is dropped and counted (``events_dropped``).

The session is a Zenoh client (or peer) that connects to a router's endpoint (``zenohd`` or a
session in router mode), never multicast, like every other process of the stack
(``onboard.interfaces.zenoh_session.open_session``). Use: ``FleetSession.publisher =
FleetStatePublisher.open(endpoint)``; the session publishes from its intake thread.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from gcs.fleet import Fleet, FleetEvent, Vehicle
from onboard.interfaces.enums import FLEET_EVENTS_KEY, FLEET_KEY
from onboard.interfaces.zenoh_session import error_reason, open_session
from planner.errors import InputError

DEFAULT_RATE_HZ = 4.0
# Events waiting for a slow subscriber: a barrier's phase changes of a 1,000-module fleet.
EVENT_QUEUE_LENGTH = 1000
CLOSE_WAIT_S = 1.0  # for the queued events to go out at close, and again for a blocked put

_log = logging.getLogger(__name__)


def _number(value: float | None) -> float | None:
    """JSON has no NaN or infinity: a vehicle that reports one is shown as unknown (null)."""
    return value if value is None or math.isfinite(value) else None


def vehicle_dict(v: Vehicle, now: float) -> dict[str, Any]:
    """One vehicle as published: what the ``modquad-gcs fleet`` table shows, as data."""
    agent = v.agent
    return {
        "link": v.link,
        "sysid": v.system_id,
        "mode": v.mode,
        "armed": v.armed,
        "lost": v.lost,
        "heartbeat_age_s": round(v.heartbeat_age(now), 3),
        "message_rate": round(v.message_rate, 1),
        "loss": round(v.loss_ratio, 4),
        "lat": _number(v.lat),
        "lon": _number(v.lon),
        "relative_alt_m": _number(v.relative_alt),
        "battery_v": _number(v.battery_voltage),
        "battery_pct": v.battery_remaining,
        "gps_fix": v.gps_fix_type,
        "satellites": v.satellites,
        "landed_state": v.landed_state,
        "agent": None if agent is None else {"phase": agent.phase, "code": agent.phase_code},
    }


def fleet_dict(vehicles: Iterable[Vehicle], now: float, seq: int) -> dict[str, Any]:
    return {"t": time.time(), "seq": seq, "vehicles": [vehicle_dict(v, now) for v in vehicles]}


def event_dict(event: FleetEvent) -> dict[str, Any]:
    v = event.vehicle
    return {
        "t": time.time(),
        "kind": event.kind,
        "link": v.link,
        "sysid": v.system_id,
        "detail": event.detail,
    }


class FleetStatePublisher:
    """Fleet state (rate-limited) and events on one Zenoh session. Neither ``publish_fleet``
    nor ``publish_event`` waits for a subscriber (see the module doc)."""

    def __init__(
        self,
        session: zenoh.Session,
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        owns_session: bool = False,
        clock: Callable[[], float] = time.monotonic,
        event_queue_length: int = EVENT_QUEUE_LENGTH,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.session = session
        self._owns_session = owns_session
        self._clock = clock
        self._period = 1.0 / rate_hz
        self._next = -math.inf
        self._fleet = session.declare_publisher(
            FLEET_KEY, congestion_control=zenoh.CongestionControl.DROP
        )
        self._events = session.declare_publisher(
            FLEET_EVENTS_KEY,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self.published = 0  # fleet samples sent
        self.events_published = 0  # events handed to Zenoh (by the drainer thread)
        self.events_dropped = 0  # events that found the queue full
        self.event_errors = 0  # puts that raised (e.g. the session closed under them)
        self._queue: queue.Queue[dict[str, Any] | None] = queue.Queue(event_queue_length)
        self._abandon = False  # closing with a full queue: its subscriber is stuck, send no more
        self._drainer = threading.Thread(
            target=self._drain_events, name="gcs-zenoh-events", daemon=True
        )
        self._drainer.start()

    @classmethod
    def open(cls, endpoint: str, rate_hz: float = DEFAULT_RATE_HZ) -> FleetStatePublisher:
        """A publisher on its own client session connected to ``endpoint`` (a router);
        InputError (one line) if the endpoint is malformed or nothing answers there."""
        if not endpoint.strip():
            raise InputError("--zenoh: empty endpoint (e.g. tcp/127.0.0.1:7447)")
        try:
            session = open_session(connect=[endpoint], mode="client")
        except Exception as exc:  # zenoh.ZError: bad endpoint or no router there
            raise InputError(f"--zenoh {endpoint}: {error_reason(exc)}") from None
        return cls(session, rate_hz=rate_hz, owns_session=True)

    def publish_fleet(self, fleet: Fleet, now: float | None = None) -> bool:
        """Send the whole fleet state unless rate-limited; True if sent."""
        wall = self._clock()
        if wall < self._next:
            return False
        self._next += self._period  # keep the cadence, without a burst after a stall
        if self._next <= wall:
            self._next = wall + self._period
        now = fleet.clock() if now is None else now
        body = fleet_dict(fleet, now, self.published)
        self._fleet.put(json.dumps(body, separators=(",", ":")).encode())
        self.published += 1
        return True

    def publish_event(self, event: FleetEvent) -> None:
        """Queue the event (as it is now) for the drainer thread; never waits."""
        try:
            self._queue.put_nowait(event_dict(event))
        except queue.Full:
            self.events_dropped += 1
            if self.events_dropped == 1:
                _log.warning(
                    "Zenoh %s: a subscriber does not keep up; %d events queued, "
                    "dropping (and counting) the rest",
                    FLEET_EVENTS_KEY,
                    self._queue.maxsize,
                )

    def _drain_events(self) -> None:
        while True:
            body = self._queue.get()
            if body is None or self._abandon:
                return
            try:
                self._events.put(json.dumps(body, separators=(",", ":")).encode())
                self.events_published += 1
            except Exception:  # the session closed under a blocked put, or Zenoh failed
                self.event_errors += 1

    def close(self) -> None:
        """Send what is queued (waiting at most CLOSE_WAIT_S), then close. A put that a stuck
        subscriber blocks holds the session's close up to the rest of its wait_before_close."""
        try:
            self._queue.put_nowait(None)
        except queue.Full:
            self._abandon = True
        self._drainer.join(CLOSE_WAIT_S)
        with contextlib.suppress(Exception):  # the session may already be gone
            self._fleet.undeclare()
            self._events.undeclare()
        if self._owns_session:
            with contextlib.suppress(Exception):
                self.session.close()
        self._drainer.join(CLOSE_WAIT_S)  # a put blocked until the session closed
