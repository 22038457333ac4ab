"""Docking vision on one core: simulated camera frames rendered per second, tag detection + pose
per second, and pose accuracy against the world truth.

    python3 -m benchmarks.docking_vision                 # table, written to results/docking_vision.md
    python3 -m benchmarks.docking_vision --frames 60     # quicker

The process is pinned to one CPU and OpenCV to one thread. Each scene is rendered `--frames`
times with sensor noise (sigma 3 grey levels) and exposure jitter (8 %); detection runs on those
frames. Truth comes from the snapshot geometry (tag centre and face normal in the camera frame).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from onboard.interfaces.calibration import CameraCalibration, default_calibration
from onboard.interfaces.faces import Face
from onboard.vision import FaceTracker, TagDetector
from sitl_mock.bodies import ModulePose, WorldSnapshot
from sitl_mock.camera import SimCamera
from sitl_mock.renderer import Renderer
from sitl_mock.sensor_model import SensorModel

RESULTS = Path(__file__).resolve().parent / "results" / "docking_vision.md"
Z = 1.5


@dataclass(frozen=True)
class Scene:
    name: str
    snapshot: WorldSnapshot
    target_tag: int | None  # the tag whose pose accuracy is measured


def docking_scene(
    cal: CameraCalibration, distance: float, lateral: float, yaw_deg: float
) -> WorldSnapshot:
    yaw = math.radians(yaw_deg)
    face = np.array([cal.mount.forward_m + distance, -lateral, Z])
    centre = face + cal.module_width_m / 2 * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    modules = [ModulePose(1, 0.0, 0.0, Z, 0.0), ModulePose(2, *map(float, centre), yaw=yaw)]
    return WorldSnapshot(0.0, modules, [[1], [2]])


def crowded_scene() -> WorldSnapshot:
    """A 3x3 structure 2 m ahead, four free modules around, the viewer in a 2-module structure."""
    modules = [ModulePose(1, 0.0, 0.0, Z, 0.0), ModulePose(2, 0.0, -0.5, Z, 0.0)]
    next_id = 3
    for row in range(3):
        for col in range(3):
            modules.append(ModulePose(next_id, 2.5 + 0.5 * row, -0.5 + 0.5 * col, Z, 0.0))
            next_id += 1
    for x, y, z, yaw in (
        (1.5, 1.2, 1.7, 0.6),
        (1.2, -1.3, 1.4, -2.0),
        (4.5, 0.3, 1.6, 2.5),
        (3.5, -2.0, 1.5, 1.0),
    ):
        modules.append(ModulePose(next_id, x, y, z, yaw))
        next_id += 1
    structures = [[1, 2], list(range(3, 12))] + [[i] for i in range(12, next_id)]
    return WorldSnapshot(0.0, modules, structures)


def crowd_scene(cal: CameraCalibration) -> WorldSnapshot:
    """The 1 m dock with 40 more modules beyond it (2 m apart, 3-13 m ahead, 12 m wide), as a
    41-module fleet hovering at its staging places looks to a docker."""
    modules = docking_scene(cal, 1.0, 0.0, 0.0).modules
    for k in range(40):
        row, col = divmod(k, 7)
        modules.append(ModulePose(3 + k, 3.0 + 2.0 * row, -6.0 + 2.0 * col, Z, 0.3 * k))
    return WorldSnapshot(0.0, modules, [[m.id] for m in modules])


def truth(cal: CameraCalibration, snap: WorldSnapshot, target: int, face: Face) -> np.ndarray:
    viewer, other = snap.pose(1), snap.pose(target)
    fx, fy, fz = other.face_centre(face, snap.module_width_m)
    dx, dy = fx - viewer.x, fy - viewer.y
    forward = dx * math.cos(viewer.yaw) + dy * math.sin(viewer.yaw) - cal.mount.forward_m
    left = -dx * math.sin(viewer.yaw) + dy * math.cos(viewer.yaw)
    yaw = (other.yaw + face.yaw_offset + math.pi - viewer.yaw + math.pi) % (2 * math.pi) - math.pi
    return np.array([-left, fz - viewer.z, forward, yaw])


def pin_to_one_core() -> str:
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"cpu {cpu}"
    return "not pinned"


@dataclass(frozen=True)
class Rate:
    cpu: float  # per second of this process's CPU time (what one core can do)
    wall: float  # per second of wall time (lower when other processes share the core)

    def __str__(self) -> str:
        return f"{self.cpu:.0f} / {self.wall:.0f}"


def rate_over(fn, items: Sequence) -> Rate:
    wall, cpu = time.perf_counter(), time.process_time()
    for item in items:
        fn(item)
    n = len(items)
    return Rate(n / (time.process_time() - cpu), n / (time.perf_counter() - wall))


def run(frames: int) -> list[str]:
    cal = default_calibration()
    detector = TagDetector(cal)
    back = cal.tag_id(2, Face.BACK)
    scenes = [
        Scene(
            f"dock {d:g} m{' yaw 10 deg, 0.1 m right' if yaw else ''}",
            docking_scene(cal, d, lat, yaw),
            back,
        )
        for d, lat, yaw in (
            (0.3, 0, 0),
            (1.0, 0, 0),
            (2.0, 0, 0),
            (0.3, 0.05, 10),
            (1.0, 0.1, 10),
            (2.0, 0.1, 10),
        )
    ]
    scenes.append(Scene("dock 1 m, 40 more modules 3-13 m beyond", crowd_scene(cal), back))
    scenes.append(Scene("crowded: 15 modules, 2-3 m", crowded_scene(), None))
    lines = [
        "| scene | render fr/s (CPU / wall) | detect+pose fr/s (CPU / wall) | tracked face fr/s (CPU / wall) | tags found | lateral err mm (mean/max) | vertical err mm | distance err mm | yaw err deg |",
        "|---|---:|---:|---:|---:|---|---|---|---|",
    ]
    for scene in scenes:
        renderer = Renderer(cal, SensorModel(seed=11))
        rendered = [renderer.render(scene.snapshot, 1) for _ in range(frames)]
        render_fps = rate_over(lambda _, s=scene, r=renderer: r.render(s.snapshot, 1), rendered)
        results = [detector.detect(f) for f in rendered]
        detect_fps = rate_over(detector.detect, rendered)
        found = np.mean([len(r) for r in results])
        tracked_fps = "-"
        if scene.target_tag is not None:  # as the agent docks: FaceTracker, window after frame 1
            tracker = FaceTracker(detector, 2, Face.BACK)
            tracked_fps = str(rate_over(tracker.find, rendered))
        cells = ["-"] * 4
        if scene.target_tag is not None:
            expected = truth(cal, scene.snapshot, 2, Face.BACK)
            errors = np.array(
                [
                    d.relative.as_array() - expected
                    for r in results
                    for d in r
                    if d.tag_id == scene.target_tag
                ]
            )
            if len(errors):
                errors = np.abs(errors) * [1000, 1000, 1000, 180 / math.pi]
                cells = [f"{errors[:, k].mean():.2f} / {errors[:, k].max():.2f}" for k in range(4)]
        lines.append(
            f"| {scene.name} | {render_fps} | {detect_fps} | {tracked_fps} | {found:.1f} | "
            + " | ".join(cells)
            + " |"
        )
    world = docking_scene(cal, 1.0, 0.0, 0.0)
    camera = SimCamera(1, lambda: world, paced=False)
    read_fps = rate_over(lambda _: camera.read(), range(frames))
    camera.release()
    lines.append("")
    lines.append(
        f"SimCamera.read() unpaced (callable source, dock 1 m scene): {read_fps} frames/s (CPU / wall)"
    )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150, help="frames per scene (default 150)")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    if args.frames < 1:
        parser.error("--frames must be >= 1")
    where = pin_to_one_core()
    table = run(args.frames)
    header = [
        "# Docking vision: camera rendering and tag detection on one core",
        "",
        f"`python3 -m benchmarks.docking_vision --frames {args.frames}` ({where}, OpenCV {cv2.__version__}, "
        "1 thread; 640x480 grey, 90 deg HFOV, 0.20 m AprilTag 36h11, noise sigma 3, exposure jitter 8 %). "
        "Errors are per frame (unfiltered) against the snapshot geometry; the machine is shared, so rates vary.",
        "",
    ]
    text = "\n".join(header + table) + "\n"
    print(text)
    if not args.no_write:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(text)


if __name__ == "__main__":
    main()
