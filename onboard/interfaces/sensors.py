"""The seams of the parts a real module swaps: its camera and its latch sensor.

The agent talks to both only through the protocols below. Implementations are found by name
through Python entry points (`importlib.metadata`): group `modquad.cameras` for
`--camera NAME`, group `modquad.latch_sensors` for `--latch-sensor NAME`. Each entry point
names a factory `factory(context: SensorContext) -> FrameSource | LatchSensor` that checks what
it needs (ValueError, one line, when it cannot work) and opens nothing costly yet. The simulator
registers `sim` in both groups (sitl_mock/sensors.py); a `--camera` that names no registered
camera is an OpenCV device (onboard/opencv_camera.py, chosen by onboard/agent_sensors.py
open_camera).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from importlib.metadata import entry_points
from typing import Any, Protocol

from onboard.interfaces.calibration import CameraCalibration
from onboard.interfaces.faces import Face

CAMERA_GROUP = "modquad.cameras"
LATCH_SENSOR_GROUP = "modquad.latch_sensors"


class Clock(Enum):
    """Which clock a sensor's time stamps run on."""

    SIMULATED = "simulated"  # the simulator's world time: may run slower or faster than real
    MONOTONIC = "monotonic"  # time.monotonic() of this computer


@dataclass(frozen=True)
class Frame:
    """One camera image (grey or BGR, numpy) and when it was captured, on the source's clock."""

    image: Any
    time_s: float


class FrameSource(Protocol):
    """A module's front camera.

    `read` blocks for the next frame not handed out before and returns None when none came
    (the device failed, or a simulated world has not moved since the last frame: the agent then
    neither searches a frame again nor lets its docking loop's time move). Frames are needed
    only while docking: `start` comes when a DOCK phase begins, `stop` when it ends (a source
    may release what costs while idle; a real camera may stay open); `close` at the end."""

    clock: Clock

    def start(self) -> None: ...

    def read(self) -> Frame | None: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class LatchState:
    """The latches of one module: `faces` maps each latched face to the module latched there
    (open faces are absent); `master` is the member commanding our structure, when the sensor
    knows it (None otherwise); `time_s` when sampled, on the sensor's clock."""

    faces: Mapping[Face, int]
    master: int | None
    time_s: float


class LatchSensor(Protocol):
    """What the module's latches hold. `state` is the latest sample, None until one came."""

    clock: Clock

    def state(self) -> LatchState | None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SensorContext:
    """What a factory may use: the module's id, the agent's Zenoh session (None without
    --zenoh), the camera calibration, and the --camera text as given (a device for OpenCV)."""

    module_id: int
    zenoh: Any
    calibration: CameraCalibration
    camera: str = ""


SensorFactory = Callable[[SensorContext], Any]


def registered(group: str) -> dict[str, SensorFactory]:
    """The factories registered in `group`, by name (loaded only when called)."""
    found = {ep.name: ep for ep in entry_points(group=group)}
    return {name: _lazy(ep) for name, ep in sorted(found.items())}


def _lazy(entry_point: Any) -> SensorFactory:
    def factory(context: SensorContext) -> Any:
        return entry_point.load()(context)

    return factory


def open_latch_sensor(name: str, context: SensorContext) -> LatchSensor:
    """The latch sensor registered as `name`; ValueError naming the registered ones."""
    factories = registered(LATCH_SENSOR_GROUP)
    factory = factories.get(name)
    if factory is None:
        known = ", ".join(factories) or "none registered"
        raise ValueError(f"--latch-sensor {name!r}: unknown (registered: {known})")
    return factory(context)
