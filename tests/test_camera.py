"""The simulated camera: what is drawn (tags, occlusion, clipping), its VideoCapture interface over
a callable and over Zenoh, and the calibration file and tag-id mapping."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

import sitl_mock.renderer as renderer_module
from onboard.agent_sensors import open_camera
from onboard.interfaces.calibration import (
    CalibrationError,
    CameraCalibration,
    calibration_bytes,
    default_calibration,
    fetch_calibration,
    load_calibration,
)
from onboard.interfaces.enums import CALIBRATION_KEY, WORLD_KEY
from onboard.interfaces.faces import TAG_FACES, Face
from onboard.interfaces.sensors import SensorContext
from onboard.interfaces.zenoh_session import open_session
from onboard.opencv_camera import OpenCvCamera
from onboard.vision import TagDetector
from sitl_mock.bodies import ModulePose, WorldSnapshot
from sitl_mock.camera import SimCamera
from sitl_mock.renderer import Renderer
from sitl_mock.sensor_model import SensorModel
from tests.support.ports import free_tcp_port

CAL = default_calibration()
Z = 1.5
QUIET = SensorModel(noise_sigma=0.0, exposure_jitter=0.0, brightness_jitter=0.0)


def snapshot(*modules: ModulePose, t: float = 0.0) -> WorldSnapshot:
    return WorldSnapshot(t=t, modules=list(modules), structures=[[m.id] for m in modules])


def viewer() -> ModulePose:
    return ModulePose(1, 0.0, 0.0, Z, 0.0)


def ahead(module_id: int, x: float, y: float = 0.0, yaw: float = 0.0) -> ModulePose:
    return ModulePose(module_id, x, y, Z, yaw)


@pytest.fixture(scope="module")
def detector() -> TagDetector:
    return TagDetector(CAL)


def seen_ids(detector: TagDetector, world: WorldSnapshot, viewer_id: int = 1) -> list[int]:
    """The far markers seen (every tag face also has a near one, seen only up close)."""
    frame = Renderer(CAL).render(world, viewer_id)
    return sorted(d.tag_id for d in detector.detect(frame) if d.marker == "far")


# -- what is drawn ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("yaw", "face"), [(0.0, Face.BACK), (math.pi / 2, Face.LEFT), (-math.pi / 2, Face.RIGHT)]
)
def test_the_face_turned_to_the_camera_shows_its_tag(
    detector: TagDetector, yaw: float, face: Face
) -> None:
    assert seen_ids(detector, snapshot(viewer(), ahead(2, 1.5, yaw=yaw))) == [CAL.tag_id(2, face)]


def test_front_faces_carry_no_tag_but_the_module_is_drawn(detector: TagDetector) -> None:
    facing_us = snapshot(viewer(), ahead(2, 1.5, yaw=math.pi))
    assert seen_ids(detector, facing_us) == []
    empty = Renderer(CAL, QUIET).render(snapshot(viewer()), 1)
    drawn = Renderer(CAL, QUIET).render(facing_us, 1)
    assert np.count_nonzero(drawn != empty) > 2000  # the module's body is there


def test_a_nearer_module_hides_the_tag_behind_it(detector: TagDetector) -> None:
    target = ahead(2, 2.5)
    assert seen_ids(detector, snapshot(viewer(), target)) == [CAL.tag_id(2, Face.BACK)]
    blocker = ahead(3, 1.2)
    # Listed in either order, the nearer module wins: only its own tag is visible.
    for modules in ((viewer(), target, blocker), (viewer(), blocker, target)):
        assert seen_ids(detector, snapshot(*modules)) == [CAL.tag_id(3, Face.BACK)]


def test_the_frame_does_not_depend_on_the_order_modules_are_listed() -> None:
    """Painter's order comes from the geometry: a docked row seen obliquely, free modules
    around it, listed forwards and backwards, render the same frame."""
    row = [ModulePose(2 + k, 1.5 + 0.5 * k, 0.5, Z, 0.0) for k in range(3)]  # docked, touching
    free = [ModulePose(5, 2.2, -0.4, Z + 0.1, 0.7), ModulePose(6, 3.5, 0.0, Z - 0.2, 2.0)]
    modules = [viewer(), *row, *free]
    forwards = Renderer(CAL, QUIET).render(snapshot(*modules), 1)
    backwards = Renderer(CAL, QUIET).render(snapshot(*reversed(modules)), 1)
    assert np.array_equal(forwards, backwards)


def test_a_crowd_renders_as_if_every_pair_of_modules_were_ordered(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Only modules whose images meet are ordered against each other (the rest cannot cover
    one another). A 40-module crowd behind two near modules that the farther-first rule would
    draw wrongly (2 is farther by its centre yet hides part of 3) renders as with every pair
    ordered."""
    near = [ModulePose(2, 1.28, -0.42, 1.483, 2.764), ModulePose(3, 1.018, 0.196, 1.677, 1.32)]
    crowd = [
        ModulePose(10 + k, 3 + 2.0 * (k // 8), -7 + 2.0 * (k % 8), Z, 0.4 * k) for k in range(40)
    ]
    world = snapshot(viewer(), *near, *crowd)
    pruned = Renderer(CAL, QUIET).render(world, 1)
    every_pair = renderer_module.draw_order  # as the renderer calls it
    monkeypatch.setattr(
        renderer_module, "draw_order", lambda m, cam, w, h, boxes=None: every_pair(m, cam, w, h)
    )
    assert np.array_equal(pruned, Renderer(CAL, QUIET).render(world, 1))
    monkeypatch.setattr(  # the scene does depend on the order: farther-first is not the same
        renderer_module,
        "draw_order",
        lambda m, cam, w, h, boxes=None: sorted(m, key=lambda p: -math.dist((p.x, p.y, p.z), cam)),
    )
    assert not np.array_equal(pruned, Renderer(CAL, QUIET).render(world, 1))


def test_the_near_module_of_a_docked_pair_is_drawn_over_the_far_one(
    detector: TagDetector,
) -> None:
    """A demo scene (square3, distance plan, seed 1, step 2): the docker looks at the tag face
    of module 3, docked in front of module 1, whose tag face points the same way. A comparison
    sort of the painter's order (not a total order) drew 1 over 3 whenever the five other
    modules were in the list, and the tag was never seen."""
    poses = [
        (1, -4.477, -2.432, 2.486, 1.5641), (2, -2.178, -2.291, 2.43, 3.1416),
        (3, -3.977, -2.435, 2.486, 3.1349), (4, -1.337, 2.036, 2.438, -3.1194),
        (5, -1.837, 2.025, 2.438, -3.1194), (6, 7.42, 2.073, 2.739, -3.1228),
        (7, -1.848, 2.525, 2.438, -1.5486), (8, -0.417, 6.672, 2.616, -1.5926),
        (9, 0.083, 6.661, 2.616, 3.1197),
    ]  # fmt: skip
    world = WorldSnapshot(
        t=0.0,
        modules=[ModulePose(*pose) for pose in poses],
        structures=[[1, 3], [2], [4, 5, 7], [6], [8, 9]],
    )
    assert CAL.tag_id(3, Face.BACK) in seen_ids(detector, world, viewer_id=2)


def test_a_module_of_the_viewers_structure_blocks_the_view(detector: TagDetector) -> None:
    target = ModulePose(2, 1.75, 0.9, Z, 0.0)  # back face 30 deg left of the optical axis
    assert CAL.tag_id(2, Face.BACK) in seen_ids(detector, snapshot(viewer(), target))
    # An L-shaped structure: module 3 docked on the viewer's left, module 4 in front of module 3.
    left_mate, corner_mate = ModulePose(3, 0.0, 0.5, Z, 0.0), ModulePose(4, 0.5, 0.5, Z, 0.0)
    world = WorldSnapshot(0.0, [viewer(), target, left_mate, corner_mate], [[1, 3, 4], [2]])
    seen = seen_ids(detector, world)
    assert CAL.tag_id(2, Face.BACK) not in seen
    assert CAL.tag_id(2, Face.RIGHT) in seen  # the target's right face still shows past it


def test_a_module_docked_on_the_camera_face_covers_the_lens(detector: TagDetector) -> None:
    front_mate = ModulePose(4, 0.5, 0.0, Z, 0.0)
    world = WorldSnapshot(0.0, [viewer(), ahead(2, 2.5), front_mate], [[1, 4], [2]])
    frame = Renderer(CAL).render(world, 1)
    assert frame.mean() < 30
    assert detector.detect(frame) == []


@pytest.mark.parametrize(
    "module",
    [
        ModulePose(2, -1.5, 0.0, Z, math.pi),  # behind the camera, its back face turned to us
        ModulePose(
            2, 1.0, 2.5, Z, -math.pi / 2
        ),  # about 66 deg to the left: outside the 90 deg view
        ModulePose(2, 1.0, 0.0, Z + 2.0, 0.0),  # high above: outside the vertical view
    ],
)
def test_modules_behind_or_outside_the_view_are_not_drawn(
    detector: TagDetector, module: ModulePose
) -> None:
    empty = Renderer(CAL, QUIET).render(snapshot(viewer()), 1)
    frame = Renderer(CAL, QUIET).render(snapshot(viewer(), module), 1)
    assert np.array_equal(frame, empty)
    assert seen_ids(detector, snapshot(viewer(), module)) == []


def test_a_module_cut_by_the_image_plane_is_clipped_not_mirrored() -> None:
    """A module reaching behind the camera: its part in front is drawn, nothing from behind."""
    beside = ModulePose(2, 0.3, 0.5, Z, 0.0)  # x 0.05..0.55: partly behind the camera (x 0.25)
    frame = Renderer(CAL, QUIET).render(snapshot(viewer(), beside), 1)
    empty = Renderer(CAL, QUIET).render(snapshot(viewer()), 1)
    changed = np.nonzero(frame != empty)
    assert changed[1].size > 0
    assert changed[1].max() < CAL.cx  # only the left half of the image shows it


def test_noise_is_seeded_and_exposure_varies_between_frames() -> None:
    world = snapshot(viewer(), ahead(2, 1.5))
    a, b = Renderer(CAL, SensorModel(seed=5)), Renderer(CAL, SensorModel(seed=5))
    first = a.render(world, 1)
    assert np.array_equal(first, b.render(world, 1))
    second = a.render(world, 1)
    assert not np.array_equal(first, second)
    assert abs(float(first.mean()) - float(second.mean())) > 0.05


def test_a_module_beyond_the_tag_id_range_is_drawn_without_tags(detector: TagDetector) -> None:
    world = snapshot(viewer(), ahead(CAL.max_module_id + 1, 1.5))
    assert seen_ids(detector, world) == []


# -- the VideoCapture-like interface ---------------------------------------------------------


def test_sim_camera_behaves_like_a_video_capture(detector: TagDetector) -> None:
    world = snapshot(viewer(), ahead(2, 1.5), t=12.5)
    camera = SimCamera(1, lambda: world, paced=False)
    assert camera.isOpened()
    assert camera.get(cv2.CAP_PROP_FRAME_WIDTH) == 640
    assert camera.get(cv2.CAP_PROP_FRAME_HEIGHT) == 480
    assert camera.get(cv2.CAP_PROP_FPS) == 30
    ok, frame = camera.read()
    assert ok and frame is not None and frame.shape == (480, 640) and frame.dtype == np.uint8
    assert [d.tag_id for d in detector.detect(frame)] == [CAL.tag_id(2, Face.BACK)]
    assert camera.get(cv2.CAP_PROP_POS_MSEC) == pytest.approx(12500)
    assert camera.set(cv2.CAP_PROP_CONVERT_RGB, 1)
    ok, bgr = camera.read()
    assert ok and bgr is not None and bgr.shape == (480, 640, 3)
    assert not camera.set(cv2.CAP_PROP_FRAME_WIDTH, 320)  # resolution fixed by calibration
    assert camera.set(cv2.CAP_PROP_FPS, 15) and camera.get(cv2.CAP_PROP_FPS) == 15
    assert camera.get(cv2.CAP_PROP_POS_FRAMES) == 2
    paced = SimCamera(1, lambda: world, paced=True)
    assert paced.set(cv2.CAP_PROP_FPS, 500)
    assert all(paced.read()[0] for _ in range(3))  # blocks to the frame rate, then delivers
    camera.release()
    assert not camera.isOpened()
    assert camera.read() == (False, None)


def test_sim_camera_read_fails_without_a_snapshot_or_its_module() -> None:
    assert SimCamera(1, lambda: None, paced=False).read() == (False, None)
    other = snapshot(ahead(2, 1.5))
    assert SimCamera(1, lambda: other, paced=False).read() == (False, None)


def test_cameras_are_chosen_by_name_or_else_are_opencv_devices() -> None:
    context = SensorContext(module_id=1, zenoh=None, calibration=CAL)
    with pytest.raises(ValueError, match="needs --zenoh"):
        open_camera("sim", context)  # registered by sitl_mock: needs the simulator's session
    with pytest.raises(ValueError, match="no camera registered by that name"):
        open_camera("webcam", context)  # neither registered nor a device
    device = open_camera("/nonexistent/video.avi", context)  # no camera of that name: a device
    try:
        assert isinstance(device, OpenCvCamera) and device.read() is None
    finally:
        device.close()


def test_sim_camera_over_zenoh_and_calibration_query(detector: TagDetector) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    sim = open_session(listen=[endpoint])
    stop = threading.Event()
    try:
        queryable = sim.declare_queryable(
            CALIBRATION_KEY, lambda q: q.reply(CALIBRATION_KEY, calibration_bytes())
        )
        publisher = sim.declare_publisher(WORLD_KEY)
        world = snapshot(viewer(), ahead(2, 1.5), t=3.0).to_bytes()

        def publish() -> None:  # the world at 50 Hz, as the simulator does
            while not stop.wait(0.02):
                publisher.put(world)

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        camera = SimCamera.from_zenoh(1, connect=[endpoint], paced=False, first_frame_timeout_s=10)
        try:
            ok, frame = camera.read()
            assert ok and frame is not None
            assert [d.tag_id for d in detector.detect(frame)] == [CAL.tag_id(2, Face.BACK)]
            assert camera.get(cv2.CAP_PROP_POS_MSEC) == pytest.approx(3000)
            agent = open_session(connect=[endpoint])
            try:
                assert fetch_calibration(agent, timeout_s=5) == CAL
            finally:
                agent.close()
        finally:
            camera.release()
            queryable.undeclare()
    finally:
        stop.set()
        sim.close()


def test_fetch_calibration_without_a_simulator_is_one_clear_error() -> None:
    lonely = open_session()  # no endpoints: nobody can answer
    try:
        with pytest.raises(CalibrationError, match="no reply"):
            fetch_calibration(lonely, timeout_s=0.5)
    finally:
        lonely.close()


# -- calibration and the id mapping ----------------------------------------------------------


def test_tag_id_mapping_round_trips_over_every_module_and_face() -> None:
    ids = set()
    for module_id in range(1, CAL.max_module_id + 1):
        for face in TAG_FACES:
            tag_id = CAL.tag_id(module_id, face)
            assert CAL.decode_tag(tag_id) == (module_id, face)
            ids.add(tag_id)
            near_id = CAL.tag_id(module_id, face, CAL.markers[1])
            assert CAL.decode_marker(near_id) == (module_id, face, CAL.markers[1])
            ids.update((tag_id, near_id))
    # Far and near markers: two ids per tag face, all distinct, within the 587 of 36h11.
    assert len(ids) == 2 * 3 * CAL.max_module_id == 582 and max(ids) == 581
    assert CAL.tag_id(1, Face.LEFT) == 0 and CAL.tag_id(2, Face.BACK) == 5
    assert CAL.tag_id(2, Face.BACK, CAL.markers[1]) == 5 + 291
    with pytest.raises(ValueError, match="no tag"):
        CAL.tag_id(1, Face.FRONT)
    with pytest.raises(ValueError, match="outside"):
        CAL.tag_id(CAL.max_module_id + 1, Face.BACK)
    assert CAL.decode_tag(582) is None and CAL.decode_tag(-1) is None


def test_calibration_file_round_trips_and_describes_the_camera(tmp_path: Path) -> None:
    assert CameraCalibration() == CAL  # the shipped file is the documented default
    assert CAL.hfov_deg == pytest.approx(90.0)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(CAL.to_dict()))
    assert load_calibration(path) == CAL
    assert CameraCalibration.from_dict(CAL.to_dict()) == CAL


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{not json", "invalid JSON"),
        ('{"format": "other"}', "format"),
        ('{"format": "modquad-camera/1", "fx": "wide"}', "fx"),
        ('{"format": "modquad-camera/1", "lens": 3}', "unknown field"),
        ('{"format": "modquad-camera/1", "tag_size_m": 0.3}', "fit the face"),
    ],
)
def test_bad_calibration_files_are_one_clear_error(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=message) as info:
        load_calibration(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.json")
