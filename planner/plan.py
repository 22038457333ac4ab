"""The plan file format `modquad-plan/1`: data classes, JSON writing and strict JSON reading.

Reading checks the form only (types, required fields); whether a plan obeys the docking
rules is the validator's job (planner.validate). See docs/PLAN_FORMAT.md.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from planner.errors import PlanFormatError
from planner.geometry import Cell, Direction
from planner.jsonio import decode_json, read_text

PLAN_FORMAT = "modquad-plan/1"
ALGORITHMS = ("steps", "distance", "reconfigure", "multi")
DEFAULT_MODULE_WIDTH_M = 0.5

Point = tuple[float, float, float]


@dataclass
class PlanModule:
    id: int
    cell: Cell
    heading: Direction
    start: Point | None = None


@dataclass
class InitialModule:
    id: int
    cell: Cell
    heading: Direction


@dataclass
class DockAction:
    docking: list[int]
    waiting: list[int]
    docking_master: int
    tag_module: int
    direction: Direction


@dataclass
class UndockAction:
    moving: list[int]
    staying: list[int]
    direction: Direction


@dataclass
class Step:
    index: int
    kind: str  # "dock" or "undock"
    actions: list[DockAction] | list[UndockAction]


@dataclass
class Plan:
    algorithm: str
    modules: list[PlanModule]
    master: int
    steps: list[Step]
    module_width_m: float = DEFAULT_MODULE_WIDTH_M
    initial: list[InitialModule] | None = None
    metrics: dict[str, Any] = field(default_factory=dict)

    def module(self, module_id: int) -> PlanModule:
        for m in self.modules:
            if m.id == module_id:
                return m
        raise KeyError(module_id)

    @property
    def docking_steps(self) -> int:
        return sum(1 for s in self.steps if s.kind == "dock")

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "format": PLAN_FORMAT,
            "algorithm": self.algorithm,
            "module_width_m": self.module_width_m,
            "modules": [_module_dict(m) for m in self.modules],
        }
        if self.initial is not None:
            data["initial"] = [
                {"id": m.id, "cell": list(m.cell), "heading": m.heading.value} for m in self.initial
            ]
        data["master"] = self.master
        data["steps"] = [
            {"index": s.index, "kind": s.kind, "actions": [_action_dict(a) for a in s.actions]}
            for s in self.steps
        ]
        data["metrics"] = self.metrics
        return data

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1) + "\n"

    def write(self, path: str | Path) -> None:
        # Write then rename, so an interrupted run never leaves half a plan behind.
        target = Path(path)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent or ".")
        with os.fdopen(fd, "w", encoding="utf-8") as tmp:
            tmp.write(self.to_json())
        Path(tmp_name).replace(target)


def _module_dict(m: PlanModule) -> dict[str, Any]:
    d: dict[str, Any] = {"id": m.id, "cell": list(m.cell), "heading": m.heading.value}
    if m.start is not None:
        d["start"] = [round(v, 6) for v in m.start]
    return d


def _action_dict(a: DockAction | UndockAction) -> dict[str, Any]:
    if isinstance(a, DockAction):
        return {
            "docking": sorted(a.docking),
            "waiting": sorted(a.waiting),
            "docking_master": a.docking_master,
            "tag_module": a.tag_module,
            "direction": a.direction.value,
        }
    return {
        "moving": sorted(a.moving),
        "staying": sorted(a.staying),
        "direction": a.direction.value,
    }


# ---------------------------------------------------------------- reading


def load_plan(path: str | Path) -> Plan:
    return parse_plan(read_text(path, PlanFormatError), str(path))


def parse_plan(text: str, source: str = "plan") -> Plan:
    data = decode_json(text, source, PlanFormatError)
    try:
        return plan_from_dict(data, source)
    except RecursionError:
        raise PlanFormatError(f"{source}: cannot be read: nested too deeply") from None


def plan_from_dict(data: Any, source: str = "plan") -> Plan:
    r = _Reader(source)
    if not isinstance(data, dict):
        r.fail("", "expected a JSON object")
    if data.get("format") != PLAN_FORMAT:
        r.fail("format", f"expected {PLAN_FORMAT!r}, got {_short(data.get('format'))}")
    algorithm = r.get(data, "algorithm", str, "")
    if algorithm not in ALGORITHMS:
        r.fail("algorithm", f"expected one of {', '.join(ALGORITHMS)}, got {algorithm!r}")
    width = r.number(data.get("module_width_m", DEFAULT_MODULE_WIDTH_M), "module_width_m")
    if width <= 0:
        r.fail("module_width_m", "must be positive")
    modules = [r.module(m, f"modules[{i}]") for i, m in enumerate(r.get(data, "modules", list, ""))]
    initial = None
    if "initial" in data:
        initial = [
            r.initial_module(m, f"initial[{i}]")
            for i, m in enumerate(r.get(data, "initial", list, ""))
        ]
    master = r.integer(data.get("master"), "master")
    steps = [r.step(s, f"steps[{i}]") for i, s in enumerate(r.get(data, "steps", list, ""))]
    metrics = data.get("metrics", {})
    if not isinstance(metrics, dict):
        r.fail("metrics", "expected an object")
    return Plan(algorithm, modules, master, steps, width, initial, metrics)


def _short(value: Any) -> str:
    """A JSON rendering of a bad value, cut short so an error stays one readable line."""
    try:
        text = json.dumps(value)
    except (ValueError, RecursionError):
        text = type(value).__name__
    return text if len(text) <= 60 else text[:57] + "..."


class _Reader:
    """Typed field access that fails with the JSON path of the offending field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, message: str) -> None:
        place = f"{self.source}: {where}" if where else self.source
        raise PlanFormatError(f"{place}: {message}")

    def get(self, obj: Any, key: str, kind: type, where: str) -> Any:
        path = f"{where}.{key}" if where else key
        if not isinstance(obj, dict):
            self.fail(where, "expected an object")
        if key not in obj:
            self.fail(path, "missing")
        value = obj[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            self.fail(path, f"expected {kind.__name__}, got {_short(value)}")
        return value

    def integer(self, value: Any, where: str) -> int:
        if not isinstance(value, int) or isinstance(value, bool):
            self.fail(where, f"expected an integer, got {_short(value)}")
        return value

    def number(self, value: Any, where: str) -> float:
        if not isinstance(value, int | float) or isinstance(value, bool):
            self.fail(where, f"expected a finite number, got {_short(value)}")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond float range
            number = math.inf
        if not math.isfinite(number):
            self.fail(where, f"expected a finite number, got {_short(value)}")
        return number

    def ids(self, value: Any, where: str) -> list[int]:
        if not isinstance(value, list) or not value:
            self.fail(where, "expected a non-empty list of module ids")
        return [self.integer(v, f"{where}[{i}]") for i, v in enumerate(value)]

    def cell(self, value: Any, where: str) -> Cell:
        if not isinstance(value, list) or len(value) != 2:
            self.fail(where, f"expected [x, y], got {_short(value)}")
        return (self.integer(value[0], f"{where}[0]"), self.integer(value[1], f"{where}[1]"))

    def direction(self, value: Any, where: str) -> Direction:
        try:
            return (
                Direction.parse(value) if isinstance(value, str) else Direction.parse(repr(value))
            )
        except ValueError as exc:
            self.fail(where, str(exc))
            raise  # unreachable; keeps type checkers content

    def module(self, m: Any, where: str) -> PlanModule:
        module_id = self.integer(self.get(m, "id", int, where), f"{where}.id")
        cell = self.cell(self.get(m, "cell", list, where), f"{where}.cell")
        heading = self.direction(self.get(m, "heading", str, where), f"{where}.heading")
        start = None
        if "start" in m:
            raw = self.get(m, "start", list, where)
            if len(raw) != 3:
                self.fail(f"{where}.start", "expected [x_m, y_m, z_m]")
            start = tuple(self.number(v, f"{where}.start[{i}]") for i, v in enumerate(raw))
        return PlanModule(module_id, cell, heading, start)  # type: ignore[arg-type]

    def initial_module(self, m: Any, where: str) -> InitialModule:
        module_id = self.integer(self.get(m, "id", int, where), f"{where}.id")
        cell = self.cell(self.get(m, "cell", list, where), f"{where}.cell")
        heading = self.direction(self.get(m, "heading", str, where), f"{where}.heading")
        return InitialModule(module_id, cell, heading)

    def step(self, s: Any, where: str) -> Step:
        index = self.integer(self.get(s, "index", int, where), f"{where}.index")
        kind = self.get(s, "kind", str, where)
        raw_actions = self.get(s, "actions", list, where)
        if not raw_actions:
            self.fail(f"{where}.actions", "a step needs at least one action")
        if kind == "dock":
            actions: Any = [
                self.dock(a, f"{where}.actions[{i}]") for i, a in enumerate(raw_actions)
            ]
        elif kind == "undock":
            actions = [self.undock(a, f"{where}.actions[{i}]") for i, a in enumerate(raw_actions)]
        else:
            self.fail(f"{where}.kind", f"expected 'dock' or 'undock', got {kind!r}")
        return Step(index, kind, actions)

    def dock(self, a: Any, where: str) -> DockAction:
        return DockAction(
            docking=self.ids(self.get(a, "docking", list, where), f"{where}.docking"),
            waiting=self.ids(self.get(a, "waiting", list, where), f"{where}.waiting"),
            docking_master=self.integer(
                self.get(a, "docking_master", int, where), f"{where}.docking_master"
            ),
            tag_module=self.integer(self.get(a, "tag_module", int, where), f"{where}.tag_module"),
            direction=self.direction(self.get(a, "direction", str, where), f"{where}.direction"),
        )

    def undock(self, a: Any, where: str) -> UndockAction:
        return UndockAction(
            moving=self.ids(self.get(a, "moving", list, where), f"{where}.moving"),
            staying=self.ids(self.get(a, "staying", list, where), f"{where}.staying"),
            direction=self.direction(self.get(a, "direction", str, where), f"{where}.direction"),
        )
