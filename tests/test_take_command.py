"""Taking command of a structure, and undocking a cut that crosses several latches (World)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
from collections.abc import Iterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from onboard.interfaces.phases import Lead, PhaseItemError, decode_item, encode_phase
from sitl_mock.autopilot import TAKE_COMMAND, UNDOCK_COMMAND
from sitl_mock.sim import Options, Simulator
from sitl_mock.world import MotionTarget, World
from tests.support.ground_station import GroundStation
from tests.support.ports import free_udp_port
from tests.test_world import ALT, check_structure_invariants, only, polyomino, run_for, run_until

NAN = math.nan
W = 0.5  # module width


def docked(layout: list[tuple[float, float, float]]) -> World:
    """Modules laid face to face (they snap on the first step), no GPS error, no wind."""
    world = World(len(layout), layout=layout, gps_noise_m=0.0, wind=False)
    world.step(0.01)
    assert len(world.snapshot().structures) == 1
    return world


def lift(world: World) -> None:
    """Arm everyone; the structure's master climbs to ALT and holds."""
    for v in world.module_ids():
        world.set_armed(v, True)
    master = world.structure_master(1)
    m = world.truth(master)
    world.command(master, MotionTarget(position=(m.x, m.y, ALT), yaw=m.yaw))
    run_until(world, lambda _: abs(world.truth(master).z - ALT) < 1e-3, 15.0)


def poses(world: World) -> dict[int, tuple[float, float, float, float]]:
    out = {}
    for v in world.module_ids():
        p = world.truth(v)
        out[v] = (p.x, p.y, p.z, math.cos(p.yaw), math.sin(p.yaw))
    return out


def fly(world: World, vid: int, vx: float, vy: float) -> None:
    world.command(vid, MotionTarget(position=(NAN, NAN, ALT), velocity=(vx, vy, NAN)))


def test_a_member_takes_command_and_only_its_setpoints_move_the_structure() -> None:
    world = docked([(0.0, 0.0, 0.0), (W, 0.0, math.pi / 2)])  # 2 turned a quarter
    lift(world)
    old = world.structure_master(1)
    new = 3 - old
    before = poses(world)
    assert world.take_command(new)
    assert world.structure_master(1) == world.structure_master(2) == new
    assert world.snapshot().extra["masters"] == {"1": new, "2": new}
    for v, pose in poses(world).items():  # nothing jumped: same bodies, new reference
        assert pose == pytest.approx(before[v], abs=1e-9)
    (event,) = only(world.step(0.01), "take_command")
    assert event["master"] == new and event["previous"] == old and event["structure"] == [1, 2]
    # The new master holds where it took over (no stale setpoint of its own pushes it)...
    run_for(world, 2.0)
    for v, pose in poses(world).items():
        assert pose == pytest.approx(before[v], abs=1e-3)
    # ...the previous master is passive now, the new one flies the structure.
    fly(world, old, 0.0, 0.5)
    run_for(world, 2.0)
    assert world.truth(new).y == pytest.approx(before[new][1], abs=1e-3)
    fly(world, new, 0.5, 0.0)
    run_for(world, 3.0)
    moved = world.truth(new).x - before[new][0]
    assert moved > 1.0
    assert world.truth(old).x - before[old][0] == pytest.approx(moved, abs=1e-6)
    check_structure_invariants(world)


def test_taking_command_is_refused_to_a_disarmed_module_and_a_no_op_for_the_master() -> None:
    world = docked([(0.0, 0.0, 0.0), (W, 0.0, 0.0)])
    master = world.structure_master(1)
    member = 3 - master
    world.set_armed(master, True)
    assert not world.take_command(member)  # it would drop an armed structure
    assert world.structure_master(member) == master
    assert world.take_command(master)
    assert not only(world.step(0.01), "take_command")
    world.set_armed(member, True)
    assert world.take_command(member) and world.structure_master(master) == member


def test_a_cut_across_two_latches_opens_one_latch_at_a_time_and_splits_at_the_last() -> None:
    # 5 3        3 hangs on 1 (below it, its right face) and on 5 (left of it, its back face):
    # 4 1 2      a loop 1-3-5-4, so no single latch frees it and no straight cut does either.
    cells = [(1, 0), (2, 0), (1, 1), (0, 0), (0, 1)]
    world = docked([(x * W, y * W, 0.0) for x, y in cells])
    lift(world)
    assert world.latched(3) == {"right": 1, "back": 5}
    assert world.undock(3, "right", partial=True)
    (release,) = only(world.step(0.01), "release")
    assert release["ids"] == [3, 1] and release["faces"] == ["right", "left"]
    assert len(world.snapshot().structures) == 1 and world.latched(3) == {"back": 5}
    check_structure_invariants(world)
    assert world.undock(3, "back", partial=True)
    (undock,) = only(world.step(0.01), "undock")
    assert sorted(undock["parts"]) == [[1, 2, 4, 5], [3]]
    # The latch opened earlier is reported with the split.
    assert sorted(r[:3:2] for r in undock["released"]) == [[3, 1], [3, 5]]
    assert world.structure_master(3) == 3 and world.latched(3) == {}
    check_structure_invariants(world)
    # The opened faces still touch but do not snap back while 3 slides up and away.
    fly(world, 3, 0.0, 0.05)
    assert not only(run_for(world, 1.0), "dock")
    assert world.truth(3).y - world.truth(1).y > W + 0.03


def test_without_partial_the_same_release_cuts_the_straight_line_behind_the_face() -> None:
    cells = [(1, 0), (2, 0), (1, 1), (0, 0), (0, 1)]
    world = docked([(x * W, y * W, 0.0) for x, y in cells])
    assert world.undock(3, "right")  # the old one-command cut: the whole row y = 1 leaves
    (undock,) = only(world.step(0.01), "undock")
    assert sorted(undock["parts"]) == [[1, 2, 4], [3, 5]]


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_any_member_can_take_command_without_moving_anything(data) -> None:
    cells = polyomino(data.draw)
    quarters = data.draw(st.lists(st.integers(0, 3), min_size=len(cells), max_size=len(cells)))
    layout = [(x * W, y * W, q * math.pi / 2) for (x, y), q in zip(cells, quarters, strict=True)]
    world = docked(layout)
    lift(world)
    before = poses(world)
    for _ in range(3):
        vid = data.draw(st.sampled_from(world.module_ids()), label="new master")
        assert world.take_command(vid)
        assert world.structure_master(1) == vid
        check_structure_invariants(world)
        run_for(world, 0.2)
    for v, pose in poses(world).items():
        assert pose == pytest.approx(before[v], abs=1e-3)


# ---------------------------------------------------------------- over MAVLink


@contextlib.contextmanager
def simulated(world: World) -> Iterator[GroundStation]:
    """The in-process simulator around `world`, one ground-station link."""
    with GroundStation(free_udp_port()) as station:
        port = station.sock.getsockname()[1]
        options = Options(vehicles=world.n, offboard_port_base=0, gcs_port=port)
        simulator = Simulator(options, world=world)
        thread = threading.Thread(target=simulator.run, kwargs={"ready": False})
        thread.start()
        try:
            station.discover(world.module_ids())
            yield station
        finally:
            simulator.request_stop()
            thread.join(5)
            simulator.close()


def statustext(station: GroundStation, sysid: int, needle: str) -> str:
    def accept(m: mavlink.MAVLink_message) -> bool:
        return m.get_srcSystem() == sysid and m.get_type() == "STATUSTEXT" and needle in m.text

    return station.wait(accept, timeout=3, what=f"{needle!r} from {sysid}").text


def test_take_command_over_mavlink_is_acked_announced_and_refused_when_disarmed() -> None:
    world = docked([(0.0, 0.0, 0.0), (W, 0.0, 0.0)])
    master = world.structure_master(1)
    member = 3 - master
    accepted, denied = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
    with simulated(world) as station:
        assert station.command(member, TAKE_COMMAND).result == accepted
        statustext(station, master, f"take_command with {member}")
        assert world.structure_master(master) == member
        assert station.command(member, TAKE_COMMAND).result == accepted  # a retry: no change
        assert station.command(member, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == accepted
        assert station.command(master, TAKE_COMMAND).result == denied  # disarmed: would drop it
        assert world.structure_master(master) == member


def test_partial_undock_over_mavlink_opens_a_latch_of_a_loop_without_splitting() -> None:
    cells = [(1, 0), (2, 0), (1, 1), (0, 0), (0, 1)]  # 3 hangs on 1 (right face) and 5 (back)
    world = docked([(x * W, y * W, 0.0) for x, y in cells])
    right, back = 3.0, 2.0  # UNDOCK face codes
    with simulated(world) as station:
        assert station.command(3, UNDOCK_COMMAND, right, 1).result == mavlink.MAV_RESULT_ACCEPTED
        statustext(station, 1, "release")
        assert world.structure_of(3) == [1, 2, 3, 4, 5] and world.latched(3) == {"back": 5}
        assert station.command(3, UNDOCK_COMMAND, back, 1).result == mavlink.MAV_RESULT_ACCEPTED
        statustext(station, 5, "undock")
        assert world.structure_of(3) == [3]


# ---------------------------------------------------------------- the agent's LEAD phase


def test_lead_phase_round_trips_and_bad_fields_are_refused_by_name() -> None:
    lead = Lead(bearing_deg=90.0, slide_m=1.5, rise_m=0.5, timeout_s=40.0)
    item = encode_phase(lead)
    fields = (item.param1, item.param2, item.param3, item.x, item.y, item.z)
    assert fields == (9.0, 90.0, 1.5, 0, 0, 0.5)
    assert decode_item(item) == lead
    for changes, result, words in (
        ({"param2": 360.0}, mavlink.MAV_MISSION_INVALID_PARAM2, "bearing"),
        ({"param3": -0.5}, mavlink.MAV_MISSION_INVALID_PARAM3, "slide"),
        ({"param3": math.inf}, mavlink.MAV_MISSION_INVALID_PARAM3, "finite"),
        ({"x": 3}, mavlink.MAV_MISSION_INVALID_PARAM5_X, "x = 0"),
        ({"z": 6.0}, mavlink.MAV_MISSION_INVALID_PARAM7, "rise"),
    ):
        bad = dataclasses.replace(item, **changes)
        with pytest.raises(PhaseItemError) as info:
            decode_item(bad)
        assert info.value.result == result and words in str(info.value)
