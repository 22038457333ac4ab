"""Docking benchmark: the onboard docking loop flown in-process against the simulator's world.

Each trial: a waiting structure hovers; the docking structure's master stages by GPS (the
simulator's metre-level GPS, noise 1 m per axis per vehicle, wind on) at a stand-off in front of
the target tag face, then the agent's own loop (SimCamera renderer -> TagDetector -> TagFilter ->
DockingSession) flies it onto the face until the magnets snap. Frames at the camera's 30 Hz,
world stepped in lock-step (simulated time, as fast as the CPU allows).

    python3 -m benchmarks.docking [--trials 100] [--big-trials 30] [--seed 0]

Prints a table and writes benchmarks/results/docking.md.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from benchmarks.tables import kept_notes
from gcs.staging import StagingConfig
from onboard.docking import DOCKING_FILTER, DockingSession
from onboard.docking_control import BodyVelocity, to_rel_pose
from onboard.interfaces.calibration import TagMarker, default_calibration
from onboard.interfaces.faces import TAG_FACES, Face
from onboard.interfaces.phases import Dock
from onboard.tag_filter import TagFilter
from onboard.vision import FaceTracker, RelativePose, TagDetector
from sitl_mock.bodies import WorldSnapshot
from sitl_mock.camera_geometry import camera_pose
from sitl_mock.renderer import Renderer
from sitl_mock.sensor_model import SensorModel
from sitl_mock.world import MotionTarget, World

FRAME_S = 1.0 / 30.0
ALTITUDE_M = 1.5
# Staging: as far in front of the tag face (by GPS, square to it) as the ground station stages
# a docker for 1 m GPS noise (gcs/staging.py StagingConfig.standoff_m).
STANDOFF_M = StagingConfig(gps_sigma_m=1.0).standoff_m
DOCK_TIMEOUT_S = Dock.default_timeout_s
RESULTS = Path(__file__).resolve().parent / "results" / "docking.md"


@dataclass
class Trial:
    seed: int
    success: bool
    lateral_mm: float = math.nan
    vertical_mm: float = math.nan
    yaw_deg: float = math.nan
    acquisition_to_snap_s: float = math.nan
    attempts: int = 0
    reason: str = ""
    camera: str = "render"


def body_to_enu(cmd: BodyVelocity, yaw: float) -> tuple[float, float, float]:
    """Body (forward, right, up) to world ENU, with the heading the vehicle believes."""
    c, s = math.cos(yaw), math.sin(yaw)
    return (cmd.forward * c + cmd.right * s, cmd.forward * s - cmd.right * c, cmd.up)


def enu_to_body(vx: float, vy: float, vz: float, yaw: float) -> BodyVelocity:
    """The inverse of body_to_enu: what the autopilot's velocity estimate says in our frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    return BodyVelocity(forward=vx * c + vy * s, right=vx * s - vy * c, up=vz)


def hover_target(
    world: World, vid: int, hold: tuple[float, float, float], yaw: float
) -> MotionTarget:
    """Climb to the hold altitude, then hover as the agent does while docked into: zero
    velocity (no chasing of GPS noise)."""
    if not world.landed(vid) and world.truth(vid).z > 0.2 and vid in _CLIMBED:
        return MotionTarget(velocity=(0.0, 0.0, 0.0), yaw=yaw)
    if world.estimate(vid).z >= hold[2] - 0.05:
        _CLIMBED.add(vid)
    return MotionTarget(velocity=(0.0, 0.0, 1.0), yaw=yaw)


_CLIMBED: set[int] = set()


def _layouts(kind: str, rng: np.random.Generator) -> tuple[list[tuple[float, float, float]], dict]:
    """Start layout and roles. 'pair': module 1 waits, 2 docks. 'big': 1+2 wait, 3(+4,5) dock."""
    yaw_w = float(rng.uniform(-math.pi, math.pi))
    if kind == "pair":
        face = TAG_FACES[int(rng.integers(3))]
        waiting = [(0.0, 0.0, yaw_w)]
        docking_rel = [(0.0, 0.0)]
        roles = {"waiting_master": 1, "tag_module": 1, "face": face, "docking_master": 2}
    elif kind == "notch":
        # The last dock of the 3x3 square: one module flies into the corner of an L, onto the
        # tag module's left face, beside a module it slides past with no clearance.
        face = Face.LEFT
        fwd = (math.cos(yaw_w) * 0.5, math.sin(yaw_w) * 0.5)
        left = (-math.sin(yaw_w) * 0.5, math.cos(yaw_w) * 0.5)
        waiting = [
            (0.0, 0.0, yaw_w),
            (fwd[0], fwd[1], yaw_w),
            (fwd[0] + left[0], fwd[1] + left[1], yaw_w),
        ]
        docking_rel = [(0.0, 0.0)]
        roles = {"waiting_master": 1, "tag_module": 1, "face": face, "docking_master": 4}
    else:
        face = Face.BACK  # the pair's back faces form a flat wall; the trio docks onto it
        left = (-math.sin(yaw_w) * 0.5, math.cos(yaw_w) * 0.5)
        waiting = [(0.0, 0.0, yaw_w), (left[0], left[1], yaw_w)]
        docking_rel = [(0.0, 0.0), (0.0, 0.5), (0.0, -0.5)]  # master, its left, its right
        roles = {"waiting_master": 1, "tag_module": 1, "face": face, "docking_master": 3}
    # Docking structure starts on the ground 1-3 m from its staging point (on the side away
    # from the waiting structure, as a ground station would stage it), facing anywhere.
    normal = yaw_w + face.yaw_offset
    stage = (3.5 * math.cos(normal), 3.5 * math.sin(normal))
    yaw_d = float(rng.uniform(-math.pi, math.pi))
    while True:
        angle, dist = float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(1, 3))
        base = (stage[0] + dist * math.cos(angle), stage[1] + dist * math.sin(angle))
        if math.hypot(*base) > 3.0:
            break
    docking = []
    for fwd, lft in docking_rel:
        x = base[0] + fwd * math.cos(yaw_d) - lft * math.sin(yaw_d)
        y = base[1] + fwd * math.sin(yaw_d) + lft * math.cos(yaw_d)
        docking.append((x, y, yaw_d))
    return waiting + docking, roles


def staging_pose(world: World, tag_module: int, face: Face) -> tuple[float, float, float]:
    """Where the docking master should be (x, y, yaw), from the tag module's GPS estimate: the
    ground station's view, not the truth."""
    est = world.estimate(tag_module)
    normal = est.yaw + face.yaw_offset
    reach = world.width / 2 + STANDOFF_M + world.width / 2
    return (est.x + reach * math.cos(normal), est.y + reach * math.sin(normal), normal + math.pi)


class ModelCamera:
    """A measurement model of camera + detector, for many trials at low cost: the target tag's
    true relative pose (from the world) with Gaussian noise at the detector's measured accuracy
    (docs/notes: ~1 mm lateral per metre, depth ~4 mm at 1 m, single-frame yaw 0.5-1.5 deg),
    seen only when one of the face's markers (far or near) is whole in the image with its quiet
    zone, big enough to decode, and in front of the camera.
    """

    LATERAL_SIGMA_PER_M = 0.0012
    DEPTH_SIGMA_PER_M = 0.004
    YAW_SIGMA_RAD = math.radians(1.2)  # at YAW_SIGMA_SIDE_PX (the far marker at 1 m)
    YAW_SIGMA_SIDE_PX = 64.0
    MIN_RANGE_M = 0.025  # the near marker is detected down to this range (rendered)
    MIN_SIDE_PX = 10.0  # smaller markers are not decoded
    # Rendered, the 0.20 m tag decodes in every frame down to ~16 px (4 m) and in about half
    # of them at 10-13 px (5-6 m) (measured: 17/30 frames at 5 m and at 6 m, head-on).
    RELIABLE_SIDE_PX = 16.0
    FLAKY_DETECTION_RATE = 0.55

    def __init__(self, seed: int, tag_module: int, face: Face) -> None:
        self.calibration = default_calibration()
        self.rng = np.random.default_rng([seed, 99])
        self.tag_module, self.face = tag_module, face

    def measure(self, snapshot: WorldSnapshot, viewer: int) -> RelativePose | None:
        cal = self.calibration
        cam = camera_pose(snapshot.pose(viewer), cal)
        target = snapshot.pose(self.tag_module)
        normal_angle = target.yaw + self.face.yaw_offset
        normal = np.array([math.cos(normal_angle), math.sin(normal_angle), 0.0])
        nx, _, nz = cam.rotation @ normal
        if nz >= -0.2:  # seen edge-on or from behind: no detection
            return None
        centre = np.array(target.face_centre(self.face))
        right = np.cross([0.0, 0.0, 1.0], normal)  # to a viewer's right, facing the face
        seen = [m for m in cal.markers if self._in_view(cam, centre + right * m.offset_right_m, m)]
        if not seen:
            return None
        x, y, z = cam.to_camera(np.array([centre]))[0]
        # As TagDetector.find_face: the near marker once it is big enough, else the far one.
        near_side = min(m.size_m for m in seen) * cal.fx / z
        marker = (
            min(seen, key=lambda m: m.size_m)
            if near_side >= 40
            else max(seen, key=lambda m: m.size_m)
        )
        side_px = marker.size_m * cal.fx / z
        if side_px < self.RELIABLE_SIDE_PX and self.rng.random() > self.FLAKY_DETECTION_RATE:
            return None
        n = self.rng.normal(size=4)
        return RelativePose(
            lateral_m=float(x) + n[0] * self.LATERAL_SIGMA_PER_M * z,
            vertical_m=float(-y) + n[1] * self.LATERAL_SIGMA_PER_M * z,
            distance_m=float(z) + n[2] * self.DEPTH_SIGMA_PER_M * z,
            yaw_rad=math.atan2(nx, -nz) + n[3] * self.yaw_sigma(side_px),
        )

    def yaw_sigma(self, side_px: float) -> float:
        """Single-frame yaw noise falls as the marker grows in the image (1.2 deg at 64 px)."""
        return max(self.YAW_SIGMA_RAD * self.YAW_SIGMA_SIDE_PX / side_px, math.radians(0.05))

    def _in_view(self, cam: object, marker_centre: np.ndarray, marker: TagMarker) -> bool:
        """The whole marker plus its quiet zone in the image, beyond the near tag's range."""
        cal = self.calibration
        x, y, z = cam.to_camera(np.array([marker_centre]))[0]
        half = marker.size_m / 2 + marker.margin_m
        return bool(
            z > self.MIN_RANGE_M
            and abs(x) + half <= z * cal.cx / cal.fx
            and abs(y) + half <= z * cal.cy / cal.fy
            and marker.size_m * cal.fx / z >= self.MIN_SIDE_PX
        )


@dataclass(frozen=True)
class _Measured:
    relative: RelativePose


def run_trial(
    seed: int,
    kind: str = "pair",
    gps_noise_m: float = 1.0,
    wind: bool = True,
    camera: str = "render",
    trace: list[dict] | None = None,
) -> Trial:
    """One seeded trial. `trace`, if given, gets one dict per docking frame (see _trace_row):
    the loop's view of the tag beside the simulator's truth, for diagnosing misses."""
    rng = np.random.default_rng([seed, 77])
    layout, roles = _layouts(kind, rng)
    # Independent receivers (gps_common=0): the harder case, twice the shared model's spread.
    world = World(
        len(layout), layout=layout, seed=seed, gps_noise_m=gps_noise_m, gps_common=0.0, wind=wind
    )
    world.step(FRAME_S)  # adjacent start positions latch into the pre-built structures
    _CLIMBED.clear()
    # Who commands each pre-built structure is the simulator's choice when it latches them.
    waiting = world.structure_master(roles["waiting_master"])
    docker = roles["docking_master"]
    for vid in world.module_ids():
        world.set_armed(vid, True)
    # Take off and stage (GPS only).
    hold_w = (world.estimate(waiting).x, world.estimate(waiting).y, ALTITUDE_M)
    yaw_w = world.estimate(waiting).yaw
    t_end = world.t + 60.0
    stage = None
    settled_since = None
    while world.t < t_end:
        world.command(waiting, hover_target(world, waiting, hold_w, yaw_w))
        if world.estimate(waiting).z > ALTITUDE_M - 0.3 and stage is None:
            x, y, yaw = staging_pose(world, roles["tag_module"], roles["face"])
            stage = (x, y, ALTITUDE_M, yaw)
        if stage is None:
            world.command(docker, MotionTarget(velocity=(0.0, 0.0, 1.0)))
        else:
            world.command(docker, MotionTarget(position=stage[:3], yaw=stage[3]))
            est = world.estimate(docker)
            close = math.dist((est.x, est.y, est.z), stage[:3]) < 0.3
            square = abs((est.yaw - stage[3] + math.pi) % (2 * math.pi) - math.pi) < 0.03
            settled_since = (settled_since or world.t) if close and square else None
            if settled_since is not None and world.t - settled_since > 1.0:
                break
        world.step(FRAME_S)
    else:
        return Trial(seed, False, reason="staging timed out", camera=camera)

    calibration = default_calibration()
    renderer = Renderer(calibration, SensorModel(seed=seed))
    tracker = FaceTracker(TagDetector(calibration), roles["tag_module"], roles["face"])
    model = ModelCamera(seed, roles["tag_module"], roles["face"]) if camera == "model" else None
    tag_filter = TagFilter(DOCKING_FILTER)
    session = DockingSession(max_attempts=Dock.max_attempts)
    acquired_at: float | None = None
    t_end = world.t + DOCK_TIMEOUT_S
    while world.t < t_end:
        world.command(waiting, hover_target(world, waiting, hold_w, yaw_w))
        snapshot = world.snapshot()
        if model is not None:
            measured = model.measure(snapshot, docker)
            detection = None if measured is None else _Measured(measured)
        else:
            detection = _find(tracker, renderer.render(snapshot, docker))
        if detection is not None:
            tag_filter.update(world.t, detection.relative)
            acquired_at = acquired_at if acquired_at is not None else world.t
        pose = to_rel_pose(tag_filter.estimate(world.t), detection)
        latched = "front" in world.latched(docker)  # our camera face, not the pre-built latches
        est = world.estimate(docker)
        measured = enu_to_body(est.vx, est.vy, est.vz, est.yaw)
        status = session.step(world.t, pose, latched, detection is not None, measured)
        if trace is not None:
            trace.append(_trace_row(world, docker, roles, detection, pose, status))
            trace[-1].update(session.internals(), measured_right=measured.right)
        if session.done:
            break
        velocity = body_to_enu(status.command, est.yaw)
        world.command(
            docker, MotionTarget(velocity=velocity, yaw=est.yaw + status.command.yaw_offset)
        )
        for event in world.step(FRAME_S):
            if event.get("type") == "dock" and docker in event["structure"]:
                return Trial(
                    seed,
                    True,
                    lateral_mm=event["lateral_mm"],
                    vertical_mm=event["vertical_mm"],
                    yaw_deg=event["yaw_error_deg"],
                    acquisition_to_snap_s=world.t - (acquired_at or world.t),
                    attempts=session.attempts,
                    camera=camera,
                )
    return Trial(
        seed, False, attempts=session.attempts, reason=session.reason or "timeout", camera=camera
    )


def _trace_row(
    world: World, docker: int, roles: dict, detection: object, pose: object, status: object
) -> dict:
    """One frame of a trial: the tag as the loop saw it (this frame's detection, the filtered
    pose it steered on) and the truth (the tag face centre in the camera frame, noise-free;
    the simulator's face-pair geometry of our front face and the tag face)."""
    snapshot = world.snapshot()
    cal = default_calibration()
    cam = camera_pose(snapshot.pose(docker), cal)
    centre = np.array(snapshot.pose(roles["tag_module"]).face_centre(roles["face"]))
    x, y, z = cam.to_camera(np.array([centre]))[0]
    geom = world._facing(docker - 1, roles["tag_module"] - 1)  # diagnostics only
    seen = None if detection is None else detection.relative
    side = np.array([-geom.normal[1], geom.normal[0]])  # the face pair's lateral axis
    ours, theirs = world.truth(docker), world.truth(roles["tag_module"])
    return {
        "t": world.t,
        "state": status.state.name,
        "seen_lateral": math.nan if seen is None else seen.lateral_m,
        "lateral": math.nan if pose is None else pose.lateral_m,
        "lateral_rate": math.nan if pose is None else pose.lateral_rate,
        "yaw": math.nan if pose is None else pose.yaw_rad,
        "true_lateral": float(x),
        "true_vertical": float(-y),
        "true_distance": float(z),
        "face_lateral": geom.lateral,
        "face_gap": geom.gap,
        "face_yaw": geom.yaw_error,
        "our_side_v": float(side @ (ours.vx, ours.vy)),
        "their_side_v": float(side @ (theirs.vx, theirs.vy)),
        "our_right_v": enu_to_body(ours.vx, ours.vy, ours.vz, ours.yaw).right,
        "right": status.command.right,
        "forward": status.command.forward,
        "yaw_offset": status.command.yaw_offset,
    }


def _find(tracker: FaceTracker, frame: np.ndarray) -> object:
    """As the agent: the face tracked frame to frame."""
    try:
        return tracker.find(frame)
    except ValueError:  # onboard/vision.py can fail on degenerate corners: count as no tag
        _DETECTOR_ERRORS.append(1)
        return None


_DETECTOR_ERRORS: list[int] = []


def detection_fps(frames: int = 200) -> float:
    calibration = default_calibration()
    world = World(2, layout=[(0.0, 0.0, 0.0), (-1.5, 0.1, 0.05)], seed=1)
    frame = Renderer(calibration).render(world.snapshot(), 2)
    detector = TagDetector(calibration)
    # One core, CPU time: on a shared machine the wall clock measures the neighbours.
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        start = time.process_time()
        for _ in range(frames):
            detector.find(frame, 2)
        return frames / (time.process_time() - start)
    finally:
        cv2.setNumThreads(threads)


def _logged(trial: Trial) -> Trial:  # progress on stderr; --log reads these lines back
    print(f"trial {trial}", file=sys.stderr, flush=True)
    return trial


def _p(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def summarise(name: str, trials: list[Trial]) -> list[str]:
    ok = [t for t in trials if t.success]
    lat = [t.lateral_mm for t in ok]
    yaw = [t.yaw_deg for t in ok]
    vert = [t.vertical_mm for t in ok]
    times = [t.acquisition_to_snap_s for t in ok]
    retried = sum(1 for t in ok if t.attempts > 1)
    return [
        f"| {name} | {len(ok)}/{len(trials)} ({100 * len(ok) / max(len(trials), 1):.0f} %) "
        f"| {_p(lat, 50):.1f} / {_p(lat, 95):.1f} / {max(lat, default=math.nan):.1f} "
        f"| {_p(vert, 50):.1f} / {max(vert, default=math.nan):.1f} "
        f"| {_p(yaw, 50):.2f} / {_p(yaw, 95):.2f} / {max(yaw, default=math.nan):.2f} "
        f"| {statistics.median(times) if times else math.nan:.1f} / {_p(times, 95):.1f} "
        f"| {retried} |"
    ]


def goal_lines(rows: dict[str, list[Trial]]) -> list[str]:
    """Per case: which of the issue's goals (>= 99 % snapped, lateral < 5 mm, yaw < 1 deg, at
    the 95th percentile) the trials meet."""
    out = []
    for name, trials in rows.items():
        if not trials:
            continue
        ok = [t for t in trials if t.success]
        rate = len(ok) / len(trials)
        lateral = _p([t.lateral_mm for t in ok], 95)
        yaw = _p([t.yaw_deg for t in ok], 95)
        verdict = [
            f"snapped {100 * rate:.0f} % ({'met' if rate >= 0.99 else 'NOT met'})",
            f"lateral p95 {lateral:.1f} mm ({'met' if lateral < 5 else 'NOT met'})",
            f"yaw p95 {yaw:.2f} deg ({'met' if yaw < 1 else 'NOT met'})",
        ]
        out.append(f"- {name}: " + ", ".join(verdict))
    return out


def load_log(path: Path) -> list[Trial]:
    """Trials from the progress lines ("trial Trial(...)") of an earlier run's stderr."""
    trials = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("trial Trial("):
            trials.append(eval(line[6:], {"Trial": Trial, "nan": math.nan}))  # our own log
    return trials


def print_trace(parser: argparse.ArgumentParser, spec: str) -> int:
    """--trace: one trial's frames as JSON lines, then the trial itself."""
    parts = spec.split(":")
    kinds, cameras = ("pair", "big", "notch"), ("model", "render")
    if not 2 <= len(parts) <= 3 or parts[0] not in kinds or not parts[1].isdigit():
        parser.error(f"--trace wants KIND:SEED[:CAMERA] with KIND one of {kinds}, got {spec!r}")
    camera = parts[2] if len(parts) == 3 else "model"
    if camera not in cameras:
        parser.error(f"--trace camera must be one of {cameras}, got {camera!r}")
    trace: list[dict] = []
    trial = run_trial(int(parts[1]), parts[0], camera=camera, trace=trace)
    for row in trace:
        print(json.dumps(row))
    print(json.dumps({"trial": repr(trial)}))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=100, help="1-onto-1, camera model")
    parser.add_argument("--big-trials", type=int, default=30, help="3-onto-2, camera model")
    parser.add_argument("--render-trials", type=int, default=20, help="1-onto-1, rendered")
    parser.add_argument("--render-big-trials", type=int, default=5, help="3-onto-2, rendered")
    parser.add_argument(
        "--notch-trials", type=int, default=30, help="1 into the corner of an L, camera model"
    )
    parser.add_argument("--render-notch-trials", type=int, default=5, help="corner, rendered")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--log",
        type=Path,
        action="append",
        default=[],
        help="summarise the trials logged on an earlier run's stderr instead of running more",
    )
    parser.add_argument(
        "--trace",
        metavar="KIND:SEED[:CAMERA]",
        help="fly one trial (kind pair, big or notch; camera model or render, default model) "
        "and print its per-frame trace as JSON lines instead of the table",
    )
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--out", type=Path, default=RESULTS, help="where to write the table")
    args = parser.parse_args(argv)
    if args.trace:
        return print_trace(parser, args.trace)
    fps = detection_fps()
    start = time.perf_counter()
    s0 = args.seed
    rows = {
        "1 onto 1, camera model": [
            _logged(run_trial(s0 + i, "pair", camera="model")) for i in range(args.trials)
        ],
        "3 onto 2, camera model": [
            _logged(run_trial(s0 + 1000 + i, "big", camera="model")) for i in range(args.big_trials)
        ],
        "1 into a corner, camera model": [
            _logged(run_trial(s0 + 2000 + i, "notch", camera="model"))
            for i in range(args.notch_trials)
        ],
    }
    if args.log:
        logged = [t for log in args.log for t in load_log(log)]
        for camera, label in (("model", "camera model"), ("render", "rendered camera")):
            rows[f"1 onto 1, {label}"] = [t for t in logged if t.camera == camera and t.seed < 1000]
            rows[f"3 onto 2, {label}"] = [
                t for t in logged if t.camera == camera and 1000 <= t.seed < 2000
            ]
            rows[f"1 into a corner, {label}"] = [
                t for t in logged if t.camera == camera and t.seed >= 2000
            ]
    else:
        rows["1 onto 1, rendered camera"] = [
            _logged(run_trial(s0 + i, "pair")) for i in range(args.render_trials)
        ]
        rows["3 onto 2, rendered camera"] = [
            _logged(run_trial(s0 + 1000 + i, "big")) for i in range(args.render_big_trials)
        ]
        rows["1 into a corner, rendered camera"] = [
            _logged(run_trial(s0 + 2000 + i, "notch")) for i in range(args.render_notch_trials)
        ]
    wall = time.perf_counter() - start
    lines = [
        "# Docking benchmark (benchmarks/docking.py)",
        "",
        "In-process: sitl_mock.World (GPS noise 1 m per axis per vehicle, wind on), the docking "
        "structure staged by GPS "
        f"{STANDOFF_M:.2f} m in front of the tag face, then TagFilter + onboard.docking."
        "DockingSession fly it in (simulated time, camera at 30 Hz). *Rendered camera*: SimCamera's "
        "renderer + TagDetector on every frame (the real pipeline). *Camera model*: the target "
        "tag's true relative pose with the detector's measured noise and field-of-view limits "
        "(ModelCamera), ~10x cheaper, for the many-trial statistics. "
        + (
            "Rows summarised from the per-trial logs of earlier runs of this script (--log)."
            if args.log
            else f"{wall:.0f} s wall on this machine (2 shared cores)."
        ),
        "",
        f"Detection + pose on a rendered 640x480 frame (one tag, one core, CPU time): "
        f"**{fps:.0f} fps**.",
        "",
        "| case | snapped | lateral mm p50 / p95 / max | vertical mm p50 / max "
        "| yaw deg p50 / p95 / max | tag acquired -> snap s p50 / p95 | trials needing a retry |",
        "|---|---|---|---|---|---|---|",
        *[line for name, trials in rows.items() if trials for line in summarise(name, trials)],
        "",
        "Alignment errors are the simulator's own measurement at the snap (its capture window is "
        "10 mm lateral/vertical, 2 deg yaw, 0.3 m/s closing). Goals: >= 99 % snapped, < 5 mm, "
        "< 1 deg. A retry is a back-off and new approach after a lost tag or a contact without "
        "latch (up to 8 per DOCK phase).",
        "",
        *goal_lines(rows),
        "",
        "Each tag face carries a far marker (0.20 m, beside the face centre) and a near one (0.02 m, "
        "at the centre): the loop steers on the near marker in the last ~0.3 m, down to a ~2 cm "
        "blind leg (docs/CAMERA.md). It follows the target's drift (relative rates plus its own "
        "modelled velocity) and searches other heights when the yaw sweep finds nothing.",
        "",
    ]
    failures = [(name, t) for name, trials in rows.items() for t in trials if not t.success]
    if failures:
        lines += ["Failures:", ""] + [
            f"- {name}, seed {t.seed}: {t.reason} (attempts {t.attempts})" for name, t in failures
        ]
        lines.append("")
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            f"{text}\n{NOTES_MARKER}{kept_notes(args.out, NOTES_MARKER)}", encoding="utf-8"
        )
    return 0


NOTES_MARKER = "<!-- notes -->"


if __name__ == "__main__":
    sys.exit(main())
