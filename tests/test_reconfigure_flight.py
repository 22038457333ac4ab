"""Flying a reconfiguration: missions from a plan (gcs/reconfiguration_missions.py), the command
line, and real flights (modquad-sitl + one modquad-agent per vehicle + the ground station's
runner, separate processes over real UDP MAVLink and Zenoh on free ports).

The undock flight needs no camera: two modules are snapped together by GPS-exact flying (the
simulator without GPS error or wind), then the ground station flies an undock-only plan: a
member takes command of the structure, releases its latch, slides clear and flies off under
its own command. The full square -> horseshoe reconfiguration starts from the square docked
on the ground (tests/support/docked_sitl.py) and needs three camera docks (about 75 s alone
with the simulator at twice real time).
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs.assembly import AssemblyOptions
from gcs.demo import Processes, agent_command
from gcs.events import read_events
from gcs.fleet import FleetSession
from gcs.mission_upload import AgentLink
from gcs.reconfiguration_missions import RISE_M, SLIDE_M, build_reconfiguration_missions
from gcs.report import final_cells, same_shape
from gcs.staging import StagingConfig
from onboard.interfaces.enums import WORLD_EVENTS_KEY, WORLD_KEY
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import Lead, Ride, Stage, Undock
from onboard.interfaces.zenoh_session import open_session
from planner.geometry import Direction
from planner.plan import InitialModule, Plan, PlanModule, Step, UndockAction, load_plan
from planner.reconfigure import plan_reconfiguration
from planner.shapes import Shape, Structure, StructureModule, load_shape, load_structure
from sitl_mock.bodies import WorldSnapshot
from sitl_mock.gps import enu_to_geodetic
from sitl_mock.sim import speed_text
from tests.support.cli import run_gcs, run_main
from tests.support.ground_station import GroundStation
from tests.support.ports import free_tcp_port, free_udp_block
from tests.support.sitl import DOCKED_SITL, FLIGHT_SPEED, running_sitl, start_sitl

ORIGIN = (47.397742, 8.545594, 488.0)  # the simulator's default geodetic origin
PX = Direction.PX
UNDOCK_CONFIG = StagingConfig(gps_sigma_m=0.3, takeoff=False)  # the simulator has no GPS error


def square_plan(tmp_path: Path) -> Path:
    path = tmp_path / "square3.json"
    assert run_main("plan", "square3", "--out", str(path)).returncode == 0
    return path


# ---------------------------------------------------------------- missions


def test_square_to_horseshoe_missions_give_every_piece_one_commander_per_step(
    tmp_path: Path,
) -> None:
    square = load_plan(square_plan(tmp_path))
    structure = Structure(tuple(StructureModule(m.id, m.cell, m.heading) for m in square.modules))
    plan = plan_reconfiguration(structure, load_shape("horseshoe9"))
    assert plan.initial is not None
    positions = {m.id: (m.cell[0] * 0.5 + 10.0, m.cell[1] * 0.5) for m in plan.initial}
    ids = {m.id: m.id for m in plan.modules}
    missions = build_reconfiguration_missions(plan, ids, ORIGIN[:2], positions, (10.5, 0.5))
    undocks = sum(1 for s in plan.steps if s.kind == "undock")
    # take command, (release, lead) per undock step, climb, regroup, settle, one per dock step
    n_steps = 1 + 2 * undocks + 3 + plan.docking_steps
    for mission in missions.missions.values():
        assert sorted(mission.steps) == list(range(n_steps))
    by_step = {k: {m: missions.missions[m].roles[k] for m in ids} for k in range(n_steps)}
    assert list(by_step[0].values()).count("lead") == 1  # one structure, one leader
    # Every undock step opens each latch the plan cuts once, from the moving side; one module
    # per cut opens its last latch in the lead step and, no barrier between, leads its part
    # clear (climbing, then sliding along the undock direction).
    for number, step in enumerate(plan.steps[:undocks]):
        k = 1 + 2 * number
        phases = {
            (m, j): missions.missions[m].phases[first : last + 1]
            for m in ids
            for j, (first, last) in [(j, missions.missions[m].steps[j]) for j in (k, k + 1)]
        }
        opened = [(m, p.face) for (m, _), ps in phases.items() for p in ps if isinstance(p, Undock)]
        moving = {i for a in step.actions for i in a.moving}  # type: ignore[union-attr]
        assert len(opened) == len(set(opened)) == cut_latches(plan, step)
        assert {m for m, _ in opened} <= moving
        slides = [ps for (_, j), ps in phases.items() if j == k + 1 and isinstance(ps[-1], Lead)]
        assert len(slides) == 2 * len(step.actions)  # each part gets a leader
        closers = [ps for ps in slides if ps[-1].slide_m == SLIDE_M]  # type: ignore[attr-defined]
        assert len(closers) == len(step.actions)
        for ps in closers:
            assert isinstance(ps[0], Undock) and ps[0].barrier
            assert not any(p.barrier for p in ps[1:])
    # Riders name a master that is itself commanding in that step (no orphaned structure).
    for k, roles in by_step.items():
        for m, role in roles.items():
            if role == "ride":
                first, _ = missions.missions[m].steps[k]
                ride = missions.missions[m].phases[first]
                assert isinstance(ride, Ride) and roles[ride.master] != "ride", (k, m)


def cut_latches(plan: Plan, step: Step) -> int:
    """How many latches of the initial structure an undock step's cuts cross."""
    assert plan.initial is not None
    cell = {m.id: m.cell for m in plan.initial}
    return sum(
        abs(cell[a][0] - cell[b][0]) + abs(cell[a][1] - cell[b][1]) == 1
        for action in step.actions
        for a in action.moving  # type: ignore[union-attr]
        for b in action.staying  # type: ignore[union-attr]
    )


def undock_only_plan() -> Plan:
    """Modules 1 and 2 side by side (1 west of 2, both facing east); 1 undocks and leaves west."""
    return Plan(
        algorithm="reconfigure",
        modules=[PlanModule(1, (0, 0), PX), PlanModule(2, (1, 0), PX)],
        master=2,
        steps=[Step(1, "undock", [UndockAction([1], [2], Direction.NX)])],
        initial=[InitialModule(1, (0, 0), PX), InitialModule(2, (1, 0), PX)],
    )


def test_an_undock_only_plan_gives_take_command_release_slide_and_regroup() -> None:
    plan = undock_only_plan()
    missions = build_reconfiguration_missions(
        plan, {1: 1, 2: 2}, ORIGIN[:2], {1: (1.5, 0.0), 2: (2.0, 0.0)}, (1.75, 0.0)
    )
    m1, m2 = missions.missions[1], missions.missions[2]
    roles = ["lead", "hold", "lead", "climb", "regroup", "settle"]
    assert [m1.roles[k] for k in range(6)] == roles
    assert [m2.roles[k] for k in range(6)] == ["ride", "ride", *roles[2:]]
    # 1 is the cut's only module: it opens the latch and, with no barrier between, slides clear.
    assert m1.steps[2] == (2, 3)
    assert m1.phases[2] == Undock(face=Face.FRONT, retreat_m=0.0, barrier=True)
    slide = m1.phases[3]
    assert isinstance(slide, Lead) and slide.slide_m == SLIDE_M and slide.bearing_deg == 270.0
    assert slide.rise_m == RISE_M and not slide.barrier  # above 2's faces: they would snap
    # Each part climbs in place to a layer of its own above both (one step), flies there (the
    # next), and settles at the staging altitude (the last); 1 rose 0.4 m when it left.
    rise1, rise2 = m1.phases[4], m2.phases[3]
    assert isinstance(rise1, Lead) and isinstance(rise2, Lead)
    assert rise1.slide_m == rise2.slide_m == 0.0
    layer1, layer2 = m1.phases[5], m2.phases[4]
    assert isinstance(layer1, Stage) and isinstance(layer2, Stage)
    assert layer1.altitude_m - rise1.rise_m == pytest.approx(2.5 + RISE_M)
    assert layer2.altitude_m - rise2.rise_m == pytest.approx(2.5)
    assert abs(layer1.altitude_m - layer2.altitude_m) >= 0.5  # two module heights apart
    assert min(layer1.altitude_m, layer2.altitude_m) > 2.5 + RISE_M
    assert layer1.barrier and layer2.barrier
    settle = m1.phases[6]
    assert isinstance(settle, Stage) and settle.altitude_m == 2.5 and settle.barrier


def test_transit_layers_are_climbed_relative_and_flown_in_each_vehicles_own_altitude_frame() -> (
    None
):
    """GPS altitudes differ by vehicle (bias): a layer is a climb from where the structure is,
    and the STAGE that follows keeps the altitude the vehicle then reads, not a common number."""
    plan = undock_only_plan()
    biased = {1: 3.0, 2: 2.0}  # both fly at the same true height; 1 reads a metre more
    missions = build_reconfiguration_missions(
        plan, {1: 1, 2: 2}, ORIGIN[:2], {1: (1.5, 0.0), 2: (2.0, 0.0)}, (1.75, 0.0),
        altitudes=biased,
    )  # fmt: skip
    for module, risen, climb in ((1, RISE_M, 0.5), (2, 0.0, 1.4)):  # 1 rose when it left
        mission = missions.missions[module]
        phases = mission.phases[mission.steps[3][0] :]  # climb, regroup
        assert phases[0] == Lead(rise_m=pytest.approx(climb), timeout_s=phases[0].timeout_s)
        assert phases[1].altitude_m == pytest.approx(biased[module] + risen + climb)


# ---------------------------------------------------------------- command line


def test_plan_only_prints_the_steps_and_writes_the_plan(tmp_path: Path) -> None:
    out = tmp_path / "reconf.json"
    result = run_main(
        "reconfigure", "horseshoe9", "--from", str(square_plan(tmp_path)), "--plan-only",
        "--plan-out", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "9 modules into horseshoe9: 3 undock steps, 3 docking steps" in result.stdout
    assert load_plan(out).algorithm == "reconfigure"


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("horseshoe9", "--spares", "1"), "no --spares"),
        (("nosuchshape",), "nosuchshape"),
        (("t5",), "5"),  # 9 modules cannot become 5
        (("horseshoe9", "--step-timeout", "0"), "--step-timeout"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, args: tuple[str, ...], words: str
) -> None:
    result = run_main("reconfigure", *args, "--from", str(square_plan(tmp_path)))
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0]


def test_without_the_structure_in_the_air_it_says_which_modules_it_did_not_hear(
    tmp_path: Path,
) -> None:
    result = run_main(
        "reconfigure", "horseshoe9", "--from", str(square_plan(tmp_path)),
        "--link", "udpin:127.0.0.1:0", "--wait", "1",
    )  # fmt: skip
    assert result.returncode == 1
    assert "modules [1, 2, 3, 4, 5, 6, 7, 8, 9] of the structure not heard" in result.stderr


def test_without_from_and_nothing_docked_in_the_air_it_asks_for_the_structure() -> None:
    result = run_main("reconfigure", "horseshoe9", "--link", "udpin:127.0.0.1:0", "--wait", "1")
    assert result.returncode == 1
    assert "could not read the flying structure within 1 s" in result.stderr
    assert "no agent has reported its latches; give it with --from" in result.stderr


# ---------------------------------------------------------------- flights


class WorldWatch:
    """The simulator's Zenoh truth: latest snapshot and every world event."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(connect=[endpoint], mode="client")
        self.events: list[dict[str, Any]] = []
        self.snapshot: WorldSnapshot | None = None
        self._lock = threading.Lock()
        self._subs = [
            self.session.declare_subscriber(WORLD_EVENTS_KEY, self._on_event),
            self.session.declare_subscriber(WORLD_KEY, self._on_world),
        ]

    def _on_event(self, sample: Any) -> None:
        with self._lock:
            self.events.append(json.loads(sample.payload.to_bytes()))

    def _on_world(self, sample: Any) -> None:
        snapshot = WorldSnapshot.from_bytes(sample.payload.to_bytes())
        with self._lock:
            self.snapshot = snapshot

    def next_snapshot(self, timeout_s: float) -> WorldSnapshot | None:
        """The first snapshot published after now (None if none within timeout_s)."""
        with self._lock:
            before = self.snapshot.t if self.snapshot is not None else -math.inf
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self.snapshot is not None and self.snapshot.t > before:
                    return self.snapshot
            time.sleep(0.05)
        return None

    def of_type(self, kind: str) -> list[dict[str, Any]]:
        with self._lock:
            return [e for e in self.events if e.get("type") == kind]

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


def _command_int(station: GroundStation, sysid: int, command: int, east: float, north: float):
    lat, lon, _ = enu_to_geodetic(east, north, 0.0, ORIGIN)
    message = mavlink.MAVLink_command_int_message(
        sysid, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 0,
        -1, 0, 0, math.nan, round(lat * 1e7), round(lon * 1e7), 2.5,
    )  # fmt: skip
    station.send(sysid, message)


def snap_side_by_side(gcs_port: int, watch: WorldWatch) -> None:
    """Vehicles 1 (0, 0) and 2 (2, 0) take off; 1 flies exactly against 2's back face and the
    magnets snap (possible only without GPS error: the test's way to a docked pair)."""
    accepted = mavlink.MAV_RESULT_ACCEPTED
    with GroundStation(gcs_port) as station:
        station.discover([1, 2], timeout=10)
        for v in (1, 2):
            deadline = time.monotonic() + 15
            while station.command(v, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result != accepted:
                assert time.monotonic() < deadline, "arming refused"
                time.sleep(0.5)
            assert station.command(v, mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7).result == (
                accepted
            )
        deadline = time.monotonic() + 30
        while not (watch.snapshot and min(m.z for m in watch.snapshot.modules) > 2.3):
            assert time.monotonic() < deadline, "takeoff did not reach 2.3 m"
            time.sleep(0.2)
        _command_int(station, 1, mavlink.MAV_CMD_DO_REPOSITION, 1.5, 0.0)
        deadline = time.monotonic() + 30
        while not watch.of_type("dock"):
            assert time.monotonic() < deadline, f"no snap; events {watch.events[-3:]}"
            time.sleep(0.2)


@pytest.mark.slow(expected_s=35)
@pytest.mark.timeout(300)
def test_a_member_takes_command_undocks_and_flies_away_under_its_own_command(
    tmp_path: Path,
) -> None:
    zenoh = f"tcp/127.0.0.1:{free_tcp_port()}"
    sim_args = ("--zenoh", zenoh, "--gps-noise", "0", "--no-wind")
    with running_sitl(2, *sim_args) as sitl:
        watch = WorldWatch(zenoh)
        processes = Processes(tmp_path)
        try:
            snap_side_by_side(sitl.gcs_port, watch)
            (dock,) = watch.of_type("dock")
            assert dock["master"] == 2  # 2 waited: the simulator made it the master
            session = FleetSession.open([f"udpin:127.0.0.1:{sitl.gcs_port}"], None, None)
            agents = AgentLink(session)
            try:
                session.start()
                for v in (1, 2):
                    processes.start(
                        f"agent{v}", agent_command(v, sitl.offboard_base, sitl.gcs_port, zenoh)
                    )
                state = _fly_undock(session, agents)
            finally:
                agents.close()
                session.close()
        finally:
            processes.stop()
            watch.close()
            assert sitl.alive(), sitl.stderr_text()[-500:]
    assert state.success, state.message + _logs(tmp_path)
    (take,) = watch.of_type("take_command")
    assert take["master"] == 1 and take["previous"] == 2 and take["structure"] == [1, 2]
    (undock,) = watch.of_type("undock")
    assert sorted(undock["parts"]) == [[1], [2]]
    assert watch.events.index(take) < watch.events.index(undock)
    snapshot = watch.snapshot
    assert snapshot is not None and snapshot.structures == [[1], [2]]
    one, two = snapshot.pose(1), snapshot.pose(2)
    # 1 slid west and flew to its place, the staging pitch west of 2 (within the 0.3 m
    # acceptance radius of each); both hover.
    assert one.x < 0.0 and abs(one.y) < 0.5
    assert two.x - one.x == pytest.approx(UNDOCK_CONFIG.pitch_m(0.5), abs=0.6)
    assert min(one.z, two.z) > 2.0
    assert snapshot.extra["masters"] == {"1": 1, "2": 2}


def _fly_undock(session: FleetSession, agents: AgentLink) -> Any:
    from gcs.reconfiguration import reconfiguration

    plan = undock_only_plan()
    structure = Structure(tuple(StructureModule(m.id, m.cell, m.heading) for m in plan.initial))
    options = AssemblyOptions(
        shape=Shape(frozenset(m.cell for m in plan.modules), "apart"),
        config=UNDOCK_CONFIG,
        wait_timeout_s=60.0,
        stage_timeout_s=60.0,
        step_timeout_s=60.0,
    )
    return reconfiguration(session, agents, options, structure, plan=plan).run()


def _logs(folder: Path) -> str:
    return "".join(
        f"\n--- {p.name}\n{p.read_text(errors='replace')[-1500:]}" for p in folder.glob("*.log")
    )


def take_off_together(gcs_port: int, ids: list[int], watch: WorldWatch) -> None:
    """Arm every module of a docked structure and send each a takeoff: the structure's master
    lifts it; the others' autopilots finish their takeoff as the structure reaches it."""
    accepted = mavlink.MAV_RESULT_ACCEPTED
    with GroundStation(gcs_port) as station:
        station.discover(ids, timeout=20)
        for v in ids:
            deadline = time.monotonic() + 20
            while station.command(v, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result != accepted:
                assert time.monotonic() < deadline, f"arming {v} refused"
                time.sleep(0.5)
        for v in ids:
            result = station.command(v, mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7).result
            assert result == accepted, v
        deadline = time.monotonic() + 40
        while not (watch.snapshot and min(m.z for m in watch.snapshot.modules) > 2.3):
            assert time.monotonic() < deadline, "the structure did not climb to 2.3 m"
            time.sleep(0.2)
        hold = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)  # PX4 AUTO.LOITER
        for v in ids:  # a member's own takeoff may never "arrive" (its GPS altitude bias)
            assert station.command(v, mavlink.MAV_CMD_DO_SET_MODE, *hold).result == accepted


# It failed 2 of 8 runs while each part's slide waited for a barrier after the release (the
# split parts hovered side by side ~1 s and could drift back and re-snap); with the closer
# leading its part clear at once it passed 12 of 12 (6 beside a busy core).
@pytest.mark.xdist_group("camera_flights")  # one after another (tests/test_assembly_e2e.py)
@pytest.mark.slow(expected_s=82)
@pytest.mark.timeout(1200)
def test_the_square_reconfigures_into_the_horseshoe_by_camera(tmp_path: Path) -> None:
    """Issue 6: the 3x3 square flying (started docked: its assembly is the other flight tests'
    job) becomes the 9-module horseshoe through `modquad-gcs reconfigure`, three camera docks.
    The ground station is not told the structure: it reads it from the agents' latch reports
    and the vehicles' headings."""
    square = square_plan(tmp_path)
    n = 9
    base = free_udp_block(n + 1)
    gcs_port = base + n + 1
    zenoh = f"tcp/127.0.0.1:{free_tcp_port()}"
    processes = Processes(tmp_path)
    watch: WorldWatch | None = None
    try:
        start_sitl(
            processes,
            [sys.executable, str(DOCKED_SITL), str(square),
             "--offboard-port-base", str(base), "--gcs-port", str(gcs_port), "--zenoh", zenoh,
             "--speed", speed_text(FLIGHT_SPEED)],
        )  # fmt: skip
        watch = WorldWatch(zenoh)
        deadline = time.monotonic() + 10
        while not (watch.snapshot and watch.snapshot.structures == [list(range(1, n + 1))]):
            assert time.monotonic() < deadline, "the square did not start docked"
            time.sleep(0.2)
        take_off_together(gcs_port, list(range(1, n + 1)), watch)
        for v in range(1, n + 1):
            processes.start(f"agent{v}", agent_command(v, base, gcs_port, zenoh))
        plan_out = tmp_path / "reconf.json"
        result = run_gcs(
            "reconfigure", "horseshoe9", "--plan-out", str(plan_out),
            "--link", f"udpin:127.0.0.1:{gcs_port}", "--wait", "120", "--step-timeout", "400",
            "--events", str(tmp_path / "events.jsonl"), "--report", str(tmp_path / "r.json"),
            timeout=2100,
        )  # fmt: skip
        snapshot = watch.next_snapshot(timeout_s=10)  # the world after the run
    finally:
        if watch is not None:
            watch.close()
        processes.stop()
    assert result.returncode == 0, result.stderr[-2000:] + _logs(tmp_path)
    (read,) = [
        e["modules"]
        for e in read_events(tmp_path / "events.jsonl").events
        if e.get("what") == "flying_structure"
    ]
    assert read == {  # the square as planned (its cells start at 0 like the read ones)
        str(m.id): [*m.cell, m.heading.value] for m in load_structure(str(square)).modules
    }
    assert snapshot is not None and snapshot.structures == [list(range(1, n + 1))]
    assert same_shape(final_cells(snapshot, list(range(1, n + 1))), load_plan(plan_out))
