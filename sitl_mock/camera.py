"""The simulated front camera of a module, fed by the world's Zenoh stream.

`SimCamera` has the cv2.VideoCapture interface (isOpened, read, grab, retrieve, release, get,
set) and renders with sitl_mock/renderer.py; sitl_mock/sensors.py serves it to the agent as its
`sim` camera. Frames are grey uint8 (H x W) unless CAP_PROP_CONVERT_RGB is set.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import cv2
import numpy as np

from onboard.interfaces.calibration import CameraCalibration
from onboard.interfaces.enums import WORLD_KEY
from sitl_mock.bodies import WorldSnapshot
from sitl_mock.renderer import Renderer
from sitl_mock.sensor_model import SensorModel

log = logging.getLogger(__name__)

SnapshotSource = Callable[[], WorldSnapshot | None]


class ZenohWorldSource:
    """Latest WorldSnapshot from a Zenoh subscription to WORLD_KEY (callable, like a test
    source). Owns its session when it opened it."""

    def __init__(self, session: object, owns_session: bool = False) -> None:
        self._session = session
        self._owns_session = owns_session
        self._latest: WorldSnapshot | None = None
        self._raw: bytes | None = None  # the newest sample, not yet decoded
        self._arrived = threading.Event()
        self._lock = threading.Lock()
        self._warned = False
        self._subscriber = session.declare_subscriber(WORLD_KEY, self._on_sample)  # type: ignore[attr-defined]

    def _on_sample(self, sample: object) -> None:
        # Only keep the bytes: decoding ~56 snapshots a second that nobody looks at cost each
        # idle agent ~5 % of a core (41 agents: two cores). __call__ decodes the newest once.
        raw = sample.payload.to_bytes()  # type: ignore[attr-defined]
        with self._lock:
            self._raw = raw
        self._arrived.set()

    def __call__(self) -> WorldSnapshot | None:
        with self._lock:
            raw, self._raw = self._raw, None
        if raw is not None:
            try:
                snapshot = WorldSnapshot.from_bytes(raw)
            except (ValueError, TypeError, KeyError) as exc:
                if not self._warned:
                    self._warned = True
                    log.warning("dropping an undecodable world snapshot on %s: %s", WORLD_KEY, exc)
            else:
                with self._lock:
                    self._latest = snapshot
        with self._lock:
            return self._latest

    def wait_for_snapshot(self, timeout_s: float) -> bool:
        return self._arrived.wait(timeout_s)

    def close(self) -> None:
        self._subscriber.undeclare()
        if self._owns_session:
            self._session.close()  # type: ignore[attr-defined]


class SimCamera:
    """A module's simulated front camera with the cv2.VideoCapture interface.

    `source` returns the latest WorldSnapshot (or None before the first one). read() renders
    the module's view of it; with `paced` it returns frames at the camera's frame rate, as a real
    camera's blocking read() does. CAP_PROP_POS_MSEC is the snapshot's simulated time.
    """

    def __init__(
        self,
        module_id: int,
        source: SnapshotSource,
        calibration: CameraCalibration | None = None,
        sensor: SensorModel | None = None,
        paced: bool = True,
        first_frame_timeout_s: float = 2.0,
    ) -> None:
        self.module_id = module_id
        self.renderer = Renderer(calibration, sensor)
        self.calibration = self.renderer.calibration
        self._source: SnapshotSource | None = source
        self._paced = paced
        self._fps = self.calibration.fps
        self._first_frame_timeout_s = first_frame_timeout_s
        self._convert_rgb = False
        self._frames = 0
        self._last_snapshot: WorldSnapshot | None = None

    @classmethod
    def from_zenoh(
        cls, module_id: int, connect: list[str], calibration: CameraCalibration | None = None, **kw
    ) -> SimCamera:
        from onboard.interfaces.zenoh_session import open_session

        source = ZenohWorldSource(open_session(connect=connect), owns_session=True)
        return cls(module_id, source, calibration, **kw)

    # -- cv2.VideoCapture interface --

    def isOpened(self) -> bool:
        return self._source is not None

    def grab(self) -> bool:
        if self._source is None:
            return False
        snapshot = self._source()
        if snapshot is None and self._frames == 0:
            wait = getattr(self._source, "wait_for_snapshot", None)
            if wait is not None and wait(self._first_frame_timeout_s):
                snapshot = self._source()
        if snapshot is not None:
            self._pace()
            snapshot = self._source()  # the newest after the wait, not the one before it
        if snapshot is None or not any(m.id == self.module_id for m in snapshot.modules):
            return False
        self._last_snapshot = snapshot
        self._frames += 1
        return True

    def retrieve(
        self, image: np.ndarray | None = None, flag: int = 0
    ) -> tuple[bool, np.ndarray | None]:
        if self._last_snapshot is None:
            return False, None
        frame = self.renderer.render(self._last_snapshot, self.module_id)
        if self._convert_rgb:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        return True, frame

    def read(self, image: np.ndarray | None = None) -> tuple[bool, np.ndarray | None]:
        if not self.grab():
            return False, None
        return self.retrieve()

    def release(self) -> None:
        source, self._source = self._source, None
        close = getattr(source, "close", None)
        if close is not None:
            close()

    def get(self, prop_id: int) -> float:
        cal = self.calibration
        values = {
            cv2.CAP_PROP_FRAME_WIDTH: float(cal.width),
            cv2.CAP_PROP_FRAME_HEIGHT: float(cal.height),
            cv2.CAP_PROP_FPS: float(self._fps),
            cv2.CAP_PROP_CONVERT_RGB: float(self._convert_rgb),
            cv2.CAP_PROP_POS_FRAMES: float(self._frames),
            cv2.CAP_PROP_POS_MSEC: self._last_snapshot.t * 1000 if self._last_snapshot else 0.0,
        }
        return values.get(prop_id, 0.0)  # unsupported properties read 0, as in OpenCV

    def set(self, prop_id: int, value: float) -> bool:
        cal = self.calibration
        if prop_id == cv2.CAP_PROP_FPS and value > 0:
            self._fps = float(value)
            return True
        if prop_id == cv2.CAP_PROP_CONVERT_RGB:
            self._convert_rgb = bool(value)
            return True
        # The resolution is fixed by the calibration; only the current one is accepted.
        if prop_id == cv2.CAP_PROP_FRAME_WIDTH:
            return int(value) == cal.width
        if prop_id == cv2.CAP_PROP_FRAME_HEIGHT:
            return int(value) == cal.height
        return False

    def __enter__(self) -> SimCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def _pace(self) -> None:
        """Frames 1/fps apart in SIMULATED time (the snapshot clock): a simulator running below
        real time gets fewer frames per wall second, so the docking loop sees the same camera
        at any speed and the agents' CPU falls with the simulator's. A simulator that stops
        advancing does not block reads: after 5 frame periods of wall time the frame comes."""
        if not self._paced or self._last_snapshot is None or self._source is None:
            return
        due = self._last_snapshot.t + 1.0 / self._fps - 1e-6
        deadline = time.monotonic() + 5.0 / self._fps
        while time.monotonic() < deadline:
            latest = self._source()
            if latest is not None and latest.t >= due:
                return
            time.sleep(min(0.004, 0.5 / self._fps))
