"""Tag detection and tag pose for docking, the same for a real and a simulated camera.

`TagDetector(calibration).detect(frame)` finds DICT_APRILTAG_36h11 markers (cv2.aruco), decodes
each id to (module id, face, marker) with the calibration's mapping, and measures the marker's
pose in the camera frame with cv2.solvePnP(SOLVEPNP_IPPE_SQUARE). Every tag face carries a far
and a near marker (onboard/interfaces/calibration.py); a detection's `relative` pose is that of the FACE
CENTRE (the docking target) computed from whichever marker it saw, and
`find_face(frame, module, face)` picks the better of the two for docking.

Camera frame (OpenCV): x right, y down, z along the optical axis. Tag frame (OpenCV's square
marker): origin at the tag centre, x to the tag's right, y up the tag, z out of the face (its
outward normal). `RelativePose`, what the docking loop steers on:
  lateral_m  = +x_cam of the tag centre: positive when the tag is right of the optical axis;
  vertical_m = -y_cam: positive when the tag is above the optical axis;
  distance_m = +z_cam: along the optical axis, positive in front;
  yaw_rad    = angle about the up axis (counter-clockwise positive, as ENU yaw) from the optical
               axis to the face's inward normal: turning the camera by +yaw_rad (to the left when
               positive) makes it look straight into the face. 0 when square to the face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from onboard.interfaces.calibration import CameraCalibration, TagMarker
from onboard.interfaces.faces import Face

# The near marker is preferred once it is this big in the image: below, its corners are too few
# pixels apart for a pose as good as the far marker's.
NEAR_PREFERRED_SIDE_PX = 40.0

WINDOW_EDGE_CLEARANCE_PX = 24  # aruco's largest threshold window is 23 px
NEAR_WINDOW_DEPTH_M = 0.01  # a face point this close to the camera plane: no window
Window = tuple[int, int, int, int]  # x0, y0, x1, y1: pixel columns x0..x1-1, rows y0..y1-1


@dataclass(frozen=True)
class RelativePose:
    lateral_m: float
    vertical_m: float
    distance_m: float
    yaw_rad: float

    def as_array(self) -> np.ndarray:
        return np.array([self.lateral_m, self.vertical_m, self.distance_m, self.yaw_rad])


@dataclass(frozen=True)
class TagDetection:
    tag_id: int
    module_id: int | None  # None for an id outside the module/face mapping
    face: Face | None
    corners_px: np.ndarray  # 4 x 2: tag top-left, top-right, bottom-right, bottom-left
    rvec: np.ndarray  # tag -> camera rotation (Rodrigues), shape (3,)
    tvec: np.ndarray  # marker centre in the camera frame, metres, shape (3,)
    relative: RelativePose  # of the face centre (the marker's offset on the face removed)
    reprojection_error_px: float
    marker: str = "far"  # which marker of the face: "far" or "near"

    @property
    def side_px(self) -> float:
        """The marker's shortest side in the image."""
        c = self.corners_px
        return float(np.min(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))

    @property
    def rotation(self) -> np.ndarray:
        return cv2.Rodrigues(self.rvec)[0]


def relative_pose(rvec: np.ndarray, tvec: np.ndarray, offset_right_m: float = 0.0) -> RelativePose:
    """The pose of the point `offset_right_m` LEFT of the marker centre on its face (the face
    centre, for a marker placed that far right of it)."""
    rotation = cv2.Rodrigues(np.asarray(rvec, dtype=float))[0]
    outward = rotation[:, 2]  # tag z axis (face normal, towards the camera) in the camera frame
    # Inward normal d = -outward; its heading left of the optical axis is atan2(-d_x, d_z).
    yaw = math.atan2(outward[0], -outward[2])
    centre = np.ravel(tvec) - rotation[:, 0] * offset_right_m
    x, y, z = (float(v) for v in centre)
    return RelativePose(lateral_m=x, vertical_m=-y, distance_m=z, yaw_rad=yaw)


def make_detector_parameters(refinement: str = "subpix") -> cv2.aruco.DetectorParameters:
    params = cv2.aruco.DetectorParameters()
    if refinement == "subpix":
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 4
        params.cornerRefinementMaxIterations = 30
        params.cornerRefinementMinAccuracy = 0.01
    elif refinement == "apriltag":
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    elif refinement == "contour":
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    elif refinement != "none":
        raise ValueError(f"unknown corner refinement {refinement!r}")
    return params


EDGE_REFINE_PASSES = 2
MIN_EDGE_CONTRAST = 20.0  # grey levels between the black border and the white quiet zone


EDGE_SAMPLES = 16  # points located along each edge


def refine_corners_by_edges(grey: np.ndarray, corners: np.ndarray) -> np.ndarray | None:
    """Corners as intersections of lines fitted to the marker's four outer edges.

    Why: cv2.cornerSubPix on the thin border of a small tag is biased inwards by a few tenths of
    a pixel (a centimetre of range at 2 m). Each edge point is located by the area under the
    normalised intensity step across the edge, which is unbiased for a symmetric blur and
    averages the noise. Returns None (keep the old corners) when an edge has too little contrast.
    """
    starts, ends = corners, np.roll(corners, -1, axis=0)  # edge k runs corner k -> k+1
    along = ends - starts
    lengths = np.linalg.norm(along, axis=1)
    if lengths.min() < 8:
        return None
    cell = float(lengths.mean()) / 8  # 36h11: 8 cells across, the outer ring black
    half = float(np.clip(0.6 * cell, 1.25, 6.0))  # stays inside the border and the quiet zone
    steps = np.linspace(-half, half, max(9, int(2 * half / 0.25) + 1))
    tangents = along / lengths[:, None]
    normals = np.column_stack([tangents[:, 1], -tangents[:, 0]])
    outward = np.einsum("ij,ij->i", normals, (starts + ends) / 2 - corners.mean(axis=0))
    normals *= np.where(outward < 0, -1.0, 1.0)[:, None]  # from the black border outwards
    t = np.linspace(0.15, 0.85, EDGE_SAMPLES)
    base = starts[:, None, :] + t[None, :, None] * along[:, None, :]  # 4 x S x 2
    samples = base[:, :, None, :] + steps[None, None, :, None] * normals[:, None, None, :]
    flat = samples.reshape(-1, len(steps), 2).astype(np.float32)
    profile = cv2.remap(grey, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR).astype(np.float64)
    profile = profile.reshape(4, EDGE_SAMPLES, len(steps))
    dark = profile[..., :2].mean(axis=2)
    contrast = np.maximum(profile[..., -2:].mean(axis=2) - dark, 1e-6)
    median_contrast = np.median(contrast, axis=1)
    if median_contrast.min() < MIN_EDGE_CONTRAST:
        return None
    darkness = np.clip(
        (dark[..., None] + contrast[..., None] - profile) / contrast[..., None], 0, 1
    )
    # Integral of the darkness over [-half, half] = edge offset + half (trapezoid rule).
    offset = np.trapezoid(darkness, steps, axis=2) - half  # 4 x S
    points = base + offset[..., None] * normals[:, None, :]
    weights = (contrast > 0.5 * median_contrast[:, None]).astype(np.float64)
    if weights.sum(axis=1).min() < 4:
        return None
    # Total-least-squares line per edge: centroid + principal direction of the points.
    centroid = np.einsum("es,esk->ek", weights, points) / weights.sum(axis=1)[:, None]
    d = (points - centroid[:, None, :]) * np.sqrt(weights)[..., None]
    scatter = np.einsum("esi,esj->eij", d, d)
    direction = np.linalg.eigh(scatter)[1][:, :, 1]  # eigenvector of the largest eigenvalue
    # Corner k joins edge k-1 and edge k: solve p + s u = q + r v.
    p, u = np.roll(centroid, 1, axis=0), np.roll(direction, 1, axis=0)
    q, v = centroid, direction
    det = u[:, 0] * -v[:, 1] - (-v[:, 0]) * u[:, 1]
    if np.abs(det).min() < 1e-6:
        return None
    rhs = q - p
    s = (rhs[:, 0] * -v[:, 1] - (-v[:, 0]) * rhs[:, 1]) / det
    refined = p + s[:, None] * u
    if np.max(np.linalg.norm(refined - corners, axis=1)) > max(2.0, 0.25 * cell):
        return None  # a fit this far off is wrong (occluded or cut edge): keep what we had
    return refined


def choose_face_marker(seen: list[TagDetection]) -> TagDetection | None:
    """Of one face's markers in a frame, the one to dock on (see TagDetector.find_face)."""
    by_marker = {d.marker: d for d in seen}
    near, far = by_marker.get("near"), by_marker.get("far")
    if near is not None and (far is None or near.side_px >= NEAR_PREFERRED_SIDE_PX):
        return near
    return far


class TagDetector:
    """Detects tags and measures their pose with one camera's calibration."""

    def __init__(
        self,
        calibration: CameraCalibration,
        refinement: str = "subpix",
        edge_refinement: bool = True,
    ) -> None:
        self.calibration = calibration
        self.edge_refinement = edge_refinement
        dictionary = cv2.aruco.getPredefinedDictionary(
            getattr(cv2.aruco, calibration.tag_dictionary)
        )
        self._dictionary, self._refinement = dictionary, refinement
        self._detector = cv2.aruco.ArucoDetector(dictionary, make_detector_parameters(refinement))
        self.camera_matrix = np.array(calibration.camera_matrix, dtype=np.float64)
        self.distortion = np.array(calibration.distortion, dtype=np.float64)
        self._far = calibration.markers[0]

    @staticmethod
    def _object_points(marker: TagMarker) -> np.ndarray:
        """The corner order SOLVEPNP_IPPE_SQUARE requires, matching aruco's corner order."""
        half = marker.size_m / 2
        return np.array(
            [[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0], [-half, -half, 0.0]]
        )

    def detect(
        self,
        frame: np.ndarray,
        tag_ids: frozenset[int] | None = None,
        window: Window | None = None,
    ) -> list[TagDetection]:
        """All tags found in a grey or BGR frame (only those in `tag_ids` when given, only
        inside `window` when given), nearest first; [] when none."""
        grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        x0, y0, x1, y1 = window or (0, 0, grey.shape[1], grey.shape[0])
        detector = self._detector if window is None else self._window_detector(window, grey)
        corners, ids, _ = detector.detectMarkers(grey[y0:y1, x0:x1])
        if ids is None or len(ids) == 0:  # OpenCV returns an empty tuple, not None
            return []
        if x0 or y0:
            origin = np.array([x0, y0], dtype=np.float64)
            corners = [c.astype(np.float64) + origin for c in corners]
        # Refining and solving is most of a crowded view's cost: only for the tags asked for.
        found = [
            (int(i), c)
            for c, i in zip(corners, np.ravel(ids), strict=True)
            if tag_ids is None or int(i) in tag_ids
        ]
        detections = [
            d
            for i, c in found
            if (d := self._measure(i, self._refine(grey, c.reshape(4, 2)))) is not None
        ]
        return sorted(detections, key=lambda d: d.relative.distance_m)

    def find(self, frame: np.ndarray, tag_id: int) -> TagDetection | None:
        """The detection of one marker id, or None."""
        return next(iter(self.detect(frame, frozenset((tag_id,)))), None)

    def _window_detector(self, window: Window, grey: np.ndarray) -> cv2.aruco.ArucoDetector:
        """aruco's marker size limits are rates of the image's larger side: for a window they
        are rescaled so that they stay the full frame's in pixels. Left as rates, a small
        window let noise specks through as candidates and cost more than the whole frame."""
        params = make_detector_parameters(self._refinement)
        scale = max(grey.shape) / max(window[2] - window[0], window[3] - window[1])
        params.minMarkerPerimeterRate *= scale
        params.maxMarkerPerimeterRate *= scale
        return cv2.aruco.ArucoDetector(self._dictionary, params)

    def find_face(self, frame: np.ndarray, module_id: int, face: Face) -> TagDetection | None:
        """The docking target: the face's near marker once it is big enough in the image (it
        stays in view to ~2 cm, the far one leaves it below ~0.25 m), else the far marker."""
        ids = self.face_tag_ids(module_id, face)
        return choose_face_marker(self.detect(frame, ids)) if ids else None

    def face_tag_ids(self, module_id: int, face: Face) -> frozenset[int]:
        """The ids of every marker on the face; empty for a face or module without tags."""
        try:
            return frozenset(
                self.calibration.tag_id(module_id, face, m) for m in self.calibration.markers
            )
        except ValueError:
            return frozenset()

    def _refine(self, grey: np.ndarray, corners: np.ndarray) -> np.ndarray:
        refined = corners.astype(np.float64)
        if not self.edge_refinement:
            return refined
        for _ in range(EDGE_REFINE_PASSES):
            better = refine_corners_by_edges(grey, refined)
            if better is None:
                break
            refined = better
        return refined

    def _solve(
        self, corners: np.ndarray, object_points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """IPPE_SQUARE, then Levenberg-Marquardt on the reprojection error. IPPE is exact for
        perfect corners but not least-squares for noisy ones: near square-on views its yaw was
        off 1.6 deg RMS at 0.3 m for 0.1 px corner noise, 0.08 deg after refinement."""
        # IPPE_SQUARE returns NaN for an exactly fronto-parallel square: fall back to the
        # iterative solver there (it converges fine in that case).
        for method in (cv2.SOLVEPNP_IPPE_SQUARE, cv2.SOLVEPNP_ITERATIVE):
            ok, rvec, tvec = cv2.solvePnP(
                object_points, corners, self.camera_matrix, self.distortion, flags=method
            )
            if ok and np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec)):
                break
        else:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(
            object_points, corners, self.camera_matrix, self.distortion, rvec, tvec
        )
        if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))) or tvec[2, 0] <= 0:
            return None
        return rvec, tvec

    def _measure(self, tag_id: int, corners: np.ndarray) -> TagDetection | None:
        decoded = self.calibration.decode_marker(tag_id)
        # An id outside the mapping is measured as a far marker with no offset.
        module_id, face, marker = decoded if decoded is not None else (None, None, self._far)
        object_points = self._object_points(marker)
        solved = self._solve(corners.astype(np.float64), object_points)
        if solved is None:
            return None
        rvec, tvec = solved
        projected, _ = cv2.projectPoints(
            object_points, rvec, tvec, self.camera_matrix, self.distortion
        )
        error = float(np.sqrt(np.mean(np.sum((projected.reshape(4, 2) - corners) ** 2, axis=1))))
        offset = marker.offset_right_m if decoded is not None else 0.0
        rvec, tvec = rvec.ravel(), tvec.ravel()
        return TagDetection(
            tag_id=tag_id,
            module_id=module_id,
            face=face,
            corners_px=corners.astype(np.float64),
            rvec=rvec,
            tvec=tvec,
            relative=relative_pose(rvec, tvec, offset),
            reprojection_error_px=error,
            marker=marker.name,
        )


class FaceTracker:
    """Finds one face's tag frame after frame, looking first where the face was last seen.

    Why: detectMarkers costs ~5 ms on a full frame with a crowd in view and grows with the
    area searched; the window around the face is a fraction of it. The window holds every
    marker the face carries (projected from the last pose) plus room for the motion between
    frames and for the detector's thresholding neighbourhood, so inside it the detector sees
    the same pixels around the tag as in the full frame. A frame where the face is not found
    in the window is searched whole."""

    MOTION_MARGIN = 0.5  # of the face's size in the image, each side
    MIN_MARGIN_PX = 48  # the edge clearance plus some motion

    def __init__(self, detector: TagDetector, module_id: int, face: Face) -> None:
        self.detector = detector
        self.module_id, self.face = module_id, face
        self.window: Window | None = None
        self._ids = detector.face_tag_ids(module_id, face)
        cal = detector.calibration
        # The face's printed area in the face frame (x right of the face centre, y up).
        reach = [(m.offset_right_m, m.size_m / 2 + m.margin_m) for m in cal.markers]
        self._extent = (
            min(o - r for o, r in reach),
            max(o + r for o, r in reach),
            max(r for _, r in reach),
        )

    def find(self, frame: np.ndarray) -> TagDetection | None:
        if not self._ids:
            return None
        seen = None
        if self.window is not None:
            seen = self.detector.detect(frame, self._ids, self.window)
            if not self._conclusive(seen, frame):
                seen = None
        if seen is None:
            seen = self.detector.detect(frame, self._ids)
        detection = choose_face_marker(seen)
        self.window = None if detection is None else self._window_around(detection, frame)
        return detection

    def _conclusive(self, seen: list[TagDetection], frame: np.ndarray) -> bool:
        """Whether the window's result is the full frame's: a marker was found, clear of the
        window's inner edges (one cut by them might be missed or mis-measured), and the far
        one was among them unless the near one is big enough to be chosen anyway."""
        if not seen:
            return False
        by_marker = {d.marker: d for d in seen}
        near = by_marker.get("near")
        if "far" not in by_marker and (near is None or near.side_px < NEAR_PREFERRED_SIDE_PX):
            return False
        x0, y0, x1, y1 = self.window or (0, 0, 0, 0)
        height, width = frame.shape[:2]
        clear = WINDOW_EDGE_CLEARANCE_PX
        for d in seen:
            (lo_x, lo_y), (hi_x, hi_y) = d.corners_px.min(axis=0), d.corners_px.max(axis=0)
            if (
                (x0 > 0 and lo_x < x0 + clear)
                or (y0 > 0 and lo_y < y0 + clear)
                or (x1 < width and hi_x > x1 - clear)
                or (y1 < height and hi_y > y1 - clear)
            ):
                return False
        return True

    def _window_around(self, detection: TagDetection, frame: np.ndarray) -> Window | None:
        marker = next(m for m in self.detector.calibration.markers if m.name == detection.marker)
        left, right, half_up = self._extent
        shift = -marker.offset_right_m  # the detected marker's frame -> the face's printed area
        area = np.array([[x + shift, y, 0.0] for x in (left, right) for y in (-half_up, half_up)])
        rotation, _ = cv2.Rodrigues(detection.rvec)
        if np.min((area @ rotation.T + detection.tvec)[:, 2]) <= NEAR_WINDOW_DEPTH_M:
            return None  # too close to bound by a projection: search everything
        pixels, _ = cv2.projectPoints(
            area,
            detection.rvec,
            detection.tvec,
            self.detector.camera_matrix,
            self.detector.distortion,
        )
        lo, hi = pixels.reshape(-1, 2).min(axis=0), pixels.reshape(-1, 2).max(axis=0)
        margin = np.maximum(self.MOTION_MARGIN * (hi - lo), self.MIN_MARGIN_PX)
        height, width = frame.shape[:2]
        x0, y0 = np.floor(np.maximum(lo - margin, 0)).astype(int)
        x1, y1 = np.ceil(np.minimum(hi + margin, (width, height))).astype(int)
        if x1 - x0 >= 0.8 * width and y1 - y0 >= 0.8 * height:
            return None  # hardly smaller than the frame
        return int(x0), int(y0), int(x1), int(y1)
