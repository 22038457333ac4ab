"""The simulator's camera and latch sensor for the onboard agent, behind its interfaces
(onboard/interfaces/sensors.py), registered as `sim` in the entry-point groups
`modquad.cameras` and `modquad.latch_sensors` (pyproject.toml): `--camera sim` and the agent's
default latch sensor with --zenoh.

- `SimFrameSource`: the module's rendered front camera (sitl_mock/camera.py SimCamera) on the
  simulator's world truth (Zenoh WORLD_KEY), stamped with the snapshot's simulated time. While
  started it paces the simulator's clock (sitl_mock/pacing.py): each read reports the frame the
  agent has acted on. MODQUAD_SIM_FRAME_DELAY_S (seconds, default 0) makes each frame that much
  later in wall time: a slow onboard computer, for testing the pacing.
- `SimLatchSensor`: the simulator's latch states (Zenoh `modquad/sim/latch/<id>`, sent on change
  and every second, sitl_mock/world_publisher.py), stamped with the simulated time.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2

from onboard.interfaces.calibration import CameraCalibration
from onboard.interfaces.enums import latch_key
from onboard.interfaces.faces import Face
from onboard.interfaces.sensors import Clock, Frame, LatchState, SensorContext
from sitl_mock.camera import SimCamera, SnapshotSource, ZenohWorldSource
from sitl_mock.pacing import PaceReporter

FRAME_DELAY_ENV = "MODQUAD_SIM_FRAME_DELAY_S"
NEEDS_ZENOH = "--camera sim needs --zenoh (the simulator's world state)"


class SimFrameSource:
    """A module's simulated camera as a FrameSource. It subscribes to the world truth (41
    modules at 60 Hz) only between `start` and `stop` (one DOCK phase): held open all the time
    it was an idle agent's largest cost. `read` skips a world snapshot already seen: a starved
    simulator published one snapshot for up to a second of wall time, and 16 docking agents
    (hourglass41, step 1) each rendered and searched it up to 6 times, CPU the simulator was
    short of."""

    clock = Clock.SIMULATED

    def __init__(
        self,
        module_id: int,
        open_world: Callable[[], SnapshotSource],
        calibration: CameraCalibration | None = None,
        paced: bool = True,
        reporter: PaceReporter | None = None,
        frame_delay_s: float = 0.0,
    ) -> None:
        self.module_id = module_id
        self._open_world = open_world
        self._calibration = calibration
        self._paced = paced
        self._reporter = reporter
        self._frame_delay_s = frame_delay_s
        self._camera: SimCamera | None = None
        self._seen_s = -math.inf  # the newest snapshot time handed out

    def start(self) -> None:
        if self._camera is None:
            self._camera = SimCamera(
                self.module_id, self._open_world(), self._calibration, paced=self._paced
            )

    def read(self) -> Frame | None:
        camera = self._camera
        if camera is None:
            return None
        if self._reporter is not None:  # asking again: the agent is done with the last frame
            seen = self._seen_s if math.isfinite(self._seen_s) else None
            self._reporter.acted(seen, 1.0 / camera.get(cv2.CAP_PROP_FPS))
        if not camera.grab():
            return None
        stamp_s = camera.get(0) / 1000.0  # 0 = cv2.CAP_PROP_POS_MSEC: the snapshot's time
        if stamp_s <= self._seen_s:
            return None
        self._seen_s = stamp_s
        ok, image = camera.retrieve()
        if self._frame_delay_s > 0:
            time.sleep(self._frame_delay_s)
        return Frame(image, stamp_s) if ok else None

    def stop(self) -> None:
        camera, self._camera = self._camera, None
        if camera is not None:
            camera.release()
            if self._reporter is not None:
                self._reporter.release()
        self._seen_s = -math.inf

    def close(self) -> None:
        self.stop()
        if self._reporter is not None:
            self._reporter.close()
            self._reporter = None


class SimLatchSensor:
    """The simulator's latch sensor of one module, from Zenoh: {"faces": {face: other id or
    null}, "master", "t", ...}."""

    clock = Clock.SIMULATED

    def __init__(self, session: Any, module_id: int) -> None:
        self.module_id = module_id
        self._state: LatchState | None = None
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(latch_key(module_id), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            data = json.loads(sample.payload.to_bytes())
            faces = {Face(f): o for f, o in data.get("faces", {}).items() if o is not None}
            master = data.get("master")
            stamp = data.get("t")
        except (ValueError, AttributeError):
            return
        with self._lock:
            time_s = 0.0 if self._state is None else self._state.time_s
            if isinstance(stamp, int | float) and math.isfinite(stamp):
                time_s = max(time_s, float(stamp))
            self._state = LatchState(faces, master, time_s)

    def state(self) -> LatchState | None:
        with self._lock:
            return self._state

    def close(self) -> None:
        self._sub.undeclare()


def open_sim_camera(context: SensorContext) -> SimFrameSource:
    """Entry point `modquad.cameras: sim`."""
    session = context.zenoh
    if session is None:
        raise ValueError(NEEDS_ZENOH)
    return SimFrameSource(
        context.module_id,
        lambda: ZenohWorldSource(session),
        context.calibration,
        reporter=PaceReporter(session, context.module_id),
        frame_delay_s=_frame_delay_s(),
    )


def _frame_delay_s() -> float:
    text = os.environ.get(FRAME_DELAY_ENV, "0")
    try:
        delay = float(text)
    except ValueError:
        raise ValueError(f"{FRAME_DELAY_ENV}={text!r}: not a number of seconds") from None
    if not (math.isfinite(delay) and 0 <= delay <= 10):
        raise ValueError(f"{FRAME_DELAY_ENV}={text!r}: must be 0..10 s")
    return delay


def open_sim_latch_sensor(context: SensorContext) -> SimLatchSensor:
    """Entry point `modquad.latch_sensors: sim`."""
    if context.zenoh is None:
        raise ValueError("--latch-sensor sim needs --zenoh (the simulator's latch states)")
    return SimLatchSensor(context.zenoh, context.module_id)
