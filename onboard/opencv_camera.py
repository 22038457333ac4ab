"""A real front camera: an OpenCV `VideoCapture` device as the agent's FrameSource.

`--camera 0` or `--camera /dev/video0` (any spec VideoCapture opens: a number, a device path,
a file or stream URL) with `--config CALIBRATION.json` for its intrinsics and the tags. Frames
are stamped with the monotonic clock when read; the device stays open for the agent's life.
"""

from __future__ import annotations

import time

import cv2

from onboard.interfaces.sensors import Clock, Frame


class OpenCvCamera:
    """FrameSource over cv2.VideoCapture."""

    clock = Clock.MONOTONIC

    def __init__(self, spec: str) -> None:
        if not spec:
            raise ValueError("--camera: empty camera spec")
        self._capture = cv2.VideoCapture(int(spec) if spec.isdigit() else spec)

    def start(self) -> None:
        """The device stays open: nothing to do."""

    def read(self) -> Frame | None:
        ok, image = self._capture.read()
        stamp = time.monotonic()
        return Frame(image, stamp) if ok and image is not None else None

    def stop(self) -> None:
        """The device stays open between DOCK phases."""

    def close(self) -> None:
        self._capture.release()
