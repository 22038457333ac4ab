"""The simulated camera's renderer: what a module's front camera sees, from the world truth.

A pinhole camera (onboard/interfaces/calibration.py: 640x480, 90 deg horizontal field of view, no
distortion) sits at the centre of the module's FRONT face looking along its heading. Every other
module is drawn as a shaded cuboid with cv2.aruco DICT_APRILTAG_36h11 tags on its LEFT, RIGHT and
BACK faces, in perspective, with occlusion, near-plane clipping (geometry:
sitl_mock/camera_geometry.py), then the sensor's exposure variation and seeded Gaussian noise
(sitl_mock/sensor_model.py). Frames are grey uint8 (H x W).
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from onboard.interfaces.calibration import CameraCalibration, TagMarker, default_calibration
from onboard.interfaces.faces import TAG_FACES, Face
from sitl_mock.bodies import ModulePose, WorldSnapshot
from sitl_mock.camera_geometry import (
    NEAR_PLANE_M,
    CameraPose,
    FaceGeometry,
    any_contains,
    camera_pose,
    clip_near,
    draw_order,
    module_faces,
)
from sitl_mock.sensor_model import SensorModel, SensorNoise

log = logging.getLogger(__name__)

SUN_DIRECTION = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
TAG_BLACK, TAG_WHITE = 20, 240  # printed tag reflectance, as grey levels under full light
BODY_ALBEDO = 125.0  # grey level of a (dark) body face lit head-on
AMBIENT = 0.6  # fraction of light that reaches faces turned away from the sun
SKY_TOP, SKY_HORIZON, GROUND_HORIZON, GROUND_NEAR = 205, 180, 110, 80
LENS_COVERED_GREY = 8  # what the camera sees with another module pressed against it
# Pixels per tag bit cell at each texture level; steps of ~1.25x keep the magnification small.
MIP_CELL_PX = (2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 40)
TAG_CELLS = 8  # 36h11: 6x6 data bits + a one-cell black border
# A marker whose shortest side on screen is under this is drawn as a flat patch of its mean
# grey: the detector finds none under 12 px (0 of 10 frames at 10.7 and 12.3 px, 9 of 10 at
# 12.8), and drawing them was most of a frame with 40 modules in view (25 -> 16 ms).
MIN_TAG_PX = 10
BOX_MARGIN_PX = 2.0  # a module's image box is widened by its anti-aliased edge
# A module drawn as one flat shape is seen lit as the mean of its four sides.
FLAT_GREY = round(
    BODY_ALBEDO * (AMBIENT + (1 - AMBIENT) * (abs(SUN_DIRECTION[0]) + abs(SUN_DIRECTION[1])) / 4)
)
SUPERSAMPLE_UP_TO_PX = 160  # tags smaller than this on screen are drawn supersampled
MAX_SUPERSAMPLE = 4

_TAG_FACE_NAMES = {f.value: f for f in TAG_FACES}


# -- textures --------------------------------------------------------------------------------


class TagTextures:
    """Tag images with their white quiet zone, at several resolutions (mip levels), cached."""

    def __init__(self, calibration: CameraCalibration) -> None:
        self.calibration = calibration
        self.dictionary = cv2.aruco.getPredefinedDictionary(
            getattr(cv2.aruco, calibration.tag_dictionary)
        )
        self._cache: dict[tuple[int, int, int], np.ndarray] = {}
        self._means: dict[tuple[int, int], int] = {}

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

    def mean_grey(self, tag_id: int, marker: TagMarker, light: float) -> int:
        """The marker's mean grey (its bits and border, without the quiet zone), lit."""
        key = (tag_id, round(light * 20))
        grey = self._means.get(key)
        if grey is None:
            texture = self.get(tag_id, marker, 0, light)
            m = self.margin_px(0, marker)
            grey = self._means[key] = round(float(texture[m:-m, m:-m].mean()))
        return grey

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


def _fill_px(frame: np.ndarray, polygon_px: np.ndarray, grey: float) -> None:
    """A convex polygon (image pixels, sub-pixel exact: 1/16 px) filled with one grey,
    anti-aliased."""
    pts = np.rint(polygon_px * 16).astype(np.int32)
    level = round(min(max(float(grey), 0.0), 255.0))
    cv2.fillConvexPoly(frame, pts, level, lineType=cv2.LINE_AA, shift=4)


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
        self._background = self._make_background()
        self.noise = SensorNoise(self.sensor, cal.width, cal.height)
        self._side_planes = self._make_side_planes()
        markers = self.calibration.markers
        self._marker_halves = np.array([marker.size_m / 2 for marker in markers])
        self._marker_offsets = np.array([marker.offset_right_m for marker in markers])
        self._warned_ids: set[int] = set()
        # A module narrower than this on screen: its far tag would be under MIN_TAG_PX.
        biggest_tag = max(marker.size_m for marker in markers)
        self._flat_below_px = MIN_TAG_PX * self.calibration.module_width_m / biggest_tag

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

    # -- per frame --

    def render(self, snapshot: WorldSnapshot, viewer_id: int) -> np.ndarray:
        """Grey uint8 frame of what `viewer_id`'s camera sees. KeyError if it is not in the
        snapshot."""
        clean = self.render_clean(snapshot, viewer_id)
        return self.noise.apply(clean)

    def render_clean(self, snapshot: WorldSnapshot, viewer_id: int) -> np.ndarray:
        pose = camera_pose(snapshot.pose(viewer_id), self.calibration)
        others = [m for m in snapshot.modules if m.id != viewer_id]
        width, height = snapshot.module_width_m, snapshot.module_height_m
        if not others:
            return self._background.copy()
        centres = np.array([(m.x, m.y, m.z) for m in others])
        yaws = np.array([m.yaw for m in others])
        if any_contains(centres, yaws, pose.centre, width, height):
            return np.full_like(self._background, LENS_COVERED_GREY)  # e.g. docked on the front
        frame = self._background.copy()
        seen = self._may_be_seen(pose.to_camera(centres), width, height)
        visible = [m for m, keep in zip(others, seen, strict=True) if keep]
        boxes, corners_px = self._screen_boxes(centres[seen], yaws[seen], pose, width, height)
        # Small enough on screen that its biggest tag would be under MIN_TAG_PX: one flat
        # shape (its outline) instead of faces and tags. With 100 modules most of a docker's
        # view is such modules, and each cost ~0.4 ms drawn face by face.
        size = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) - 2 * BOX_MARGIN_PX
        flat = {m.id: k for k, m in enumerate(visible) if size[k] < self._flat_below_px}
        for module in draw_order(visible, pose.centre, width, height, boxes):
            k = flat.get(module.id)
            if k is None:
                self._draw_module(frame, module, pose, width, height)
            else:
                self._draw_outline(frame, corners_px[k])
        return frame

    def _draw_outline(self, frame: np.ndarray, corners_px: np.ndarray) -> None:
        hull = cv2.convexHull(corners_px.astype(np.float32))
        _fill_px(frame, hull.reshape(-1, 2), FLAT_GREY)

    def _screen_boxes(
        self, centres: np.ndarray, yaws: np.ndarray, pose: CameraPose, width: float, height: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Each cuboid's image bounding box (N x 4: x0, y0, x1, y1), widened by the
        anti-aliased edge's pixels, unbounded for one reaching behind the near plane; and its
        eight corners in the image (N x 8 x 2; meaningless for those)."""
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
        margin = BOX_MARGIN_PX
        boxes = np.column_stack(
            [
                u.min(axis=1) - margin,
                v.min(axis=1) - margin,
                u.max(axis=1) + margin,
                v.max(axis=1) + margin,
            ]
        )
        boxes[behind] = (-np.inf, -np.inf, np.inf, np.inf)
        return boxes, np.stack([u, v], axis=2)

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
        _fill_px(frame, self._project(polygon), grey)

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
        if side_px < MIN_TAG_PX:
            if side_px >= 2:
                _fill_px(frame, tag_px, self.textures.mean_grey(tag_id, marker, light))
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
