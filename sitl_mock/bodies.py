"""The simulator's world-state model: true poses, and the snapshot that the simulator publishes
on Zenoh (key WORLD_KEY, onboard/interfaces/enums.py). The simulator serves this interface; the
camera model and tests read it. The faces and the module's size are the module's own
definitions (onboard/interfaces/faces.py).

Frames: world ENU (x east, y north, z up), metres; yaw in radians, 0 = facing +x (east),
counter-clockwise positive. A module's camera is on its FRONT face (the +heading side).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

from onboard.interfaces.faces import MODULE_HEIGHT_M, MODULE_WIDTH_M, Face


@dataclass
class ModulePose:
    """True pose of one module (centre of its cuboid)."""

    id: int
    x: float
    y: float
    z: float
    yaw: float
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0

    def face_centre(self, face: Face, width: float = MODULE_WIDTH_M) -> tuple[float, float, float]:
        angle = self.yaw + face.yaw_offset
        half = width / 2
        return (self.x + half * math.cos(angle), self.y + half * math.sin(angle), self.z)


@dataclass
class WorldSnapshot:
    """What the simulator publishes on WORLD_KEY: the truth, never seen over MAVLink."""

    t: float  # simulated time, seconds since start
    modules: list[ModulePose]
    structures: list[list[int]]  # rigid bodies: lists of module ids (singletons included)
    module_width_m: float = MODULE_WIDTH_M
    module_height_m: float = MODULE_HEIGHT_M
    extra: dict = field(default_factory=dict)

    def to_bytes(self) -> bytes:
        # Built by hand: dataclasses.asdict deep-copies every pose and costs ~10x more.
        raw = {
            "t": self.t,
            "modules": [vars(m) for m in self.modules],
            "structures": self.structures,
            "module_width_m": self.module_width_m,
            "module_height_m": self.module_height_m,
            "extra": self.extra,
        }
        return json.dumps(raw, separators=(",", ":")).encode()

    @classmethod
    def from_bytes(cls, data: bytes) -> WorldSnapshot:
        raw = json.loads(data)
        modules = [ModulePose(**m) for m in raw.pop("modules")]
        return cls(modules=modules, **raw)

    def pose(self, module_id: int) -> ModulePose:
        for m in self.modules:
            if m.id == module_id:
                return m
        raise KeyError(module_id)
