"""Recovery: a spare takes a failed module's place, a restarted agent rejoins, a run goes on
from its event log after the ground station died.

Spares (`SpareRecovery`): with a spare, the failed module still alone (not docked yet) and the
failure not an unplanned dock (onboard/interfaces/phases.py UNPLANNED_DOCK: no spare undoes a dock), the
failed vehicle is sent to land, everyone holds, the spare takes the module's place and the
remaining steps are issued again (new missions from the current step, the actions already
docked left out; a docker the hold stopped in its DOCK phase goes on from the DOCK, not staged
again). Otherwise everything holds and the operator is told what failed and what to do.

Rejoin (`Rejoin`): an agent that restarts (its heartbeat comes back with no mission, IDLE) gets
the phases it has left, from the first phase of the current step (or the next step, if it had
finished this one; from its DOCK if it died in it), re-numbered from 0, and is started again.

Resume (`ResumeFromLog`): find the fleet of the logged run (gcs/run_log.py `SavedRun`), hold it,
read what each agent has done, and run the rest: the steps not completed, without the docks
already made.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, replace

from gcs.assignment import wait_for_vehicles
from gcs.fleet import Vehicle
from gcs.missions import AgentMission, MissionSet, resume_missions
from gcs.run_context import (
    POLL_S,
    AssemblyFailed,
    Failure,
    RunContext,
    StepProgress,
    plan_step_of,
)
from gcs.run_log import SavedRun, dock_phase, record_missions
from gcs.run_upload import MissionUploader
from onboard.interfaces.phases import UNPLANNED_DOCK, AgentStatus, ModeWord
from planner.plan import DockAction

FRESH_REPORT_TIMEOUT_S = 5.0  # wall: an agent's next heartbeat (1 Hz of its wall clock)


# ---------------------------------------------------------------- spares


class SpareRecovery:
    """A failed module is replaced by a spare when one can take its place; else the run stops
    with every vehicle holding."""

    def __init__(self, ctx: RunContext, uploader: MissionUploader, progress: StepProgress) -> None:
        self.ctx = ctx
        self.uploader = uploader
        self.progress = progress

    def replaces_at_once(self, module: int, plan_step: int) -> bool:
        return bool(self.ctx.state.spares) and self._alone(module, plan_step)

    def recover(self, failure: Failure) -> int:
        """Replace the failed module by a spare and return the step to go on with, or raise."""
        ctx, s = self.ctx, self.ctx.state
        assert s.plan is not None and s.missions is not None
        ctx.record_failure(failure)
        plan_step = plan_step_of(s.missions, failure.step)
        refused = self.why_no_replacement(failure, plan_step)
        if refused is None:
            spare = s.spares.pop(0)
            failure.replaced_by = spare
            ctx.land_vehicle(failure.vehicle)
            s.assignment[failure.module] = spare
            done = self._done_actions(plan_step)
            from_dock = self.stopped_in_dock(plan_step, done, failure.module)
            ctx.log(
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
                ctx.origin,
                s.missions,
                max(plan_step, 1),
                done,
                restage,
                from_dock,
            )
            record_missions(ctx)
            self.uploader.upload(s.missions, sorted(s.assignment.values()))
            return 0
        raise AssemblyFailed(
            f"module {failure.module} (vehicle {failure.vehicle}) failed in step {plan_step}: "
            f"{failure.reason}; {refused}, so every vehicle holds. To go on: `modquad-gcs abort` "
            "lands everything; or bring the vehicle's agent back and run the assembly again "
            "(with --spares K to replace failures automatically)"
        )

    def why_no_replacement(self, failure: Failure, plan_step: int) -> str | None:
        """Why no spare can take the failed module's place (None: one can)."""
        if UNPLANNED_DOCK in failure.reason:  # the agent's failure text, within ours
            return "the structure is not the plan's and a spare cannot undo a dock"
        if not self.ctx.state.spares:
            return "no spare left"
        if not self._alone(failure.module, plan_step):
            return f"module {failure.module} is already part of a structure"
        return None

    def _not_staged(self, step: int) -> set[int]:
        """Modules whose staging (mission step 0) was cut short: they stage again."""
        s = self.ctx.state
        assert s.missions is not None
        if step != 0:
            return set()
        return {
            m.module
            for m in s.missions.missions.values()
            if m.roles.get(0) == "stage" and m.vehicle not in self.progress.done
        }

    def _alone(self, module: int, plan_step: int) -> bool:
        """True if `module` has not docked with anything before `plan_step` (its docks in that
        step count only when they completed, which a failed module's did not)."""
        s = self.ctx.state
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
        s = self.ctx.state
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
            if k in mission.steps and self.progress.completed(mission, k)
        }

    def stopped_in_dock(
        self, plan_step: int, done: set[tuple[int, int]], failed: int
    ) -> set[tuple[int, int]]:
        """(step, action index) of the docks of `plan_step` not done whose docking master the
        hold stopped in its DOCK phase (its agent's heartbeat: HELD in a DOCK), the failed
        module in neither part: they go on from the DOCK (add_dock_steps `from_dock`)."""
        stopped = set()
        for index, action, mission, k in self._docks_of(plan_step):
            if (plan_step, index) in done or failed in (*action.docking, *action.waiting):
                continue
            v = self.ctx.vehicle(mission.vehicle)
            word = v.agent.mode_word if v is not None and v.agent is not None else None
            if dock_phase(word, mission.steps, k) is not None:
                stopped.add((plan_step, index))
        return stopped


# ---------------------------------------------------------------- restarted agents


@dataclass(frozen=True)
class Rejoined:
    """A restarted agent has its remaining phases; start it at `start_seq` (None: its next
    start comes with the next step)."""

    start_seq: int | None


class Rejoin:
    """Notices an agent that restarted and gives it the phases it has left."""

    def __init__(self, ctx: RunContext, uploader: MissionUploader) -> None:
        self.ctx = ctx
        self.uploader = uploader
        # vehicle -> its agent's last mode word that was not IDLE, and when it was heard
        self.last_word: dict[int, tuple[ModeWord, float]] = {}

    def heard(self, vehicle: int, word: ModeWord | None, at: float) -> None:
        """The agent's latest report (a restart's IDLE does not hide where it was)."""
        if word is not None and word.status is not AgentStatus.IDLE:
            self.last_word[vehicle] = (word, at)

    def restarted(self, vehicle: int, v: Vehicle) -> bool:
        """The agent reports no mission in a heartbeat sent after it had confirmed one."""
        word = v.agent.mode_word if v.agent is not None else None
        uploaded = self.uploader.uploaded_at.get(vehicle)
        return (
            word is not None
            and word.status is AgentStatus.IDLE
            and uploaded is not None
            and v.agent is not None
            and v.agent.last_heartbeat > uploaded
        )

    def rejoin(
        self, mission: AgentMission, k: int, finished_step: bool
    ) -> Failure | Rejoined | None:
        """Upload a restarted agent's remaining phases (`finished_step`: it had done step k).
        None: it had finished everything, nothing left to give it."""
        ctx, s = self.ctx, self.ctx.state
        assert s.missions is not None
        vid = mission.vehicle
        first = k + 1 if finished_step else k
        if first not in mission.steps:
            self.uploader.confirmed_now(vid)
            return None
        in_dock = self.died_in_dock(mission, first) if first == k else None
        remaining = remaining_mission(mission, first, in_dock)
        ctx.log("decision", durable=True, what="rejoin", vehicle=vid, module=mission.module,
                from_step=first, from_dock=in_dock is not None,
                items=len(remaining.phases))  # fmt: skip
        record_missions(ctx, rejoin=True, replacing=remaining)  # written ahead of the upload
        result = self.uploader.upload_rejoin(remaining)
        if not result.ok:
            return Failure(
                mission.module, vid, k, f"restarted agent: upload failed: {result.reason}"
            )
        s.missions.missions[mission.module] = remaining
        return Rejoined(remaining.steps[k][0] if first == k else None)

    def died_in_dock(self, mission: AgentMission, k: int) -> int | None:
        """The DOCK phase of step k the restarted agent was running or held in when last heard
        (for this mission), or None. It goes on from there: its vehicle held where the camera
        had the tag, and staging again by GPS near the face misses by the GPS error (see
        add_dock_steps `from_dock`)."""
        last = self.last_word.get(mission.vehicle)
        uploaded = self.uploader.uploaded_at.get(mission.vehicle)
        if last is None or uploaded is None or last[1] <= uploaded:
            return None
        return dock_phase(last[0], mission.steps, k)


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
    out.waits_for = {k: w for k, w in mission.waits_for.items() if k >= first_step}
    return out


# ---------------------------------------------------------------- resume from the event log


class ResumeFromLog:
    """The setup of `modquad-gcs resume`: the logged run's fleet, held, and the missions of
    what is left."""

    def __init__(self, saved: SavedRun) -> None:
        self.saved = saved

    def prepare(self, ctx: RunContext) -> MissionSet:
        saved, s = self.saved, ctx.state
        s.plan, s.assignment, s.spares = saved.plan, dict(saved.assignment), list(saved.spares)
        ctx.origin = saved.origin
        ctx.log("decision", durable=True, what="resume", log=saved.source,
                missions_first_step=saved.first_step)  # fmt: skip
        assigned = sorted(s.assignment.values())
        s.keys = wait_for_vehicles(ctx, assigned, optional=s.spares)
        s.spares = [v for v in s.spares if v in s.keys]
        landing = [vid for vid in assigned if _status(ctx.vehicle(vid)) is AgentStatus.LANDING]
        if landing:
            raise AssemblyFailed(
                f"vehicles {landing} are landing (their lost-ground-station failsafe, or an "
                "abort): the run cannot go on; land everything with `modquad-gcs abort` and "
                "assemble again"
            )
        since = ctx.session.clock()
        ctx.hold_all()
        point = saved.resume_point(_fresh_words(ctx, assigned, since))
        ctx.log("decision", durable=True, what="resume_point", first_step=point.first_step,
                done=[list(a) for a in sorted(point.all_done)], restage=sorted(point.restage),
                docks_done=len(point.all_done),
                actions_from_dock=[list(a) for a in sorted(point.from_dock)])  # fmt: skip
        previous = MissionSet({}, saved.staging, saved.origin, saved.config, saved.first_step)
        return resume_missions(
            s.plan, s.assignment, ctx.origin, previous, point.first_step, point.done,
            point.restage, point.from_dock,
        )  # fmt: skip

    def on_success(self, ctx: RunContext) -> None:
        pass


def _fresh_words(ctx: RunContext, vehicles: list[int], since: float) -> dict[int, ModeWord | None]:
    """Each agent's mode word from a heartbeat sent after `since` (None if none came)."""
    deadline = time.monotonic() + FRESH_REPORT_TIMEOUT_S
    while True:
        words: dict[int, ModeWord | None] = {}
        for vid in vehicles:
            v = ctx.vehicle(vid)
            fresh = v is not None and v.agent is not None and v.agent.last_heartbeat > since
            words[vid] = v.agent.mode_word if fresh and v and v.agent else None
        if all(w is not None for w in words.values()) or time.monotonic() > deadline:
            return words
        ctx.sleep(POLL_S)


def _status(v: Vehicle | None) -> AgentStatus | None:
    word = v.agent.mode_word if v is not None and v.agent is not None else None
    return None if word is None else word.status
