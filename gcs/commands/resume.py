"""`modquad-gcs resume EVENTS`: go on with an assembly whose ground station stopped (a crash,
kill -9, a power cut, or a run that ended with everything holding).

    modquad-gcs resume EVENTS [--link URL ...] [--key FILE] [--report report.json] [--tlog run.tlog]
                       [--wait S] [--step-timeout S]

EVENTS is the event log of the run (`assemble --events`); the resumed run appends to it, so a
second crash can be resumed the same way. From the log (gcs/assembly.py writes and fsyncs it):
the plan, the vehicle -> module assignment, the staging geometry, the seq map of every mission
set uploaded, and every step and dock completed. Then, with the fleet:

1. wait for every assigned vehicle and its agent (by system id, on the given links);
2. refuse if any is landing (its lost-ground-station failsafe fired, or an abort);
3. hold everyone, and read each agent's report (its HEARTBEAT mode word, fresh after the hold):
   a docking master that completed its dock of the step in progress counts as docked even if
   the ground station died before it saw that;
4. rebuild the missions from the first plan step with a dock not made (the docks made are left
   out; staging is repeated only by modules that had not finished it; a docking master the
   hold stopped in its DOCK goes on from the DOCK, not staged again), upload them and run
   them to the end with the same runner as `assemble` (Assembly.run_from).

Exit 0 when assembled, 1 when the run failed again, 2 for a log it cannot use.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.assembly import Assembly, AssemblyOptions, dock_phase
from gcs.commands.link_args import add_link_arguments
from gcs.events import read_events
from gcs.missions import StagingConfig
from onboard.interfaces.phases import AgentStatus, ModeWord
from planner.errors import InputError, PlanFormatError
from planner.plan import DockAction, Plan, plan_from_dict
from planner.shapes import Shape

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


# ---------------------------------------------------------------- command line


class ResumedAssembly(Assembly):
    """An Assembly whose run() goes on from a logged run (for the shared `execute`)."""

    def __init__(self, saved: SavedRun, *args: Any) -> None:
        super().__init__(*args)
        self.saved = saved

    def run(self) -> Any:
        return self.resume(self.saved)


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "resume",
        help="go on with an assembly from its event log (after the ground station stopped)",
        description="Restart an assembly from its append-only event log without repeating "
        "completed docks.",
    )
    parser.add_argument("events", help="the run's event log (assemble --events); appended to")
    add_link_arguments(parser)  # the same --link (and --key) as the run had
    parser.add_argument("--report", metavar="PATH", help="write report.json here")
    parser.add_argument("--tlog", metavar="PATH", help="MAVLink telemetry log")
    parser.add_argument("--wait", type=float, default=60.0, metavar="S")
    parser.add_argument("--step-timeout", type=float, default=240.0, metavar="S")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gcs.commands.assemble import execute

    for name in ("wait", "step_timeout"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"--{name.replace('_', '-')} must be a positive number, got {value:g}")
    saved = SavedRun.from_log(args.events)
    if saved.succeeded:
        print(f"modquad-gcs: nothing to resume: {saved.ended}", file=sys.stderr)
        return 0
    cells = frozenset(m.cell for m in saved.plan.modules)
    options = AssemblyOptions(
        shape=Shape(cells, saved.shape),
        config=saved.config,
        wait_timeout_s=args.wait,
        step_timeout_s=args.step_timeout,
    )
    args.shape = saved.shape
    return execute(
        args,
        lambda session, agents, events: ResumedAssembly(saved, session, agents, options, events),
    )
