"""The agent's sensors: the camera and the latch sensor chosen by name (onboard/interfaces/
sensors.py; the simulator registers `sim`), and `Latches`, the agent's view of its latch sensor."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable, Mapping

from onboard.flight_phases import PhaseFailed
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import UNPLANNED_DOCK
from onboard.interfaces.sensors import (
    CAMERA_GROUP,
    Clock,
    FrameSource,
    LatchSensor,
    SensorContext,
    registered,
)

NO_LATCH_SENSOR = "none"  # --latch-sensor none: fly without one (no DOCK, no DOCKED_INTO)
SIM_SENSORS = "sim"  # the simulator's camera and latch sensor (sitl_mock/sensors.py)


class Latches:
    """The agent's view of its latch sensor (onboard/interfaces/sensors.py LatchSensor): which
    face holds which module, and the checks the phases make on it."""

    def __init__(self, sensor: LatchSensor) -> None:
        self.sensor = sensor

    def _faces(self) -> Mapping[Face, int]:
        state = self.sensor.state()
        return {} if state is None else state.faces

    @property
    def heard(self) -> bool:
        """A sample has come: the latches are known."""
        return self.sensor.state() is not None

    @property
    def master(self) -> int | None:
        state = self.sensor.state()
        return None if state is None else state.master

    def simulated_time(self) -> Callable[[], float] | None:
        """The simulator's clock as of the latest sample, when the sensor runs on it and has
        been heard; else None."""
        if self.sensor.clock is not Clock.SIMULATED or not self.heard:
            return None
        sensor = self.sensor

        def now() -> float:
            state = sensor.state()
            return 0.0 if state is None else state.time_s

        return now

    def faces(self) -> dict[str, int]:
        """A copy of the latches: face name -> the module latched there."""
        return {face.value: other for face, other in self._faces().items()}

    def latched(self, face: Face | None = None) -> bool:
        faces = self._faces()
        return bool(faces) if face is None else face in faces

    def check_partner(self, face: Face, planned: int) -> None:
        """PhaseFailed if `face` is latched to another module than the `planned` one: a part
        passing by bumped us, or a docker missed its own face. The structure is then not the
        plan's, and only the operator can decide what to undo."""
        partner = self._faces().get(face)
        if partner is not None and partner != planned:
            raise PhaseFailed(
                f"{UNPLANNED_DOCK}: our {face.value} face latched to module {partner}, "
                f"not to {planned} as planned"
            )

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.sensor.close()


def open_camera(name: str, context: SensorContext) -> FrameSource:
    """The camera registered as `name`, else the OpenCV device `name` (a number, a path or a
    URL); ValueError for a bare name nobody registered (e.g. `sim` when the entry points are
    not installed: `pip install -e .`), which OpenCV would open as a camera without frames."""
    cameras = registered(CAMERA_GROUP)
    factory = cameras.get(name)
    if factory is not None:
        return factory(context)
    if not (name.isdigit() or any(mark in name for mark in "/.:")):
        known = ", ".join(cameras) or "none"
        raise ValueError(
            f"--camera {name!r}: no camera registered by that name (registered: {known}); "
            "a device is a number or a path, e.g. 0 or /dev/video0"
        )
    from onboard.opencv_camera import OpenCvCamera  # cv2's capture only for a real camera

    return OpenCvCamera(name)


def latch_sensor_name(args: argparse.Namespace) -> str | None:
    """The latch sensor to open: --latch-sensor, by default the simulator's when --zenoh is
    given (its latch samples come over Zenoh); None for none."""
    name = args.latch_sensor or (SIM_SENSORS if args.zenoh else NO_LATCH_SENSOR)
    return None if name == NO_LATCH_SENSOR else name
