"""Plans -> per-agent phased missions (gcs/missions.py), and their upload with read-back
(gcs/mission_upload.py) against the agent's real GCS-link component over real UDP, with loss."""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs import missions
from gcs.fleet import FleetSession
from gcs.link import LinkHub
from gcs.mission_upload import AgentLink, same_item
from gcs.missions import build_missions
from gcs.staging import (
    OPEN_SIDE_SHIFT_M,
    TRANSIT_LAYER_M,
    TRANSIT_LAYERS,
    Components,
    StagingConfig,
    face_towards,
    first_dock_conflict,
    staging_layout,
    starts_staging,
    transit_altitude,
)
from onboard.gcs_link import GcsLink
from onboard.interfaces.faces import Face
from onboard.interfaces.phases import (
    NO_SEQ,
    AgentStatus,
    Dock,
    DockedInto,
    DockState,
    Hold,
    ModeWord,
    Phase,
    PhaseKind,
    Ride,
    Stage,
    Takeoff,
    decode_item,
    encode_phase,
    global_to_offset,
)
from planner.api import make_plan
from planner.geometry import Direction, step
from planner.plan import DockAction
from planner.shapes import load_shape

ORIGIN = (47.397742, 8.545594)


def _missions(shape: str, offset: int = 0):
    plan = make_plan(load_shape(shape), "steps")
    assignment = {m.id: m.id + offset for m in plan.modules}
    return plan, build_missions(plan, assignment, ORIGIN, (10.0, -5.0), StagingConfig())


@pytest.mark.parametrize("shape", ["t5", "square3", "plus5", "hourglass41"])
def test_every_module_gets_stage_and_one_barrier_phase_per_step(shape: str) -> None:
    plan, ms = _missions(shape, offset=20)
    assert set(ms.missions) == {m.id for m in plan.modules}
    for mission in ms.missions.values():
        assert mission.vehicle == mission.module + 20
        assert isinstance(mission.phases[0], Takeoff) and mission.phases[0].barrier
        assert isinstance(mission.phases[1], Stage) and not mission.phases[1].barrier
        assert sorted(mission.steps) == list(range(len(plan.steps) + 1))
        for k in range(1, len(plan.steps) + 1):
            first, last = mission.steps[k]
            assert mission.phases[first].barrier  # the ground station starts each step
            assert all(not p.barrier for p in mission.phases[first + 1 : last + 1])
        # Through the wire format and back, unchanged.
        for phase in mission.phases:
            assert decode_item(encode_phase(phase)) == phase


@pytest.mark.parametrize("shape", ["t5", "square3", "hourglass41"])
def test_roles_follow_the_plan(shape: str) -> None:
    plan, ms = _missions(shape, offset=20)
    heading = {m.id: m.heading for m in plan.modules}
    for k, plan_step in enumerate(plan.steps, start=1):
        masters, tags = set(), set()
        for action in plan_step.actions:
            assert isinstance(action, DockAction)
            a, b = action.docking_master, action.tag_module
            masters.add(a)
            tags.add(b)
            first, last = ms.missions[a].steps[k]
            *stages, dock = ms.missions[a].phases[first : last + 1]
            stage = stages[-1]  # after a transit leg over other parts, if any
            assert all(isinstance(p, Stage) for p in stages) and isinstance(dock, Dock)
            assert dock.tag_module == b + 20
            face = dock.tag_face
            assert face is not Face.FRONT
            assert face is face_towards(heading[b], action.direction.opposite)
            # The stand-off pose is behind the docked place, along the docking direction.
            assert stage.heading_deg == pytest.approx((90 - action.direction.yaw_deg) % 360)
            (into,) = ms.missions[b].phases[
                ms.missions[b].steps[k][0] : ms.missions[b].steps[k][1] + 1
            ]
            assert isinstance(into, DockedInto)
            assert into.docking_master == a + 20 and into.face is face
        for module, mission in ms.missions.items():
            if module in masters | tags:
                continue
            (phase,) = mission.phases[mission.steps[k][0] : mission.steps[k][1] + 1]
            assert isinstance(phase, Hold | Ride)


def test_tag_face_is_the_one_facing_the_docker() -> None:
    # A module facing north (+y) docked into from the west (docker travels +x): its left face.
    assert face_towards(Direction.PY, Direction.NX) is Face.LEFT
    assert face_towards(Direction.PY, Direction.PX) is Face.RIGHT
    assert face_towards(Direction.PX, Direction.NX) is Face.BACK
    assert face_towards(Direction.NY, Direction.NY) is Face.FRONT


def test_staging_keeps_docking_partners_apart_beyond_gps_error() -> None:
    plan, ms = _missions("square3")
    cfg = ms.config
    pos = ms.staging
    ids = list(pos)
    closest = min(math.dist(pos[a], pos[b]) for a in ids for b in ids if a < b)
    assert closest >= 2 * math.sqrt(2) * cfg.gps_sigma_m + plan.module_width_m
    # The docking master of step 1 stages on its approach line, `standoff` from the tag face.
    action = plan.steps[0].actions[0]
    assert isinstance(action, DockAction)
    first, _ = ms.missions[action.docking_master].steps[1]
    stage = ms.missions[action.docking_master].phases[first]
    assert isinstance(stage, Stage)
    east, north = global_to_offset(*ORIGIN, stage.latitude_deg, stage.longitude_deg)
    bx, by = pos[action.tag_module]
    dx, dy = action.direction.vector
    gap = (bx - east) * dx + (by - north) * dy - plan.module_width_m
    assert gap == pytest.approx(cfg.standoff_m, abs=0.01)
    assert abs((bx - east) * dy - (by - north) * dx) < 0.01  # on the line, no sideways offset
    layout = staging_layout(plan, (0.0, 0.0), 4.0)
    cell = {m.id: m.cell for m in plan.modules}
    a, b = 1, next(i for i in ids if cell[i] == step(cell[1], Direction.PX))
    assert layout[b][0] - layout[a][0] == pytest.approx(4.0)


def test_a_dock_into_a_corner_stages_off_the_line_on_the_open_side(monkeypatch) -> None:
    """The neighbour beside a corner's face hides the tag from its side of the line."""

    def last_stage() -> tuple[float, float]:
        plan, ms = _missions("square3")
        (action,) = plan.steps[-1].actions
        first, _ = ms.missions[action.docking_master].steps[len(plan.steps)]
        stage = ms.missions[action.docking_master].phases[first]
        assert isinstance(stage, Stage)
        return global_to_offset(*ORIGIN, stage.latitude_deg, stage.longitude_deg)

    plan, _ = _missions("square3")
    cell = {m.id: m.cell for m in plan.modules}
    (action,) = plan.steps[-1].actions  # the square's last module, into the corner of an L
    assert isinstance(action, DockAction)
    a, d = action.docking_master, action.direction
    side = (-d.vector[1], d.vector[0])
    walled = [
        s for s in (1, -1) if (cell[a][0] + s * side[0], cell[a][1] + s * side[1]) in cell.values()
    ]
    assert len(walled) == 1  # a corner: a neighbour on one side only
    shifted, shift_m = last_stage(), OPEN_SIDE_SHIFT_M
    monkeypatch.setattr("gcs.staging.OPEN_SIDE_SHIFT_M", 0.0)
    on_line = last_stage()
    shift = (shifted[0] - on_line[0], shifted[1] - on_line[1])
    across = shift[0] * side[0] + shift[1] * side[1]
    assert across == pytest.approx(-walled[0] * shift_m, abs=0.01)
    assert math.hypot(*shift) == pytest.approx(abs(across), abs=0.01)  # only sideways
    # A flat face (step 1) stays on the line: covered by the staging test above.


def test_a_part_whose_way_to_its_stand_off_passes_another_part_flies_over_it() -> None:
    cfg = StagingConfig()
    docker_at, standoff = (-10.0, 0.0), (8.0, 0.0)
    cells = {1: (0, 0), 2: (0, 0), 3: (0, 0)}  # singletons: a module's place is its anchor's

    def transit(obstacle: tuple[float, float], rank: int = 0) -> float | None:
        parts = Components.singletons({1: docker_at, 2: obstacle, 3: (10.0, 0.0)})
        return transit_altitude(parts, 1, standoff, cells, 0.5, cfg, rank)

    assert transit((0.0, 1.2)) is not None  # 1.2 m between centres: 0.7 m between edges
    assert transit((0.0, 1.6)) is None  # 1.1 m between edges: clear
    assert transit((-11.0, 1.2)) is None  # beside the start, not on the way
    layers = {transit((0.0, 0.0), rank) for rank in range(TRANSIT_LAYERS)}
    assert len(layers) == TRANSIT_LAYERS  # concurrent docks fly at distinct layers
    assert min(layers) >= cfg.altitude_m + TRANSIT_LAYER_M  # type: ignore[type-var]


def test_a_transit_dock_climbs_then_stages_then_docks(monkeypatch) -> None:
    monkeypatch.setattr("gcs.staging.PATH_CLEARANCE_M", 100.0)  # every way is blocked
    plan, ms = _missions("square3")
    for k, plan_step in enumerate(plan.steps, start=1):
        for action in plan_step.actions:
            mission = ms.missions[action.docking_master]
            first, last = mission.steps[k]
            over, stage, dock = mission.phases[first : last + 1]
            assert isinstance(over, Stage) and isinstance(stage, Stage) and isinstance(dock, Dock)
            assert over.barrier and not stage.barrier  # one barrier phase per step
            assert over.altitude_m > stage.altitude_m == ms.config.altitude_m
            assert (over.latitude_deg, over.longitude_deg) == (
                stage.latitude_deg,
                stage.longitude_deg,
            )
            assert stage.acceptance_radius_m == ms.config.acceptance_radius_m
    # The steps plan's parts are neighbours: none of its docks needs the detour.
    monkeypatch.undo()
    plan, ms = _missions("square3")
    for k, plan_step in enumerate(plan.steps, start=1):
        for action in plan_step.actions:
            first, last = ms.missions[action.docking_master].steps[k]
            assert last - first == 1


def test_unknown_assignment_is_one_clear_error() -> None:
    from planner.errors import InputError

    plan = make_plan(load_shape("t5"), "steps")
    with pytest.raises(InputError, match="assignment"):
        build_missions(plan, {1: 1}, ORIGIN, (0.0, 0.0))


# ---------------------------------------------------------------- upload over real UDP


class _Handler:
    """Stands in for the agent's decisions: accepts every mission, records starts."""

    def __init__(self) -> None:
        self.missions: list[list[Phase]] = []
        self.starts: list[int] = []

    def accept_mission(self, phases: list[Phase]) -> str | None:
        self.missions.append(phases)
        return None

    def clear_mission(self) -> str | None:
        return None

    def start_phase(self, seq: int) -> tuple[int, str | None]:
        self.starts.append(seq)
        return mavlink.MAV_RESULT_ACCEPTED, None

    def command(self, command: int, params: tuple[float, ...]) -> tuple[int, str | None]:
        return mavlink.MAV_RESULT_ACCEPTED, None


class _LossyRelay:
    """UDP relay between the agent and the ground station that drops chosen datagrams."""

    def __init__(self, gcs_port: int, drop: Callable[[bytes, bool], bool]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.gcs = ("127.0.0.1", gcs_port)
        self.agent: tuple[str, int] | None = None
        self.drop = drop
        self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.sock], [], [], 0.05)
            if not ready:
                continue
            data, addr = self.sock.recvfrom(65535)
            to_gcs = addr != self.gcs
            if to_gcs:
                self.agent = addr
            if self.drop(data, to_gcs):
                self.dropped += 1
                continue
            target = self.gcs if to_gcs else self.agent
            if target is not None:
                self.sock.sendto(data, target)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


def _msg_id(data: bytes) -> int:
    return data[7] | data[8] << 8 | data[9] << 16 if data[0] == 0xFD else data[5]


@pytest.fixture
def ground() -> Iterator[tuple[FleetSession, AgentLink]]:
    hub = LinkHub.open(["udpin:127.0.0.1:0"])
    session = FleetSession(hub)
    link = AgentLink(session)
    session.start()
    try:
        yield session, link
    finally:
        link.close()
        session.stop()
        hub.close()


def _agent(
    device: str, system_id: int
) -> tuple[GcsLink, _Handler, threading.Event, threading.Thread]:
    handler = _Handler()
    gcs = GcsLink(device, system_id, handler)
    stop = threading.Event()

    def loop() -> None:
        word = ModeWord(NO_SEQ, 0, AgentStatus.IDLE, DockState.IDLE)
        last = 0.0
        while not stop.is_set():
            gcs.poll()
            if time.monotonic() - last > 0.2:
                gcs.send_heartbeat(word, mavlink.MAV_STATE_ACTIVE)
                last = time.monotonic()
            time.sleep(0.005)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    return gcs, handler, stop, thread


def _run_upload(ground, relay_drop: Callable[[bytes, bool], bool] | None, full: bool = True):
    session, link = ground
    port = session.hub.links[0].address[1]
    relay = _LossyRelay(port, relay_drop) if relay_drop else None
    target = relay.port if relay else port
    gcs, handler, stop, thread = _agent(f"udpout:127.0.0.1:{target}", 7)
    try:
        assert session.wait_for(lambda f: link.peer_of(0, 7) is not None, 5.0)
        _plan, ms = _missions("t5", offset=0)
        phases = ms.missions[2].phases
        result = link.upload_verified((0, 7), phases)
        if not full:
            return result, handler, phases, None, None, relay
        back = link.read_back((0, 7))
        start = link.start_phase((0, 7), 2).result(timeout=5)
        return result, handler, phases, back, start, relay
    finally:
        stop.set()
        thread.join()
        gcs.close()
        if relay:
            relay.close()


def test_upload_with_read_back(ground) -> None:
    result, handler, phases, back, start, _ = _run_upload(ground, None)
    assert result.ok and result.attempts == 1, result
    got = [encode_phase(p) for p in handler.missions[-1]]
    assert all(map(same_item, got, [encode_phase(p) for p in phases]))
    assert back is not None and all(map(same_item, back, [encode_phase(p) for p in phases]))
    assert start.accepted and handler.starts == [2]


def test_upload_survives_a_lost_item_and_a_lost_ack(ground) -> None:
    lost = {"item1": 0, "ack": 0}

    def drop(data: bytes, to_gcs: bool) -> bool:
        mid = _msg_id(data)
        if not to_gcs and mid == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT and lost["item1"] < 2:
            seq = data[10 + 28] | data[10 + 29] << 8  # MISSION_ITEM_INT: seq after 7 x 4 bytes
            if seq == 1:
                lost["item1"] += 1
                return True
        if to_gcs and mid == mavlink.MAVLINK_MSG_ID_MISSION_ACK and lost["ack"] < 1:
            lost["ack"] += 1
            return True
        return False

    result, handler, phases, back, start, _relay = _run_upload(ground, drop)
    assert lost == {"item1": 2, "ack": 1}
    assert result.ok, result
    got = [encode_phase(p) for p in handler.missions[-1]]  # the agent holds the mission sent
    assert len(got) == len(phases)
    assert all(map(same_item, got, [encode_phase(p) for p in phases]))
    assert back is not None and len(back) == len(phases)
    assert start.accepted


def test_upload_to_a_silent_agent_fails_with_a_reason(ground) -> None:
    result, *_ = _run_upload(ground, lambda data, to_gcs: to_gcs and _msg_id(data) != 0, full=False)
    assert not result.ok and "no answer" in result.reason


# ---------------------------------------------------------------- abort over real UDP


class _RecordingHandler(_Handler):
    def __init__(self) -> None:
        super().__init__()
        self.commands: list[int] = []

    def command(self, command: int, params: tuple[float, ...]) -> tuple[int, str | None]:
        self.commands.append(command)
        return mavlink.MAV_RESULT_ACCEPTED, None


def test_abort_command_reaches_every_agent(tmp_path) -> None:
    import subprocess
    import sys
    from pathlib import Path

    from onboard.interfaces.enums import ABORT_COMMAND
    from tests.support.ports import free_udp_port

    port = free_udp_port()
    agents = []
    for sysid in (3, 4):
        gcs, handler, stop, thread = _agent(f"udpout:127.0.0.1:{port}", sysid)
        recording = _RecordingHandler()
        gcs.handler = recording
        agents.append((gcs, recording, stop, thread))
    try:
        result = subprocess.run(
            [
                sys.executable,
                "-m",
                "gcs.cli",
                "abort",
                "--link",
                f"udpin:127.0.0.1:{port}",
                "--listen",
                "1.5",
                "--events",
                str(tmp_path / "ev.jsonl"),
            ],
            cwd=Path(__file__).resolve().parents[1],
            capture_output=True,
            text=True,
            timeout=30,
        )
    finally:
        for gcs, _h, stop, thread in agents:
            stop.set()
            thread.join()
            gcs.close()
    assert result.returncode == 0, result.stderr
    assert sorted(result.stdout.split("\n")[:2]) == [
        "link 0 agent 3: ACCEPTED",
        "link 0 agent 4: ACCEPTED",
    ]
    for _gcs, handler, _s, _t in agents:
        assert handler.commands == [ABORT_COMMAND]


def test_abort_with_no_agent_says_so() -> None:
    import subprocess
    import sys
    from pathlib import Path

    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "gcs.cli",
            "abort",
            "--link",
            "udpin:127.0.0.1:0",
            "--listen",
            "0.5",
        ],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert result.returncode == 1
    assert "no agent heard" in result.stderr


def test_a_start_counts_as_taken_only_when_the_agent_runs_or_passed_the_phase() -> None:
    from gcs.step_runner import start_taken

    def word(seq: int, status: AgentStatus) -> ModeWord:
        return ModeWord(seq, 1, status, DockState.IDLE)

    assert not start_taken(word(0, AgentStatus.WAITING), 0)  # uploaded, waiting for its start
    assert not start_taken(word(2, AgentStatus.HELD), 2)
    assert not start_taken(word(NO_SEQ, AgentStatus.IDLE), 0)
    assert not start_taken(None, 0)
    assert start_taken(word(0, AgentStatus.RUNNING), 0)
    assert start_taken(word(1, AgentStatus.RUNNING), 0)  # autocontinued to the next phase
    assert start_taken(word(3, AgentStatus.WAITING), 2)  # done with it already


def _scattered_starts(n: int, spacing: float, seed: int) -> dict[int, tuple[float, float]]:
    """Seeded scattered starts, as the simulator lays them out for a distance demo."""
    from sitl_mock.world import World

    world = World(n, layout="random", spacing=spacing, seed=seed)
    return {m: world.home(m)[:2] for m in world.module_ids()}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_distance_plan_is_flown_from_where_its_modules_start(seed: int) -> None:
    cfg = StagingConfig()
    starts = _scattered_starts(9, cfg.pitch_m(0.5) + 2.0, seed)
    plan = make_plan(
        load_shape("square3"), "distance", starts={m: (*p, 0.0) for m, p in starts.items()}
    )
    staging, why = starts_staging(plan, starts, cfg)
    assert staging == starts and why == ""
    ms = build_missions(plan, {m: m for m in starts}, ORIGIN, (0.0, 0.0), cfg, staging)
    for m, mission in ms.missions.items():  # everyone takes off and hovers where it is
        stage = mission.phases[1]
        assert isinstance(stage, Stage)
        east, north = global_to_offset(*ORIGIN, stage.latitude_deg, stage.longitude_deg)
        assert math.dist((east, north), starts[m]) < 0.01
    # The first step's dockers stage one stand-off from their partners' starts, as the
    # distance model has them fly: straight from where they are to the waiting module.
    for action in plan.steps[0].actions:
        assert isinstance(action, DockAction)
        mission = ms.missions[action.docking_master]
        first, last = mission.steps[1]
        stage = [p for p in mission.phases[first : last + 1] if isinstance(p, Stage)][-1]
        east, north = global_to_offset(*ORIGIN, stage.latitude_deg, stage.longitude_deg)
        gap = math.dist((east, north), starts[action.tag_module])
        assert gap == pytest.approx(0.5 + cfg.standoff_m, abs=OPEN_SIDE_SHIFT_M + 0.01)


def test_starts_too_close_or_in_a_docks_way_are_not_staged_at() -> None:
    from planner.plan import Plan, PlanModule, Step

    cfg = StagingConfig()
    px = Direction.PX
    plan = Plan(
        algorithm="distance",
        modules=[PlanModule(1, (0, 0), px), PlanModule(2, (1, 0), px), PlanModule(3, (2, 0), px)],
        master=3,
        steps=[
            Step(1, "dock", [DockAction([1], [2], 1, 2, px)]),
            Step(2, "dock", [DockAction([1, 2], [3], 2, 3, px)]),
        ],
    )
    clear = {1: (-10.0, 0.0), 2: (0.0, 0.0), 3: (10.0, 0.0)}
    assert starts_staging(plan, clear, cfg) == (clear, "")
    near = {**clear, 3: (0.0, 3.0)}
    assert starts_staging(plan, near, cfg) == (
        None,
        f"modules 2 and 3 start 3.0 m apart, less than the {cfg.pitch_m(0.5):.1f} m staging pitch",
    )
    # 3 hovers between 1's stand-off pose (3.8 m west of 2) and its docked place: in the way.
    in_the_way = {**clear, 3: (-2.0, 0.5)}
    assert first_dock_conflict(plan, in_the_way, cfg) == (
        "step 1: module 1 docking would pass 0.5 m from module 3"
    )
    beside = {**clear, 3: (-2.0, 1.6)}  # 1.1 m between edges: clear
    assert first_dock_conflict(plan, beside, cfg) is None


def _step_phases(mission: missions.AgentMission, k: int) -> list[Phase]:
    first, last = mission.steps[k]
    return mission.phases[first : last + 1]


def test_a_dock_the_hold_stopped_in_its_dock_phase_goes_on_from_the_dock() -> None:
    """After a spare's re-plan, a docker held mid-DOCK (the camera on the tag, centimetres
    from the face) docks from where it hovers; a docker held before its DOCK stages again."""
    plan, ms = _missions("t5")
    first = plan.steps[0].actions
    stopped, staged = first[0].docking_master, first[1].docking_master
    resumed = missions.resume_missions(
        plan, {m.id: m.id for m in plan.modules}, ORIGIN, ms, 1, set(), set(), {(1, 0)}
    )
    phases = _step_phases(resumed.missions[stopped], 1)
    assert [type(p) for p in phases] == [Dock] and phases[0].barrier
    assert phases[0].tag_module == first[0].tag_module
    phases = _step_phases(resumed.missions[staged], 1)
    assert isinstance(phases[0], Stage) and phases[0].barrier
    assert isinstance(phases[-1], Dock) and not phases[-1].barrier
    again = missions.resume_missions(
        plan, {m.id: m.id for m in plan.modules}, ORIGIN, ms, 1, set(), set()
    )
    assert isinstance(_step_phases(again.missions[stopped], 1)[0], Stage)
    for later in (2, 3):  # the steps after are as planned either way
        assert [_step_phases(m, later) for m in resumed.missions.values()] == [
            _step_phases(m, later) for m in again.missions.values()
        ]


def test_the_ground_station_resumes_from_the_dock_only_docks_held_in_their_dock() -> None:
    from types import SimpleNamespace

    from gcs.assembly import Assembly, AssemblyOptions

    shape = load_shape("square3")
    assembly = Assembly(None, None, AssemblyOptions(shape=shape))  # type: ignore[arg-type]
    plan = assembly.state.plan = make_plan(shape, "steps")
    assignment = assembly.state.assignment = {m.id: m.id + 20 for m in plan.modules}
    ms = assembly.state.missions = build_missions(plan, assignment, ORIGIN, (0.0, 0.0))
    actions = plan.steps[0].actions
    assert len(actions) >= 3
    by_vehicle = ms.by_vehicle()
    held = {a.docking_master + 20: PhaseKind.DOCK for a in actions}
    held[actions[1].docking_master + 20] = PhaseKind.STAGE  # held before its DOCK began

    def vehicle(v: int) -> SimpleNamespace:
        kind = held.get(v, PhaseKind.HOLD)
        first, dock = by_vehicle[v].steps[1]  # a docker's step: STAGE ... DOCK
        seq = dock if kind == PhaseKind.DOCK else first
        word = ModeWord(seq, kind, AgentStatus.HELD, DockState.APPROACH)
        return SimpleNamespace(agent=SimpleNamespace(mode_word=word))

    assembly.context.vehicle = vehicle  # type: ignore[method-assign]
    everyone = {(1, i) for i in range(len(actions))} - {(1, 1)}
    assert assembly.recovery.stopped_in_dock(1, set(), failed=0) == everyone
    assert assembly.recovery.stopped_in_dock(1, {(1, 0)}, failed=0) == everyone - {(1, 0)}
    failed = actions[2].waiting[0]  # a module of that dock failed: it starts over
    assert assembly.recovery.stopped_in_dock(1, set(), failed=failed) == everyone - {(1, 2)}
    assert assembly.recovery.stopped_in_dock(0, set(), failed=0) == set()  # failed while staging


def test_the_ground_station_plans_a_distance_assembly_within_the_step_budget_given() -> None:
    from types import SimpleNamespace

    from gcs.assembly import Assembly, AssemblyOptions
    from gcs.assignment import plan_and_assign
    from onboard.interfaces.phases import offset_to_global
    from planner.distance import StepTrade

    shape = load_shape("square3")
    starts = _scattered_starts(9, 12.0, 1)

    def plan_with(trade: StepTrade) -> int:
        options = AssemblyOptions(shape=shape, algorithm="distance", trade=trade)
        assembly = Assembly(None, None, options)  # type: ignore[arg-type]
        vehicles = []
        for m, (east, north) in starts.items():
            lat, lon = offset_to_global(*ORIGIN, east, north)
            vehicles.append(SimpleNamespace(system_id=m, key=(0, m), lat=lat, lon=lon))
        plan_and_assign(assembly.context, vehicles)  # type: ignore[arg-type]
        plan = assembly.state.plan
        assert plan is not None and plan.algorithm == "distance"
        return plan.docking_steps

    fewest = make_plan(shape, "steps").docking_steps
    assert plan_with(StepTrade(per_step=0.0)) > fewest  # least distance: more steps here
    assert plan_with(StepTrade(max_steps=fewest, per_step=0.0)) == fewest
