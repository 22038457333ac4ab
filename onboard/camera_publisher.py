"""An agent's camera frames on Zenoh, for the ground station's recording (``modquad-gcs replay``).

Key ``modquad/agent/<id>/camera``: the payload is one JPEG; the sample's attachment is the
detection as JSON: ``{"id", "t" (the frame's capture time, on the camera's clock), "width",
"height", "tag_id" (or null), "corners" ([[u, v] x4] in pixels, or null), "pose" (null or the
estimated relative pose, e.g. {"along": m, "cross": m, "vertical": m, "yaw_deg": deg})}``.
Sent at most ``max_hz`` (default 2) per second and best effort (congestion DROP): frames are for
a person replaying the run, never for control, so the docking loop never waits on them.

Use: ``pub = CameraPublisher(session, module_id)``, then in the docking loop
``pub.publish(frame, t, tag_id=..., corners=..., pose=...)`` (returns False when rate-limited;
``pub.due()`` says so before encoding); ``pub.close()`` at the end.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

from onboard.interfaces.enums import camera_key

DEFAULT_MAX_HZ = 2.0
JPEG_QUALITY = 70


def encode_frame(frame: Any, quality: int = JPEG_QUALITY) -> bytes:
    """A grey or BGR image (numpy array) as JPEG bytes."""
    import cv2

    ok, buffer = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buffer.tobytes()


def detection_dict(
    module_id: int,
    t: float,
    shape: Sequence[int],
    tag_id: int | None = None,
    corners: Any = None,
    pose: dict[str, float] | None = None,
) -> dict[str, Any]:
    return {
        "id": module_id,
        "t": t,
        "width": int(shape[1]),
        "height": int(shape[0]),
        "tag_id": tag_id,
        "corners": None if corners is None else [[float(u), float(v)] for u, v in corners],
        "pose": pose,
    }


class CameraPublisher:
    """Rate-limited JPEG frames with their detection on ``modquad/agent/<id>/camera``."""

    def __init__(
        self,
        session: Any,
        module_id: int,
        *,
        max_hz: float = DEFAULT_MAX_HZ,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not max_hz > 0:
            raise ValueError(f"max_hz must be > 0, got {max_hz}")
        import zenoh

        self.module_id = module_id
        self._clock = clock
        self._period = 1.0 / max_hz
        self._next = -float("inf")
        self._pub = session.declare_publisher(
            camera_key(module_id), congestion_control=zenoh.CongestionControl.DROP
        )
        self.published = 0

    def due(self) -> bool:
        """A frame may go out now: the rate allows it and somebody subscribes (with no
        recorder or view listening, a docking agent spends nothing on JPEGs)."""
        return self._clock() >= self._next and self._listened()

    def _listened(self) -> bool:
        try:
            return bool(self._pub.matching_status.matching)
        except Exception:  # no matching status on this session: assume someone listens
            return True

    def publish(
        self,
        frame: Any,
        t: float,
        *,
        tag_id: int | None = None,
        corners: Any = None,
        pose: dict[str, float] | None = None,
    ) -> bool:
        now = self._clock()
        if now < self._next:
            return False
        self._next = now + self._period
        meta = detection_dict(self.module_id, t, frame.shape, tag_id, corners, pose)
        self._pub.put(encode_frame(frame), attachment=json.dumps(meta, separators=(",", ":")))
        self.published += 1
        return True

    def publish_detection(self, image: Any, t: float, detection: Any = None) -> bool:
        """`publish` with what an onboard/vision.py `TagDetection` (or None) says."""
        if detection is None:
            return self.publish(image, t)
        rel = detection.relative
        pose = {
            "along": rel.distance_m,
            "cross": rel.lateral_m,
            "vertical": rel.vertical_m,
            "yaw_deg": math.degrees(rel.yaw_rad),
        }
        return self.publish(
            image, t, tag_id=detection.tag_id, corners=detection.corners_px, pose=pose
        )

    def close(self) -> None:
        with contextlib.suppress(Exception):  # the session may already be closed
            self._pub.undeclare()
