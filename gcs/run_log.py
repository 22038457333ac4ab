"""The run's event log as a ground station that died left it: the records an assembly writes
for a restart (`record_start`, `record_missions`: fsync'ed as they happen) and the saved-run model
read back from them (`SavedRun`), with where to go on from (`SavedRun.resume_point`).

What the log holds: the plan, the vehicle -> module assignment, the staging geometry, the seq map
of every mission set uploaded, and every step and dock completed. `modquad-gcs resume`
(gcs/commands/resume.py) reads it; gcs/recovery.py `ResumeFromLog` goes on from it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.events import read_events
from gcs.missions import MissionSet
from gcs.run_context import RunContext
from gcs.staging import StagingConfig
from onboard.interfaces.phases import AgentStatus, ModeWord, PhaseKind
from planner.errors import InputError, PlanFormatError
from planner.plan import DockAction, Plan, plan_from_dict

# ---------------------------------------------------------------- the records a run writes


def record_start(ctx: RunContext, missions: MissionSet) -> None:
    """What `modquad-gcs resume` needs to rebuild the run (fsync'ed)."""
    s = ctx.state
    assert s.plan is not None
    ctx.log(
        "mission_start",
        shape=ctx.options.shape.name,
        plan=s.plan.to_dict(),
        assignment={str(k): v for k, v in s.assignment.items()},
        spares=s.spares,
        keys={str(v): list(key) for v, key in s.keys.items()},
        origin=list(missions.origin),
        staging={str(m): list(en) for m, en in missions.staging.items()},
        config=dataclasses.asdict(missions.config),
    )


def record_missions(ctx: RunContext, rejoin: bool = False) -> None:
    """Each mission set as uploaded: which seqs are which step, per vehicle (fsync'ed).
    `rejoin`: the same set, one restarted agent's mission renumbered."""
    s = ctx.state
    assert s.missions is not None
    ctx.log(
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


# ---------------------------------------------------------------- the run they describe

Dock = tuple[int, int]  # (plan step, action index)


@dataclass(frozen=True)
class ResumePoint:
    first_step: int  # the plan step to go on from (len(steps) + 1: every dock is made)
    done: set[Dock]  # docks of `first_step` already made
    restage: set[int]  # modules that take off and stage again
    all_done: set[Dock]  # every dock made
    # docks of `first_step` the hold stopped in their DOCK phase: they go on from the DOCK
    # (gcs/missions.py add_dock_steps `from_dock`), not staged again beside their partner
    from_dock: set[Dock] = field(default_factory=set)


@dataclass
class LoggedMissions:
    """One agent's mission of the latest set, as the log recorded it."""

    module: int
    steps: dict[int, tuple[int, int]]
    roles: dict[int, str]


@dataclass
class SavedRun:
    """A run as its event log describes it."""

    source: str
    shape: str
    plan: Plan
    assignment: dict[int, int]  # module -> vehicle
    spares: list[int]
    origin: tuple[float, float]
    staging: dict[int, tuple[float, float]]
    config: StagingConfig
    first_step: int = 1  # of the latest mission set
    missions: dict[int, LoggedMissions] = field(default_factory=dict)  # by vehicle
    completed_steps: set[int] = field(default_factory=set)  # mission steps of the latest set
    step_done: dict[int, set[int]] = field(default_factory=dict)  # mission step -> vehicles
    docks_done: set[Dock] = field(default_factory=set)
    ended: str | None = None  # the last mission_end's message, if the run ended
    succeeded: bool = False
    closed: bool = False  # after mission_end, until a resume of this run: not this run's events

    @classmethod
    def from_log(cls, path: str | Path) -> SavedRun:
        try:
            events = read_events(path).events
        except OSError as exc:
            raise InputError(f"{path}: cannot read the event log: {exc.strerror}") from None
        return cls.from_events(events, str(path))

    @classmethod
    def from_events(cls, events: list[dict[str, Any]], source: str = "events") -> SavedRun:
        starts = [i for i, e in enumerate(events) if e.get("kind") == "mission_start"]
        if not starts:
            raise InputError(f"{source}: no mission_start event: not the log of an assembly run")
        start = events[starts[-1]]
        try:
            run = cls._from_start(start, source)
            for event in events[starts[-1] + 1 :]:
                run._apply(event)
        except (KeyError, TypeError, ValueError, PlanFormatError) as exc:
            raise InputError(f"{source}: damaged run record: {exc}") from None
        if not run.missions:
            raise InputError(f"{source}: the run never uploaded its missions: assemble again")
        return run

    @classmethod
    def _from_start(cls, start: dict[str, Any], source: str) -> SavedRun:
        plan = plan_from_dict(start["plan"], source)
        config = StagingConfig(**start["config"])
        lat, lon = (float(v) for v in start["origin"])
        staging = {int(m): (float(e), float(n)) for m, (e, n) in start["staging"].items()}
        return cls(
            source=source,
            shape=str(start.get("shape", "structure")),
            plan=plan,
            assignment={int(m): int(v) for m, v in start["assignment"].items()},
            spares=[int(v) for v in start.get("spares", [])],
            origin=(lat, lon),
            staging=staging,
            config=config,
        )

    def _apply(self, e: dict[str, Any]) -> None:
        kind = e.get("kind")
        if kind == "decision" and e.get("what") == "resume":
            self.closed = False
        if self.closed:  # e.g. a reconfiguration run after this one, in the same log
            return
        if kind == "missions":
            self._missions(e)
        elif kind == "step_complete":
            self.completed_steps.add(int(e["step"]))
            self._docks_of_step(int(e.get("plan_step", 0)))
        elif kind == "step_done":
            step = int(e["step"])
            self.step_done.setdefault(step, set()).add(int(e["vehicle"]))
            if "module" in e:
                self._dock_of_master(int(e.get("plan_step", 0)), int(e["module"]))
        elif kind == "decision" and e.get("what") in ("replace", "resume_point"):
            made = e.get("actions_done", e.get("done", []))
            self.docks_done.update((int(p), int(i)) for p, i in made)
        elif kind == "mission_end":
            self.ended = str(e.get("message", ""))
            self.succeeded = bool(e.get("success"))
            self.closed = True

    def _missions(self, e: dict[str, Any]) -> None:
        if not e.get("rejoin"):  # a new set: its steps start over
            self.completed_steps, self.step_done = set(), {}
        self.first_step = int(e["first_step"])
        self.assignment = {int(m): int(v) for m, v in e["assignment"].items()}
        self.spares = [int(v) for v in e.get("spares", self.spares)]
        self.missions = {
            int(vid): LoggedMissions(
                module=int(m["module"]),
                steps={int(k): (int(a), int(b)) for k, (a, b) in m["steps"].items()},
                roles={int(k): str(r) for k, r in m.get("roles", {}).items()},
            )
            for vid, m in e["missions"].items()
        }

    def _docks_of_step(self, plan_step: int) -> None:
        if 1 <= plan_step <= len(self.plan.steps):
            actions = self.plan.steps[plan_step - 1].actions
            self.docks_done.update((plan_step, i) for i in range(len(actions)))

    def _dock_of_master(self, plan_step: int, module: int) -> None:
        for index, action in _actions(self.plan, plan_step):
            if action.docking_master == module:
                self.docks_done.add((plan_step, index))

    # -- where to go on from -----------------------------------------------------------------

    def step_in_progress(self) -> int | None:
        """The first mission step of the latest set not completed (None: all were)."""
        steps = sorted({k for m in self.missions.values() for k in m.steps})
        return next((k for k in steps if k not in self.completed_steps), None)

    def resume_point(self, words: Mapping[int, ModeWord | None]) -> ResumePoint:
        """Where to go on from, given each vehicle's current report (None: not heard)."""
        done = set(self.docks_done)
        held: set[Dock] = set()
        k = self.step_in_progress()
        if k is not None and k >= 1:
            masters = list(self._docking_masters(k, words))
            done |= {d for d, word, steps in masters if _completed(word, steps[k][1])}
            held = {  # held in (or running) that step's DOCK: it goes on from there
                d
                for d, word, steps in masters
                if d not in done and dock_phase(word, steps, k) is not None
            }
        restage: set[int] = set()
        if k == 0:
            finished = self.step_done.get(0, set())
            restage = {
                m.module
                for vid, m in self.missions.items()
                if m.roles.get(0) == "stage"
                and vid not in finished
                and not _completed(words.get(vid), m.steps[0][1])
            }
        first = next(
            (
                number
                for number in range(1, len(self.plan.steps) + 1)
                if any((number, i) not in done for i, _ in _actions(self.plan, number))
            ),
            len(self.plan.steps) + 1,
        )
        in_first = {d for d in done if d[0] == first}
        return ResumePoint(first, in_first, restage, done, {d for d in held if d[0] == first})

    def _docking_masters(
        self, k: int, words: Mapping[int, ModeWord | None]
    ) -> Iterator[tuple[Dock, ModeWord | None, dict[int, tuple[int, int]]]]:
        """Each dock of mission step k whose docking master's logged mission has that step,
        with the master's report and its mission's step -> seq map."""
        plan_step = self.first_step + k - 1
        for index, action in _actions(self.plan, plan_step):
            vid = self.assignment.get(action.docking_master)
            m = self.missions.get(vid) if vid is not None else None
            if m is not None and k in m.steps:
                yield (plan_step, index), words.get(vid), m.steps


def _actions(plan: Plan, plan_step: int) -> Iterable[tuple[int, DockAction]]:
    if not 1 <= plan_step <= len(plan.steps):
        return []
    return [
        (i, a) for i, a in enumerate(plan.steps[plan_step - 1].actions) if isinstance(a, DockAction)
    ]


def _completed(word: ModeWord | None, last_seq: int) -> bool:
    """Known done from the agent's own report; an agent without its mission (restarted) knows
    nothing."""
    if word is None or word.status is AgentStatus.IDLE:
        return False
    return word.completed(last_seq)


def dock_phase(word: ModeWord | None, steps: Mapping[int, tuple[int, int]], k: int) -> int | None:
    """The seq of a DOCK of mission step k (`steps`: step -> first and last seq) that `word`
    says its agent is running or is held in (the hold stopped it there), or None."""
    if word is None or word.kind != PhaseKind.DOCK:
        return None
    if word.status not in (AgentStatus.RUNNING, AgentStatus.HELD):
        return None
    first, final = steps.get(k, (1, 0))
    return word.seq if first <= word.seq <= final else None
