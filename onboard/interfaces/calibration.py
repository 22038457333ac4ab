"""Camera and tag calibration shared by the simulated camera and the onboard vision pipeline.

One `CameraCalibration` describes a module's front camera (pinhole intrinsics, zero distortion,
image size, mounting) and the fiducial tags on the other modules (size, dictionary, and the
mapping tag id <-> (module id, face)). The simulator renders with it; the onboard agent detects
and measures with it, reading it from a JSON file (`--config`, format in docs/CAMERA.md) or from
the simulator over Zenoh (CALIBRATION_KEY, see `fetch_calibration`).

Each tag face carries two markers (`TagMarker`): a FAR tag (0.20 m) beside the face centre,
seen from the staging stand-off down to ~0.25 m, and a NEAR tag (0.02 m) at the face centre,
seen from ~0.4 m down to ~2.5 cm, where the far tag no longer fits the image. Why two: with one
face-sized tag the last ~15 cm were flown blind and the waiting module's drift decided whether the
magnets caught.

Tag ids: far id = 3 * (module_id - 1) + face_index, face_index LEFT=0, RIGHT=1, BACK=2 (FRONT
carries the camera, no tag); near id = far id + 3 * max_module_id. DICT_APRILTAG_36h11 has 587
ids, so modules 1..97 carry tags; modules outside that range are drawn without tags (and cannot be
docked onto by vision).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from onboard.interfaces.enums import CALIBRATION_KEY
from onboard.interfaces.faces import MODULE_HEIGHT_M, MODULE_WIDTH_M, TAG_FACES, Face
from planner.errors import InputError

FORMAT = "modquad-camera/1"
DEFAULT_CALIBRATION_PATH = Path(__file__).with_name("calibration.json")

# Number of markers in each supported cv2.aruco dictionary (the id space for the tag mapping).
DICTIONARY_SIZES = {"DICT_APRILTAG_36h11": 587}

TAG_FACE_ORDER: tuple[Face, ...] = TAG_FACES  # LEFT, RIGHT, BACK: face_index 0, 1, 2


@dataclass(frozen=True)
class TagMarker:
    """One printed marker on every tag face: its size, quiet zone, place and id range."""

    name: str  # "far" or "near"
    size_m: float  # side of the outer black square
    margin_m: float  # white quiet zone around it
    offset_right_m: float  # marker centre, right of the face centre as seen from outside
    id_base: int  # tag id = id_base + 3 * (module_id - 1) + face_index


TAG_ID_RULE = (
    "far: 3 * (module_id - 1) + face_index; near: far + 3 * max_module_id;"
    " face_index left=0 right=1 back=2"
)


class CalibrationError(InputError):
    """A calibration file or message that cannot be used."""


def focal_from_hfov(width_px: int, hfov_deg: float) -> float:
    return (width_px / 2) / math.tan(math.radians(hfov_deg) / 2)


@dataclass(frozen=True)
class CameraMount:
    """Camera optical centre in the module body frame (x forward, y left, z up), metres, and a
    pitch (radians, positive = looking up). Default: centre of the front face, looking level."""

    forward_m: float = MODULE_WIDTH_M / 2
    left_m: float = 0.0
    up_m: float = 0.0
    pitch_rad: float = 0.0


@dataclass(frozen=True)
class CameraCalibration:
    """Pinhole camera + tag model. Pixel coordinates follow OpenCV: integer = pixel centre, so
    the default principal point (319.5, 239.5) is the exact image centre."""

    width: int = 640
    height: int = 480
    fx: float = 320.0  # 90 deg horizontal field of view at 640 px
    fy: float = 320.0
    cx: float = 319.5
    cy: float = 239.5
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1 k2 p1 p2 k3 (OpenCV order)
    fps: float = 30.0
    tag_size_m: float = 0.20  # side of the far marker's outer black square
    tag_margin_m: float = 0.025  # white quiet zone around it (one bit cell): fills the face height
    tag_offset_m: float = 0.125  # far marker centre, right of the face centre (seen from outside)
    near_tag_size_m: float = 0.02  # the near marker at the face centre; 0 = none
    near_tag_margin_m: float = 0.0025  # one of its bit cells
    tag_dictionary: str = "DICT_APRILTAG_36h11"
    tags_per_module: int = 3
    mount: CameraMount = field(default_factory=CameraMount)
    module_width_m: float = MODULE_WIDTH_M
    module_height_m: float = MODULE_HEIGHT_M

    # -- derived -------------------------------------------------------------------------------

    @property
    def camera_matrix(self) -> list[list[float]]:
        return [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2 * math.atan((self.width / 2) / self.fx))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan((self.height / 2) / self.fy))

    @property
    def markers_per_face(self) -> int:
        return 2 if self.near_tag_size_m > 0 else 1

    @property
    def max_module_id(self) -> int:
        """Highest module id whose every tag id fits in the dictionary."""
        per_module = self.tags_per_module * self.markers_per_face
        return DICTIONARY_SIZES[self.tag_dictionary] // per_module

    @property
    def markers(self) -> tuple[TagMarker, ...]:
        """The markers on every tag face: far first, then near (if any)."""
        far = TagMarker("far", self.tag_size_m, self.tag_margin_m, self.tag_offset_m, 0)
        if self.near_tag_size_m <= 0:
            return (far,)
        ids_per_marker = self.tags_per_module * self.max_module_id
        near = TagMarker("near", self.near_tag_size_m, self.near_tag_margin_m, 0.0, ids_per_marker)
        return far, near

    # -- tag id mapping ------------------------------------------------------------------------

    def tag_id(self, module_id: int, face: Face, marker: TagMarker | None = None) -> int:
        """The id of `marker` (default: the far one) on `face` of module `module_id`;
        ValueError for FRONT or an unmappable module id."""
        if face not in TAG_FACE_ORDER:
            raise ValueError(f"the {face.value} face carries no tag")
        if not 1 <= module_id <= self.max_module_id:
            raise ValueError(f"module id {module_id} outside 1..{self.max_module_id}: no tags")
        base = 0 if marker is None else marker.id_base
        return base + self.tags_per_module * (module_id - 1) + TAG_FACE_ORDER.index(face)

    def decode_marker(self, tag_id: int) -> tuple[int, Face, TagMarker] | None:
        """(module_id, face, marker) for a tag id, None for an id outside the mapping."""
        per_marker = self.tags_per_module * self.max_module_id
        index, local = divmod(tag_id, per_marker)
        markers = self.markers
        if tag_id < 0 or index >= len(markers):
            return None
        module_index, face_index = divmod(local, self.tags_per_module)
        return module_index + 1, TAG_FACE_ORDER[face_index], markers[index]

    def decode_tag(self, tag_id: int) -> tuple[int, Face] | None:
        """(module_id, face) for a tag id (far or near), None for an id outside the mapping."""
        decoded = self.decode_marker(tag_id)
        return None if decoded is None else decoded[:2]

    # -- serialisation -------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["distortion"] = list(self.distortion)
        data["tag_id_rule"] = TAG_ID_RULE
        return {"format": FORMAT, **data}

    @classmethod
    def from_dict(cls, data: Any, source: str = "calibration") -> CameraCalibration:
        return _parse(data, source)


def _parse(data: Any, source: str) -> CameraCalibration:
    def fail(msg: str) -> CalibrationError:
        return CalibrationError(f"{source}: {msg}")

    if not isinstance(data, dict):
        raise fail("expected a JSON object")
    if data.get("format") != FORMAT:
        raise fail(f'"format" must be "{FORMAT}", got {data.get("format")!r}')
    known = {f.name for f in fields(CameraCalibration)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key in ("format", "tag_id_rule"):
            continue
        if key not in known:
            raise fail(f"unknown field {key!r}")
        kwargs[key] = value
    try:
        kwargs = _typed(kwargs)
    except (TypeError, ValueError) as exc:
        raise fail(str(exc)) from None
    cal = CameraCalibration(**kwargs)
    _check(cal, fail)
    return cal


def _typed(kwargs: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in kwargs.items():
        if key == "mount":
            if not isinstance(value, dict):
                raise TypeError("mount: expected an object")
            mount_fields = {f.name for f in fields(CameraMount)}
            unknown = set(value) - mount_fields
            if unknown:
                raise ValueError(f"mount: unknown field {sorted(unknown)[0]!r}")
            out[key] = CameraMount(**{k: _number(v, f"mount.{k}") for k, v in value.items()})
        elif key == "distortion":
            if not isinstance(value, list) or len(value) not in (4, 5, 8):
                raise ValueError("distortion: expected a list of 4, 5 or 8 numbers")
            out[key] = tuple(_number(v, "distortion") for v in value)
        elif key == "tag_dictionary":
            if value not in DICTIONARY_SIZES:
                raise ValueError(f"tag_dictionary: unsupported {value!r}")
            out[key] = value
        elif key in ("width", "height", "tags_per_module"):
            if not isinstance(value, int) or isinstance(value, bool):
                raise TypeError(f"{key}: expected an integer")
            out[key] = value
        else:
            out[key] = _number(value, key)
    return out


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise TypeError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _check(cal: CameraCalibration, fail: Any) -> None:
    if cal.width <= 0 or cal.height <= 0:
        raise fail("width and height must be positive")
    if cal.fx <= 0 or cal.fy <= 0 or cal.fps <= 0:
        raise fail("fx, fy and fps must be positive")
    if cal.tag_size_m <= 0 or cal.tag_margin_m < 0:
        raise fail("tag_size_m must be positive and tag_margin_m not negative")
    if cal.near_tag_size_m < 0 or cal.near_tag_margin_m < 0:
        raise fail("near_tag_size_m and near_tag_margin_m must not be negative")
    for marker in cal.markers:
        panel_half = marker.size_m / 2 + marker.margin_m
        if 2 * panel_half > cal.module_height_m + 1e-9:
            raise fail(f"{marker.name} tag plus margin must fit the face height")
        if abs(marker.offset_right_m) + panel_half > cal.module_width_m / 2 + 1e-9:
            raise fail(f"{marker.name} tag plus margin must fit the face width")
    if len(cal.markers) == 2:
        far, near = cal.markers
        if abs(far.offset_right_m) - far.size_m / 2 < near.size_m / 2 + near.margin_m:
            raise fail("the far tag must not cover the near tag's quiet zone")
    if cal.tags_per_module != len(TAG_FACE_ORDER):
        raise fail(f"tags_per_module must be {len(TAG_FACE_ORDER)}")


def load_calibration(path: str | Path) -> CameraCalibration:
    """Read a calibration JSON file; CalibrationError (one line) for anything unusable."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(
            f"{path}:{exc.lineno}:{exc.colno}: invalid JSON: {exc.msg}"
        ) from None
    return _parse(data, str(path))


def default_calibration() -> CameraCalibration:
    """The documented calibration file shipped beside this module (onboard/interfaces/calibration.json)."""
    return load_calibration(DEFAULT_CALIBRATION_PATH)


def calibration_dict(calibration: CameraCalibration | None = None) -> dict[str, Any]:
    """What the simulator serves on CALIBRATION_KEY (a queryable replying with this as JSON)."""
    return (calibration or default_calibration()).to_dict()


def calibration_bytes(calibration: CameraCalibration | None = None) -> bytes:
    return json.dumps(calibration_dict(calibration), separators=(",", ":")).encode()


def fetch_calibration(session: Any, timeout_s: float = 2.0) -> CameraCalibration:
    """Ask the simulator's queryable on CALIBRATION_KEY; CalibrationError if nobody answers."""
    for reply in session.get(CALIBRATION_KEY, timeout=timeout_s):
        if reply.ok is not None:
            raw = reply.ok.payload.to_bytes()
            try:
                data = json.loads(raw)
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise CalibrationError(f"{CALIBRATION_KEY}: invalid JSON: {exc}") from None
            return _parse(data, CALIBRATION_KEY)
    raise CalibrationError(f"{CALIBRATION_KEY}: no reply within {timeout_s:g} s")
