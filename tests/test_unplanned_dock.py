"""A face latched to another module than the plan's is reported as a failed phase: a part
passing by can bump a hovering one onto a face nobody planned (square3, distance plan: a pair
latched onto module 5 while its partner searched), and the ground station must hear of it.
The latch sensor is the simulator's (sitl_mock/sensors.py), fed latch samples, behind the
agent's own Latches."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable, Iterator
from types import SimpleNamespace
from typing import Any

import pytest

from onboard.agent import build_parser, hosted_args
from onboard.agent_sensors import Latches
from onboard.flight_phases import STAGE_SETTLED_S, PhaseFailed
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import (
    UNPLANNED_DOCK,
    Dock,
    DockedInto,
    Hold,
    Stage,
    offset_to_global,
)
from onboard.mission_agent import Agent
from sitl_mock.sensors import SimLatchSensor
from tests.support.positions import feed_position


class _Session:
    """Stands in for a Zenoh session: keeps the latch subscriber's callback."""

    def __init__(self) -> None:
        self.callback: Callable[[Any], None] | None = None

    def declare_subscriber(self, key: str, callback: Callable[[Any], None]) -> Any:
        self.callback = callback
        return SimpleNamespace(undeclare=lambda: None)


def _sample(faces: dict[str, int | None], t: float = 12.5) -> Any:
    """A latch sample of the simulator, stamped with its clock `t`."""
    data = json.dumps({"faces": faces, "master": 9, "t": t}).encode()
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data))


@pytest.fixture
def agent_with_latch() -> Iterator[tuple[Agent, _Session]]:
    args = build_parser().parse_args(
        ["--id", "9", "--autopilot", "udpin://127.0.0.1:9", "--gcs", "udpout:127.0.0.1:9"]
    )
    agent = Agent(hosted_args(args)[0])
    session = _Session()
    agent.latch = Latches(SimLatchSensor(session, 9))
    agent.passive = True  # riding in a structure: DOCKED_INTO only waits for the latch
    yield agent, session
    agent.close()


def _docked_into(agent: Agent, session: _Session, faces: dict[str, int | None]) -> None:
    async def run() -> None:
        waiting = asyncio.create_task(
            agent._do_docked_into(DockedInto(docking_master=3, face=Face.LEFT))
        )
        await asyncio.sleep(0.1)
        assert not waiting.done()  # nothing latched yet
        assert session.callback is not None
        session.callback(_sample(faces))
        await asyncio.wait_for(waiting, 2.0)

    asyncio.run(run())


def test_the_planned_docker_on_the_planned_face_completes_docked_into(agent_with_latch) -> None:
    agent, session = agent_with_latch
    _docked_into(agent, session, {"left": 3, "right": None})


def test_another_module_on_the_face_fails_docked_into_naming_it(agent_with_latch) -> None:
    agent, session = agent_with_latch
    with pytest.raises(
        PhaseFailed, match="unplanned dock: our left face latched to module 5, not to 3"
    ):
        _docked_into(agent, session, {"left": 5})


def test_a_tag_module_docked_into_on_two_faces_waits_for_both_in_any_order(
    agent_with_latch,
) -> None:
    """A multi step's tag module has one DOCKED_INTO per face (gcs/missions.py): the second
    face's docker may latch first; the first phase still waits for its own face, and the
    second then completes at once, checked against its own docker."""
    agent, session = agent_with_latch
    first = DockedInto(docking_master=3, face=Face.LEFT)
    second = DockedInto(docking_master=4, face=Face.RIGHT, barrier=False)

    async def run(second_partner: int) -> None:
        waiting = asyncio.create_task(agent._do_docked_into(first))
        assert session.callback is not None
        session.callback(_sample({"left": None, "right": second_partner}))
        await asyncio.sleep(0.1)
        assert not waiting.done()  # the other face's dock does not end this phase
        session.callback(_sample({"left": 3, "right": second_partner}))
        await asyncio.wait_for(waiting, 2.0)
        await asyncio.wait_for(agent._do_docked_into(second), 0.5)  # latched already

    asyncio.run(run(4))
    with pytest.raises(PhaseFailed, match="right face latched to module 5, not to 4"):
        asyncio.run(run(5))


def test_a_docker_latched_to_the_wrong_module_is_told_so(agent_with_latch) -> None:
    agent, session = agent_with_latch
    assert agent.latch is not None and session.callback is not None
    session.callback(_sample({"front": 4}))
    agent.latch.check_partner(Face.FRONT, 4)  # as planned
    with pytest.raises(PhaseFailed, match="front face latched to module 4, not to 7"):
        agent.latch.check_partner(Face.FRONT, 7)
    agent.latch.check_partner(Face.BACK, 7)  # nothing on that face: nothing to say


def test_the_ground_station_does_not_send_a_spare_for_an_unplanned_dock() -> None:
    from gcs.assembly import Assembly, AssemblyOptions, Failure
    from planner.api import make_plan
    from planner.shapes import load_shape

    shape = load_shape("square3")
    assembly = Assembly(None, None, AssemblyOptions(shape=shape, spares=1))  # type: ignore[arg-type]
    assembly.state.plan = make_plan(shape, "steps")
    assembly.state.spares = [10]
    lone = assembly.state.plan.steps[0].actions[0].docking_master  # docks first: alone in step 1
    timed_out = Failure(lone, lone, 1, "agent FAILED phase 3: phase 3 DOCK timed out after 180 s")
    assert assembly.recovery.why_no_replacement(timed_out, 1) is None  # the spare takes its place
    text = f"agent FAILED phase 5: {UNPLANNED_DOCK}: our left face latched to module 5, not to 3"
    refused = assembly.recovery.why_no_replacement(Failure(lone, lone, 1, text), 1)
    assert refused is not None and "cannot undo a dock" in refused
    assembly.state.spares = []
    assert assembly.recovery.why_no_replacement(timed_out, 1) == "no spare left"


def test_staging_takes_command_of_a_structure_another_member_commands(agent_with_latch) -> None:
    from onboard.interfaces.enums import TAKE_COMMAND

    agent, session = agent_with_latch
    sent: list[int] = []

    async def command_long(command: int, params: list[float]) -> int:
        sent.append(command)
        return 0  # MAV_RESULT_ACCEPTED

    agent.autopilot.command_long = command_long  # type: ignore[method-assign]
    assert agent.latch is not None and session.callback is not None

    def after(faces: dict[str, int | None], master: int) -> list[int]:
        data = json.dumps({"faces": faces, "master": master, "t": 1.0}).encode()
        session.callback(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data)))
        sent.clear()
        asyncio.run(agent._command_own_structure())
        return list(sent)

    assert after({"left": 3}, master=3) == [TAKE_COMMAND]  # the simulator made 3 our master
    assert after({"left": 3}, master=9) == []  # we command it already
    assert after({"left": None}, master=9) == []  # alone: nothing to take


def test_the_ground_station_sees_a_passive_module_latched_where_the_plan_has_no_latch() -> None:
    """Every agent reports its latches (LATCH_* at 1 Hz); the ground station checks them all
    against the plan's parts, so a hovering module bumped onto a passing part is caught even
    though its own agent expects no latch."""
    from gcs.assembly import Assembly, AssemblyOptions
    from gcs.flying_structure import latches_of
    from planner.api import make_plan
    from planner.shapes import Structure, StructureModule, load_shape

    shape = load_shape("square3")
    assembly = Assembly(None, None, AssemblyOptions(shape=shape))  # type: ignore[arg-type]
    plan = assembly.state.plan = make_plan(shape, "steps")
    vehicle_of = {m.id: m.id + 20 for m in plan.modules}  # vehicle ids are not module ids
    assembly.state.assignment = dict(vehicle_of)
    reports: dict[int, dict[str, int]] = {v: {} for v in vehicle_of.values()}
    assembly.context.vehicle = lambda v: SimpleNamespace(agent=SimpleNamespace(latches=reports[v]))  # type: ignore[method-assign]
    final = latches_of(
        Structure(tuple(StructureModule(m.id, m.cell, m.heading) for m in plan.modules))
    )
    (first,) = plan.steps[0].actions[:1]
    pair = [*first.docking, *first.waiting]
    for module in pair:  # step 1's first dock made: its faces hold each other
        reports[vehicle_of[module]] = {
            f: vehicle_of[p] for f, p in final[module].items() if p in pair
        }
    assert assembly.runner.latches.unplanned_latch(2, 1) is None
    failure = assembly.runner.latches.unplanned_latch(0, 0)  # before step 1 nothing may be latched
    assert failure is not None and UNPLANNED_DOCK in failure.reason
    # A module of another part, hovering, latches onto the pair: its neighbour in the end,
    # but not yet in the same part.
    face, partner = next(
        (f, p)
        for m in plan.modules
        if m.id not in pair
        for f, p in final[m.id].items()
        if p in pair
    )
    bumped = next(
        m.id for m in plan.modules if m.id not in pair and final[m.id].get(face) == partner
    )
    reports[vehicle_of[bumped]] = {face: vehicle_of[partner]}
    failure = assembly.runner.latches.unplanned_latch(2, 1)
    assert failure is not None and (failure.module, failure.vehicle) == (bumped, vehicle_of[bumped])
    assert f"its {face} face latched to vehicle {vehicle_of[partner]}" in failure.reason
    assert "cannot undo a dock" in (assembly.recovery.why_no_replacement(failure, 1) or "")


def _staging_towards_a_dock(agent: Agent, tag_module: int = 4) -> Stage:
    """Phases of one dock step (stand-off STAGE, then DOCK onto `tag_module`), 2 m away from
    the stand-off, current phase the STAGE; the autopilot needs no connection."""
    stage = Stage(latitude_deg=47.0, longitude_deg=8.0, altitude_m=2.5, heading_deg=90.0)
    agent.phases, agent.seq = [stage, Dock(tag_module=tag_module, barrier=False)], 0
    t = agent.autopilot.telemetry
    lat, lon = offset_to_global(stage.latitude_deg, stage.longitude_deg, 2.0, 0.0)
    t.latitude_deg, t.longitude_deg, t.relative_altitude_m, t.heading_deg = lat, lon, 2.5, 90.0

    async def offboard() -> None:
        return None

    agent._ensure_offboard = offboard  # type: ignore[method-assign]
    return stage


def _stage_then_latch(agent: Agent, session: _Session, faces: dict[str, int | None]) -> None:
    """Run the STAGE, latch `faces` while it flies, and wait (2 s) for the STAGE to end."""
    stage = _staging_towards_a_dock(agent)

    async def run() -> None:
        staging = asyncio.create_task(agent._do_stage(stage))
        await asyncio.sleep(0.3)
        assert not staging.done()  # 2 m to go
        assert session.callback is not None
        session.callback(_sample(faces))
        await asyncio.wait_for(staging, 2.0)

    asyncio.run(run())


def test_a_stage_whose_dock_is_made_while_it_flies_ends_at_once(agent_with_latch) -> None:
    """A hold stopped a docker's approach; its re-staging drove it back onto the face and the
    magnets caught: the STAGE ends (its setpoints no longer move the pair) and the DOCK
    that follows completes on the latch."""
    agent, session = agent_with_latch
    _stage_then_latch(agent, session, {"front": 4})


def test_a_stage_whose_dock_was_made_during_a_hold_does_not_fly(agent_with_latch) -> None:
    agent, session = agent_with_latch
    stage = _staging_towards_a_dock(agent)
    assert session.callback is not None
    session.callback(_sample({"front": 4}))
    agent.autopilot._setpoint = None

    async def take_command(command: int, params: list[float]) -> int:
        raise AssertionError("a finished dock's pair must not be taken and flown")

    agent.autopilot.command_long = take_command  # type: ignore[method-assign]
    asyncio.run(asyncio.wait_for(agent._do_stage(stage), 1.0))
    assert agent.autopilot._setpoint is None  # no setpoint: nothing flown


def test_another_module_on_the_front_face_while_staging_is_an_unplanned_dock(
    agent_with_latch,
) -> None:
    agent, session = agent_with_latch
    with pytest.raises(PhaseFailed, match="front face latched to module 5, not to 4"):
        _stage_then_latch(agent, session, {"front": 5})


def test_a_staging_stage_with_no_dock_ahead_goes_on_flying_when_latched(agent_with_latch) -> None:
    """Staging a docked structure (a resume) has no DOCK ahead: its latches are not news."""
    agent, session = agent_with_latch
    stage = _staging_towards_a_dock(agent)
    agent.phases = [stage, Hold(duration_s=0.0, barrier=True)]
    assert session.callback is not None
    session.callback(_sample({"front": 4}))

    async def run() -> None:
        staging = asyncio.create_task(agent._do_stage(stage))
        await asyncio.sleep(0.5)
        assert not staging.done()
        staging.cancel()

    asyncio.run(run())


def _position_at(agent: Agent, stage: Stage, time_boot_s: float, east_m: float = 0.0) -> None:
    """The autopilot's position `east_m` from the stage's place (square, at altitude), stamped
    with the vehicle's clock."""
    lat, lon = offset_to_global(stage.latitude_deg, stage.longitude_deg, east_m, 0.0)
    feed_position(agent.autopilot, time_boot_s, lat, lon, stage.altitude_m, stage.heading_deg)


def test_a_stage_settles_for_a_second_of_the_vehicles_clock_not_of_wall_time(
    agent_with_latch,
) -> None:
    """At its place, square and at altitude, a STAGE ends after STAGE_SETTLED_S on the clock
    its positions are stamped with (the simulator's in SITL): while that clock stands (the
    world waits for a camera) it does not end on wall time."""
    agent, _ = agent_with_latch
    stage = _staging_towards_a_dock(agent)
    _position_at(agent, stage, 19.0, east_m=2.0)  # on its way

    async def run() -> None:
        staging = asyncio.create_task(agent._do_stage(stage))
        for _ in range(15):  # a wall second and more of positions, no simulated time
            _position_at(agent, stage, 20.0)
            await asyncio.sleep(0.1)
        assert not staging.done()
        _position_at(agent, stage, 20.0 + STAGE_SETTLED_S)
        await asyncio.wait_for(staging, 1.0)

    asyncio.run(run())


def test_at_four_times_real_time_a_stage_settles_on_the_positions_stamps(agent_with_latch) -> None:
    """At --speed 4 the positions come 0.4 simulated seconds apart (ten a wall second): the
    STAGE ends at the first one a settled second after it got there, not before, and not a
    wall second (four simulated ones) later."""
    agent, _ = agent_with_latch
    stage = _staging_towards_a_dock(agent)
    _position_at(agent, stage, 19.6, east_m=2.0)

    async def run() -> None:
        staging = asyncio.create_task(agent._do_stage(stage))
        for stamp in (20.0, 20.4, 20.8):
            _position_at(agent, stage, stamp)
            await asyncio.sleep(0.05)
            assert not staging.done(), stamp
        _position_at(agent, stage, 21.2)
        await asyncio.wait_for(staging, 0.5)

    asyncio.run(run())
