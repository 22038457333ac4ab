"""Tag detection + pose on rendered frames against the snapshot's geometry, and the tag filter."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from onboard.interfaces.calibration import default_calibration
from onboard.interfaces.faces import Face
from onboard.tag_filter import FilterConfig, TagFilter
from onboard.vision import FaceTracker, RelativePose, TagDetector
from sitl_mock.bodies import ModulePose, WorldSnapshot
from sitl_mock.renderer import Renderer
from sitl_mock.sensor_model import SensorModel

CAL = default_calibration()
CAMERA_HEIGHT = 1.5


def docking_scene(distance: float, lateral: float = 0.0, yaw: float = 0.0) -> WorldSnapshot:
    """Module 1 at the origin facing +x; module 2 placed so that its BACK face centre is
    `distance` ahead of module 1's camera and `lateral` to its right, turned by `yaw`."""
    camera = np.array([CAL.mount.forward_m, 0.0, CAMERA_HEIGHT])
    face_centre = camera + np.array([distance, -lateral, 0.0])
    centre = face_centre + CAL.module_width_m / 2 * np.array([math.cos(yaw), math.sin(yaw), 0])
    modules = [
        ModulePose(1, 0.0, 0.0, CAMERA_HEIGHT, 0.0),
        ModulePose(2, *(float(c) for c in centre), yaw=yaw),
    ]
    return WorldSnapshot(t=0.0, modules=modules, structures=[[1], [2]])


def truth(snapshot: WorldSnapshot, viewer_id: int, target_id: int, face: Face) -> RelativePose:
    """The tag's relative pose from the snapshot by plain trigonometry (not the renderer's code)."""
    viewer, target = snapshot.pose(viewer_id), snapshot.pose(target_id)
    fx, fy, fz = target.face_centre(face, snapshot.module_width_m)
    dx, dy = fx - viewer.x, fy - viewer.y
    forward = dx * math.cos(viewer.yaw) + dy * math.sin(viewer.yaw) - CAL.mount.forward_m
    left = -dx * math.sin(viewer.yaw) + dy * math.cos(viewer.yaw)
    inward_normal_yaw = target.yaw + face.yaw_offset + math.pi
    yaw = (inward_normal_yaw - viewer.yaw + math.pi) % (2 * math.pi) - math.pi
    return RelativePose(lateral_m=-left, vertical_m=fz - viewer.z, distance_m=forward, yaw_rad=yaw)


@pytest.fixture(scope="module")
def detector() -> TagDetector:
    return TagDetector(CAL)


@pytest.mark.parametrize(
    ("distance", "lateral", "yaw_deg", "tol_xy_mm", "tol_z_mm", "tol_yaw_deg"),
    [
        (0.3, 0.0, 0.0, 1.0, 1.0, 1.0),
        (1.0, 0.0, 0.0, 1.0, 2.0, 2.5),
        (2.0, 0.0, 0.0, 1.5, 4.0, 3.0),
        (0.3, 0.1, 10.0, 1.0, 1.0, 0.5),
        (1.0, 0.1, 10.0, 1.0, 2.0, 1.0),
        (2.0, 0.1, 10.0, 1.5, 4.0, 1.0),
    ],
)
def test_rendered_tag_pose_matches_the_snapshot_geometry(
    detector: TagDetector,
    distance: float,
    lateral: float,
    yaw_deg: float,
    tol_xy_mm: float,
    tol_z_mm: float,
    tol_yaw_deg: float,
) -> None:
    """The FAR marker sits 0.125 m beside the face centre: its face-centre estimate also carries
    that lever arm times the yaw error, mostly along the optical axis."""
    snapshot = docking_scene(distance, lateral, math.radians(yaw_deg))
    expected = truth(snapshot, 1, 2, Face.BACK)
    renderer = Renderer(CAL, SensorModel(seed=7))
    lever_mm = 1000 * CAL.tag_offset_m * math.sin(math.radians(tol_yaw_deg))
    for _ in range(3):  # three noisy frames, each must be accurate on its own
        found = [d for d in detector.detect(renderer.render(snapshot, 1)) if d.marker == "far"]
        assert [d.tag_id for d in found] == [CAL.tag_id(2, Face.BACK)]
        tag = found[0]
        assert (tag.module_id, tag.face) == (2, Face.BACK)
        got = tag.relative
        assert abs(got.lateral_m - expected.lateral_m) * 1000 < tol_xy_mm
        assert abs(got.vertical_m - expected.vertical_m) * 1000 < tol_xy_mm
        assert abs(got.distance_m - expected.distance_m) * 1000 < tol_z_mm + lever_mm
        assert abs(math.degrees(got.yaw_rad - expected.yaw_rad)) < tol_yaw_deg
        # relative = marker centre moved back along the marker's x axis to the face centre
        face_centre = tag.tvec - tag.rotation[:, 0] * CAL.tag_offset_m
        assert np.allclose(face_centre, [got.lateral_m, -got.vertical_m, got.distance_m])


@pytest.mark.parametrize(("distance", "lateral"), [(0.04, 0.0), (0.1, 0.005), (0.2, 0.01)])
def test_the_near_marker_measures_the_face_centre_up_close(
    detector: TagDetector, distance: float, lateral: float
) -> None:
    """Below ~0.22 m the far marker is out of the image; the near one at the face centre stays
    in view to ~2.5 cm and find_face picks it."""
    snapshot = docking_scene(distance, lateral, math.radians(1.0))
    expected = truth(snapshot, 1, 2, Face.BACK)
    frame = Renderer(CAL, SensorModel(seed=3)).render(snapshot, 1)
    tag = detector.find_face(frame, 2, Face.BACK)
    assert tag is not None and tag.marker == "near"
    assert tag.tag_id == CAL.tag_id(2, Face.BACK, CAL.markers[1])
    got = tag.relative
    assert abs(got.lateral_m - expected.lateral_m) * 1000 < 0.5
    assert abs(got.vertical_m - expected.vertical_m) * 1000 < 0.5
    assert abs(got.distance_m - expected.distance_m) * 1000 < 1.0
    assert abs(math.degrees(got.yaw_rad - expected.yaw_rad)) < 1.0


def test_find_face_prefers_the_far_marker_while_the_near_one_is_small(
    detector: TagDetector,
) -> None:
    frame = Renderer(CAL, SensorModel(seed=3)).render(docking_scene(0.35), 1)
    markers = {d.marker for d in detector.detect(frame)}
    assert markers == {"far", "near"}  # both decoded at 0.35 m...
    tag = detector.find_face(frame, 2, Face.BACK)
    assert tag is not None and tag.marker == "far"  # ...the near one is only ~18 px


def test_signs_of_the_relative_pose(detector: TagDetector) -> None:
    """Tag right of the axis and face turned left (target yaw +) -> lateral > 0 and yaw > 0."""
    snapshot = docking_scene(1.0, lateral=0.15, yaw=math.radians(20))
    got = detector.detect(Renderer(CAL).render(snapshot, 1))[0].relative
    assert got.lateral_m > 0.1
    assert math.radians(15) < got.yaw_rad < math.radians(25)


def test_nothing_found_is_an_empty_list_and_bgr_frames_work(detector: TagDetector) -> None:
    empty = np.full((CAL.height, CAL.width), 128, np.uint8)
    assert detector.detect(empty) == []
    frame = Renderer(CAL).render(docking_scene(1.0), 1)
    bgr = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    assert [d.tag_id for d in detector.detect(bgr) if d.marker == "far"] == [
        CAL.tag_id(2, Face.BACK)
    ]
    assert detector.find(bgr, CAL.tag_id(2, Face.LEFT)) is None


def crowded_approach(distance: float, lateral: float) -> WorldSnapshot:
    """The docking scene with a row of other modules 3 m behind the target, in view."""
    scene = docking_scene(distance, lateral)
    row = [ModulePose(10 + k, distance + 3.5, -2.0 + 0.8 * k, CAMERA_HEIGHT, 0.0) for k in range(6)]
    return WorldSnapshot(t=0.0, modules=scene.modules + row, structures=[[1], [2]])


def test_face_tracker_searches_near_the_face_and_measures_what_a_full_search_does(
    detector: TagDetector,
) -> None:
    """An approach from 2 m to 0.3 m with the target drifting sideways: after the first frame
    the tracker looks in a window around the face, and each pose is the full search's."""
    renderer = Renderer(CAL, SensorModel(seed=4))
    tracker = FaceTracker(detector, 2, Face.BACK)
    windows = []
    for k in range(12):
        frame = renderer.render(crowded_approach(2.0 - 0.15 * k, 0.02 * k - 0.1), 1)
        tracker_window = tracker.window
        got = tracker.find(frame)
        full = detector.find_face(frame, 2, Face.BACK)
        assert got is not None and full is not None
        assert got.marker == full.marker
        assert np.allclose(got.tvec, full.tvec, atol=1e-4) and np.allclose(
            got.rvec, full.rvec, atol=1e-4
        )
        windows.append(tracker_window)
    assert windows[0] is None  # nothing known yet: the whole frame
    assert all(w is not None for w in windows[1:8])  # then the window (far marker in view)
    x0, y0, x1, y1 = windows[1]
    assert (x1 - x0) * (y1 - y0) < 0.3 * CAL.width * CAL.height


def test_face_tracker_finds_a_face_that_jumped_out_of_its_window(detector: TagDetector) -> None:
    renderer = Renderer(CAL, SensorModel(seed=5))
    tracker = FaceTracker(detector, 2, Face.BACK)
    assert tracker.find(renderer.render(docking_scene(1.5, lateral=-0.6), 1)) is not None
    assert tracker.window is not None and tracker.window[2] < CAL.width / 2  # left half
    moved = tracker.find(renderer.render(docking_scene(1.5, lateral=0.6), 1))
    assert moved is not None and moved.relative.lateral_m > 0.5  # found by the full search
    assert tracker.window is not None and tracker.window[0] > CAL.width / 2
    assert tracker.find(np.full((CAL.height, CAL.width), 128, np.uint8)) is None
    assert tracker.window is None  # lost: the next frame is searched whole


# -- filter ----------------------------------------------------------------------------------


MEASUREMENT_SIGMA = (0.005, 0.005, 0.010, math.radians(2))  # at 1 m, as FilterConfig scales it


def moving_target(t: float) -> np.ndarray:
    return np.array([0.10 - 0.05 * t, 0.02, 1.2 - 0.1 * t, 0.1 + 0.02 * t])


def noisy(rng: np.random.Generator, t: float) -> RelativePose:
    truth_now = moving_target(t)
    d = truth_now[2]
    sigma = np.array(MEASUREMENT_SIGMA) * [d, d, d * d, d]
    return RelativePose(*(truth_now + rng.normal(0, sigma)))


def test_filter_converges_on_a_constant_velocity_target() -> None:
    rng = np.random.default_rng(3)
    config = FilterConfig(measurement_sigma=MEASUREMENT_SIGMA, process_noise=(1e-5,) * 4)
    tracker = TagFilter(config)
    filtered, raw = [], []
    for t in np.arange(0, 4, 1 / 30):
        measurement = noisy(rng, float(t))
        tracker.update(float(t), measurement)
        if t >= 3:  # the last second: compare filter and raw errors
            estimate = tracker.estimate()
            assert estimate is not None
            filtered.append(estimate.pose.as_array() - moving_target(float(t)))
            raw.append(measurement.as_array() - moving_target(float(t)))
    rms_filtered = np.sqrt(np.mean(np.square(filtered), axis=0))
    rms_raw = np.sqrt(np.mean(np.square(raw), axis=0))
    assert np.all(rms_filtered < 0.5 * rms_raw), (rms_filtered, rms_raw)
    final = tracker.estimate()
    assert final is not None
    assert np.allclose(final.velocity, [-0.05, 0.0, -0.1, 0.02], atol=0.02)
    assert tracker.rejected <= 1  # honest noise is (almost) never gated out


def test_filter_rejects_an_outlier_and_keeps_its_estimate() -> None:
    rng = np.random.default_rng(4)
    tracker = TagFilter()
    t = 0.0
    for t in np.arange(0, 2, 1 / 30):
        tracker.update(float(t), noisy(rng, float(t)))
    before = tracker.estimate()
    assert before is not None
    t_outlier = float(t) + 1 / 30
    wrong = RelativePose(*(moving_target(t_outlier) + np.array([0.3, 0.0, 0.5, 0.0])))
    assert tracker.update(t_outlier, wrong) is False
    after = tracker.estimate(t_outlier)
    assert after is not None
    assert np.all(np.abs(after.pose.as_array() - moving_target(t_outlier))[:3] < 0.01)
    assert tracker.update(t_outlier + 1 / 30, noisy(rng, t_outlier + 1 / 30)) is True


def test_filter_follows_a_real_jump_after_repeated_rejections() -> None:
    tracker = TagFilter(FilterConfig(max_consecutive_rejections=3))
    for k in range(30):
        tracker.update(k / 30, RelativePose(0.0, 0.0, 1.0, 0.0))
    jumped = RelativePose(0.4, 0.0, 1.6, 0.0)
    results = [tracker.update(1 + k / 30, jumped) for k in range(3)]
    assert results == [False, False, False]
    estimate = tracker.estimate()
    assert estimate is not None and abs(estimate.pose.lateral_m - 0.4) < 1e-9


def test_filter_reports_lost_after_the_timeout_and_restarts() -> None:
    tracker = TagFilter(FilterConfig(lost_timeout_s=0.5))
    assert tracker.is_lost(0.0) and tracker.estimate(0.0) is None
    tracker.update(0.0, RelativePose(0.0, 0.0, 1.0, 0.0))
    tracker.update(0.1, RelativePose(0.0, 0.0, 0.98, 0.0))
    assert not tracker.is_lost(0.55)
    assert tracker.predict(0.55) is not None
    assert tracker.is_lost(0.65)
    assert tracker.estimate(0.65) is None
    assert tracker.update(2.0, RelativePose(0.2, 0.0, 0.5, 0.0)) is True  # a new track
    estimate = tracker.estimate()
    assert estimate is not None and estimate.pose.distance_m == pytest.approx(0.5)


def test_filter_drops_measurements_older_than_its_state() -> None:
    tracker = TagFilter()
    tracker.update(1.0, RelativePose(0.0, 0.0, 1.0, 0.0))
    tracker.update(1.1, RelativePose(0.0, 0.0, 0.99, 0.0))
    assert tracker.update(1.05, RelativePose(0.0, 0.0, 0.995, 0.0)) is False
    estimate = tracker.estimate()
    assert estimate is not None and estimate.t == pytest.approx(1.1)
