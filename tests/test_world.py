"""The simulated world: flight response, position hold on GPS, magnetic docking, collisions, undock."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.interfaces.faces import Face
from sitl_mock.bodies import WorldSnapshot
from sitl_mock.world import (
    CAPTURE_GAP_M,
    LATERAL_TOL_M,
    MAX_ACCEL_XY,
    MAX_SPEED_XY,
    MAX_SPEED_Z,
    MotionTarget,
    World,
)

NAN = math.nan
DT = 0.01
ALT = 2.0


def run_until(world: World, done: Callable[[list[dict]], bool], timeout_s: float) -> list[dict]:
    """Step until ``done(events so far)``; fail if sim time runs out."""
    events: list[dict] = []
    end = world.t + timeout_s
    while world.t < end:
        events += world.step(DT)
        if done(events):
            return events
    raise AssertionError(f"condition not reached in {timeout_s} s sim time; events {events}")


def run_for(world: World, seconds: float) -> list[dict]:
    events: list[dict] = []
    end = world.t + seconds
    while world.t < end - 1e-9:
        events += world.step(DT)
    return events


def take_off(world: World, vids: list[int]) -> None:
    for v in vids:
        world.set_armed(v, True)
        p = world.truth(v)
        world.command(v, MotionTarget(position=(p.x, p.y, ALT), yaw=p.yaw))

    def up(_: list[dict]) -> bool:
        return all(abs(world.truth(v).z - ALT) < 1e-3 for v in vids)

    run_until(world, up, 15.0)


def hold(world: World, vid: int) -> None:
    p = world.truth(vid)
    world.command(vid, MotionTarget(position=(p.x, p.y, p.z), yaw=p.yaw))


def face_frame(world: World, vid: int, face: Face) -> tuple[np.ndarray, np.ndarray]:
    """(face centre xy, outward unit normal) of a module face, from the truth."""
    p = world.truth(vid)
    angle = p.yaw + face.yaw_offset
    normal = np.array([math.cos(angle), math.sin(angle)])
    return np.array([p.x, p.y]) + normal * world.width / 2, normal


def approach(
    world: World,
    mover: int,
    mover_face: Face,
    target: int,
    target_face: Face,
    *,
    lateral_m: float = 0.0,
    speed: float = 0.1,
    standoff: float = 0.2,
) -> list[dict]:
    """Fly mover's structure (by its master) so mover_face closes on target_face; until an event."""
    master = world.structure_master(mover)
    centre, normal = face_frame(world, target, target_face)
    side = np.array([-normal[1], normal[0]])
    mover_centre, _ = face_frame(world, mover, mover_face)
    goal = centre + normal * standoff + side * lateral_m
    m = world.truth(master)
    dest = np.array([m.x, m.y]) + (goal - mover_centre)
    world.command(master, MotionTarget(position=(dest[0], dest[1], ALT), yaw=m.yaw))

    def arrived(_: list[dict]) -> bool:
        p = world.truth(master)
        return math.hypot(p.x - dest[0], p.y - dest[1]) < 2e-4 and math.hypot(p.vx, p.vy) < 1e-3

    run_until(world, arrived, 20.0)
    v = -normal * speed
    world.command(
        master, MotionTarget(position=(NAN, NAN, ALT), velocity=(v[0], v[1], NAN), yaw=m.yaw)
    )
    return run_until(world, lambda ev: bool(ev), 10.0)


def only(events: list[dict], kind: str) -> list[dict]:
    return [e for e in events if e["type"] == kind]


def quiet_world(positions: list[tuple[float, ...]]) -> World:
    """No GPS error, no wind: the geometry is exactly what the commands say."""
    return World(len(positions), layout=positions, gps_noise_m=0.0, wind=False)


# ---------------------------------------------------------------- flight


def test_vehicles_start_disarmed_on_the_ground_at_the_grid_layout() -> None:
    world = World(5, spacing=3.0, gps_noise_m=0.0)
    assert [world.home(v) for v in (1, 2, 3, 4)] == [
        (0.0, 0.0, 0.0),
        (3.0, 0.0, 0.0),
        (6.0, 0.0, 0.0),
        (0.0, 3.0, 0.0),
    ]
    run_for(world, 2.0)
    for v in world.module_ids():
        pose = world.truth(v)
        assert world.landed(v)
        assert (pose.x, pose.y, pose.z) == world.home(v)
        assert world.structure_of(v) == [v]


def test_random_layout_is_seeded_and_keeps_modules_apart() -> None:
    a = World(30, layout="random", spacing=1.5, seed=4)
    b = World(30, layout="random", spacing=1.5, seed=4)
    homes = np.array([a.home(v)[:2] for v in a.module_ids()])
    assert homes.tolist() == [list(b.home(v)[:2]) for v in b.module_ids()]
    gaps = np.linalg.norm(homes[:, None] - homes[None], axis=2) + np.eye(30) * 99
    assert gaps.min() >= 1.5


def test_armed_without_a_setpoint_stays_on_the_ground_even_as_gps_drifts() -> None:
    world = World(1, gps_noise_m=2.0, seed=1)
    world.set_armed(1, True)
    run_for(world, 60.0)
    assert world.landed(1) and world.truth(1).z == 0.0


def test_take_off_and_move_respect_speed_and_acceleration_limits() -> None:
    world = World(1, gps_noise_m=0.0, wind=False)
    world.set_armed(1, True)
    world.command(1, MotionTarget(position=(20.0, 0.0, 5.0), yaw=0.0))
    speeds_xy, speeds_z, accels = [], [], []
    run_for(world, 0.05)
    assert not world.landed(1)
    last = world.truth(1)
    for _ in range(2500):
        world.step(DT)
        p = world.truth(1)
        speeds_xy.append(math.hypot(p.vx, p.vy))
        speeds_z.append(abs(p.vz))
        accels.append(math.hypot(p.vx - last.vx, p.vy - last.vy) / DT)
        last = p
    assert max(speeds_xy) == pytest.approx(MAX_SPEED_XY, abs=0.05)
    assert max(speeds_z) == pytest.approx(MAX_SPEED_Z, abs=0.05)
    assert max(accels) <= MAX_ACCEL_XY + 1e-6
    assert (last.x, last.y, last.z) == pytest.approx((20.0, 0.0, 5.0), abs=1e-3)


def test_yaw_turns_at_a_limited_rate_to_the_setpoint() -> None:
    world = quiet_world([(0.0, 0.0, 0.0)])
    take_off(world, [1])
    world.command(1, MotionTarget(position=(0.0, 0.0, ALT), yaw=math.pi / 2))
    run_for(world, 0.5)
    assert 0.1 < world.truth(1).yaw < math.pi / 2 * 0.6  # 60 deg/s at most
    run_for(world, 4.0)
    assert world.truth(1).yaw == pytest.approx(math.pi / 2, abs=1e-3)


def test_position_hold_in_wind_holds_the_estimate_and_truth_is_off_by_the_gps_error() -> None:
    world = World(6, spacing=5.0, gps_noise_m=1.0, wind=True, seed=7)
    targets = {v: (world.home(v)[0], world.home(v)[1], 3.0) for v in world.module_ids()}
    for v in world.module_ids():
        world.set_armed(v, True)
        world.command(v, MotionTarget(position=targets[v], yaw=0.0))
    run_for(world, 8.0)
    worst_est = worst_truth_vs_gps = 0.0
    truth_offsets = []
    for _ in range(600):  # 60 s
        world.step(0.1)
        for v in world.module_ids():
            est, truth = world.estimate(v), world.truth(v)
            tgt = np.array(targets[v])
            est_p = np.array([est.x, est.y, est.z])
            truth_p = np.array([truth.x, truth.y, truth.z])
            worst_est = max(worst_est, float(np.linalg.norm(est_p - tgt)))
            # The truth sits where the target is minus the vehicle's GPS error.
            expected = tgt - world.gps.error[v - 1]
            worst_truth_vs_gps = max(worst_truth_vs_gps, float(np.linalg.norm(truth_p - expected)))
            truth_offsets.append(np.linalg.norm((truth_p - tgt)[:2]))
    assert worst_est < 0.4
    assert worst_truth_vs_gps < 0.4
    assert np.mean(truth_offsets) > 0.5  # GPS-only: the truth is off by about a metre


def test_disarming_in_the_air_falls_to_the_ground_and_lands() -> None:
    world = quiet_world([(0.0, 0.0, 0.0)])
    take_off(world, [1])
    world.set_armed(1, False)
    run_until(world, lambda _: world.landed(1), 3.0)
    assert world.truth(1).z == 0.0 and world.truth(1).vz == 0.0


# ---------------------------------------------------------------- docking


def test_aligned_modules_dock_and_move_as_one_body_under_the_waiting_master() -> None:
    world = quiet_world([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0)])
    take_off(world, [1, 2])
    events = approach(world, 1, Face.FRONT, 2, Face.BACK)
    (dock,) = events
    assert dock["type"] == "dock"
    assert (dock["docking"], dock["waiting"]) == (1, 2)
    assert dock["faces"] == ["front", "back"]
    assert dock["lateral_mm"] < 0.5 and dock["yaw_error_deg"] < 0.05
    assert 0 < dock["gap_mm"] <= CAPTURE_GAP_M * 1000
    assert dock["closing_speed_ms"] == pytest.approx(0.1, abs=0.01)
    assert world.structure_of(1) == world.structure_of(2) == [1, 2]
    assert world.structure_master(1) == 2
    assert world.latched(1) == {"front": 2} and world.latched(2) == {"back": 1}
    # Snapped exactly onto the grid: one module width apart.
    a, b = world.truth(1), world.truth(2)
    assert (b.x - a.x, b.y - a.y) == pytest.approx((0.5, 0.0), abs=1e-9)
    # The master moves both; the docked module's own commands are ignored.
    world.command(2, MotionTarget(position=(a.x, 3.0, ALT), yaw=0.0))
    world.command(1, MotionTarget(position=(-10.0, -10.0, 0.5), yaw=2.0))
    run_for(world, 12.0)
    a, b = world.truth(1), world.truth(2)
    assert b.y == pytest.approx(3.0, abs=1e-3) and a.y == pytest.approx(3.0, abs=1e-3)
    assert (b.x - a.x, a.z, a.yaw) == pytest.approx((0.5, ALT, 0.0), abs=1e-3)


def test_lateral_misalignment_collides_bounces_and_does_not_dock() -> None:
    world = quiet_world([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0)])
    take_off(world, [1, 2])
    events = approach(world, 1, Face.FRONT, 2, Face.BACK, lateral_m=0.05)
    (hit,) = events
    assert hit["type"] == "collision"
    assert hit["ids"] == [1, 2]
    assert hit["lateral_mm"] == pytest.approx(50.0, abs=0.5)
    assert any("lateral" in r for r in hit["reasons"])
    # Still pressing against it: the same contact, not a stream of new collision events.
    assert run_for(world, 2.0) == []
    assert world.truth(2).x - world.truth(1).x >= world.width - 1e-3
    hold(world, 1)
    run_for(world, 3.0)
    assert world.structure_of(1) == [1] and world.latched(1) == {}
    a, b = world.truth(1), world.truth(2)
    assert b.x - a.x > world.width  # pushed apart, not interpenetrating


def test_yaw_misalignment_collides_and_does_not_dock() -> None:
    world = quiet_world([(0.0, 0.0, math.radians(10.0)), (2.0, 0.0, 0.0)])
    take_off(world, [1, 2])
    events = approach(world, 1, Face.FRONT, 2, Face.BACK)
    (hit,) = only(events, "collision")
    assert hit["yaw_error_deg"] == pytest.approx(10.0, abs=0.1)
    assert not only(events, "dock")
    hold(world, 1)
    run_for(world, 3.0)
    assert world.structure_of(1) == [1]


def test_closing_too_fast_collides() -> None:
    world = quiet_world([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0)])
    take_off(world, [1, 2])
    (hit,) = approach(world, 1, Face.FRONT, 2, Face.BACK, speed=0.6, standoff=0.6)
    assert hit["type"] == "collision"
    assert any("closing" in r for r in hit["reasons"])


def test_small_residual_errors_snap_and_are_reported() -> None:
    world = quiet_world([(0.0, 0.0, math.radians(1.5)), (2.0, 0.0, 0.0)])
    take_off(world, [1, 2])
    (dock,) = approach(world, 1, Face.FRONT, 2, Face.BACK, lateral_m=0.006)
    assert dock["type"] == "dock"
    assert dock["lateral_mm"] == pytest.approx(6.0, abs=0.3)
    assert dock["yaw_error_deg"] == pytest.approx(1.5, abs=0.05)
    assert dock["lateral_mm"] <= LATERAL_TOL_M * 1000
    a, b = world.truth(1), world.truth(2)
    assert (b.x - a.x, b.y - a.y, a.yaw) == pytest.approx((0.5, 0.0, 0.0), abs=1e-9)


def test_the_module_commanded_toward_the_other_is_the_docking_one() -> None:
    world = quiet_world([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0)])
    take_off(world, [1, 2])
    # Module 2 (back face first) flies to module 1's front: module 1 waits and stays master.
    (dock,) = approach(world, 2, Face.BACK, 1, Face.FRONT)
    assert (dock["docking"], dock["waiting"], dock["master"]) == (2, 1, 1)
    assert world.structure_master(2) == 1


def test_with_no_setpoint_toward_either_the_front_face_is_the_docking_one() -> None:
    """Both modules commanded to stand still (a docker braking to a stop at the touch), and the
    module with the tag face drifting onto the other's front (a gust): the FRONT face, the one
    with the camera, docks; by true velocities the drifting module would have been taken for
    the docker (a flaky two-module flight: docking 1, waiting 2)."""
    width = World(1).width
    left_yaw = math.pi - Face.LEFT.yaw_offset  # module 2's left face looks at module 1's front
    world = quiet_world([(0.0, 0.0, 0.0), (width + 0.05, 0.0, left_yaw)])
    take_off(world, [1, 2])
    for vid in (1, 2):
        world.command(vid, MotionTarget(velocity=(0.0, 0.0, 0.0), yaw=world.truth(vid).yaw))
    events: list[dict] = []
    for _ in range(300):  # a gust: module 2 pushed toward module 1, no setpoint behind it
        world._motion.vel[1, 0] = -0.05
        events += world.step(DT)
        if events:
            break
    (dock,) = events
    assert dock["type"] == "dock" and dock["faces"] == ["front", "left"]
    assert (dock["docking"], dock["waiting"]) == (1, 2)


def build_line(world: World, vids: list[int]) -> None:
    """Dock vids[i] front-to-back onto vids[i + 1], from the end: a line along +x."""
    for mover, target in zip(reversed(vids[:-1]), reversed(vids[1:]), strict=True):
        (dock,) = approach(world, mover, Face.FRONT, target, Face.BACK)
        assert dock["type"] == "dock"
    hold(world, world.structure_master(vids[0]))


def test_three_module_structure_docks_to_a_two_module_structure() -> None:
    world = quiet_world([(0, 0, 0), (1.2, 0, 0), (2.4, 0, 0), (0, 3, 0), (1.2, 3, 0)])
    take_off(world, [1, 2, 3, 4, 5])
    build_line(world, [1, 2, 3])
    build_line(world, [4, 5])
    assert world.structure_of(1) == [1, 2, 3] and world.structure_of(4) == [4, 5]
    # The line 1-2-3 flies up (+y) under B: 2's left face meets 4's right face, 3's left 5's right.
    (dock,) = approach(world, 2, Face.LEFT, 4, Face.RIGHT)
    assert dock["type"] == "dock"
    assert sorted(dock["latched"]) == [[2, "left", 4, "right"], [3, "left", 5, "right"]]
    assert world.structure_of(1) == [1, 2, 3, 4, 5]
    assert world.structure_master(1) == 5
    poses = {v: world.truth(v) for v in world.module_ids()}
    origin = poses[1]
    cells = {
        v: (round((p.x - origin.x) / world.width, 9), round((p.y - origin.y) / world.width, 9))
        for v, p in poses.items()
    }
    assert cells == {1: (0, 0), 2: (1, 0), 3: (2, 0), 4: (1, 1), 5: (2, 1)}
    # Moving the master moves all five rigidly.
    world.command(5, MotionTarget(position=(0.0, 0.0, ALT), yaw=0.0))
    run_for(world, 10.0)
    five, one = world.truth(5), world.truth(1)
    assert math.hypot(five.x, five.y) < 5e-3
    assert (one.x - five.x, one.y - five.y) == pytest.approx((-1.0, -0.5), abs=1e-9)


def test_sliding_into_a_corner_snaps_on_the_face_it_closes_on() -> None:
    # An L of 1, 2, 3 (laid adjacent, they latch at once); 4 flies +x into the corner onto 1's
    # back face, passing 2 mm from 3's face: 3's face meets 4's left face within the capture
    # window too (2 mm gap, the last few mm of the approach as its offset), but the snap is the
    # front face's, with its 2 mm. (Any closer to 3 and 4 hits 3's corner head-on.)
    world = quiet_world([(0.0, 0.0, 0.0), (0.0, 0.5, 0.0), (-0.5, 0.5, 0.0), (-2.0, 0.0, 0.0)])
    world.step(DT)
    assert world.structure_of(1) == [1, 2, 3]
    take_off(world, [world.structure_master(1), 4])
    events = approach(world, 4, Face.FRONT, 1, Face.BACK, lateral_m=0.002)  # side: (0, -1)
    (dock,) = events
    assert (dock["docking"], dock["docking_face"], dock["waiting"]) == (4, "front", 1)
    assert dock["lateral_mm"] < 5.0
    assert sorted(dock["latched"]) == [[4, "front", 1, "back"], [4, "left", 3, "right"]]


def test_rotating_structure_carries_members_around_the_master() -> None:
    world = quiet_world([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0)])
    take_off(world, [1, 2])
    approach(world, 1, Face.FRONT, 2, Face.BACK)
    b = world.truth(2)
    world.command(2, MotionTarget(position=(b.x, b.y, ALT), yaw=math.pi / 2))
    run_for(world, 6.0)
    a, b = world.truth(1), world.truth(2)
    assert (a.x, a.y - b.y, a.yaw) == pytest.approx((b.x, -0.5, math.pi / 2), abs=1e-3)


def test_undock_splits_and_the_parts_fly_apart_without_re_snapping() -> None:
    world = quiet_world([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0)])
    take_off(world, [1, 2])
    approach(world, 1, Face.FRONT, 2, Face.BACK)
    assert not world.undock(1, "left")  # nothing latched there
    assert world.undock(1, "front")
    (event,) = world.step(DT)
    assert event["type"] == "undock" and event["parts"] == [[2], [1]]
    assert world.structure_of(1) == [1] and world.structure_master(1) == 1
    assert world.latched(1) == {} and world.latched(2) == {}
    world.command(1, MotionTarget(position=(NAN, NAN, ALT), velocity=(-0.05, 0.0, NAN), yaw=0.0))
    events = run_for(world, 3.0)
    assert events == []
    assert world.truth(2).x - world.truth(1).x > world.width + 0.1


PUBLISHED_EVENT_FIELDS = {  # docs/ARCHITECTURE.md "Events": the format on modquad/sim/events
    "dock": {
        "type", "t", "ids", "faces", "docking", "waiting", "docking_face", "waiting_face",
        "lateral_mm", "vertical_mm", "yaw_error_deg", "closing_speed_ms", "gap_mm", "master",
        "structure", "latched",
    },
    "collision": {
        "type", "t", "ids", "faces", "lateral_mm", "vertical_mm", "yaw_error_deg",
        "closing_speed_ms", "gap_mm", "reasons",
    },
    "undock": {"type", "t", "ids", "released", "parts", "masters"},
    "take_command": {"type", "t", "ids", "master", "previous", "structure"},
}  # fmt: skip


def plain_values(value: object) -> bool:
    """Only JSON's own Python types all the way down (no numpy scalars, tuples or enums)."""
    if isinstance(value, dict):
        return all(type(k) is str and plain_values(v) for k, v in value.items())
    if isinstance(value, list):
        return all(plain_values(v) for v in value)
    return type(value) in (str, int, float, bool)


def test_world_events_carry_the_published_fields_as_plain_values() -> None:
    world = quiet_world([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 3.0, 0.0), (2.0, 3.0, 0.0)])
    take_off(world, [1, 2, 3, 4])
    events = approach(world, 1, Face.FRONT, 2, Face.BACK)
    assert world.take_command(1)
    events += world.step(DT)
    assert world.undock(1, "front")
    events += world.step(DT)
    events += approach(world, 3, Face.FRONT, 4, Face.BACK, lateral_m=0.05)
    assert [e["type"] for e in events] == ["dock", "take_command", "undock", "collision"]
    for event in events:
        assert set(event) == PUBLISHED_EVENT_FIELDS[event["type"]], event["type"]
        assert plain_values(event), event
    dock, _, undock, collision = events
    assert dock["latched"] == [[1, "front", 2, "back"]]
    assert undock["released"] == [[2, "back", 1, "front"]] and undock["masters"] == [1, 2]
    assert any("lateral" in r for r in collision["reasons"])


def test_undock_of_a_loop_cuts_along_the_straight_line_behind_the_face() -> None:
    world = quiet_world([(0, 0, 0), (1.2, 0, 0), (0, 3, 0), (1.2, 3, 0)])
    take_off(world, [1, 2, 3, 4])
    build_line(world, [1, 2])
    build_line(world, [3, 4])
    approach(world, 1, Face.LEFT, 3, Face.RIGHT)
    assert world.structure_of(1) == [1, 2, 3, 4]  # a 2x2 square: latches form a loop
    assert world.undock(1, "left")
    (event,) = world.step(DT)
    assert sorted(event["parts"]) == [[1, 2], [3, 4]]
    assert len(event["released"]) == 2
    assert world.structure_master(1) == 1 and world.structure_master(3) == 4


def test_bad_arguments_are_rejected_clearly() -> None:
    world = World(2, gps_noise_m=0.0)
    with pytest.raises(KeyError):
        world.truth(3)
    with pytest.raises(ValueError):
        world.undock(1, "top")
    with pytest.raises(ValueError):
        World(2, layout=[(0.0, 0.0)])
    with pytest.raises(ValueError):
        World(2, layout="spiral")
    with pytest.raises(ValueError):
        world.step(0.0)
    with pytest.raises(ValueError):
        world.command(1, MotionTarget(position=(1.0, 2.0)))  # type: ignore[arg-type]


def test_snapshot_carries_poses_structures_and_latches_and_round_trips() -> None:
    world = quiet_world([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 4.0, 0.0)])
    take_off(world, [1, 2, 3])
    approach(world, 1, Face.FRONT, 2, Face.BACK)
    snap = WorldSnapshot.from_bytes(world.snapshot().to_bytes())
    assert snap.t == pytest.approx(world.t)
    assert snap.structures == [[1, 2], [3]]
    assert snap.extra["latches"] == {"1": {"front": 2}, "2": {"back": 1}}
    assert snap.extra["masters"] == {"1": 2, "2": 2, "3": 3}
    assert snap.extra["armed"] == [1, 2, 3] and snap.extra["landed"] == []
    assert snap.pose(1).x == pytest.approx(world.truth(1).x)


@pytest.mark.parametrize(
    ("waiting_yaw_deg", "docking_face", "waiting_face"),
    [(90.0, Face.FRONT, Face.LEFT), (180.0, Face.RIGHT, Face.BACK), (-30.0, Face.LEFT, Face.FRONT)],
)
def test_any_face_pair_snaps_face_to_face_at_any_heading(
    waiting_yaw_deg: float, docking_face: Face, waiting_face: Face
) -> None:
    yaw_b = math.radians(waiting_yaw_deg)
    yaw_a = yaw_b + waiting_face.yaw_offset + math.pi - docking_face.yaw_offset
    out = yaw_b + waiting_face.yaw_offset  # start 2 m out from the waiting face, off to the side
    start = (2.0 * math.cos(out) + 0.3, 2.0 * math.sin(out) - 0.3, yaw_a)
    world = quiet_world([start, (0.0, 0.0, yaw_b)])
    take_off(world, [1, 2])
    (dock,) = approach(world, 1, docking_face, 2, waiting_face)
    assert dock["type"] == "dock" and dock["faces"] == [docking_face.value, waiting_face.value]
    assert world.latched(1) == {docking_face.value: 2}
    assert world.latched(2) == {waiting_face.value: 1}
    centre_b, normal_b = face_frame(world, 2, waiting_face)
    centre_a, normal_a = face_frame(world, 1, docking_face)
    assert centre_a == pytest.approx(centre_b, abs=1e-9)
    assert normal_a == pytest.approx(-normal_b, abs=1e-9)


def test_a_docked_line_turned_onto_a_rotated_module_stays_on_its_grid() -> None:
    # Line 1-2 along +x (yaw 0); module 3 faces north, so its back face looks south at 1's left.
    world = quiet_world([(0.0, 0.0, 0.0), (1.2, 0.0, 0.0), (0.0, 2.0, math.pi / 2)])
    take_off(world, [1, 2, 3])
    build_line(world, [1, 2])
    (dock,) = approach(world, 1, Face.LEFT, 3, Face.BACK)
    assert dock["type"] == "dock" and dock["master"] == 3
    three = world.truth(3)
    world.command(3, MotionTarget(position=(three.x, three.y, ALT), yaw=math.pi))
    run_for(world, 6.0)
    one, two, three = world.truth(1), world.truth(2), world.truth(3)
    # Turned a quarter turn counter-clockwise with the master: 1 is now east of 3, 2 north of 1.
    assert math.hypot(one.x - two.x, one.y - two.y) == pytest.approx(0.5, abs=1e-12)
    assert (one.x - three.x, one.y - three.y) == pytest.approx((0.5, 0.0), abs=1e-4)
    assert (two.x - one.x, two.y - one.y) == pytest.approx((0.0, 0.5), abs=1e-4)
    assert (one.yaw, two.yaw) == pytest.approx((math.pi / 2, math.pi / 2), abs=1e-3)


def polyomino(draw: st.DrawFn) -> list[tuple[int, int]]:
    """A random connected set of 2..9 grid cells, grown one free neighbour at a time."""
    size = draw(st.integers(2, 9))
    cells = [(0, 0)]
    while len(cells) < size:
        frontier = sorted(
            {(x + dx, y + dy) for x, y in cells for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))}
            - set(cells)
        )
        cells.append(draw(st.sampled_from(frontier)))
    return cells


def check_structure_invariants(world: World) -> None:
    """Structures partition the modules; latches are mutual, face to face, and connect them."""
    seen: list[int] = []
    for structure in world.snapshot().structures:
        seen += structure
        master = world.structure_master(structure[0])
        assert master in structure
        assert all(world.structure_of(v) == structure for v in structure)
        reached, todo = {structure[0]}, [structure[0]]
        while todo:
            v = todo.pop()
            for face, other in world.latched(v).items():
                assert other in structure
                back = [f for f, o in world.latched(other).items() if o == v]
                assert len(back) == 1
                centre_v, normal_v = face_frame(world, v, Face(face))
                centre_o, normal_o = face_frame(world, other, Face(back[0]))
                assert centre_v == pytest.approx(centre_o, abs=1e-9)
                assert normal_v == pytest.approx(-normal_o, abs=1e-9)
                if other not in reached:
                    reached.add(other)
                    todo.append(other)
        assert reached == set(structure)
    assert sorted(seen) == world.module_ids()


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_modules_laid_face_to_face_snap_into_one_structure_and_split_cleanly(data) -> None:
    cells = polyomino(data.draw)
    quarters = data.draw(st.lists(st.integers(0, 3), min_size=len(cells), max_size=len(cells)))
    # Exactly face to face (any yaw wobble would overlap the corners of diagonal neighbours).
    layout = [
        (x * 0.5, y * 0.5, q * math.pi / 2) for (x, y), q in zip(cells, quarters, strict=True)
    ]
    world = World(len(cells), layout=layout, gps_noise_m=0.0, wind=False)
    events = world.step(DT)
    assert not only(events, "collision")
    assert len(world.snapshot().structures) == 1
    adjacent = sum((x + 1, y) in cells for x, y in cells) + sum(
        (x, y + 1) in cells for x, y in cells
    )
    assert sum(len(world.latched(v)) for v in world.module_ids()) == 2 * adjacent
    check_structure_invariants(world)
    for v, (x, y, yaw) in enumerate(layout, start=1):  # already on the grid: nothing moved
        pose = world.truth(v)
        assert (pose.x, pose.y) == pytest.approx((x, y), abs=1e-9)
        assert math.cos(pose.yaw - yaw) == pytest.approx(1.0, abs=1e-12)
    for _ in range(3):
        vid = data.draw(st.sampled_from(world.module_ids()), label="undock module")
        faces = sorted(world.latched(vid))
        if not faces:
            continue
        face = data.draw(st.sampled_from(faces), label="face")
        before = len(world.snapshot().structures)
        split = world.undock(vid, face)
        assert len(world.snapshot().structures) == before + split
        check_structure_invariants(world)


def test_non_finite_setpoint_components_are_unset_axes_not_nan_poses() -> None:
    world = quiet_world([(0.0, 0.0, 0.0)])
    take_off(world, [1])
    inf = math.inf
    world.command(1, MotionTarget(position=(NAN, inf, ALT), velocity=(0.5, -inf, NAN), yaw=inf))
    run_for(world, 2.0)
    pose = world.truth(1)
    assert all(math.isfinite(v) for v in (pose.x, pose.y, pose.z, pose.yaw, pose.vx, pose.vy))
    assert pose.vx == pytest.approx(0.5, abs=0.01)  # the one velocity axis that was set
    assert (pose.y, pose.z, pose.yaw) == pytest.approx((0.0, ALT, 0.0), abs=1e-3)  # held
