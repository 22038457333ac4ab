"""The simulated front camera of a module: renders what it sees from the world truth.

A pinhole camera (onboard/interfaces/calibration.py: 640x480, 90 deg horizontal field of view, no
distortion) sits at the centre of the module's FRONT face looking along its heading. Every other
module is drawn as a shaded cuboid with cv2.aruco DICT_APRILTAG_36h11 tags on its LEFT, RIGHT and
BACK faces, in perspective, with occlusion, near-plane clipping, per-frame exposure variation and
seeded Gaussian sensor noise. Frames are grey uint8 (H x W) unless CAP_PROP_CONVERT_RGB is set.

`SimCamera` has the cv2.VideoCapture interface (isOpened, read, grab, retrieve, release, get,
set); sitl_mock/sensors.py serves it to the agent as its `sim` camera.

Frames (see docs/CAMERA.md): world ENU; module body x forward, y left, z up; camera (OpenCV)
x right, y down, z along the optical axis.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from onboard.interfaces.calibration import CameraCalibration, TagMarker, default_calibration
from onboard.interfaces.enums import WORLD_KEY
from onboard.interfaces.faces import TAG_FACES, Face
from sitl_mock.bodies import ModulePose, WorldSnapshot

log = logging.getLogger(__name__)

NEAR_PLANE_M = 0.02
SUN_DIRECTION = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
TAG_BLACK, TAG_WHITE = 20, 240  # printed tag reflectance, as grey levels under full light
BODY_ALBEDO = 125.0  # grey level of a (dark) body face lit head-on
AMBIENT = 0.6  # fraction of light that reaches faces turned away from the sun
SKY_TOP, SKY_HORIZON, GROUND_HORIZON, GROUND_NEAR = 205, 180, 110, 80
LENS_COVERED_GREY = 8  # what the camera sees with another module pressed against it
# Pixels per tag bit cell at each texture level; steps of ~1.25x keep the magnification small.
MIP_CELL_PX = (2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 40)
TAG_CELLS = 8  # 36h11: 6x6 data bits + a one-cell black border
SUPERSAMPLE_UP_TO_PX = 160  # tags smaller than this on screen are drawn supersampled
MAX_SUPERSAMPLE = 4

# Face outward normals in the module body frame (x forward, y left, z up).
_FACE_NORMALS = {
    "front": (1.0, 0.0, 0.0),
    "back": (-1.0, 0.0, 0.0),
    "left": (0.0, 1.0, 0.0),
    "right": (0.0, -1.0, 0.0),
    "top": (0.0, 0.0, 1.0),
    "bottom": (0.0, 0.0, -1.0),
}
_TAG_FACE_NAMES = {f.value: f for f in TAG_FACES}

SnapshotSource = Callable[[], WorldSnapshot | None]


# -- geometry --------------------------------------------------------------------------------


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def body_to_camera_axes(pitch: float) -> np.ndarray:
    """Columns: camera x (right), y (down), z (optical axis) in the body frame."""
    cp, sp = math.cos(pitch), math.sin(pitch)
    z = np.array([cp, 0.0, sp])
    x = np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


@dataclass(frozen=True)
class CameraPose:
    """World -> camera transform: X_cam = rotation @ (X_world - centre)."""

    centre: np.ndarray
    rotation: np.ndarray

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        return (points_world - self.centre) @ self.rotation.T


def camera_pose(viewer: ModulePose, calibration: CameraCalibration) -> CameraPose:
    m = calibration.mount
    r_wb = yaw_matrix(viewer.yaw)
    centre = np.array([viewer.x, viewer.y, viewer.z]) + r_wb @ [m.forward_m, m.left_m, m.up_m]
    r_wc = r_wb @ body_to_camera_axes(m.pitch_rad)
    return CameraPose(centre=centre, rotation=r_wc.T)


@dataclass(frozen=True)
class FaceGeometry:
    """One face of a module's cuboid, in world coordinates."""

    name: str
    normal: np.ndarray
    centre: np.ndarray
    right: np.ndarray  # unit vector to a viewer's right, looking at the face from outside
    up: np.ndarray  # unit vector up the face (as seen from outside)
    half_right: float
    half_up: float

    def corners(self, half_right: float | None = None, half_up: float | None = None) -> np.ndarray:
        """Top-left, top-right, bottom-right, bottom-left, as seen from outside."""
        hr = self.half_right if half_right is None else half_right
        hu = self.half_up if half_up is None else half_up
        r, u, c = self.right * hr, self.up * hu, self.centre
        return np.array([c - r + u, c + r + u, c + r - u, c - r - u])


@dataclass(frozen=True)
class _FaceTemplates:
    """The six faces in the body frame, one row each."""

    names: tuple[str, ...]
    normals: np.ndarray
    centres: np.ndarray
    rights: np.ndarray
    ups: np.ndarray
    halves: np.ndarray  # half extents along right and up


@functools.lru_cache(maxsize=8)
def _face_templates(width: float, height: float) -> _FaceTemplates:
    half = {"x": width / 2, "y": width / 2, "z": height / 2}
    world_up = np.array([0.0, 0.0, 1.0])
    rows = []
    for name, n_body in _FACE_NORMALS.items():
        n = np.array(n_body)
        axis = "xyz"[int(np.argmax(np.abs(n)))]
        if axis == "z":  # top/bottom: "up" on the face points along the module heading
            up = np.array([1.0, 0.0, 0.0]) * (1.0 if n[2] > 0 else -1.0)
            extents = (width / 2, width / 2)
        else:
            up = world_up
            extents = (width / 2, height / 2)
        rows.append((name, n, n * half[axis], np.cross(up, n), up, extents))
    names, normals, centres, rights, ups, halves = zip(*rows, strict=True)
    return _FaceTemplates(names, *(np.array(a) for a in (normals, centres, rights, ups, halves)))


def module_faces(
    module: ModulePose, width: float, height: float, facing: np.ndarray | None = None
) -> list[FaceGeometry]:
    """The module's faces in world coordinates; with `facing` (a point), only those turned
    towards it."""
    t = _face_templates(width, height)
    r_bw = yaw_matrix(module.yaw).T  # rows times r_bw: each row rotated into the world
    normals, rights, ups = t.normals @ r_bw, t.rights @ r_bw, t.ups @ r_bw
    centres = np.array([module.x, module.y, module.z]) + t.centres @ r_bw
    if facing is None:
        chosen = range(len(t.names))
    else:
        chosen = np.flatnonzero(((facing - centres) * normals).sum(axis=1) > 0)
    return [
        FaceGeometry(t.names[i], normals[i], centres[i], rights[i], ups[i], *t.halves[i])
        for i in chosen
    ]


def _any_contains(
    centres: np.ndarray, yaws: np.ndarray, point: np.ndarray, width: float, height: float
) -> bool:
    """Whether `point` lies in (or on, within a millimetre) any of the cuboids (centres N x 3,
    yaws N)."""
    offset = point - centres
    c, s = np.cos(yaws), np.sin(yaws)
    forward = c * offset[:, 0] + s * offset[:, 1]  # the offset in each module's body frame
    left = -s * offset[:, 0] + c * offset[:, 1]
    slack = 1e-3
    inside = (
        (np.abs(forward) <= width / 2 + slack)
        & (np.abs(left) <= width / 2 + slack)
        & (np.abs(offset[:, 2]) <= height / 2 + slack)
    )
    return bool(inside.any())


def clip_near(points_cam: np.ndarray, near: float = NEAR_PLANE_M) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (N x 3, camera frame) to z >= near."""
    if points_cam[:, 2].min() >= near:
        return points_cam  # wholly in front: nothing to clip (the common case)
    out: list[np.ndarray] = []
    n = len(points_cam)
    for i in range(n):
        a, b = points_cam[i], points_cam[(i + 1) % n]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.empty((0, 3))


# -- draw order ------------------------------------------------------------------------------


def _camera_side(a: ModulePose, b: ModulePose, cam: np.ndarray, width: float, height: float) -> int:
    """+1 if a plane separating cuboids a and b has the camera on a's side (a may hide b),
    -1 if on b's side, 0 if they overlap. Touching (docked) cuboids share a face plane, which
    separates them."""
    if abs(a.z - b.z) >= height:
        mid = (a.z + b.z) / 2
        return 1 if (cam[2] - mid) * (a.z - b.z) > 0 else -1
    for yaw in (a.yaw, b.yaw):
        for phi in (yaw, yaw + math.pi / 2):
            axis = (math.cos(phi), math.sin(phi))
            pa, pb = a.x * axis[0] + a.y * axis[1], b.x * axis[0] + b.y * axis[1]
            ra, rb = _square_radius(a.yaw - phi, width), _square_radius(b.yaw - phi, width)
            if abs(pa - pb) >= ra + rb - 1e-9:
                mid = (pa + pb) / 2 + (ra - rb) / 2 * (1 if pa < pb else -1)
                pc = cam[0] * axis[0] + cam[1] * axis[1]
                return 1 if (pc - mid) * (pa - pb) > 0 else -1
    return 0


def _square_radius(angle: float, width: float) -> float:
    return width / 2 * (abs(math.cos(angle)) + abs(math.sin(angle)))


def draw_order(
    modules: list[ModulePose],
    cam: np.ndarray,
    width: float,
    height: float,
    screen_boxes: np.ndarray | None = None,
) -> list[ModulePose]:
    """Painter's order: a module that may hide another is drawn after it. Two disjoint convex
    cuboids always have a separating plane; the one on the camera's side may hide the other.
    That relation is not a total order, so a comparison sort cannot use it (sorted() once put a
    docked pair's far module after its near one, drawing the far tag over the near: square3,
    distance plan, seed 1, its step-2 docker never saw the tag). A topological sort does;
    among the modules it leaves free, and to break a cycle, the farthest goes first.
    With `screen_boxes` (N x 4: x0, y0, x1, y1 of each module's image), modules whose boxes do
    not meet are not ordered: neither can cover the other's pixels."""
    n = len(modules)
    distance = [math.dist((m.x, m.y, m.z), cam) for m in modules]
    hides: list[list[int]] = [[] for _ in range(n)]  # hides[i]: drawn after i
    blockers = [0] * n  # how many modules must be drawn before this one
    if screen_boxes is None:
        meets = np.ones((n, n), dtype=bool)
    else:
        lo, hi = screen_boxes[:, :2], screen_boxes[:, 2:]
        meets = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2)
    for i in range(n):
        for j in range(i + 1, n):
            if not meets[i, j]:
                continue
            side = _camera_side(modules[i], modules[j], cam, width, height)
            if side:
                near, far = (i, j) if side > 0 else (j, i)
                hides[far].append(near)
                blockers[near] += 1
    order: list[ModulePose] = []
    left = set(range(n))
    while left:
        ready = [i for i in left if blockers[i] <= 0] or list(left)
        k = max(ready, key=distance.__getitem__)
        order.append(modules[k])
        left.remove(k)
        for near in hides[k]:
            blockers[near] -= 1
    return order


# -- textures --------------------------------------------------------------------------------


class TagTextures:
    """Tag images with their white quiet zone, at several resolutions (mip levels), cached."""

    def __init__(self, calibration: CameraCalibration) -> None:
        self.calibration = calibration
        self.dictionary = cv2.aruco.getPredefinedDictionary(
            getattr(cv2.aruco, calibration.tag_dictionary)
        )
        self._cache: dict[tuple[int, int, int], np.ndarray] = {}

    def level_for(self, projected_side_px: float) -> int:
        """The finest level not finer than the image: bilinear sampling then magnifies, which
        keeps every edge's sub-pixel position; minifying would alias edges to the pixel grid."""
        level = 0
        for index, cell in enumerate(MIP_CELL_PX):
            if cell * TAG_CELLS <= projected_side_px:
                level = index
        return level

    @staticmethod
    def margin_px(level: int, marker: TagMarker) -> int:
        marker_px = MIP_CELL_PX[level] * TAG_CELLS
        return max(1, round(marker.margin_m / marker.size_m * marker_px))

    def get(self, tag_id: int, marker: TagMarker, level: int, light: float) -> np.ndarray:
        shade = round(light * 20)  # 5 % light steps keep the cache small
        key = (tag_id, level, shade)
        texture = self._cache.get(key)
        if texture is None:
            marker_px = MIP_CELL_PX[level] * TAG_CELLS
            image = cv2.aruco.generateImageMarker(self.dictionary, tag_id, marker_px)
            m = self.margin_px(level, marker)
            panel = cv2.copyMakeBorder(image, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
            lut = np.linspace(TAG_BLACK, TAG_WHITE, 256) * (shade / 20)
            texture = lut.clip(0, 255).astype(np.uint8)[panel]
            self._cache[key] = texture
        return texture


# -- renderer --------------------------------------------------------------------------------


@dataclass
class SensorModel:
    """Per-frame sensor effects. Seeded, so a run is reproducible."""

    noise_sigma: float = 3.0  # grey levels, Gaussian, independent per pixel
    exposure_jitter: float = 0.08  # std of the per-frame gain around 1
    brightness_jitter: float = 6.0  # std of the per-frame offset, grey levels
    seed: int = 0


class Renderer:
    """Draws one camera's view of a WorldSnapshot."""

    def __init__(
        self, calibration: CameraCalibration | None = None, sensor: SensorModel | None = None
    ) -> None:
        self.calibration = calibration or default_calibration()
        self.sensor = sensor or SensorModel()
        self.textures = TagTextures(self.calibration)
        cal = self.calibration
        self.k = np.array(cal.camera_matrix)
        self._rng = np.random.default_rng(self.sensor.seed)
        self._background = self._make_background()
        self._noise = self._make_noise_pool()
        self._side_planes = self._make_side_planes()
        markers = self.calibration.markers
        self._marker_halves = np.array([marker.size_m / 2 for marker in markers])
        self._marker_offsets = np.array([marker.offset_right_m for marker in markers])
        self._warned_ids: set[int] = set()

    # -- static parts --

    def _make_background(self) -> np.ndarray:
        cal = self.calibration
        rows = np.arange(cal.height, dtype=float)
        horizon = cal.cy - cal.fy * math.tan(cal.mount.pitch_rad)
        above = np.clip((horizon - rows) / cal.height, 0, 1)
        below = np.clip((rows - horizon) / cal.height, 0, 1)
        column = np.where(
            rows < horizon,
            SKY_HORIZON + (SKY_TOP - SKY_HORIZON) * above,
            GROUND_HORIZON + (GROUND_NEAR - GROUND_HORIZON) * below,
        )
        return np.repeat(column[:, None], cal.width, axis=1).round().astype(np.uint8)

    def _make_side_planes(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit normals, pointing out of the view, of its left/right planes in the camera's
        (x, z) and of its top/bottom planes in (y, z)."""
        cal = self.calibration
        planes = []
        for focal, lo, hi in (
            (cal.fx, -cal.cx - 0.5, cal.width - cal.cx - 0.5),
            (cal.fy, -cal.cy - 0.5, cal.height - cal.cy - 0.5),
        ):
            normals = np.array([[focal, -hi], [-focal, lo]])
            planes.append(normals / np.linalg.norm(normals, axis=1, keepdims=True))
        return planes[0], planes[1]

    def _make_noise_pool(self) -> np.ndarray | None:
        if self.sensor.noise_sigma <= 0:
            return None
        cal = self.calibration
        pool = self._rng.normal(0.0, self.sensor.noise_sigma, size=(2 * cal.height, cal.width))
        return np.rint(pool).astype(np.int16)

    # -- per frame --

    def render(self, snapshot: WorldSnapshot, viewer_id: int) -> np.ndarray:
        """Grey uint8 frame of what `viewer_id`'s camera sees. KeyError if it is not in the
        snapshot."""
        clean = self.render_clean(snapshot, viewer_id)
        return self.apply_sensor(clean)

    def render_clean(self, snapshot: WorldSnapshot, viewer_id: int) -> np.ndarray:
        pose = camera_pose(snapshot.pose(viewer_id), self.calibration)
        others = [m for m in snapshot.modules if m.id != viewer_id]
        width, height = snapshot.module_width_m, snapshot.module_height_m
        if not others:
            return self._background.copy()
        centres = np.array([(m.x, m.y, m.z) for m in others])
        yaws = np.array([m.yaw for m in others])
        if _any_contains(centres, yaws, pose.centre, width, height):
            return np.full_like(self._background, LENS_COVERED_GREY)  # e.g. docked on the front
        frame = self._background.copy()
        seen = self._may_be_seen(pose.to_camera(centres), width, height)
        visible = [m for m, keep in zip(others, seen, strict=True) if keep]
        boxes = self._screen_boxes(centres[seen], yaws[seen], pose, width, height)
        for module in draw_order(visible, pose.centre, width, height, boxes):
            self._draw_module(frame, module, pose, width, height)
        return frame

    def _screen_boxes(
        self, centres: np.ndarray, yaws: np.ndarray, pose: CameraPose, width: float, height: float
    ) -> np.ndarray:
        """Each cuboid's image bounding box (N x 4: x0, y0, x1, y1), widened by the
        anti-aliased edge's pixels; unbounded for one reaching behind the near plane."""
        half = np.array([width / 2, width / 2, height / 2])
        signs = np.array([(a, b, c) for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)])
        body = signs * half  # 8 x 3
        c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
        world = np.stack(
            [
                centres[:, None, 0] + c * body[:, 0] - s * body[:, 1],
                centres[:, None, 1] + s * body[:, 0] + c * body[:, 1],
                centres[:, None, 2] + body[:, 2],
            ],
            axis=2,
        )  # N x 8 x 3
        cam = pose.to_camera(world.reshape(-1, 3)).reshape(-1, 8, 3)
        behind = cam[:, :, 2].min(axis=1) < NEAR_PLANE_M
        depth = np.where(behind[:, None], 1.0, cam[:, :, 2])
        uvw = cam @ self.k.T
        u, v = uvw[:, :, 0] / depth, uvw[:, :, 1] / depth
        margin = 2.0
        boxes = np.column_stack(
            [
                u.min(axis=1) - margin,
                v.min(axis=1) - margin,
                u.max(axis=1) + margin,
                v.max(axis=1) + margin,
            ]
        )
        boxes[behind] = (-np.inf, -np.inf, np.inf, np.inf)
        return boxes

    def _may_be_seen(self, centres_cam: np.ndarray, width: float, height: float) -> np.ndarray:
        """Per module (its centre in the camera frame): not wholly behind the near plane nor
        outside the view, judged by its bounding sphere against the four side planes."""
        radius = math.hypot(width, width, height) / 2
        in_front = centres_cam[:, 2] >= NEAR_PLANE_M - radius
        # Rows: unit normals of the side planes (through the optical centre) in (x, z) and (y, z).
        x_planes, y_planes = self._side_planes
        outside_x = centres_cam[:, [0, 2]] @ x_planes.T > radius
        outside_y = centres_cam[:, [1, 2]] @ y_planes.T > radius
        return in_front & ~outside_x.any(axis=1) & ~outside_y.any(axis=1)

    def apply_sensor(self, frame: np.ndarray) -> np.ndarray:
        s = self.sensor
        gain = float(np.clip(self._rng.normal(1.0, s.exposure_jitter), 0.5, 1.5))
        offset = float(self._rng.normal(0.0, s.brightness_jitter))
        if gain != 1.0 or offset != 0.0:
            frame = cv2.convertScaleAbs(frame, alpha=gain, beta=offset)
        if self._noise is not None:
            row = int(self._rng.integers(0, self.calibration.height))
            frame = cv2.add(
                frame, self._noise[row : row + self.calibration.height], dtype=cv2.CV_8U
            )
        return frame

    def _draw_module(
        self, frame: np.ndarray, module: ModulePose, pose: CameraPose, width: float, height: float
    ) -> None:
        for face in module_faces(module, width, height, facing=pose.centre):
            light = AMBIENT + (1 - AMBIENT) * max(0.0, float(face.normal @ SUN_DIRECTION))
            self._fill(frame, pose.to_camera(face.corners()), BODY_ALBEDO * light)
            tag_face = _TAG_FACE_NAMES.get(face.name)
            if tag_face is not None:
                self._draw_tag(frame, module.id, tag_face, face, pose, light)

    def _project(self, points_cam: np.ndarray) -> np.ndarray:
        uvw = points_cam @ self.k.T
        return uvw[:, :2] / uvw[:, 2:3]

    def _fill(self, frame: np.ndarray, corners_cam: np.ndarray, grey: float) -> None:
        polygon = clip_near(corners_cam)
        if len(polygon) < 3:
            return
        pts = np.rint(self._project(polygon) * 16).astype(np.int32)
        grey_level = round(min(max(float(grey), 0.0), 255.0))
        cv2.fillConvexPoly(frame, pts, grey_level, lineType=cv2.LINE_AA, shift=4)

    def _draw_tag(
        self,
        frame: np.ndarray,
        module_id: int,
        face: Face,
        geometry: FaceGeometry,
        pose: CameraPose,
        light: float,
    ) -> None:
        cal = self.calibration
        try:
            tag_ids = [cal.tag_id(module_id, face, marker) for marker in cal.markers]
        except ValueError:
            if module_id not in self._warned_ids:
                self._warned_ids.add(module_id)
                log.warning("module %d is outside the tag id range: drawn without tags", module_id)
            return
        # Every marker of the face at once: one projection instead of one per marker.
        halves = self._marker_halves[:, None]
        centres = geometry.centre + geometry.right * self._marker_offsets[:, None]
        r, u = geometry.right * halves, geometry.up * halves
        corners = np.stack([centres - r + u, centres + r + u, centres + r - u, centres - r - u], 1)
        tags_cam = pose.to_camera(corners.reshape(-1, 3)).reshape(-1, 4, 3)
        for tag_id, marker, tag_cam in zip(tag_ids, cal.markers, tags_cam, strict=True):
            self._draw_marker(frame, tag_id, marker, geometry, pose, light, tag_cam)

    def _draw_marker(
        self,
        frame: np.ndarray,
        tag_id: int,
        marker: TagMarker,
        geometry: FaceGeometry,
        pose: CameraPose,
        light: float,
        tag_cam: np.ndarray,
    ) -> None:
        """`tag_cam`: the marker's corners in the camera frame (top-left first)."""
        # A tag cut by the near plane cannot be seen whole (so never detected): skip it.
        if tag_cam[:, 2].min() < NEAR_PLANE_M:
            return
        tag_px = self._project(tag_cam)
        edges = tag_px - tag_px[[3, 0, 1, 2]]
        side_px = math.sqrt(float(np.min((edges * edges).sum(axis=1))))
        if side_px < 4:
            return
        supersample = min(max(math.ceil(SUPERSAMPLE_UP_TO_PX / side_px), 1), MAX_SUPERSAMPLE)
        level = self.textures.level_for(side_px * supersample)
        texture = self.textures.get(tag_id, marker, level, light)
        self._warp(frame, texture, marker, level, geometry, pose, tag_cam[0], supersample)

    def _warp(
        self,
        frame: np.ndarray,
        texture: np.ndarray,
        marker: TagMarker,
        level: int,
        geometry: FaceGeometry,
        pose: CameraPose,
        tag_top_left_cam: np.ndarray,
        supersample: int,
    ) -> None:
        """Warp the panel texture onto the face: texture pixel centre (i, j) sits at
        panel_top_left + right * (i + 0.5) * k - up * (j + 0.5) * k, k metres per texel.

        Small tags are drawn `supersample` times finer and area-averaged down, as a sensor
        integrates light over each pixel: point-sampled edges would be off by up to ~0.06 px."""
        k = marker.size_m / (MIP_CELL_PX[level] * TAG_CELLS)
        margin = self.textures.margin_px(level, marker) * k
        r_cam, u_cam = pose.rotation @ geometry.right, pose.rotation @ geometry.up
        origin = tag_top_left_cam - r_cam * margin + u_cam * margin
        h_metric = self.k @ np.column_stack([r_cam, -u_cam, origin])
        texel = np.array([[k, 0.0, 0.5 * k], [0.0, k, 0.5 * k], [0.0, 0.0, 1.0]])
        h = h_metric @ texel
        side = texture.shape[0]
        corners = np.array(
            [[-0.5, -0.5], [side - 0.5, -0.5], [side - 0.5, side - 0.5], [-0.5, side - 0.5]]
        )
        projected = cv2.perspectiveTransform(corners[None], h)[0]
        x0, y0 = np.floor(projected.min(axis=0)).astype(int)
        x1, y1 = np.ceil(projected.max(axis=0)).astype(int) + 1
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, frame.shape[1]), min(y1, frame.shape[0])
        if x1 <= x0 or y1 <= y0:
            return
        f = supersample
        # Image pixel (x, y) covers sub-pixels f*(x - x0) + 0..f-1; sub-pixel centres sit at
        # x0 - 0.5 + (sx + 0.5) / f in image coordinates.
        to_sub = np.array(
            [[f, 0.0, f * (0.5 - x0) - 0.5], [0.0, f, f * (0.5 - y0) - 0.5], [0.0, 0.0, 1.0]]
        )
        roi = frame[y0:y1, x0:x1]
        size = (int(x1 - x0) * f, int(y1 - y0) * f)
        fine = roi if f == 1 else cv2.resize(roi, size, interpolation=cv2.INTER_NEAREST)
        cv2.warpPerspective(
            texture,
            to_sub @ h,
            size,
            dst=fine,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_TRANSPARENT,
        )
        if f > 1:
            roi[:] = cv2.resize(fine, roi.shape[::-1], interpolation=cv2.INTER_AREA)


# -- the VideoCapture-like camera ------------------------------------------------------------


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
