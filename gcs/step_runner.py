"""The step runner: barriers over the uploaded missions, and the faults seen while they run.

Step 0 (take off + stage), then each docking step k: every agent is told to start its first
phase of step k; step k+1 starts when every agent has completed its phases of step k (each
docking master reported DOCKED, each tag module felt the latch). Timeout per step, on the
vehicle clock (gcs/fleet.py `VehicleTimer`): how long the vehicles have flown, so a simulator
held or slowed down gets as much flying per step as a real fleet, and one at `--speed max` no
more. A refused start is retried after START_RETRY_S on the same clock.

Wall-clock timers here, because they time programs, not flights: an agent's silence
(`silent_after_s`, `restart_grace_s`: its heartbeats are sent on its wall clock, and a process
restarts in wall time).

Faults: an agent silent for `silent_after_s` (nothing at all heard from it), or FAILED (a failed
dock, a phase timeout), or reporting a latch the plan's parts do not have after the step under
way (`PlannedLatches`: an unplanned dock; any module's latch reports, passive ones too), fails
its module; the run's `Recovery` decides what that costs. If it would not replace a silent
module at once, the module gets `restart_grace_s` more first: failing would only make everyone
hold, and a crashed agent started again (its watchdog) takes seconds to be heard (1.7-12.6 s
measured on two busy cores); meanwhile its vehicle holds (the autopilot's offboard-loss
failsafe). An agent that restarts is given its remaining phases (gcs/recovery.py `Rejoin`).
"""

from __future__ import annotations

import time
from typing import Any

import networkx as nx
from pymavlink.dialects.v20 import common as mavlink

from gcs.fleet import VehicleTimer
from gcs.flying_structure import latches_of
from gcs.missions import AgentMission
from gcs.recovery import Rejoin, Rejoined
from gcs.run_context import (
    POLL_S,
    Failure,
    Recovery,
    RunContext,
    StepProgress,
    StepRecord,
    plan_step_of,
)
from onboard.interfaces.phases import NO_SEQ, UNPLANNED_DOCK, AgentStatus, ModeWord
from planner.plan import Plan
from planner.shapes import Structure, StructureModule

START_TRIES = 3
START_RETRY_S = 1.0  # vehicle clock: asked again once its vehicle has flown on a little


class PlannedLatches:
    """Every agent's latch reports checked against the plan's parts after each step (an
    assembly's; a reconfiguration's parts come apart as well as together: it has none)."""

    def __init__(self, ctx: RunContext) -> None:
        self.ctx = ctx
        # plan step -> (the plan, module -> face -> partner)
        self._cache: dict[int, tuple[Plan, dict[int, dict[str, int]]]] = {}

    def unplanned_latch(self, k: int, plan_step: int) -> Failure | None:
        """A latch the plan does not have once plan_step is done: a part passing by bumped a
        module and the magnets caught. The docking pair's agents catch their own faces; this
        sees every module's, passive ones too (from their agents' latch reports)."""
        s = self.ctx.state
        if s.plan is None:
            return None
        expected = self.latches_after(plan_step)
        vehicle_module = {vehicle: module for module, vehicle in s.assignment.items()}
        for module, vehicle in sorted(s.assignment.items()):
            v = self.ctx.vehicle(vehicle)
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

    def latches_after(self, plan_step: int) -> dict[int, dict[str, int]]:
        """Module -> face -> partner module: the latches of the plan's parts after plan_step."""
        plan = self.ctx.state.plan
        assert plan is not None
        cached = self._cache.get(plan_step)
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
        self._cache[plan_step] = (plan, expected)
        return expected


class StepRunner:
    def __init__(
        self,
        ctx: RunContext,
        progress: StepProgress,
        rejoin: Rejoin,
        recovery: Recovery,
        latches: PlannedLatches | None,
    ) -> None:
        self.ctx = ctx
        self.progress = progress
        self.rejoin = rejoin
        self.recovery = recovery
        self.latches = latches
        self._start_tries: dict[int, int] = {}
        self._retry_after: dict[int, VehicleTimer] = {}  # vehicle -> since its start was refused
        self._start_sent: dict[int, float] = {}  # vehicle -> when its last start was sent
        self._awaited: set[int] = set()  # silent vehicles given time to restart (logged once)
        self._clears: dict[int, Any] = {}  # held docker -> its CLEAR_COMMAND's future

    def run_steps(self, first_step: int) -> None:
        """Every mission step from `first_step` to the last, recovering from failures."""
        s = self.ctx.state
        assert s.missions is not None and s.plan is not None
        k = first_step
        while k <= max(max(m.steps) for m in s.missions.missions.values()):
            failure = self.run_step(k)
            if failure is None:
                k += 1
                continue
            k = self.recovery.recover(failure)

    def _step_timeout(self, k: int) -> float:
        options = self.ctx.options
        return options.stage_timeout_s if k == 0 else options.step_timeout_s

    def run_step(self, k: int) -> Failure | None:
        """Start step k everywhere and wait for it; the first failure, or None when done."""
        ctx, s = self.ctx, self.ctx.state
        assert s.missions is not None
        modules = [m.module for m in s.missions.missions.values() if k in m.steps]
        missions = [s.missions.missions[module] for module in modules]
        s.step = k
        plan_step = plan_step_of(s.missions, k)
        s.phase = "staging" if k == 0 else f"step {plan_step}"
        record = StepRecord(k, time.monotonic(), total=len(missions))
        s.steps.append(record)
        ctx.log("phase_change", step=k, plan_step=plan_step, modules=len(missions))
        ctx.make_durable()  # the step before it complete, on disk before this one starts
        pending: dict[int, Any] = {}
        self._start_tries = {}
        self._retry_after = {}
        self._clears = {}
        self.progress.new_step()
        for mission in missions:
            self._send_start(mission.vehicle, mission.steps[k][0], pending)
        if ctx.on_step is not None:
            ctx.on_step(k)
        clock = ctx.session.fleet.timer()
        done = self.progress.done
        running = False
        while len(done) < len(modules):
            if ctx.abort_requested:
                raise KeyboardInterrupt
            # Staging (k = 0) may follow docks already made (a resume, a spare's re-plan):
            # the latches of the first step to run are allowed then.
            if self.latches is not None:
                failure = self.latches.unplanned_latch(
                    k, plan_step if k > 0 else s.missions.first_step
                )
                if failure is not None:
                    record.ended = time.monotonic()
                    return failure
            for module in modules:
                mission = s.missions.missions[module]  # a rejoined agent's is renumbered
                failure = self._check(mission, k, pending)
                if failure is not None:
                    record.ended = time.monotonic()
                    return failure
                if mission.vehicle not in done and self.progress.completed(mission, k):
                    done.add(mission.vehicle)
                    ctx.log(
                        "step_done",
                        step=k,
                        plan_step=plan_step,
                        vehicle=mission.vehicle,
                        module=module,
                        role=mission.roles.get(k, ""),
                    )
            if not running and all(s.missions.missions[m].vehicle in self.progress.acked
                                   for m in modules):  # fmt: skip
                running = True
                ctx.log("step_running", step=k, plan_step=plan_step)
                if ctx.on_step_running is not None:
                    ctx.on_step_running(k)
            record.done = len(done)
            self._clear_held_dockers(k, modules)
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
            ctx.sleep(POLL_S)
        record.ended = time.monotonic()
        seconds = round(record.ended - record.started, 3)
        ctx.log("step_complete", step=k, plan_step=plan_step, seconds=seconds)
        return None

    def _check(self, mission: AgentMission, k: int, pending: dict[int, Any]) -> Failure | None:
        ctx = self.ctx
        v = ctx.vehicle(mission.vehicle)
        now = ctx.session.clock()
        if v is None or v.agent is None:
            return Failure(mission.module, mission.vehicle, k, "vehicle not heard")
        # Any message counts (MISSION_CURRENT comes at 4 Hz): at 30% loss three 1 Hz heartbeats
        # in a row are lost every ~40 s, which is a lossy link, not a silent agent.
        heard = ctx.agents.last_heard(ctx.state.keys[mission.vehicle]) or 0.0
        age = now - max(v.agent.last_heartbeat, heard)
        if age > ctx.options.silent_after_s and not self._may_come_back(mission, k, age):
            return Failure(mission.module, mission.vehicle, k, f"agent silent for {age:.1f} s")
        word = v.agent.mode_word
        self.rejoin.heard(mission.vehicle, word, v.agent.last_heartbeat)
        if self.rejoin.restarted(mission.vehicle, v):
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
                self.progress.acked[mission.vehicle] = now
                return None
            first = mission.steps[k][0]
            # A retry of a start the agent already acted on is refused as busy: not a fault.
            if start_taken(word, first):
                self.progress.acked[mission.vehicle] = now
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
            ctx.log("decision", what="restart_phase", vehicle=mission.vehicle, result=name)
            self._retry_after[mission.vehicle] = ctx.session.fleet.timer()
        retry = self._retry_after.get(mission.vehicle)
        if retry is not None and retry.elapsed() >= START_RETRY_S:
            del self._retry_after[mission.vehicle]
            self._send_start(mission.vehicle, mission.steps[k][0], pending)
        return None

    def _clear_held_dockers(self, k: int, modules: list[int]) -> None:
        """Clear each held docker of step k to close in once every docker it waits for has
        latched (their DOCKs done); sent until the agent accepts it."""
        ctx, s = self.ctx, self.ctx.state
        assert s.missions is not None
        done = self.progress.done
        for module in modules:
            mission = s.missions.missions[module]
            waits = mission.waits_for.get(k)
            if not waits or mission.vehicle in done:
                continue
            if any(s.missions.missions[m].vehicle not in done for m in waits):
                continue
            sent = self._clears.get(mission.vehicle)
            if sent is not None:
                if not sent.done():
                    continue
                # Answered: accepted; or refused, and its DOCK times out (a resend would not help)
                if sent.exception() is None and sent.result().result is not None:
                    continue
            else:
                ctx.log("decision", what="clear_to_close", step=k, vehicle=mission.vehicle,
                        module=module, after=sorted(waits))  # fmt: skip
            seq = mission.steps[k][1]  # the docker's DOCK
            self._clears[mission.vehicle] = ctx.agents.clear_to_close(s.keys[mission.vehicle], seq)

    def _rejoin(self, mission: AgentMission, k: int, pending: dict[int, Any]) -> Failure | None:
        """A restarted agent's remaining phases uploaded; started where the others are."""
        vid = mission.vehicle
        outcome = self.rejoin.rejoin(mission, k, finished_step=vid in self.progress.done)
        if not isinstance(outcome, Rejoined):
            return outcome  # a failure, or None: nothing left to give it
        # Its mission is new: what it said about the old one no longer counts.
        for table in (self.progress.acked, self._start_tries, self._retry_after, self._clears):
            table.pop(vid, None)
        self._awaited.discard(vid)
        if outcome.start_seq is not None:
            self._send_start(vid, outcome.start_seq, pending)
        return None

    def _may_come_back(self, mission: AgentMission, k: int, age: float) -> bool:
        """A silent agent no spare could replace is waited for, up to restart_grace_s more: it
        may be restarting, and failing it now would only make everyone hold."""
        ctx = self.ctx
        assert ctx.state.missions is not None
        if age > ctx.options.silent_after_s + ctx.options.restart_grace_s:
            return False
        if self.recovery.replaces_at_once(mission.module, plan_step_of(ctx.state.missions, k)):
            return False  # a spare takes its place at once
        if mission.vehicle not in self._awaited:
            self._awaited.add(mission.vehicle)
            ctx.log("decision", what="await_restart", vehicle=mission.vehicle,
                    module=mission.module, step=k, silent_s=round(age, 1))  # fmt: skip
        return True

    def _send_start(self, vehicle: int, seq: int, pending: dict[int, Any]) -> None:
        self._start_sent[vehicle] = self.ctx.session.clock()
        pending[vehicle] = self.ctx.agents.start_phase(self.ctx.state.keys[vehicle], seq)


_RUN_STATES = (AgentStatus.RUNNING, AgentStatus.DONE, AgentStatus.FAILED, AgentStatus.LANDING)


def start_taken(word: ModeWord | None, first: int) -> bool:
    """True if the agent is running phase `first` or is past it (before its start it waits,
    or is held, at `first`)."""
    if word is None or word.seq == NO_SEQ or word.status is AgentStatus.IDLE:
        return False
    return word.seq > first or (word.seq == first and word.status in _RUN_STATES)
