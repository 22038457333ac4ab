"""One assembly run: wait for the fleet, plan, assign, upload, run the phases with barriers.

The ground station never flies anything itself: every vehicle is commanded by its onboard agent,
which executes the phased mission it was given (gcs/missions.py) and reports through its
heartbeat's mode word. `Assembly` puts the run's parts together, each with its collaborators
given explicitly (they share a gcs/run_context.py `RunContext`: options, state, fleet, log):

- the setup (how the run starts): gcs/assignment.py `FleetAssignment` (wait for the fleet, plan,
  assign vehicles to module ids), gcs/recovery.py `ResumeFromLog` (go on from the event log of
  a run whose ground station died), or gcs/reconfiguration.py's (the structure flying now);
- mission upload with read-back, in parallel: gcs/run_upload.py `MissionUploader`;
- the step runner with its barriers, step timeouts and fault detection: gcs/step_runner.py
  `StepRunner` (with `PlannedLatches`, the unplanned-dock check, for an assembly);
- recovery: gcs/recovery.py `SpareRecovery` (a spare takes a failed module's place) and
  `Rejoin` (a restarted agent gets its remaining phases), or the reconfiguration's hold-and-stop.

Ctrl-C / abort: every agent holds, then lands (the agent's abort command).

While a run lasts the ground station sends a GCS HEARTBEAT to every agent: the agents'
lost-ground-station failsafe (onboard/failsafe.py) holds, then lands, when they stop. They stop
as soon as the session's intake is found deaf (gcs/fleet.py `FleetSession.intake_failure`): a
ground station that no longer hears the fleet must not tell it all is well. The run then fails
with the reason, without commanding anything (nothing it sends could be confirmed).

Every decision, phase change and failure goes to the event log; what a restart needs (the plan,
the assignment, the staging geometry, each upload's seq map, every step and dock completed) is
fsync'ed as it happens (gcs/run_log.py), so `modquad-gcs resume` can go on from it: `run_from`
is the one runner every setup uses.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from gcs.assignment import FleetAssignment
from gcs.events import EventLog
from gcs.fleet import FleetSession
from gcs.mission_upload import COMMAND_WAIT_S, AgentKey, AgentLink
from gcs.missions import MissionSet
from gcs.recovery import Rejoin, SpareRecovery
from gcs.run_context import (
    SILENT_AFTER_S,
    AssemblyFailed,
    AssemblyOptions,
    AssemblyState,
    Failure,
    Recovery,
    RunContext,
    Setup,
    StepProgress,
    StepRecord,
)
from gcs.run_log import record_missions
from gcs.run_upload import MissionUploader
from gcs.step_runner import PlannedLatches, StepRunner
from planner.errors import InputError, PlanningError

__all__ = [
    "SILENT_AFTER_S",
    "Assembly",
    "AssemblyFailed",
    "AssemblyOptions",
    "AssemblyState",
    "Failure",
    "StepRecord",
    "abort_fleet",
]

# 4 Hz, not QGC's 1 Hz: the agents' failsafe holds after 5 s without one, and at 30% loss five
# 1 Hz beats in a row are lost every ~7 min of flight per agent (0.3^5 a beat); 20 in a row never.
COMMANDER_HEARTBEAT_S = 0.25

RecoveryFactory = Callable[[RunContext, MissionUploader, StepProgress], Recovery]


class Assembly:
    def __init__(
        self,
        session: FleetSession,
        agents: AgentLink,
        options: AssemblyOptions,
        events: EventLog | None = None,
        *,
        setup: Setup | None = None,
        recovery: RecoveryFactory = SpareRecovery,
        latches: Callable[[RunContext], PlannedLatches] | None = PlannedLatches,
    ) -> None:
        """`setup`: how the run starts (default: a new assembly, FleetAssignment).
        `recovery`: what a failed module costs (default: a spare replaces it when it can).
        `latches`: the check of every agent's latches against the plan's parts (None: none)."""
        self.context = ctx = RunContext(session, agents, options, events)
        self.setup: Setup = setup or FleetAssignment()
        self.uploader = MissionUploader(ctx)
        self.progress = StepProgress(ctx)
        self.rejoin = Rejoin(ctx, self.uploader)
        self.recovery = recovery(ctx, self.uploader, self.progress)
        self.runner = StepRunner(
            ctx, self.progress, self.rejoin, self.recovery, latches(ctx) if latches else None
        )
        self._beating = threading.Event()  # set: stop the agents' heartbeat
        self._deaf: str | None = None  # why the heartbeat stopped: the intake is deaf

    # The run's collaborators and state, for whoever runs it (CLI, demo, reconfiguration).
    @property
    def session(self) -> FleetSession:
        return self.context.session

    @property
    def agents(self) -> AgentLink:
        return self.context.agents

    @property
    def options(self) -> AssemblyOptions:
        return self.context.options

    @property
    def events(self) -> EventLog | None:
        return self.context.events

    @property
    def state(self) -> AssemblyState:
        return self.context.state

    @property
    def on_step(self) -> Callable[[int], None] | None:
        """Called with each mission step's number as it starts."""
        return self.context.on_step

    @on_step.setter
    def on_step(self, hook: Callable[[int], None] | None) -> None:
        self.context.on_step = hook

    @property
    def on_step_running(self) -> Callable[[int], None] | None:
        """Called with each mission step's number once every one of its agents has accepted
        its start (a refused start, an agent still connecting, is retried before that)."""
        return self.context.on_step_running

    @on_step_running.setter
    def on_step_running(self, hook: Callable[[int], None] | None) -> None:
        self.context.on_step_running = hook

    def log(self, kind: str, durable: bool = False, **fields: Any) -> None:
        self.context.log(kind, durable, **fields)

    def request_abort(self) -> None:
        self.context.request_abort()

    def hold_all(self, exclude: set[int] = frozenset()) -> None:  # type: ignore[assignment]
        self.context.hold_all(exclude)

    def abort_all(self) -> None:
        self.context.abort_all()

    # -- the run ---------------------------------------------------------------------------

    def run(self) -> AssemblyState:
        """Set the run up (its setup) and fly it to the end, with the fault handling."""
        state = self._guarded(self._prepare_and_fly)
        if state.success:
            self.setup.on_success(self.context)
        return state

    def _prepare_and_fly(self) -> None:
        missions = self.setup.prepare(self.context)
        if missions is not None:
            self.run_from(missions)

    def run_from(self, missions: MissionSet) -> None:
        """Upload `missions` (which start at plan step missions.first_step, mission step 0 being
        staging or holding) to every assigned vehicle and run them to the end, with the fault
        handling; the one runner of every setup. The `missions` record is on disk before the
        upload, and each step's record before the next step starts (write-ahead: the uploader
        and the step runner wait for the log)."""
        ctx, s = self.context, self.context.state
        s.missions = missions
        record_missions(ctx)
        self.uploader.upload(missions, sorted(s.assignment.values()))
        self.runner.run_steps(0)
        s.success = True
        s.phase = "assembled"
        s.message = f"assembled {ctx.options.shape.name} ({len(s.assignment)} modules)"
        ctx.log("mission_end", success=True, message=s.message)

    def _guarded(self, body: Callable[[], None]) -> AssemblyState:
        s = self.state
        beat = threading.Thread(target=self._beat_agents, name="gcs-agent-heartbeat", daemon=True)
        self._beating.clear()
        beat.start()
        try:
            body()
        except (AssemblyFailed, InputError, PlanningError) as exc:
            s.phase = "failed"
            s.message = self._deaf_message() or str(exc)
            self.log("mission_end", success=False, message=s.message)
        except KeyboardInterrupt:
            deaf = self._deaf_message()
            s.phase = "failed" if deaf else "aborted"
            s.message = deaf or "interrupted: every vehicle holds, then lands"
            if not deaf:
                self.abort_all()
            self.log("mission_end", success=False, message=s.message)
        finally:
            s.ended = time.monotonic()
            self._beating.set()
            beat.join(timeout=2.0)
        return s

    def _beat_agents(self) -> None:
        """The agents' commander is alive: GCS HEARTBEAT to each agent (the fleet session
        heartbeats the autopilots; the agents listen on their own ports)."""
        msg = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )
        while not self._beating.is_set():
            deaf = self.session.intake_failure()
            if deaf is not None:
                self._deaf = deaf
                self.request_abort()  # the run stops at its next wait; _guarded says why
                return
            for link, sysid in self.agents.agents():
                peer = self.agents.peer_of(link, sysid)
                if peer is not None:
                    with contextlib.suppress(OSError):
                        self.session.hub.send(link, peer, msg)
            self._beating.wait(COMMANDER_HEARTBEAT_S)

    def _deaf_message(self) -> str | None:
        if self._deaf is None:
            return None
        return (
            f"ground station deaf ({self._deaf}): heartbeats to the agents stopped, so their "
            "failsafe holds, then lands"
        )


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
