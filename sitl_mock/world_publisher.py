"""Publishes the simulated world's truth over Zenoh.

Keys (all under ``SIM_KEY_PREFIX`` = ``modquad/sim``, defined in onboard/interfaces/enums.py):

- ``WORLD_KEY`` (``modquad/sim/world``): one ``WorldSnapshot`` JSON per sample
  (``WorldSnapshot.from_bytes`` reads it), at most ``max_rate_hz`` (default 60) per wall-clock
  second; congestion control DROP, so a slow subscriber never stalls the physics.
- ``WORLD_EVENTS_KEY`` (``modquad/sim/events``): one JSON object per world event (dock,
  collision, undock; fields in ``sitl_mock/world.py``), reliable and never dropped (BLOCK).
- ``LATCH_KEY_FORMAT`` (``modquad/sim/latch/<id>``): the latch sensor of module ``<id>``:
  ``{"id": 3, "t": 12.5, "faces": {"front": 2, "left": null, "back": null, "right": null},
  "master": 2, "structure": [2, 3]}`` (a face maps to the module latched there, or null).
  Sent when it changes (checked at each snapshot publish) and every ``LATCH_REFRESH_S`` (1 s)
  for every module, so a late subscriber learns the state within a second.
- ``CALIBRATION_KEY`` (``modquad/sim/calibration``): a queryable answering with the camera
  calibration JSON (``onboard.interfaces.calibration.calibration_dict()`` unless one is given).

Use: ``pub = WorldPublisher(session)`` then ``pub.publish(world.snapshot())`` (returns False when
rate-limited; check ``pub.due()`` first to skip building the snapshot) and
``pub.publish_events(events)`` with what ``World.step`` returned; ``pub.close()`` at the end.
Extension: ``WorldPublisher(world, listen=[...], connect=[...])`` opens (and later closes) its own
session with ``onboard.interfaces.zenoh_session.open_session`` and ``publish()`` with no snapshot takes
``world.snapshot()`` when due; ``extra=`` merges keys into the snapshot's ``extra``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from typing import Any

import zenoh

from onboard.interfaces.enums import CALIBRATION_KEY, WORLD_EVENTS_KEY, WORLD_KEY, latch_key
from onboard.interfaces.faces import Face
from onboard.interfaces.zenoh_session import open_session
from sitl_mock.bodies import WorldSnapshot
from sitl_mock.world import World

LATCH_REFRESH_S = 1.0
DEFAULT_MAX_RATE_HZ = 60.0


class WorldPublisher:
    """World truth, events, latch states and calibration on one Zenoh session."""

    def __init__(
        self,
        session: zenoh.Session | World,
        *,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        calibration: dict[str, Any] | None = None,
        max_rate_hz: float = DEFAULT_MAX_RATE_HZ,
        clock: Any = time.monotonic,
    ) -> None:
        if max_rate_hz <= 0:
            raise ValueError(f"max_rate_hz must be > 0, got {max_rate_hz}")
        self._world: World | None = None
        if isinstance(session, World):
            self._world = session
            self._session = open_session(listen=listen, connect=connect)
            self._owns_session = True
        else:
            self._session = session
            self._owns_session = False
        self._clock = clock
        self._period = 1.0 / max_rate_hz
        self._next_publish = -float("inf")
        self._next_latch_refresh = -float("inf")
        self._last_latch: dict[int, tuple[Any, ...]] = {}
        self._snapshots = self._session.declare_publisher(
            WORLD_KEY, congestion_control=zenoh.CongestionControl.DROP
        )
        self._events = self._session.declare_publisher(
            WORLD_EVENTS_KEY,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        if calibration is None:
            from onboard.interfaces.calibration import calibration_dict

            calibration = calibration_dict()
        self._calibration = json.dumps(calibration).encode()
        self._queryable = self._session.declare_queryable(CALIBRATION_KEY, self._answer_calibration)
        self.published = 0  # snapshots sent, for diagnostics

    @property
    def session(self) -> zenoh.Session:
        return self._session

    def due(self) -> bool:
        """Whether the next ``publish`` would send (the rate limit allows it)."""
        return self._clock() >= self._next_publish

    def publish(
        self,
        snapshot: WorldSnapshot | None = None,
        *,
        extra: dict[str, Any] | None = None,
        force: bool = False,
    ) -> bool:
        """Send a snapshot (and changed latch states) unless rate-limited; True if sent.
        `force`: whatever the rate (a paced camera is waiting for this world time)."""
        now = self._clock()
        if now < self._next_publish and not force:
            return False
        if snapshot is None:
            if self._world is None:
                raise ValueError("publish() needs a snapshot (this publisher has no world)")
            snapshot = self._world.snapshot()
        if extra:
            snapshot.extra.update(extra)
        # Keep the cadence without bursting after a stall.
        self._next_publish += self._period
        if self._next_publish <= now:
            self._next_publish = now + self._period
        self._snapshots.put(snapshot.to_bytes())
        self.published += 1
        self._publish_latches(snapshot, refresh=now >= self._next_latch_refresh)
        if now >= self._next_latch_refresh:
            self._next_latch_refresh = now + LATCH_REFRESH_S
        return True

    def publish_events(self, events: Iterable[dict[str, Any]]) -> int:
        """Send each event as its own JSON sample; returns how many were sent."""
        sent = 0
        for event in events:
            self._events.put(json.dumps(event, separators=(",", ":")).encode())
            sent += 1
        return sent

    def close(self) -> None:
        self._queryable.undeclare()
        self._snapshots.undeclare()
        self._events.undeclare()
        if self._owns_session:
            self._session.close()

    def _publish_latches(self, snapshot: WorldSnapshot, refresh: bool) -> None:
        latches = snapshot.extra.get("latches")
        masters = snapshot.extra.get("masters")
        if latches is None or masters is None:
            return  # not a World snapshot: nothing known about latches
        members: dict[int, list[int]] = {}
        for structure in snapshot.structures:
            for vid in structure:
                members[vid] = structure
        for module in snapshot.modules:
            faces = latches.get(str(module.id), {})
            master = masters.get(str(module.id))
            structure = members.get(module.id, [module.id])
            # Compare a cheap key first: encoding every module's state at every publish (60 Hz
            # x 41 modules) was most of the publisher's cost, and latches rarely change.
            key = (tuple(faces.get(f.value) for f in Face), master, tuple(structure))
            if not refresh and self._last_latch.get(module.id) == key:
                continue
            self._last_latch[module.id] = key
            body = json.dumps(
                {
                    "faces": {f.value: faces.get(f.value) for f in Face},
                    "master": master,
                    "structure": structure,
                },
                separators=(",", ":"),
            ).encode()
            payload = b'{"id":%d,"t":%s,' % (module.id, json.dumps(snapshot.t).encode()) + body[1:]
            self._session.put(latch_key(module.id), payload)

    def _answer_calibration(self, query: zenoh.Query) -> None:
        query.reply(CALIBRATION_KEY, self._calibration)
