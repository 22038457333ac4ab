"""Multi-dock plans (several parts dock into one waiting part in one step) as phased missions
(gcs/missions.py), their latches (gcs/step_runner.py PlannedLatches), their dock events in the
report (gcs/report.py) and `--algorithm multi` on demo and assemble. No flight: the flight is
tests/test_assembly_e2e.py `test_square3_assembles_with_several_dockers_per_step`."""

from __future__ import annotations

import itertools
import json
import math
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs.cli import build_parser
from gcs.missions import HEAD_ON_HOLD_M, AgentMission, MissionSet, build_missions
from gcs.staging import OPEN_SIDE_SHIFT_M, Components, StagingConfig, face_towards
from onboard.interfaces.phases import (
    AgentStatus,
    Dock,
    DockedInto,
    DockState,
    ModeWord,
    Phase,
    PhaseKind,
    Stage,
    decode_item,
    encode_phase,
    global_to_offset,
    heading_deg_to_enu_yaw,
)
from planner.api import make_plan
from planner.multi_geometry import SEARCH_ROOM_M
from planner.plan import DockAction, Plan
from planner.shapes import load_shape
from tests.support.step_bench import StepBench

ORIGIN = (47.397742, 8.545594)
VEHICLE_OFFSET = 20  # vehicle = module + 20, so a module id is never taken for a vehicle id
# Shapes whose multi plan docks two or three parts into one waiting part in some step (the
# hourglass too, but its plan takes 10 s).
MULTI_SHAPES = ["t5", "plus5", "l6", "square3", "horseshoe9"]


def _multi(shape: str) -> tuple[Plan, MissionSet]:
    plan = make_plan(load_shape(shape), "multi")
    assert plan.metrics["most_dockers"] >= 2  # a multi step to fly, not a binary plan
    assignment = {m.id: m.id + VEHICLE_OFFSET for m in plan.modules}
    return plan, build_missions(plan, assignment, ORIGIN, (10.0, -5.0), StagingConfig())


def _step_phases(mission: AgentMission, k: int) -> list[Phase]:
    first, last = mission.steps[k]
    return mission.phases[first : last + 1]


def _docks_by_tag_module(plan: Plan, k: int) -> dict[int, list[DockAction]]:
    by_tag: dict[int, list[DockAction]] = defaultdict(list)
    for action in plan.steps[k - 1].actions:
        assert isinstance(action, DockAction)
        by_tag[action.tag_module].append(action)
    return by_tag


@pytest.mark.parametrize("shape", MULTI_SHAPES)
def test_every_module_of_a_multi_plan_gets_one_barrier_phase_per_step(shape: str) -> None:
    plan, ms = _multi(shape)
    for mission in ms.missions.values():
        assert sorted(mission.steps) == list(range(len(plan.steps) + 1))
        ranges = [mission.steps[k] for k in sorted(mission.steps)]
        # The steps' phases follow each other, none left out or shared.
        assert ranges[0][0] == 0 and ranges[-1][1] == len(mission.phases) - 1
        assert all(b[0] == a[1] + 1 for a, b in itertools.pairwise(ranges))
        for k in range(1, len(plan.steps) + 1):
            first, *rest = _step_phases(mission, k)
            assert first.barrier  # the ground station starts each step
            assert not any(p.barrier for p in rest)
        for phase in mission.phases:
            assert decode_item(encode_phase(phase)) == phase


@pytest.mark.parametrize("shape", MULTI_SHAPES)
def test_a_tag_module_expects_every_face_docked_onto_it_in_the_step(shape: str) -> None:
    """One DOCKED_INTO per dock onto the module, in plan order, each naming its docker and
    the face it closes on: its step ends only when every one of them is latched."""
    plan, ms = _multi(shape)
    heading = {m.id: m.heading for m in plan.modules}
    several = 0
    for k in range(1, len(plan.steps) + 1):
        for tag, docks in _docks_by_tag_module(plan, k).items():
            phases = _step_phases(ms.missions[tag], k)
            assert all(isinstance(p, DockedInto) for p in phases)
            assert [(p.docking_master, p.face) for p in phases] == [  # type: ignore[attr-defined]
                (
                    a.docking_master + VEHICLE_OFFSET,
                    face_towards(heading[tag], a.direction.opposite),
                )
                for a in docks
            ]
            assert len({p.face for p in phases}) == len(phases)  # type: ignore[attr-defined]
            # Each docker's DOCK tracks the tag on that same face.
            for action, into in zip(docks, phases, strict=True):
                (dock,) = [
                    p for p in _step_phases(ms.missions[action.docking_master], k)
                    if isinstance(p, Dock)
                ]  # fmt: skip
                assert dock.tag_module == tag + VEHICLE_OFFSET and dock.tag_face is into.face  # type: ignore[attr-defined]
            if len(docks) > 1:
                several += 1
                first, last = ms.missions[tag].steps[k]
                # The first face latched, the next phase running: the step is not done.
                word = ModeWord(
                    first + 1, PhaseKind.DOCKED_INTO, AgentStatus.RUNNING, DockState.IDLE
                )
                assert not word.completed(last)
                assert ModeWord(last + 1, 0, AgentStatus.WAITING, DockState.IDLE).completed(last)
    assert several or shape in ("t5", "l6")  # their dockers share a waiting part, not a module


@pytest.mark.parametrize("shape", MULTI_SHAPES)
def test_each_docker_stages_off_its_own_face_of_the_waiting_part(shape: str) -> None:
    """Each docker's stand-off is behind its own docked place (standoff + a module width from
    the tag module's hover place, against its direction; off the line only by the corner
    shift), camera along its direction; the stand-offs around one waiting part are further
    apart than two search rooms (planner/multi_geometry.py), so dockers do not meet there."""
    plan, ms = _multi(shape)
    width, config = plan.module_width_m, ms.config
    parts = Components.singletons(ms.staging)
    cell = {m.id: m.cell for m in plan.modules}
    for k, plan_step in enumerate(plan.steps, start=1):
        standoffs: dict[int, list[tuple[float, float]]] = defaultdict(list)
        for action in plan_step.actions:
            assert isinstance(action, DockAction)
            *_, stage, dock = _step_phases(ms.missions[action.docking_master], k)
            assert isinstance(stage, Stage) and isinstance(dock, Dock)
            east, north = global_to_offset(*ORIGIN, stage.latitude_deg, stage.longitude_deg)
            tx, ty = parts.where(action.tag_module, cell, width)
            dx, dy = action.direction.vector
            behind = (tx - east) * dx + (ty - north) * dy
            beside = (tx - east) * dy - (ty - north) * dx
            assert behind == pytest.approx(width + config.standoff_m, abs=0.01)
            assert abs(beside) in (pytest.approx(0.0, abs=0.01), pytest.approx(OPEN_SIDE_SHIFT_M))
            yaw = heading_deg_to_enu_yaw(stage.heading_deg)
            assert (math.cos(yaw), math.sin(yaw)) == (
                pytest.approx(dx, abs=1e-9),
                pytest.approx(dy, abs=1e-9),
            )
            standoffs[parts.master(action.tag_module)].append((east, north))
        for places in standoffs.values():
            for p, q in itertools.combinations(places, 2):
                assert math.dist(p, q) > 2 * SEARCH_ROOM_M
        for action in plan_step.actions:
            parts.dock(action.docking_master, action.tag_module)


def test_the_latches_between_dockers_of_one_step_are_planned_after_that_step_only() -> None:
    """Square3's step 2: three parts dock into the middle row; the bottom row's docker (7, 8)
    and the right column's (3, 6, 9) end side by side and latch to each other too."""
    from gcs.step_runner import PlannedLatches

    plan, _ = _multi("square3")
    cell = {m.id: m.cell for m in plan.modules}
    latches = PlannedLatches(SimpleNamespace(state=SimpleNamespace(plan=plan)))  # type: ignore[arg-type]
    (bottom,) = [a for a in plan.steps[1].actions if cell[a.docking_master] == (1, 0)]
    (right,) = [a for a in plan.steps[1].actions if cell[a.docking_master] == (2, 1)]
    corner = next(m for m in right.docking if cell[m] == (2, 0))
    edge = bottom.docking_master
    after = {step: latches.latches_after(step) for step in (1, 2)}
    assert corner not in after[1].get(edge, {}).values()
    assert corner in after[2][edge].values()


def test_the_report_gives_each_dock_of_a_multi_step_its_step() -> None:
    """After the first dock into a waiting part, the next snap makes a structure holding the
    dockers latched before: it is still that step's dock, of its own docking part."""
    from gcs.assembly import AssemblyState
    from gcs.report import _dockings

    plan, _ = _multi("square3")
    vehicle = {m.id: m.id + VEHICLE_OFFSET for m in plan.modules}
    structure: dict[int, frozenset[int]] = {v: frozenset([v]) for v in vehicle.values()}
    events, expected = [], []
    for number, plan_step in enumerate(plan.steps, start=1):
        for action in reversed(plan_step.actions):  # another order than the plan's
            a, b = vehicle[action.docking_master], vehicle[action.tag_module]
            merged = structure[a] | structure[b]
            for v in merged:
                structure[v] = merged
            events.append({"ids": [a, b], "structure": sorted(merged), "lateral_mm": 1.0, "t": 1.0})
            expected.append((number, sorted(vehicle[m] for m in action.docking)))
    observer = SimpleNamespace(first_t=0.0, docks=lambda: events)
    state = AssemblyState(plan=plan, assignment=vehicle)
    docks = _dockings(state, observer)  # type: ignore[arg-type]
    assert [(d["step"], d["docking"]) for d in docks] == expected
    assert len(docks) == len(vehicle) - 1
    # Two dockers ending side by side can touch each other before either reaches the waiting
    # part (square3's step 2: the bottom row and the right column): both snaps are step 2's.
    at = {m.cell: vehicle[m.id] for m in plan.modules}
    step1 = len(plan.steps[0].actions)
    right = {at[(2, y)] for y in range(3)}
    bottom, middle = {at[(0, 0)], at[(1, 0)]}, {at[(0, 1)], at[(1, 1)]}
    events[step1:] = [
        {"ids": [at[(2, 0)], at[(1, 0)]], "structure": sorted(right | bottom), "t": 2.0},
        {"ids": [at[(1, 1)], at[(2, 1)]], "structure": sorted(right | bottom | middle), "t": 3.0},
    ]
    assert [d["step"] for d in _dockings(state, observer)][step1:] == [2, 2]  # type: ignore[arg-type]


@pytest.mark.parametrize("command", [["demo", "square3"], ["assemble", "square3"]])
def test_demo_and_assemble_take_the_multi_algorithm(command: list[str]) -> None:
    args = build_parser().parse_args([*command, "--algorithm", "multi"])
    assert args.algorithm == "multi"


def test_dockers_whose_places_touch_are_held_until_the_ones_beside_them_latched() -> None:
    """square3's step 2: both rows slide along the right column's place, so they close in first
    (together); the column's DOCK holds HEAD_ON_HOLD_M out until the ground station clears it,
    and then it arrives head-on beside them."""
    plan, missions = _multi("square3")
    docks = {a.docking_master: a for a in plan.steps[1].actions if isinstance(a, DockAction)}
    (column,) = (m for m, a in docks.items() if len(a.docking) == 3)
    rows = {m for m in docks if m != column}
    held = missions.missions[column]
    dock = _step_phases(held, 2)[-1]
    assert isinstance(dock, Dock) and dock.hold_gap_m == HEAD_ON_HOLD_M
    assert held.waits_for == {2: frozenset(rows)}
    assert decode_item(encode_phase(dock)).hold_gap_m == pytest.approx(dock.hold_gap_m)
    for row in rows:
        first = _step_phases(missions.missions[row], 2)[-1]
        assert isinstance(first, Dock) and first.hold_gap_m == 0.0
        assert not missions.missions[row].waits_for
    # Step 1's two dockers come from opposite sides of one module: apart, neither waits.
    assert all(not m.waits_for.get(1) for m in missions.missions.values())


def test_a_binary_plan_holds_no_docker() -> None:
    plan = make_plan(load_shape("square3"), "steps")
    assignment = {m.id: m.id + VEHICLE_OFFSET for m in plan.modules}
    missions = build_missions(plan, assignment, ORIGIN, (10.0, -5.0), StagingConfig())
    for mission in missions.missions.values():
        assert not mission.waits_for
        assert all(p.hold_gap_m == 0.0 for p in mission.phases if isinstance(p, Dock))


SQUARE3_TEXT = "###\n###\n###"
SQUARE3_STEP_2 = 2  # its mission step (0 stages)


def _held_column_bench(tmp_path: Path) -> tuple[StepBench, AgentMission, list[int]]:
    """square3's step 2 on a fed fleet (tests/support/step_bench.py): the column's docker, held,
    and the vehicles of the two rows' dockers it waits for."""
    bench = StepBench(tmp_path, 0.1, 0.1, text=SQUARE3_TEXT, algorithm="multi", step=SQUARE3_STEP_2)
    (held,) = (m for m in bench.missions.missions.values() if m.waits_for.get(SQUARE3_STEP_2))
    waits = sorted(bench.missions.missions[m].vehicle for m in held.waits_for[SQUARE3_STEP_2])
    return bench, held, waits


def _flies_the_step(bench: StepBench, waits: list[int], clears: list[int]) -> None:
    """The rows latch at polls 5 and 10, everyone is done at poll 20; the step completes."""

    def script(b: StepBench) -> None:
        if b.polls in (5, 10):
            b.complete(waits[0 if b.polls == 5 else 1])
        if b.polls == 20:
            for vehicle in b.vehicles:
                b.complete(vehicle)

    answers = iter(clears)
    bench.answer_clear = lambda vehicle: next(answers, mavlink.MAV_RESULT_ACCEPTED)
    bench.on_poll = script
    assert bench.run_step() is None


def _clear_decisions(tmp_path: Path) -> list[dict]:
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    return [e for e in events if e.get("what") == "clear_to_close"]


def test_a_held_docker_is_cleared_when_the_last_docker_it_waits_for_latches(
    tmp_path: Path,
) -> None:
    """Not while one row is still closing in; at once when both have latched. The first clear
    goes unanswered (lost): it is sent again, and not after the agent accepted it."""
    bench, held, waits = _held_column_bench(tmp_path)
    _flies_the_step(bench, waits, clears=[None])  # type: ignore[list-item]
    dock_seq = held.steps[SQUARE3_STEP_2][1]
    assert bench.clears == [(held.vehicle, dock_seq, 10), (held.vehicle, dock_seq, 11)]
    (decision,) = _clear_decisions(tmp_path)
    assert decision["vehicle"] == held.vehicle
    assert decision["after"] == sorted(held.waits_for[SQUARE3_STEP_2])


def test_a_refused_clear_is_not_sent_again(tmp_path: Path) -> None:
    """The agent said no (its DOCK is not the one cleared): resending would not change that;
    the DOCK's own timeout ends it."""
    bench, held, waits = _held_column_bench(tmp_path)
    _flies_the_step(bench, waits, clears=[mavlink.MAV_RESULT_DENIED])
    assert [(vehicle, poll) for vehicle, _, poll in bench.clears] == [(held.vehicle, 10)]
