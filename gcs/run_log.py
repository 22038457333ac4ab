"""The run's event log as a ground station that died left it: the records an assembly writes
for a restart (`record_start`, `record_missions`: on disk before the upload that depends on
them, gcs/run_upload.py) and the saved-run model read back from them (`SavedRun`), with where
to go on from (`SavedRun.resume_point`).

What the log holds: the plan, the vehicle -> module assignment, the staging geometry, the seq map
of every mission set uploaded, and every step and dock completed. `modquad-gcs resume`
(gcs/commands/resume.py) reads it; gcs/recovery.py `ResumeFromLog` goes on from it.

Reading it back trusts nothing: every field of this run's records is checked for its type,
range and consistency with the plan (a damaged one is an InputError naming its line and field),
so whatever `SavedRun` accepts can be resumed without an exception; a damaged line refuses the
log unless forced (docs/PROTOCOL.md "Damaged logs").
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.events import read_events
from gcs.missions import AgentMission, MissionSet
from gcs.run_context import RunContext
from gcs.staging import StagingConfig
from onboard.interfaces.phases import AgentStatus, ModeWord, PhaseKind
from planner.errors import InputError, PlanFormatError
from planner.plan import DockAction, Plan, plan_from_dict
from planner.validate import validate_plan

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


def record_missions(
    ctx: RunContext, rejoin: bool = False, replacing: AgentMission | None = None
) -> None:
    """Each mission set before it is uploaded: which seqs are which step, per vehicle (fsync'ed
    before the upload: gcs/run_upload.py). `rejoin`: the same set, one restarted agent's
    mission renumbered (`replacing`: that mission, not yet in ctx.state)."""
    s = ctx.state
    assert s.missions is not None
    missions = dict(s.missions.missions)
    if replacing is not None:
        missions[replacing.module] = replacing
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
            for m in missions.values()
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
    warnings: list[str] = field(default_factory=list)  # what the reader left out, and why

    @classmethod
    def from_log(cls, path: str | Path, force: bool = False) -> SavedRun:
        """The run of the log's last mission_start. InputError (one line) for a record that
        cannot be used, and for a damaged line (it may have held a durable record) unless
        `force`; a partial last line (a crash mid-write) and a fragment a writer sealed are
        left out with a warning: no command depended on them (write-ahead: docs/PROTOCOL.md)."""
        try:
            read = read_events(path)
        except OSError as exc:
            raise InputError(f"{path}: cannot read the event log: {exc.strerror}") from None
        warnings = []
        if read.damaged:
            (line, why), more = read.damaged[0], len(read.damaged) - 1
            also = f" (and {more} more damaged line{'s' * (more > 1)})" if more else ""
            if not force:
                raise InputError(
                    f"{path}: line {line} is damaged: {why}{also}; a record the run depends on "
                    "may be lost, so it is not resumed (`resume --force` goes on without it)"
                )
            lines = ", ".join(str(n) for n, _ in read.damaged[:8])
            warnings.append(f"{path}: --force: damaged lines left out: {lines}{also and ', ...'}")
        for line in read.sealed:
            warnings.append(
                f"{path}: line {line}: a write a crash cut short (sealed when the log was "
                "reopened): left out"
            )
        if read.partial_lines:
            warnings.append(
                f"{path}: the last line is cut short ({read.partial_bytes} bytes: a crash "
                "mid-write): left out"
            )
        run = cls.from_events(read.events, str(path), read.lines)
        run.warnings = warnings
        return run

    @classmethod
    def from_events(
        cls, events: list[dict[str, Any]], source: str = "events", lines: list[int] | None = None
    ) -> SavedRun:
        """`lines`: each event's line number, for the errors (default: its position + 1)."""
        numbers = lines if lines is not None else list(range(1, len(events) + 1))
        starts = [i for i, e in enumerate(events) if e.get("kind") == "mission_start"]
        if not starts:
            raise InputError(f"{source}: no mission_start event: not the log of an assembly run")
        first = starts[-1]
        index = first
        try:
            run = cls._from_start(events[first], source)
            for index in range(first + 1, len(events)):
                run._apply(events[index])
        except _Damaged as exc:
            event = events[index]
            raise InputError(
                f"{source}: line {numbers[index]}: damaged `{event.get('kind')}` record: {exc}"
            ) from None
        except PlanFormatError as exc:
            raise InputError(f"{source}: line {numbers[index]}: {exc}") from None
        if not run.missions:
            raise InputError(f"{source}: the run never uploaded its missions: assemble again")
        return run

    @classmethod
    def _from_start(cls, start: dict[str, Any], source: str) -> SavedRun:
        plan = plan_from_dict(_get(start, "plan"), "mission_start plan")
        broken = validate_plan(plan)
        if broken:
            raise _Damaged(f"`plan` breaks the plan rules: {broken[0]}")
        modules = {m.id for m in plan.modules}
        shape = _get(start, "shape", "structure")
        if not isinstance(shape, str):
            raise _Damaged(f"`shape` is {_what(shape)}, expected a string")
        return cls(
            source=source,
            shape=shape,
            plan=plan,
            assignment=_assignment(_get(start, "assignment"), modules),
            spares=_vehicles(_get(start, "spares", []), "spares"),
            origin=_origin(_get(start, "origin")),
            staging=_staging(_get(start, "staging"), modules),
            config=_config(_get(start, "config")),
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
            self.completed_steps.add(_int(_get(e, "step"), "step", low=0))
            self._docks_of_step(_int(_get(e, "plan_step", 0), "plan_step"))
        elif kind == "step_done":
            step = _int(_get(e, "step"), "step", low=0)
            self.step_done.setdefault(step, set()).add(_vehicle(_get(e, "vehicle"), "vehicle"))
            if "module" in e:
                plan_step = _int(_get(e, "plan_step", 0), "plan_step")
                self._dock_of_master(plan_step, _int(e["module"], "module"))
        elif kind == "decision" and e.get("what") in ("replace", "resume_point"):
            name = "actions_done" if "actions_done" in e else "done"
            made = _list(_get(e, name, []), name)
            self.docks_done.update(_pair(d, f"{name}[{i}]", _int) for i, d in enumerate(made))
        elif kind == "mission_end":
            message, success = _get(e, "message", ""), _get(e, "success", False)
            if not isinstance(success, bool):
                raise _Damaged(f"`success` is {_what(success)}, expected true or false")
            self.ended = str(message)
            self.succeeded = success
            self.closed = True

    def _missions(self, e: dict[str, Any]) -> None:
        rejoin = _get(e, "rejoin", False)
        if not isinstance(rejoin, bool):
            raise _Damaged(f"`rejoin` is {_what(rejoin)}, expected true or false")
        modules = {m.id for m in self.plan.modules}
        first_step = _int(_get(e, "first_step"), "first_step", 1, len(self.plan.steps) + 1)
        assignment = _assignment(_get(e, "assignment"), modules)
        spares = _vehicles(_get(e, "spares", self.spares), "spares")
        missions = {
            _vehicle_key(vid, "missions"): _logged_mission(m, f"missions[{vid!r}]")
            for vid, m in _obj(_get(e, "missions"), "missions").items()
        }
        for vid, m in missions.items():
            if assignment.get(m.module) != vid:
                raise _Damaged(
                    f"`missions[{str(vid)!r}]`: module {m.module} is not assigned to vehicle {vid}"
                )
        if not rejoin:  # a new set: its steps start over
            self.completed_steps, self.step_done = set(), {}
        self.first_step, self.assignment, self.spares = first_step, assignment, spares
        self.missions = missions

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


# ---------------------------------------------------------------- a record's fields, checked

_REQUIRED: Any = object()
MAX_SYSTEM_ID = 255  # a vehicle id is its MAVLink system id


class _Damaged(ValueError):
    """A field of a record that cannot be used (the message names it)."""


def _what(value: Any) -> str:
    if isinstance(value, bool):
        return json.dumps(value)
    name = {dict: "an object", list: "a list", str: "a string", type(None): "null"}
    if type(value) in name:
        return name[type(value)]
    return f"{_short(value)}"


def _short(value: Any) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= 40 else text[:37] + "..."


def _get(e: dict[str, Any], name: str, default: Any = _REQUIRED) -> Any:
    if name in e:
        return e[name]
    if default is _REQUIRED:
        raise _Damaged(f"`{name}` is missing")
    return default


def _int(value: Any, where: str, low: int | None = None, high: int | None = None) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise _Damaged(f"`{where}` is {_what(value)}, expected an integer")
    if (low is not None and value < low) or (high is not None and value > high):
        span = f"{low}..{high}" if high is not None else f">= {low}"
        raise _Damaged(f"`{where}` is {value}, expected {span}")
    return value


def _number(value: Any, where: str) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise _Damaged(f"`{where}` is {_what(value)}, expected a number")
    if not math.isfinite(value):
        raise _Damaged(f"`{where}` is {value}, expected a finite number")
    return float(value)


def _obj(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _Damaged(f"`{where}` is {_what(value)}, expected an object")
    return value


def _list(value: Any, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise _Damaged(f"`{where}` is {_what(value)}, expected a list")
    return value


def _pair(value: Any, where: str, item: Callable[[Any, str], Any]) -> tuple[Any, Any]:
    if not isinstance(value, list) or len(value) != 2:
        raise _Damaged(f"`{where}` is {_what(value)}, expected a list of two")
    return item(value[0], f"{where}[0]"), item(value[1], f"{where}[1]")


def _key(key: str, where: str) -> int:
    """An object's key that names a number (JSON keys are strings)."""
    if not re.fullmatch(r"-?[0-9]+", key):
        raise _Damaged(f"`{where}` has the key {key!r}, expected an integer")
    return int(key)


def _vehicle(value: Any, where: str) -> int:
    return _int(value, where, 1, MAX_SYSTEM_ID)


def _vehicle_key(key: str, where: str) -> int:
    return _vehicle(_key(key, where), f"{where}[{key!r}]")


def _vehicles(value: Any, where: str) -> list[int]:
    return [_vehicle(v, f"{where}[{i}]") for i, v in enumerate(_list(value, where))]


def _assignment(value: Any, modules: set[int]) -> dict[int, int]:
    """module -> vehicle, every module of the plan once, no vehicle twice."""
    out = {
        _key(m, "assignment"): _vehicle(v, f"assignment[{m!r}]")
        for m, v in _obj(value, "assignment").items()
    }
    if set(out) != modules:
        raise _Damaged(f"`assignment` has modules {sorted(out)}, the plan {sorted(modules)}")
    if len(set(out.values())) != len(out):
        raise _Damaged("`assignment` gives a vehicle two modules")
    return out


def _origin(value: Any) -> tuple[float, float]:
    lat, lon = _pair(value, "origin", _number)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise _Damaged(f"`origin` is {_short(value)}, expected [latitude, longitude] in degrees")
    return lat, lon


def _staging(value: Any, modules: set[int]) -> dict[int, tuple[float, float]]:
    out = {
        _key(m, "staging"): _pair(en, f"staging[{m!r}]", _number)
        for m, en in _obj(value, "staging").items()
    }
    if set(out) != modules:
        raise _Damaged(f"`staging` has modules {sorted(out)}, the plan {sorted(modules)}")
    return out


def _config(value: Any) -> StagingConfig:
    fields = {f.name: f for f in dataclasses.fields(StagingConfig)}
    given = _obj(value, "config")
    values: dict[str, Any] = {}
    for name, v in given.items():
        if name == "time_scale":
            continue  # written by earlier versions (timeouts stretched by 1/speed): not needed
        if name not in fields:
            raise _Damaged(f"`config` has {name!r}, not a staging setting")
        where = f"config.{name}"
        if isinstance(fields[name].default, bool):
            if not isinstance(v, bool):
                raise _Damaged(f"`{where}` is {_what(v)}, expected true or false")
            values[name] = v
        else:
            values[name] = _number(v, where)
            if values[name] < 0 or (values[name] == 0 and name != "gps_sigma_m"):
                raise _Damaged(f"`{where}` is {v}, expected a positive number")
    return StagingConfig(**values)


def _logged_mission(value: Any, where: str) -> LoggedMissions:
    m = _obj(value, where)
    module = _int(_get(m, "module"), f"{where}.module")
    steps = {
        _key(k, f"{where}.steps"): _pair(r, f"{where}.steps[{k!r}]", _seq)
        for k, r in _obj(_get(m, "steps"), f"{where}.steps").items()
    }
    roles = {}
    for k, role in _obj(m.get("roles", {}), f"{where}.roles").items():
        if not isinstance(role, str):
            raise _Damaged(f"`{where}.roles[{k!r}]` is {_what(role)}, expected a string")
        roles[_key(k, f"{where}.roles")] = role
    if any(k < 0 for k in steps) or any(a > b for a, b in steps.values()):
        raise _Damaged(f"`{where}.steps` is not step -> [first, last] seq")
    if not set(roles) <= set(steps):
        raise _Damaged(f"`{where}.roles` names steps its `steps` does not have")
    return LoggedMissions(module=module, steps=steps, roles=roles)


def _seq(value: Any, where: str) -> int:
    return _int(value, where, low=0)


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
