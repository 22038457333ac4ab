"""One assembly run: wait for the fleet, plan, assign, upload, run the phases with barriers.

The ground station never flies anything itself: every vehicle is commanded by its onboard agent,
which executes the phased mission it was given (gcs/missions.py) and reports through its
heartbeat's mode word. The run:

1. Wait until enough vehicles are heard, each with a GPS position and an agent.
2. Read their positions, plan (`distance`: the positions are the starts), assign vehicles to
   module ids (`steps`: optimal assignment of vehicles to staging places, scipy
   linear_sum_assignment on the distance; the rest are spares, left on the ground).
3. Upload each agent's mission with read-back (gcs/mission_upload.py), in parallel.
4. Barriers: step 0 (take off + stage), then each docking step k: every agent is told to start
   its first phase of step k; step k+1 starts when every agent has completed its phases of
   step k (each docking master reported DOCKED, each tag module felt the latch). Timeout per
   step.
5. Faults: an agent silent for 3 s (nothing at all heard from it), or FAILED (a failed dock, a
   phase timeout), or reporting a latch the plan's parts do not have after the step under way
   (an unplanned dock: any module's latch reports, passive ones too), fails its module. If no
   spare could take a silent module's place, it gets `restart_grace_s` (15 s) more first:
   failing would only make everyone hold, and a crashed agent started again (its watchdog)
   takes seconds to be heard (1.7-12.6 s measured on two busy cores); meanwhile its vehicle
   holds (the autopilot's offboard-loss failsafe).
   With a spare, the failed module still alone (not docked yet) and the failure not an unplanned
   dock (onboard/phases.py UNPLANNED_DOCK: no spare undoes a dock), the failed vehicle is sent
   to land, everyone holds, the spare takes the module's place and the remaining steps are
   issued again (new missions from the current step, the actions already docked left out;
   a docker the hold stopped in its DOCK phase goes on from the DOCK, not staged again).
   Otherwise everything holds and the operator is told what failed and what to do.
6. Ctrl-C / abort: every agent holds, then lands (the agent's abort command).
7. An agent that restarts (its heartbeat comes back with no mission, IDLE) gets the phases it
   has left, from the first phase of the current step (or the next step, if it had finished
   this one; from its DOCK if it died in it), re-numbered from 0, and is started again.

While a run lasts the ground station sends a 1 Hz GCS HEARTBEAT to every agent: the agents'
lost-ground-station failsafe (onboard/failsafe.py) holds, then lands, when they stop.

Every decision, phase change and failure goes to the event log; what a restart needs (the plan,
the assignment, the staging geometry, each upload's seq map, every step and dock completed) is
fsync'ed as it happens, so `modquad-gcs resume` (gcs/commands/resume.py) can go on from it:
`run_from` is the one runner both use.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import networkx as nx
import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from scipy.optimize import linear_sum_assignment

from gcs.events import EventLog
from gcs.fleet import FleetSession, Vehicle
from gcs.flying_structure import latches_of
from gcs.mission_upload import COMMAND_WAIT_S, AgentKey, AgentLink
from gcs.missions import (
    AgentMission,
    MissionSet,
    StagingConfig,
    build_missions,
    resume_missions,
    staging_layout,
    starts_staging,
)
from onboard.interfaces.phases import (
    NO_SEQ,
    UNPLANNED_DOCK,
    WALL_TIMEOUT_FACTOR,
    AgentStatus,
    ModeWord,
    PhaseKind,
    global_to_offset,
)
from planner.api import make_plan
from planner.distance import StepTrade
from planner.errors import InputError, PlanningError
from planner.plan import DockAction, Plan
from planner.shapes import Shape, Structure, StructureModule

if TYPE_CHECKING:
    from gcs.commands.resume import SavedRun

SILENT_AFTER_S = 3.0
RESTART_GRACE_S = 15.0
START_TRIES = 3
HOLD_CONFIRM_S = 3.0  # for the agents' HELD after a hold-all (their heartbeat is 1 Hz)
START_RETRY_S = 1.0
POLL_S = 0.1
# 4 Hz, not QGC's 1 Hz: the agents' failsafe holds after 5 s without one, and at 30% loss five
# 1 Hz beats in a row are lost every ~7 min of flight per agent (0.3^5 a beat); 20 in a row never.
COMMANDER_HEARTBEAT_S = 0.25
FRESH_REPORT_TIMEOUT_S = 5.0


class AssemblyFailed(RuntimeError):
    """The run stopped; the message says what failed and what the operator can do."""


@dataclass
class AssemblyOptions:
    shape: Shape
    algorithm: str = "steps"
    spares: int = 0
    config: StagingConfig = field(default_factory=StagingConfig)
    wait_timeout_s: float = 60.0
    stage_timeout_s: float = 240.0
    step_timeout_s: float = 240.0
    silent_after_s: float = SILENT_AFTER_S
    restart_grace_s: float = RESTART_GRACE_S  # more silence allowed when no spare can replace
    trade: StepTrade | None = None  # distance: docking steps against distance (planner default)


class VehicleClock:
    """Time since it started, on the vehicles' own clocks (GLOBAL_POSITION_INT time_boot_ms):
    an autopilot's clock runs at real time on hardware and at the simulator's pace in SITL, so
    a step timeout means as much flying on a slowed-down simulator as on a real fleet. The
    median over the vehicles that report it (one rebooted or silent vehicle does not stop
    it); the wall clock when none does, or when WALL_TIMEOUT_FACTOR times more wall time has
    passed (a simulator that stopped)."""

    def __init__(
        self, vehicles: Sequence[Vehicle | None], wall: Callable[[], float] = time.monotonic
    ) -> None:
        self._started = [(v, v.boot_s) for v in vehicles if v is not None and v.boot_s is not None]
        self._wall = wall
        self._wall_start = wall()

    def elapsed(self) -> float:
        wall = self._wall() - self._wall_start
        ran = sorted(
            v.boot_s - start
            for v, start in self._started
            if v.boot_s is not None and v.boot_s >= start  # a lower clock: it rebooted
        )
        if not ran:
            return wall
        return max(ran[len(ran) // 2], wall / WALL_TIMEOUT_FACTOR)


@dataclass
class StepRecord:
    step: int
    started: float
    ended: float | None = None
    done: int = 0
    total: int = 0


@dataclass
class Failure:
    module: int
    vehicle: int
    step: int
    reason: str
    replaced_by: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return dict(vars(self))


@dataclass
class AssemblyState:
    """What the progress view and the report read (updated by the run's thread)."""

    phase: str = "waiting for vehicles"
    plan: Plan | None = None
    missions: MissionSet | None = None
    assignment: dict[int, int] = field(default_factory=dict)  # module -> vehicle
    keys: dict[int, AgentKey] = field(default_factory=dict)  # vehicle -> (link, sysid)
    spares: list[int] = field(default_factory=list)
    step: int = -1
    steps: list[StepRecord] = field(default_factory=list)
    failures: list[Failure] = field(default_factory=list)
    started: float = field(default_factory=time.monotonic)
    ended: float | None = None
    success: bool = False
    message: str = ""


class Assembly:
    # Every agent's latch reports are checked against the plan's parts (a reconfiguration's
    # parts come apart as well as together: it does not check).
    checks_latches = True

    def __init__(
        self,
        session: FleetSession,
        agents: AgentLink,
        options: AssemblyOptions,
        events: EventLog | None = None,
    ) -> None:
        self.session = session
        self.agents = agents
        self.options = options
        self.events = events
        self.state = AssemblyState()
        self._abort = threading.Event()
        self.on_step: Callable[[int], None] | None = None  # called as each step starts
        self._acked: dict[int, float] = {}
        self._start_tries: dict[int, int] = {}
        self._retry_at: dict[int, float] = {}
        self._origin: tuple[float, float] = (0.0, 0.0)
        self._centre: tuple[float, float] = (0.0, 0.0)
        self._beating = threading.Event()  # set: stop the agents' heartbeat
        self._uploaded_at: dict[int, float] = {}  # vehicle -> when its mission was confirmed
        # vehicle -> its agent's last mode word that was not IDLE, and when it was heard
        self._last_word: dict[int, tuple[ModeWord, float]] = {}
        self._step_done: set[int] = set()  # vehicles done with the current step
        self._start_sent: dict[int, float] = {}  # vehicle -> when its last start was sent
        # plan step -> (the plan, module -> face -> partner)
        self._latch_cache: dict[int, tuple[Plan, dict[int, dict[str, int]]]] = {}
        self._awaited: set[int] = set()  # silent vehicles given time to restart (logged once)

    # -- helpers ---------------------------------------------------------------------------

    def log(self, kind: str, durable: bool = False, **fields: Any) -> None:
        if self.events is not None:
            self.events.record(kind, durable=durable, **fields)

    def request_abort(self) -> None:
        self._abort.set()

    def _vehicle(self, vehicle_id: int) -> Vehicle | None:
        key = self.state.keys.get(vehicle_id)
        return None if key is None else self.session.fleet.get(*key)

    def _ready(self, v: Vehicle) -> bool:
        return (
            not v.lost
            and v.lat is not None
            and v.lon is not None
            and v.agent is not None
            and v.agent.mode_word is not None
            and self.agents.peer_of(v.link, v.system_id) is not None
        )

    # -- the run ---------------------------------------------------------------------------

    def run(self) -> AssemblyState:
        """Wait for the fleet, plan, assign, and run the assembly from its start."""
        return self._guarded(self._assemble)

    def resume(self, saved: SavedRun) -> AssemblyState:
        """Go on with a run the event log describes (after the ground station died)."""
        return self._guarded(lambda: self._resume(saved))

    def _assemble(self) -> None:
        vehicles = self._wait_for_fleet()
        missions = self._plan_and_assign(vehicles)
        self.run_from(missions)

    def run_from(self, missions: MissionSet) -> None:
        """Upload `missions` (which start at plan step missions.first_step, mission step 0 being
        staging or holding) to every assigned vehicle and run them to the end, with the fault
        handling; the one runner of assemble and resume."""
        s = self.state
        s.missions = missions
        self._record_missions()
        self._upload(missions, sorted(s.assignment.values()))
        self._run_steps(0)
        s.success = True
        s.phase = "assembled"
        s.message = f"assembled {self.options.shape.name} ({len(s.assignment)} modules)"
        self.log("mission_end", success=True, message=s.message)

    def _resume(self, saved: SavedRun) -> None:
        """Find the fleet of the logged run, hold it, read what each agent has done, and run
        the rest: the steps not completed, without the docks already made."""
        s = self.state
        s.plan, s.assignment, s.spares = saved.plan, dict(saved.assignment), list(saved.spares)
        self._origin = saved.origin
        self.log("decision", durable=True, what="resume", log=saved.source,
                 missions_first_step=saved.first_step)  # fmt: skip
        assigned = sorted(s.assignment.values())
        s.keys = self._wait_for_vehicles(assigned, optional=s.spares)
        s.spares = [v for v in s.spares if v in s.keys]
        landing = [vid for vid in assigned if _status(self._vehicle(vid)) is AgentStatus.LANDING]
        if landing:
            raise AssemblyFailed(
                f"vehicles {landing} are landing (their lost-ground-station failsafe, or an "
                "abort): the run cannot go on; land everything with `modquad-gcs abort` and "
                "assemble again"
            )
        since = self.session.clock()
        self.hold_all()
        point = saved.resume_point(self._fresh_words(assigned, since))
        self.log("decision", durable=True, what="resume_point", first_step=point.first_step,
                 done=[list(a) for a in sorted(point.all_done)], restage=sorted(point.restage),
                 docks_done=len(point.all_done),
                 actions_from_dock=[list(a) for a in sorted(point.from_dock)])  # fmt: skip
        previous = MissionSet({}, saved.staging, saved.origin, saved.config, saved.first_step)
        missions = resume_missions(
            s.plan, s.assignment, self._origin, previous, point.first_step, point.done,
            point.restage, point.from_dock,
        )  # fmt: skip
        self.run_from(missions)

    def _wait_for_vehicles(self, vehicles: list[int], optional: list[int]) -> dict[int, AgentKey]:
        """The fleet keys of these system ids (any link), once each is heard with its agent."""
        self.state.phase = f"waiting for vehicles {vehicles}"
        deadline = time.monotonic() + self.options.wait_timeout_s
        while True:
            keys = {v.system_id: v.key for v in self.session.fleet if self._ready(v)}
            missing = sorted(set(vehicles) - set(keys))
            if not missing:
                return {vid: key for vid, key in keys.items() if vid in {*vehicles, *optional}}
            if time.monotonic() > deadline:
                raise AssemblyFailed(
                    f"vehicles {missing} of the logged run not heard with their agents within "
                    f"{self.options.wait_timeout_s:g} s; start them (same --link as before)"
                )
            self._sleep(POLL_S)

    def _fresh_words(self, vehicles: list[int], since: float) -> dict[int, ModeWord | None]:
        """Each agent's mode word from a heartbeat sent after `since` (None if none came)."""
        deadline = time.monotonic() + FRESH_REPORT_TIMEOUT_S
        while True:
            words: dict[int, ModeWord | None] = {}
            for vid in vehicles:
                v = self._vehicle(vid)
                fresh = v is not None and v.agent is not None and v.agent.last_heartbeat > since
                words[vid] = v.agent.mode_word if fresh and v and v.agent else None
            if all(w is not None for w in words.values()) or time.monotonic() > deadline:
                return words
            self._sleep(POLL_S)

    def _guarded(self, body: Callable[[], None]) -> AssemblyState:
        s = self.state
        beat = threading.Thread(target=self._beat_agents, name="gcs-agent-heartbeat", daemon=True)
        self._beating.clear()
        beat.start()
        try:
            body()
        except (AssemblyFailed, InputError, PlanningError) as exc:
            s.phase = "failed"
            s.message = str(exc)
            self.log("mission_end", success=False, message=s.message)
        except KeyboardInterrupt:
            s.phase = "aborted"
            s.message = "interrupted: every vehicle holds, then lands"
            self.abort_all()
            self.log("mission_end", success=False, message=s.message)
        finally:
            s.ended = time.monotonic()
            self._beating.set()
            beat.join(timeout=2.0)
        return s

    def _beat_agents(self) -> None:
        """The agents' commander is alive: GCS HEARTBEAT to each agent at 1 Hz (the fleet
        session heartbeats the autopilots; the agents listen on their own ports)."""
        msg = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )
        while not self._beating.is_set():
            for link, sysid in self.agents.agents():
                peer = self.agents.peer_of(link, sysid)
                if peer is not None:
                    with contextlib.suppress(OSError):
                        self.session.hub.send(link, peer, msg)
            self._beating.wait(COMMANDER_HEARTBEAT_S)

    def _wait_for_fleet(self) -> list[Vehicle]:
        need = len(self.options.shape) + self.options.spares
        self.state.phase = f"waiting for {need} vehicles with agents"
        self.log("decision", what="wait_for_fleet", need=need)
        deadline = time.monotonic() + self.options.wait_timeout_s
        while True:
            ready = [v for v in self.session.fleet if self._ready(v)]
            if len(ready) >= need:
                break
            if time.monotonic() > deadline:
                raise AssemblyFailed(
                    f"only {len(ready)} of {need} vehicles with GPS and an onboard agent heard "
                    f"within {self.options.wait_timeout_s:g} s; start more vehicles/agents, or "
                    "check their --gcs URL points at this ground station's --link"
                )
            self._sleep(POLL_S)
        ready.sort(key=lambda v: v.key)
        ids = [v.system_id for v in ready]
        if len(set(ids)) != len(ids):
            # Phases name partners by module id = system id: one assembly, one id space.
            raise AssemblyFailed(f"system ids heard twice on different links: {sorted(ids)}")
        return ready[:need]

    def _plan_and_assign(self, vehicles: list[Vehicle]) -> MissionSet:
        s = self.state
        opts = self.options
        n = len(opts.shape)
        first = vehicles[0]
        assert first.lat is not None and first.lon is not None
        self._origin = (first.lat, first.lon)
        pos = {v.system_id: self._en(v) for v in vehicles}
        s.keys = {v.system_id: v.key for v in vehicles}
        centre = tuple(float(c) for c in np.mean(list(pos.values()), axis=0))
        self._centre = (centre[0], centre[1])
        s.phase = "planning"
        if opts.algorithm == "distance":
            # The distance planner gives module i the cell it assigns it: choose the n
            # vehicles nearest the centre, module i = the i-th of them.
            chosen = sorted(pos, key=lambda vid: math.dist(pos[vid], centre))[:n]
            chosen.sort()
            starts = {i + 1: (*pos[vid], 0.0) for i, vid in enumerate(chosen)}
            plan = make_plan(opts.shape, "distance", starts=starts, trade=opts.trade)
            assignment = {i + 1: vid for i, vid in enumerate(chosen)}
            # Fly it from the starts (the distance it was planned for) when that is safe.
            staging, why = starts_staging(
                plan, {m: pos[v] for m, v in assignment.items()}, opts.config
            )
            at = "starts" if staging is not None else "expanded configuration"
            self.log("decision", what="staging", at=at, why=why or None)
        else:
            plan = make_plan(opts.shape, opts.algorithm)
            assignment = self._assign(plan, pos, centre)
            staging = None
        s.plan = plan
        s.assignment = assignment
        s.spares = sorted(set(pos) - set(assignment.values()))
        missions = build_missions(plan, assignment, self._origin, centre, opts.config, staging)
        self.log(
            "decision",
            what="plan",
            algorithm=plan.algorithm,
            docking_steps=plan.docking_steps,
            assignment={str(k): v for k, v in assignment.items()},
            spares=s.spares,
        )
        self._record_start(missions)
        return missions

    def _record_start(self, missions: MissionSet) -> None:
        """What `modquad-gcs resume` needs to rebuild the run (fsync'ed)."""
        s = self.state
        assert s.plan is not None
        self.log(
            "mission_start",
            shape=self.options.shape.name,
            plan=s.plan.to_dict(),
            assignment={str(k): v for k, v in s.assignment.items()},
            spares=s.spares,
            keys={str(v): list(key) for v, key in s.keys.items()},
            origin=list(missions.origin),
            staging={str(m): list(en) for m, en in missions.staging.items()},
            config=dataclasses.asdict(missions.config),
        )

    def _record_missions(self, rejoin: bool = False) -> None:
        """Each mission set as uploaded: which seqs are which step, per vehicle (fsync'ed).
        `rejoin`: the same set, one restarted agent's mission renumbered."""
        s = self.state
        assert s.missions is not None
        self.log(
            "missions",
            durable=True,
            rejoin=rejoin,
            first_step=s.missions.first_step,
            assignment={str(k): v for k, v in s.assignment.items()},
            spares=s.spares,
            missions={
                str(m.vehicle): {
                    "module": m.module,
                    "items": len(m.phases),
                    "steps": {str(k): list(r) for k, r in m.steps.items()},
                    "roles": {str(k): r for k, r in m.roles.items()},
                }
                for m in s.missions.missions.values()
            },
        )

    def _assign(
        self, plan: Plan, pos: dict[int, tuple[float, float]], centre: Any
    ) -> dict[int, int]:
        """Vehicles to module ids: least total distance to the staging places."""
        pitch = self.options.config.pitch_m(plan.module_width_m)
        staging = staging_layout(plan, centre, pitch)
        modules = sorted(staging)
        vids = sorted(pos)
        cost = np.array([[math.dist(pos[v], staging[m]) for m in modules] for v in vids])
        rows, cols = linear_sum_assignment(cost)
        return {modules[c]: vids[r] for r, c in zip(rows, cols, strict=True)}

    def _en(self, v: Vehicle) -> tuple[float, float]:
        assert v.lat is not None and v.lon is not None
        return global_to_offset(self._origin[0], self._origin[1], v.lat, v.lon)

    def _upload(self, missions: MissionSet | None, vehicles: list[int]) -> None:
        assert missions is not None
        self.state.phase = "uploading missions"
        by_vehicle = missions.by_vehicle()

        def one(vid: int) -> tuple[int, Any]:
            return vid, self.agents.upload_verified(self.state.keys[vid], by_vehicle[vid].phases)

        with ThreadPoolExecutor(max_workers=min(16, len(vehicles))) as pool:
            results = list(pool.map(one, vehicles))
        bad = []
        for vid, result in results:
            self.log(
                "upload",
                vehicle=vid,
                ok=result.ok,
                items=len(by_vehicle[vid].phases),
                attempts=result.attempts,
                resends=result.resends,
                reason=result.reason,
            )
            if not result.ok:
                bad.append(f"vehicle {vid}: {result.reason}")
            else:
                self._uploaded_at[vid] = self.session.clock()
        if bad:
            raise AssemblyFailed("mission upload failed: " + "; ".join(bad))

    # -- barriers --------------------------------------------------------------------------

    def _run_steps(self, first_step: int) -> None:
        s = self.state
        assert s.missions is not None and s.plan is not None
        k = first_step
        while k <= max(max(m.steps) for m in s.missions.missions.values()):
            failure = self._run_step(k)
            if failure is None:
                k += 1
                continue
            k = self._recover(failure)

    def _unplanned_latch(self, k: int, plan_step: int) -> Failure | None:
        """A latch the plan does not have once plan_step is done: a part passing by bumped a
        module and the magnets caught. The docking pair's agents catch their own faces; this
        sees every module's, passive ones too (from their agents' latch reports)."""
        s = self.state
        if not self.checks_latches or s.plan is None:
            return None
        expected = self._latches_after(plan_step)
        vehicle_module = {vehicle: module for module, vehicle in s.assignment.items()}
        for module, vehicle in sorted(s.assignment.items()):
            v = self._vehicle(vehicle)
            for face, partner in sorted((v.agent.latches if v and v.agent else {}).items()):
                if vehicle_module.get(partner) != expected.get(module, {}).get(face):
                    return Failure(
                        module,
                        vehicle,
                        k,
                        f"{UNPLANNED_DOCK}: its {face} face latched to vehicle {partner}, which "
                        f"the plan does not put there (after step {plan_step})",
                    )
        return None

    def _latches_after(self, plan_step: int) -> dict[int, dict[str, int]]:
        """Module -> face -> partner module: the latches of the plan's parts after plan_step."""
        plan = self.state.plan
        assert plan is not None
        cached = self._latch_cache.get(plan_step)
        if cached is not None and cached[0] is plan:  # a spare's re-plan is another plan
            return cached[1]
        parts = nx.Graph()
        parts.add_nodes_from(m.id for m in plan.modules)
        for step in plan.steps:
            if step.kind == "dock" and step.index <= plan_step:
                for action in step.actions:
                    nx.add_path(parts, [*action.docking, *action.waiting])
        part_of = {m: k for k, c in enumerate(nx.connected_components(parts)) for m in c}
        final = Structure(tuple(StructureModule(m.id, m.cell, m.heading) for m in plan.modules))
        expected = {
            module: {f: p for f, p in faces.items() if part_of[p] == part_of[module]}
            for module, faces in latches_of(final).items()
        }
        self._latch_cache[plan_step] = (plan, expected)
        return expected

    def _step_timeout(self, k: int) -> float:
        return self.options.stage_timeout_s if k == 0 else self.options.step_timeout_s

    def _run_step(self, k: int) -> Failure | None:
        """Start step k everywhere and wait for it; the first failure, or None when done."""
        s = self.state
        assert s.missions is not None
        modules = [m.module for m in s.missions.missions.values() if k in m.steps]
        missions = [s.missions.missions[module] for module in modules]
        s.step = k
        plan_step = s.missions.first_step + k - 1 if k > 0 else 0
        s.phase = "staging" if k == 0 else f"step {plan_step}"
        record = StepRecord(k, time.monotonic(), total=len(missions))
        s.steps.append(record)
        self.log("phase_change", step=k, plan_step=plan_step, modules=len(missions))
        pending = {}
        self._start_tries: dict[int, int] = {}
        self._retry_at: dict[int, float] = {}
        self._acked: dict[int, float] = {}  # vehicle -> when its start was acknowledged
        for mission in missions:
            self._send_start(mission.vehicle, mission.steps[k][0], pending)
        if self.on_step is not None:
            self.on_step(k)
        clock = VehicleClock([self._vehicle(m.vehicle) for m in missions])
        done = self._step_done = set()
        while len(done) < len(modules):
            if self._abort.is_set():
                raise KeyboardInterrupt
            # Staging (k = 0) may follow docks already made (a resume, a spare's re-plan):
            # the latches of the first step to run are allowed then.
            failure = self._unplanned_latch(k, plan_step if k > 0 else s.missions.first_step)
            if failure is not None:
                record.ended = time.monotonic()
                return failure
            for module in modules:
                mission = s.missions.missions[module]  # a rejoined agent's is renumbered
                failure = self._check(mission, k, pending)
                if failure is not None:
                    record.ended = time.monotonic()
                    return failure
                if mission.vehicle not in done and self._completed(mission, k):
                    done.add(mission.vehicle)
                    self.log(
                        "step_done",
                        step=k,
                        plan_step=plan_step,
                        vehicle=mission.vehicle,
                        module=module,
                        role=mission.roles.get(k, ""),
                    )
            record.done = len(done)
            if clock.elapsed() > self._step_timeout(k):
                late = sorted(m.vehicle for m in missions if m.vehicle not in done)
                record.ended = time.monotonic()
                mission = next(m for m in missions if m.vehicle == late[0])
                return Failure(
                    mission.module,
                    mission.vehicle,
                    k,
                    f"step {k} not done after {self._step_timeout(k):g} s of vehicle time "
                    f"(vehicles {late})",
                )
            self._sleep(POLL_S)
        record.ended = time.monotonic()
        seconds = round(record.ended - record.started, 3)
        self.log("step_complete", step=k, plan_step=plan_step, seconds=seconds)
        return None

    def _completed(self, mission: AgentMission, k: int) -> bool:
        """Phases of step k done, by a heartbeat sent after the agent took the start (an older
        one may still describe a previous mission)."""
        v = self._vehicle(mission.vehicle)
        if v is None or v.agent is None or v.agent.mode_word is None:
            return False
        acked = self._acked.get(mission.vehicle)
        if acked is None or v.agent.last_heartbeat <= acked:
            return False
        return v.agent.mode_word.completed(mission.steps[k][1])

    def _check(self, mission: AgentMission, k: int, pending: dict[int, Any]) -> Failure | None:
        v = self._vehicle(mission.vehicle)
        now = self.session.clock()
        if v is None or v.agent is None:
            return Failure(mission.module, mission.vehicle, k, "vehicle not heard")
        # Any message counts (MISSION_CURRENT comes at 4 Hz): at 30% loss three 1 Hz heartbeats
        # in a row are lost every ~40 s, which is a lossy link, not a silent agent.
        heard = self.agents.last_heard(self.state.keys[mission.vehicle]) or 0.0
        age = now - max(v.agent.last_heartbeat, heard)
        if age > self.options.silent_after_s and not self._may_come_back(mission, k, age):
            return Failure(mission.module, mission.vehicle, k, f"agent silent for {age:.1f} s")
        word = v.agent.mode_word
        if word is not None and word.status is not AgentStatus.IDLE:
            self._last_word[mission.vehicle] = (word, v.agent.last_heartbeat)
        if self._restarted(mission.vehicle, v):
            return self._rejoin(mission, k, pending)
        if word is not None and word.status is AgentStatus.FAILED:
            text = v.last_text[1] if v.last_text else ""
            return Failure(
                mission.module, mission.vehicle, k, f"agent FAILED phase {word.seq}: {text}"
            )
        future = pending.get(mission.vehicle)
        if future is not None and future.done():
            pending.pop(mission.vehicle)
            result = future.result() if future.exception() is None else None
            if result is not None and result.accepted:
                self._acked[mission.vehicle] = now
                return None
            first = mission.steps[k][0]
            # A retry of a start the agent already acted on is refused as busy: not a fault.
            if _started(word, first):
                self._acked[mission.vehicle] = now
                return None
            name = "no route" if result is None else result.name
            busy = result is not None and result.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            # Unanswered by an agent silent since: its silence (or its restart) decides.
            away = result is None and v.agent.last_heartbeat <= self._start_sent.get(
                mission.vehicle, 0.0
            )
            # Retried until the step's timeout: "not yet" (autopilot still connecting), and no
            # answer from an agent we still hear (a lossy link: its silence rule catches a dead
            # one). Only an explicit refusal counts toward START_TRIES.
            unanswered = result is None
            if not (busy or away or unanswered):
                tries = self._start_tries.get(mission.vehicle, 0) + 1
                self._start_tries[mission.vehicle] = tries
                if tries >= START_TRIES:
                    return Failure(mission.module, mission.vehicle, k, f"start refused: {name}")
            self.log("decision", what="restart_phase", vehicle=mission.vehicle, result=name)
            self._retry_at[mission.vehicle] = time.monotonic() + START_RETRY_S
        retry = self._retry_at.get(mission.vehicle)
        if retry is not None and time.monotonic() >= retry:
            del self._retry_at[mission.vehicle]
            self._send_start(mission.vehicle, mission.steps[k][0], pending)
        return None

    def _may_come_back(self, mission: AgentMission, k: int, age: float) -> bool:
        """A silent agent no spare could replace is waited for, up to restart_grace_s more: it
        may be restarting, and failing it now would only make everyone hold."""
        s = self.state
        assert s.missions is not None
        if age > self.options.silent_after_s + self.options.restart_grace_s:
            return False
        plan_step = s.missions.first_step + k - 1 if k > 0 else 0
        if s.spares and self._alone(mission.module, plan_step):
            return False  # a spare takes its place at once
        if mission.vehicle not in self._awaited:
            self._awaited.add(mission.vehicle)
            self.log("decision", what="await_restart", vehicle=mission.vehicle,
                     module=mission.module, step=k, silent_s=round(age, 1))  # fmt: skip
        return True

    def _send_start(self, vehicle: int, seq: int, pending: dict[int, Any]) -> None:
        self._start_sent[vehicle] = self.session.clock()
        pending[vehicle] = self.agents.start_phase(self.state.keys[vehicle], seq)

    # -- restarted agents ------------------------------------------------------------------

    def _restarted(self, vehicle: int, v: Vehicle) -> bool:
        """The agent reports no mission in a heartbeat sent after it had confirmed one."""
        word = v.agent.mode_word if v.agent is not None else None
        uploaded = self._uploaded_at.get(vehicle)
        return (
            word is not None
            and word.status is AgentStatus.IDLE
            and uploaded is not None
            and v.agent is not None
            and v.agent.last_heartbeat > uploaded
        )

    def _rejoin(self, mission: AgentMission, k: int, pending: dict[int, Any]) -> Failure | None:
        """Upload a restarted agent's remaining phases and start it where the others are."""
        s = self.state
        assert s.missions is not None
        vid = mission.vehicle
        first = k if vid not in self._step_done else k + 1
        if first not in mission.steps:  # it had finished everything: nothing left to give it
            self._uploaded_at[vid] = self.session.clock()
            return None
        in_dock = self._died_in_dock(mission, first) if first == k else None
        remaining = remaining_mission(mission, first, in_dock)
        self.log("decision", durable=True, what="rejoin", vehicle=vid, module=mission.module,
                 from_step=first, from_dock=in_dock is not None,
                 items=len(remaining.phases))  # fmt: skip
        result = self.agents.upload_verified(s.keys[vid], remaining.phases)
        self.log("upload", vehicle=vid, ok=result.ok, items=len(remaining.phases),
                 attempts=result.attempts, resends=result.resends, reason=result.reason,
                 rejoin=True)  # fmt: skip
        if not result.ok:
            return Failure(
                mission.module, vid, k, f"restarted agent: upload failed: {result.reason}"
            )
        s.missions.missions[mission.module] = remaining
        self._uploaded_at[vid] = self.session.clock()
        self._record_missions(rejoin=True)
        for table in (self._acked, self._start_tries, self._retry_at):
            table.pop(vid, None)
        self._awaited.discard(vid)
        if first == k:
            self._send_start(vid, remaining.steps[k][0], pending)
        return None

    def _died_in_dock(self, mission: AgentMission, k: int) -> int | None:
        """The DOCK phase of step k the restarted agent was running or held in when last heard
        (for this mission), or None. It goes on from there: its vehicle held where the camera
        had the tag, and staging again by GPS near the face misses by the GPS error (see
        add_dock_steps `from_dock`)."""
        last = self._last_word.get(mission.vehicle)
        uploaded = self._uploaded_at.get(mission.vehicle)
        if last is None or uploaded is None or last[1] <= uploaded:
            return None
        return dock_phase(last[0], mission.steps, k)

    # -- faults ----------------------------------------------------------------------------

    def _recover(self, failure: Failure) -> int:
        """Replace the failed module by a spare and return the step to go on with, or raise."""
        s = self.state
        assert s.plan is not None and s.missions is not None
        s.failures.append(failure)
        self.log("failure", durable=True, **failure.to_dict())
        self.hold_all(exclude={failure.vehicle})
        plan_step = s.missions.first_step + failure.step - 1 if failure.step > 0 else 0
        refused = self._why_no_replacement(failure, plan_step)
        if refused is None:
            spare = s.spares.pop(0)
            failure.replaced_by = spare
            self._land_vehicle(failure.vehicle)
            s.assignment[failure.module] = spare
            done = self._done_actions(plan_step)
            from_dock = self._stopped_in_dock(plan_step, done, failure.module)
            self.log(
                "decision",
                durable=True,
                what="replace",
                module=failure.module,
                failed=failure.vehicle,
                spare=spare,
                resume_step=max(plan_step, 1),
                actions_done=[list(a) for a in sorted(done)],
                actions_from_dock=[list(a) for a in sorted(from_dock)],
            )
            restage = {failure.module} | self._not_staged(failure.step)
            s.missions = resume_missions(
                s.plan,
                s.assignment,
                self._origin,
                s.missions,
                max(plan_step, 1),
                done,
                restage,
                from_dock,
            )
            self._record_missions()
            self._upload(s.missions, sorted(s.assignment.values()))
            return 0
        raise AssemblyFailed(
            f"module {failure.module} (vehicle {failure.vehicle}) failed in step {plan_step}: "
            f"{failure.reason}; {refused}, so every vehicle holds. To go on: `modquad-gcs abort` "
            "lands everything; or bring the vehicle's agent back and run the assembly again "
            "(with --spares K to replace failures automatically)"
        )

    def _why_no_replacement(self, failure: Failure, plan_step: int) -> str | None:
        """Why no spare can take the failed module's place (None: one can)."""
        if UNPLANNED_DOCK in failure.reason:  # the agent's failure text, within ours
            return "the structure is not the plan's and a spare cannot undo a dock"
        if not self.state.spares:
            return "no spare left"
        if not self._alone(failure.module, plan_step):
            return f"module {failure.module} is already part of a structure"
        return None

    def _not_staged(self, step: int) -> set[int]:
        """Modules whose staging (mission step 0) was cut short: they stage again."""
        s = self.state
        assert s.missions is not None
        if step != 0:
            return set()
        return {
            m.module
            for m in s.missions.missions.values()
            if m.roles.get(0) == "stage" and m.vehicle not in self._step_done
        }

    def _alone(self, module: int, plan_step: int) -> bool:
        """True if `module` has not docked with anything before `plan_step` (its docks in that
        step count only when they completed, which a failed module's did not)."""
        s = self.state
        assert s.plan is not None
        for number, step in enumerate(s.plan.steps, start=1):
            if number >= max(plan_step, 1):
                break
            for action in step.actions:
                assert isinstance(action, DockAction)
                if module in action.docking or module in action.waiting:
                    return False
        return True

    def _docks_of(self, plan_step: int) -> Iterator[tuple[int, DockAction, AgentMission, int]]:
        """(action index, action, its docking master's mission, mission step) of each dock of
        `plan_step` (none for staging, plan step 0)."""
        s = self.state
        assert s.plan is not None and s.missions is not None
        if plan_step < 1:
            return
        k = plan_step - s.missions.first_step + 1
        for index, action in enumerate(s.plan.steps[plan_step - 1].actions):
            assert isinstance(action, DockAction)
            yield index, action, s.missions.missions[action.docking_master], k

    def _done_actions(self, plan_step: int) -> set[tuple[int, int]]:
        """(step, action index) of the docks of `plan_step` whose docking master is done."""
        return {
            (plan_step, index)
            for index, _, mission, k in self._docks_of(plan_step)
            if k in mission.steps and self._completed(mission, k)
        }

    def _stopped_in_dock(
        self, plan_step: int, done: set[tuple[int, int]], failed: int
    ) -> set[tuple[int, int]]:
        """(step, action index) of the docks of `plan_step` not done whose docking master the
        hold stopped in its DOCK phase (its agent's heartbeat: HELD in a DOCK), the failed
        module in neither part: they go on from the DOCK (add_dock_steps `from_dock`)."""
        stopped = set()
        for index, action, mission, k in self._docks_of(plan_step):
            if (plan_step, index) in done or failed in (*action.docking, *action.waiting):
                continue
            v = self._vehicle(mission.vehicle)
            word = v.agent.mode_word if v is not None and v.agent is not None else None
            if dock_phase(word, mission.steps, k) is not None:
                stopped.add((plan_step, index))
        return stopped

    def _land_vehicle(self, vehicle: int) -> None:
        key = s_key = self.state.keys.get(vehicle)
        if key is None:
            return
        v = self.session.fleet.get(*s_key)
        comp = v.component_id if v is not None and v.component_id else 1
        self.session.commands.send(key[0], key[1], comp, mavlink.MAV_CMD_NAV_LAND)
        self.log("decision", what="land_failed_vehicle", vehicle=vehicle)

    def hold_all(self, exclude: set[int] = frozenset()) -> None:  # type: ignore[assignment]
        flying = set(self.state.assignment.values()) - set(exclude)  # spares stay on the ground
        futures = [self.agents.hold(key) for vid, key in self.state.keys.items() if vid in flying]
        self.log("decision", what="hold_all", vehicles=len(futures))
        for f in futures:
            # A vehicle we cannot reach is reported by its silence.
            with contextlib.suppress(Exception):
                f.result(timeout=COMMAND_WAIT_S)
        self._await_held(flying)

    def _await_held(self, vehicles: set[int]) -> None:
        """Until every agent we hear reports HELD (its heartbeat, 1 Hz), at most HOLD_CONFIRM_S:
        the operator is told "every vehicle holds" only once they say so (or could not)."""
        deadline = time.monotonic() + HOLD_CONFIRM_S
        while time.monotonic() < deadline:
            heard = [self._vehicle(vid) for vid in vehicles]
            if all(
                v is None
                or v.agent is None
                or (v.agent.mode_word is not None and v.agent.mode_word.status is AgentStatus.HELD)
                for v in heard
            ):
                return
            time.sleep(POLL_S)

    def abort_all(self) -> None:
        self.log("abort", vehicles=len(self.state.keys))
        futures = [self.agents.abort(key) for key in self.state.keys.values()]
        for f in futures:
            with contextlib.suppress(Exception):
                f.result(timeout=COMMAND_WAIT_S)

    def _sleep(self, seconds: float) -> None:
        if self._abort.wait(seconds):
            raise KeyboardInterrupt


def remaining_mission(
    mission: AgentMission, first_step: int, from_seq: int | None = None
) -> AgentMission:
    """The phases of `mission` from step `first_step` on, renumbered from seq 0. `from_seq` (a
    phase of that step): start there instead, that phase waiting for the start (a barrier)."""
    offset = mission.steps[first_step][0] if from_seq is None else from_seq
    out = AgentMission(vehicle=mission.vehicle, module=mission.module)
    out.phases = list(mission.phases[offset:])
    out.phases[0] = replace(out.phases[0], barrier=True)
    out.steps = {
        k: (max(a - offset, 0), b - offset)
        for k, (a, b) in mission.steps.items()
        if k >= first_step
    }
    out.roles = {k: r for k, r in mission.roles.items() if k >= first_step}
    return out


_RUN_STATES = (AgentStatus.RUNNING, AgentStatus.DONE, AgentStatus.FAILED, AgentStatus.LANDING)


def dock_phase(word: ModeWord | None, steps: Mapping[int, tuple[int, int]], k: int) -> int | None:
    """The seq of a DOCK of mission step k (`steps`: step -> first and last seq) that `word`
    says its agent is running or is held in (the hold stopped it there), or None."""
    if word is None or word.kind != PhaseKind.DOCK:
        return None
    if word.status not in (AgentStatus.RUNNING, AgentStatus.HELD):
        return None
    first, final = steps.get(k, (1, 0))
    return word.seq if first <= word.seq <= final else None


def _status(v: Vehicle | None) -> AgentStatus | None:
    word = v.agent.mode_word if v is not None and v.agent is not None else None
    return None if word is None else word.status


def _started(word: ModeWord | None, first: int) -> bool:
    """True if the agent is running phase `first` or is past it (before its start it waits,
    or is held, at `first`)."""
    if word is None or word.seq == NO_SEQ or word.status is AgentStatus.IDLE:
        return False
    return word.seq > first or (word.seq == first and word.status in _RUN_STATES)


def abort_fleet(
    agents: AgentLink, keys: list[AgentKey], log: Callable[..., Any] | None = None
) -> dict[AgentKey, str]:
    """Every agent holds, then lands. Returns each agent's command result name."""
    futures = {key: agents.abort(key) for key in keys}
    out = {}
    for key, future in futures.items():
        try:
            out[key] = future.result(timeout=COMMAND_WAIT_S).name
        except Exception as exc:
            out[key] = str(exc)
    if log is not None:
        log("abort", agents={f"{k[0]}:{k[1]}": r for k, r in out.items()})
    return out
