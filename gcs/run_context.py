"""What every part of an assembly run shares: its options, its state, the fleet and the agents,
the event log, and the commands every part may give the whole fleet (hold, abort).

The run itself is gcs/assembly.py `Assembly`, which puts the parts together: fleet wait and
assignment (gcs/assignment.py), mission upload (gcs/run_upload.py), the step runner with its
barriers (gcs/step_runner.py) and recovery (gcs/recovery.py: spares, rejoin, resume).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NoReturn, Protocol

from pymavlink.dialects.v20 import common as mavlink

from gcs.events import EventLog, EventLogFailed
from gcs.fleet import FleetSession, Vehicle
from gcs.mission_upload import COMMAND_WAIT_S, AgentKey, AgentLink
from gcs.missions import AgentMission, MissionSet
from gcs.staging import StagingConfig
from onboard.interfaces.phases import AgentStatus, global_to_offset
from planner.distance import StepTrade
from planner.plan import Plan
from planner.shapes import Shape

# Wall-clock timers (client protocols: they time programs, not flights). An agent's silence
# and its restart: heartbeats go out at 1 Hz of its wall clock, a process restarts in wall
# time. HOLD_CONFIRM_S: the agent reports HELD in its next heartbeat, whatever the world does.
# The assembly's own timers (a step, a start retry) run on the vehicle clock (step_runner.py).
SILENT_AFTER_S = 3.0
RESTART_GRACE_S = 15.0
HOLD_CONFIRM_S = 3.0  # for the agents' HELD after a hold-all (their heartbeat is 1 Hz)
POLL_S = 0.1
# The write-ahead barrier's patience with a slow disk (an fsync takes ~4 ms here; a stalled
# NFS or a dying SD card can take forever): then the run stops, every vehicle holding.
DURABLE_TIMEOUT_S = 30.0


class AssemblyFailed(RuntimeError):
    """The run stopped; the message says what failed and what the operator can do."""


@dataclass
class AssemblyOptions:
    shape: Shape
    algorithm: str = "steps"
    spares: int = 0
    config: StagingConfig = field(default_factory=StagingConfig)
    wait_timeout_s: float = 60.0  # wall: for programs to start and be heard (heartbeats)
    stage_timeout_s: float = 240.0  # vehicle clock: step 0 (take off, stage)
    step_timeout_s: float = 240.0  # vehicle clock: each docking step
    silent_after_s: float = SILENT_AFTER_S
    restart_grace_s: float = RESTART_GRACE_S  # more silence allowed when no spare can replace
    trade: StepTrade | None = None  # distance: docking steps against distance (planner default)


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


def plan_step_of(missions: MissionSet, k: int) -> int:
    """The plan step that mission step k of `missions` flies (0: staging)."""
    return missions.first_step + k - 1 if k > 0 else 0


class Setup(Protocol):
    """How a run starts: what it waits for and the missions it flies (gcs/assignment.py
    `FleetAssignment`, gcs/recovery.py `ResumeFromLog`, gcs/reconfiguration.py)."""

    def prepare(self, ctx: RunContext) -> MissionSet | None:
        """The missions to upload and fly; None: nothing to fly (the setup ended the run and
        says why in ctx.state)."""
        ...

    def on_success(self, ctx: RunContext) -> None:
        """After a run that succeeded (e.g. its own wording of ctx.state.message)."""
        ...


class Recovery(Protocol):
    """What a failed module costs the run (gcs/recovery.py `SpareRecovery`, or the
    reconfiguration's hold-and-stop)."""

    def recover(self, failure: Failure) -> int:
        """Deal with the failure; the mission step to go on from, or raise AssemblyFailed."""
        ...

    def replaces_at_once(self, module: int, plan_step: int) -> bool:
        """True if a failure of `module` in `plan_step` would be replaced at once (so a silent
        agent is not given time to restart)."""
        ...


class RunContext:
    """The collaborators and the state of one run, shared by its parts."""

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
        self.origin: tuple[float, float] = (0.0, 0.0)  # lat, lon of the missions' east/north
        self.on_step: Callable[[int], None] | None = None  # called as each step starts
        # ... and once every agent of the step has accepted its start (the step flies)
        self.on_step_running: Callable[[int], None] | None = None
        self._abort = threading.Event()

    def log(self, kind: str, durable: bool = False, **fields: Any) -> None:
        if self.events is not None:
            self.events.record(kind, durable=durable, **fields)

    def make_durable(self) -> None:
        """The write-ahead barrier: every record so far is on disk before the command that
        depends on it (an upload, a step's starts) is sent, so a resume never reads a log that
        knows less than the fleet was told. AssemblyFailed, every vehicle holding, if the log
        cannot get there."""
        if self.events is None:
            return
        try:
            durable = self.events.wait_durable(DURABLE_TIMEOUT_S)
        except EventLogFailed as exc:
            self._log_failed(str(exc))
        if not durable:
            self._log_failed(f"{self.events.path} not on disk after {DURABLE_TIMEOUT_S:g} s")

    def check_log(self) -> None:
        """AssemblyFailed (every vehicle holding) once a write or fsync of the log failed."""
        if self.events is not None and self.events.failure is not None:
            self._log_failed(self.events.failure)

    def _log_failed(self, reason: str) -> NoReturn:
        self.hold_all()
        raise AssemblyFailed(
            f"event log: {reason}; the run stops with every vehicle holding, since a resume "
            "could not trust the log (`modquad-gcs abort` lands them)"
        )

    def request_abort(self) -> None:
        self._abort.set()

    @property
    def abort_requested(self) -> bool:
        return self._abort.is_set()

    def sleep(self, seconds: float) -> None:
        """Wait, unless an abort is asked for (KeyboardInterrupt: the run's Ctrl-C path); the
        run's loops wait here, so a log that failed stops the run within one wait."""
        if self._abort.wait(seconds):
            raise KeyboardInterrupt
        self.check_log()

    def vehicle(self, vehicle_id: int) -> Vehicle | None:
        key = self.state.keys.get(vehicle_id)
        return None if key is None else self.session.fleet.get(*key)

    def ready(self, v: Vehicle) -> bool:
        """Heard, with a GPS position and its agent (mode word and return address)."""
        return (
            not v.lost
            and v.lat is not None
            and v.lon is not None
            and v.agent is not None
            and v.agent.mode_word is not None
            and self.agents.peer_of(v.link, v.system_id) is not None
        )

    def east_north(self, v: Vehicle) -> tuple[float, float]:
        """The vehicle's position from the run's origin, metres."""
        assert v.lat is not None and v.lon is not None
        return global_to_offset(self.origin[0], self.origin[1], v.lat, v.lon)

    # -- the whole fleet ----------------------------------------------------------------------

    def record_failure(self, failure: Failure) -> None:
        """Log the failure (fsync'ed) and hold everyone else."""
        self.state.failures.append(failure)
        self.log("failure", durable=True, **failure.to_dict())
        self.hold_all(exclude={failure.vehicle})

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
            heard = [self.vehicle(vid) for vid in vehicles]
            if all(
                v is None
                or v.agent is None
                or (v.agent.mode_word is not None and v.agent.mode_word.status is AgentStatus.HELD)
                for v in heard
            ):
                return
            time.sleep(POLL_S)

    def land_vehicle(self, vehicle: int) -> None:
        key = self.state.keys.get(vehicle)
        if key is None:
            return
        v = self.session.fleet.get(*key)
        comp = v.component_id if v is not None and v.component_id else 1
        self.session.commands.send(key[0], key[1], comp, mavlink.MAV_CMD_NAV_LAND)
        self.log("decision", what="land_failed_vehicle", vehicle=vehicle)

    def abort_all(self) -> None:
        self.log("abort", vehicles=len(self.state.keys))
        futures = [self.agents.abort(key) for key in self.state.keys.values()]
        for f in futures:
            with contextlib.suppress(Exception):
                f.result(timeout=COMMAND_WAIT_S)


class StepProgress:
    """Who has done the step under way, as the agents report it (shared with recovery)."""

    def __init__(self, ctx: RunContext) -> None:
        self.ctx = ctx
        self.acked: dict[int, float] = {}  # vehicle -> when its start was acknowledged
        self.done: set[int] = set()  # vehicles done with the current step

    def new_step(self) -> None:
        self.acked = {}
        self.done = set()

    def completed(self, mission: AgentMission, k: int) -> bool:
        """Phases of step k done, by a heartbeat sent after the agent took the start (an older
        one may still describe a previous mission)."""
        v = self.ctx.vehicle(mission.vehicle)
        if v is None or v.agent is None or v.agent.mode_word is None:
            return False
        acked = self.acked.get(mission.vehicle)
        if acked is None or v.agent.last_heartbeat <= acked:
            return False
        return v.agent.mode_word.completed(mission.steps[k][1])
