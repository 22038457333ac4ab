"""Tag detection and tag pose for docking, the same for a real and a simulated camera.

`TagDetector(calibration).detect(frame)` finds DICT_APRILTAG_36h11 markers (cv2.aruco), decodes
each id to (module id, face, marker) with the calibration's mapping, and measures the marker's
pose in the camera frame with cv2.solvePnP(SOLVEPNP_IPPE_SQUARE). Every tag face carries a far
and a near marker (sitl_mock/calibration.py); a detection's `relative` pose is that of the FACE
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

from sitl_mock.bodies import Face
from sitl_mock.calibration import CameraCalibration, TagMarker

# The near marker is preferred once it is this big in the image: below, its corners are too few
# pixels apart for a pose as good as the far marker's.
NEAR_PREFERRED_SIDE_PX = 40.0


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

    def detect(self, frame: np.ndarray) -> list[TagDetection]:
        """All tags found in a grey or BGR frame, nearest first; [] when none."""
        grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self._detector.detectMarkers(grey)
        if ids is None or len(ids) == 0:  # OpenCV returns an empty tuple, not None
            return []
        detections = [
            d
            for c, i in zip(corners, np.ravel(ids), strict=True)
            if (d := self._measure(int(i), self._refine(grey, c.reshape(4, 2)))) is not None
        ]
        return sorted(detections, key=lambda d: d.relative.distance_m)

    def find(self, frame: np.ndarray, tag_id: int) -> TagDetection | None:
        """The detection of one marker id, or None."""
        return next((d for d in self.detect(frame) if d.tag_id == tag_id), None)

    def find_face(self, frame: np.ndarray, module_id: int, face: Face) -> TagDetection | None:
        """The docking target: the face's near marker once it is big enough in the image (it
        stays in view to ~2 cm, the far one leaves it below ~0.25 m), else the far marker."""
        seen = {
            d.marker: d for d in self.detect(frame) if d.module_id == module_id and d.face is face
        }
        near, far = seen.get("near"), seen.get("far")
        if near is not None and (far is None or near.side_px >= NEAR_PREFERRED_SIDE_PX):
            return near
        return far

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
