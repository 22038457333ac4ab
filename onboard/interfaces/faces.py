"""A module's faces and size: the one definition of the face order and of its numberings.

Frames: a module's body x forward (its heading), y left, z up. The FRONT face carries the
camera; LEFT, RIGHT and BACK carry tags. `Face` lists the faces counter-clockwise from the
heading, so a face's place in it is its quarter turn from FRONT; every other numbering on the
wire is derived here or beside its message (the phase protocol's face codes: onboard/interfaces/
phases.py FACE_CODES; the tag ids: onboard/interfaces/calibration.py).
"""

from __future__ import annotations

import math
from enum import Enum

from planner.plan import DEFAULT_MODULE_WIDTH_M

# The planner plans structures on a grid of this cell, so the module's side is the planner's
# default cell (the planner, the bottom layer, imports nothing of ours).
MODULE_WIDTH_M = DEFAULT_MODULE_WIDTH_M  # square footprint side (paper: w), 0.5 m
MODULE_HEIGHT_M = 0.25  # frame height (paper: h)


class Face(Enum):
    """A module's vertical faces, counter-clockwise from its heading (the order is the
    definition: `quarter` and the numberings derived from it depend on it)."""

    FRONT = "front"
    LEFT = "left"
    BACK = "back"
    RIGHT = "right"

    @property
    def quarter(self) -> int:
        """Quarter turns counter-clockwise from FRONT: 0 front, 1 left, 2 back, 3 right (also
        the vehicle's undock parameter, onboard/interfaces/enums.py UNDOCK_COMMAND)."""
        return _QUARTERS[self]

    @classmethod
    def from_quarter(cls, quarter: int) -> Face:
        """The face `quarter` turns counter-clockwise from FRONT (any integer, modulo 4)."""
        return FACE_ORDER[quarter % 4]

    @property
    def yaw_offset(self) -> float:
        """Angle of the face's outward normal relative to the module's heading (radians, in
        (-pi, pi]: RIGHT is -pi/2)."""
        quarter = self.quarter
        return math.pi / 2 * (quarter if quarter <= 2 else quarter - 4)

    @property
    def latch_name(self) -> str:
        """The NAMED_VALUE_INT name of this face's latch report: LATCH_F, LATCH_L, ..."""
        return f"LATCH_{self.value[0].upper()}"


FACE_ORDER: tuple[Face, ...] = tuple(Face)
_QUARTERS = {face: quarter for quarter, face in enumerate(FACE_ORDER)}
# The faces with tags, in tag-index order (tag ids, onboard/interfaces/calibration.py; the phase
# protocol's face codes are this index + 1, FRONT last).
TAG_FACES: tuple[Face, ...] = (Face.LEFT, Face.RIGHT, Face.BACK)
