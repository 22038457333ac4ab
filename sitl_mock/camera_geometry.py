"""The simulated camera's geometry: its pose on a module, the modules' faces as seen from it,
near-plane clipping and the painter's order the renderer (sitl_mock/renderer.py) draws in.

Frames (see docs/CAMERA.md): world ENU; module body x forward, y left, z up; camera (OpenCV)
x right, y down, z along the optical axis.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from onboard.interfaces.calibration import CameraCalibration
from sitl_mock.bodies import ModulePose

NEAR_PLANE_M = 0.02

# Face outward normals in the module body frame (x forward, y left, z up).
_FACE_NORMALS = {
    "front": (1.0, 0.0, 0.0),
    "back": (-1.0, 0.0, 0.0),
    "left": (0.0, 1.0, 0.0),
    "right": (0.0, -1.0, 0.0),
    "top": (0.0, 0.0, 1.0),
    "bottom": (0.0, 0.0, -1.0),
}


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


def any_contains(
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
