"""The view's Zenoh subscriptions: every key it draws, on one client session of its own (so the
view stays out of the ground station's MAVLink path), each sample handed to a ``FleetScene``."""

from __future__ import annotations

import contextlib
import json
from typing import Any

from gcs.view.scene import FleetScene
from onboard.interfaces.enums import AGENT_STATE_KEY_FORMAT as STATE_KEY
from onboard.interfaces.enums import CALIBRATION_KEY, FLEET_KEY, WORLD_KEY
from onboard.interfaces.enums import CAMERA_KEY_FORMAT as CAMERA_KEY
from onboard.interfaces.enums import FLEET_EVENTS_KEY as GCS_EVENTS_KEY
from onboard.interfaces.enums import WORLD_EVENTS_KEY as EVENTS_KEY
from onboard.interfaces.zenoh_session import open_session
from sitl_mock.bodies import WorldSnapshot


def _agent_id(key: str) -> int | None:
    parts = key.split("/")  # modquad/agent/<id>/...
    try:
        return int(parts[2])
    except (IndexError, ValueError):
        return None


class ZenohFeed:
    """Subscribes ``scene`` to the world, the fleet, the agents and their cameras at ``endpoint``."""

    def __init__(self, endpoint: str, scene: FleetScene, session: Any = None) -> None:
        self.scene = scene
        self._owns_session = session is None
        self.session = session or open_session(connect=[endpoint], mode="client")
        self.truth_seen = False
        self.errors = 0  # samples that did not parse
        s = self.session
        self._subs = [
            s.declare_subscriber(WORLD_KEY, self._on_world),
            s.declare_subscriber(EVENTS_KEY, self._json(scene.world_event)),
            s.declare_subscriber(FLEET_KEY, self._on_fleet),
            s.declare_subscriber(GCS_EVENTS_KEY, self._json(scene.fleet_event)),
            s.declare_subscriber(STATE_KEY.format(id="*"), self._json(scene.agent_state)),
            s.declare_subscriber(CAMERA_KEY.format(id="*"), self._on_camera),
        ]

    def query_hfov(self, timeout_s: float = 2.0) -> float | None:
        """The camera's horizontal field of view from the simulator's calibration, if it answers."""
        import math

        with contextlib.suppress(Exception):
            for reply in self.session.get(CALIBRATION_KEY, timeout=timeout_s):
                cal = json.loads(reply.ok.payload.to_bytes())
                camera = cal.get("camera", cal)
                width, fx = camera.get("width"), camera.get("fx")
                if width and fx:
                    return math.degrees(2 * math.atan(width / 2 / fx))
        return None

    def _json(self, handler: Any) -> Any:
        def callback(sample: Any) -> None:
            try:
                handler(json.loads(sample.payload.to_bytes()))
            except (ValueError, TypeError, KeyError):
                self.errors += 1

        return callback

    def _on_world(self, sample: Any) -> None:
        self.truth_seen = True
        if not self.scene.world_due():
            return  # up to 60 snapshots a second arrive; decoding them all was most of the cost
        try:
            snap = WorldSnapshot.from_bytes(sample.payload.to_bytes())
        except (ValueError, TypeError, KeyError):
            self.errors += 1
            return
        self.scene.world(snap)

    def _on_fleet(self, sample: Any) -> None:
        try:
            body = json.loads(sample.payload.to_bytes())
        except ValueError:
            self.errors += 1
            return
        self.scene.fleet(body, truth=True if self.truth_seen else None)

    def _on_camera(self, sample: Any) -> None:
        module_id = _agent_id(str(sample.key_expr))
        try:
            meta = json.loads(sample.attachment.to_bytes()) if sample.attachment else {}
        except ValueError:
            meta = {}
        if module_id is None:
            self.errors += 1
            return
        self.scene.camera_frame(module_id, sample.payload.to_bytes(), meta)

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        if self._owns_session:
            with contextlib.suppress(Exception):
                self.session.close()
