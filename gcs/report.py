"""The run's report (report.json) and pictures, with the simulator's truth when there is one.

`WorldObserver` subscribes to the simulator's Zenoh world snapshots and events
(onboard/interfaces/enums.py WORLD_KEY / WORLD_EVENTS_KEY): the final cells and the docking errors in the
report come from there, never from the vehicles' own estimates. Without a simulator (a real
fleet) those fields are left empty.

report.json: {"success", "shape", "n", "algorithm", "docking_steps", "final_cells": [[x, y]...],
"sim_time_s", "wall_time_s", "assembly_sim_time_s", "assembly_wall_time_s", "simulator",
"total_distance_m", "planned_distance_m", "dockings": [{"step", "docking", "waiting",
"lateral_error_mm", "yaw_error_deg", "time_s"}], "failures": [...], "message"}.

`sim_time_s` runs from the observer's first snapshot (the agents' start-up included);
`assembly_sim_time_s` / `assembly_wall_time_s` from the first step's flying (every agent of it
accepted its start; the agents' start-up, connecting to their vehicles and waiting for them to
be ready, is wall time before it) to the end: the figures to compare between speeds.
`simulator`: the paced clock's figures from the last snapshot (sitl_mock/sim.py
`_snapshot_extra`): {"speed_target", "rtf" (simulated / wall time over the assembly),
"waited_s" (wall time the world stood for docking cameras), "waited_on" (the modules it waited
for most, seconds each), "dropped" (cameras given up after the grace period)}.

`total_distance_m` is what the modules flew, from the simulator's true poses: the horizontal
path length of every module over the run (climbs and descents left out, as in the plan's
distance model), counted in steps of ODOMETER_STEP_M so that hovering in the wind does not add
up. `planned_distance_m` is the plan's own figure (its distance model, from the start
positions it was given). They differ: a distance plan is flown from its starts when they allow
it (gcs/staging.py `starts_staging`), with a stand-off approach per dock and the GPS error on
top of the model's straight flights; otherwise every module stages first.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import networkx as nx

from gcs.assembly import AssemblyState
from onboard.interfaces.enums import WORLD_EVENTS_KEY, WORLD_KEY
from planner.plan import DockAction, Plan
from sitl_mock.bodies import WorldSnapshot

ODOMETER_STEP_M = 0.05  # hover jitter is millimetres per snapshot; a flight leg is metres


class Odometer:
    """Horizontal distance flown per module, from true poses, counted once a module has moved
    ODOMETER_STEP_M from where it last counted (so hovering in the wind adds nothing)."""

    def __init__(self) -> None:
        self.flown_m: dict[int, float] = {}
        self._counted_at: dict[int, tuple[float, float]] = {}

    def update(self, snap: WorldSnapshot) -> None:
        for m in snap.modules:
            last = self._counted_at.setdefault(m.id, (m.x, m.y))
            step = math.hypot(m.x - last[0], m.y - last[1])
            if step >= ODOMETER_STEP_M:
                self.flown_m[m.id] = self.flown_m.get(m.id, 0.0) + step
                self._counted_at[m.id] = (m.x, m.y)


class WorldObserver:
    """Latest world snapshot and every world event, from the simulator's Zenoh endpoint."""

    def __init__(self, endpoint: str) -> None:
        from onboard.interfaces.zenoh_session import open_session

        self.session: Any = open_session(connect=[endpoint], mode="client")
        self.snapshot: WorldSnapshot | None = None
        self.events: list[dict[str, Any]] = []
        self.first_t: float | None = None
        self.assembly_start: tuple[float, float] | None = None  # (world time, wall time)
        self.odometer = Odometer()
        self._lock = threading.Lock()
        self._subs = [
            self.session.declare_subscriber(WORLD_KEY, self._on_world),
            self.session.declare_subscriber(WORLD_EVENTS_KEY, self._on_event),
        ]

    def _on_world(self, sample: Any) -> None:
        try:
            snap = WorldSnapshot.from_bytes(sample.payload.to_bytes())
        except (ValueError, TypeError, KeyError):
            return
        with self._lock:
            self.snapshot = snap
            if self.first_t is None:
                self.first_t = snap.t
            self.odometer.update(snap)

    def mark_assembly_start(self) -> None:
        """The assembly's first step flies from now: every agent of it accepted its start
        (kept once: later calls change nothing)."""
        with self._lock:
            if self.assembly_start is None and self.snapshot is not None:
                self.assembly_start = (self.snapshot.t, time.monotonic())

    def flown_m(self) -> dict[int, float]:
        """Horizontal distance each module has flown so far (metres, by module id)."""
        with self._lock:
            return dict(self.odometer.flown_m)

    def _on_event(self, sample: Any) -> None:
        try:
            event = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(event, dict):
            with self._lock:
                self.events.append(event)

    def docks(self) -> list[dict[str, Any]]:
        with self._lock:
            return [e for e in self.events if e.get("type") == "dock"]

    def latest(self) -> WorldSnapshot | None:
        with self._lock:
            return self.snapshot

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


def final_cells(snapshot: WorldSnapshot, modules: list[int]) -> list[list[int]]:
    """Grid cells of `modules` in the frame of the first one (module widths), from true poses:
    rotated into that module's heading, so the cells read like the plan's up to a translation
    and the structure's turn."""
    poses = {m.id: m for m in snapshot.modules if m.id in modules}
    if not poses:
        return []
    ref = poses[min(poses)]
    w = snapshot.module_width_m
    c, s = math.cos(-ref.yaw), math.sin(-ref.yaw)
    out = []
    for mid in sorted(poses):
        p = poses[mid]
        dx, dy = p.x - ref.x, p.y - ref.y
        out.append([round((c * dx - s * dy) / w), round((s * dx + c * dy) / w)])
    return out


def same_shape(cells: list[list[int]], plan: Plan) -> bool:
    """True if `cells` are the plan's final cells up to a translation and quarter turns."""
    target = {tuple(m.cell) for m in plan.modules}
    got = [tuple(c) for c in cells]
    for _ in range(4):
        mx, my = min(c[0] for c in got), min(c[1] for c in got)
        tx, ty = min(c[0] for c in target), min(c[1] for c in target)
        if {(c[0] - mx + tx, c[1] - my + ty) for c in got} == target:
            return True
        got = [(-c[1], c[0]) for c in got]
    return False


def build_report(
    state: AssemblyState,
    shape_name: str,
    observer: WorldObserver | None,
    wall_time_s: float,
    flown_before: dict[int, float] | None = None,
) -> dict[str, Any]:
    """`flown_before`: the observer's odometers when this run began (a reconfiguration after
    an assembly), so that only this run's flying counts."""
    plan = state.plan
    vehicles = sorted(state.assignment.values())
    snapshot = observer.latest() if observer is not None else None
    cells = final_cells(snapshot, vehicles) if snapshot is not None and vehicles else []
    structure_ok = None
    if snapshot is not None and plan is not None and vehicles:
        one = any(set(vehicles) <= set(s) for s in snapshot.structures)
        structure_ok = one and same_shape(cells, plan)
    docks = _dockings(state, observer)
    sim_time = None
    if snapshot is not None and observer is not None and observer.first_t is not None:
        sim_time = round(snapshot.t - observer.first_t, 3)
    success = state.success and (structure_ok is not False)
    assembly_sim = assembly_wall = None
    if snapshot is not None and observer is not None and observer.assembly_start is not None:
        t0, wall0 = observer.assembly_start
        assembly_sim = round(snapshot.t - t0, 3)
        assembly_wall = round(time.monotonic() - wall0, 3)
    return {
        "success": bool(success),
        "shape": shape_name,
        "n": len(plan.modules) if plan else 0,
        "algorithm": plan.algorithm if plan else None,
        "docking_steps": plan.docking_steps if plan else None,
        "final_cells": cells,
        "final_structure_matches": structure_ok,
        "sim_time_s": sim_time,
        "wall_time_s": round(wall_time_s, 3),
        "assembly_sim_time_s": assembly_sim,
        "assembly_wall_time_s": assembly_wall,
        "simulator": _simulator_figures(snapshot, assembly_sim, assembly_wall),
        "total_distance_m": _flown_total(observer, vehicles, flown_before or {}),
        "planned_distance_m": plan.metrics.get("total_distance_m") if plan else None,
        "assignment": {str(k): v for k, v in sorted(state.assignment.items())},
        "dockings": docks,
        "failures": [f.to_dict() for f in state.failures],
        "collisions": _collisions(observer),
        "message": state.message,
    }


def _simulator_figures(
    snapshot: WorldSnapshot | None, sim_s: float | None, wall_s: float | None
) -> dict[str, Any] | None:
    if snapshot is None:
        return None
    extra = snapshot.extra
    pacing = extra.get("pacing") or {}
    return {
        "speed_target": extra.get("speed_target"),
        "rtf": round(sim_s / wall_s, 3) if sim_s is not None and wall_s else None,
        "waited_s": pacing.get("waited_s"),
        "waited_on": pacing.get("waited_on"),
        "dropped": pacing.get("dropped"),
    }


def _flown_total(
    observer: WorldObserver | None, vehicles: list[int], before: dict[int, float]
) -> float | None:
    if observer is None or observer.latest() is None:
        return None
    flown = observer.flown_m()
    return round(sum(flown.get(v, 0.0) - before.get(v, 0.0) for v in vehicles), 2)


def _dockings(state: AssemblyState, observer: WorldObserver | None) -> list[dict[str, Any]]:
    """One entry per dock event the simulator reported, matched to the plan's step."""
    if observer is None or state.plan is None:
        return []
    # A planned dock is known by the structure it makes (which face pair snapped first, and
    # which side the simulator saw move, can differ from the plan's master and tag module).
    planned: dict[frozenset[int], tuple[int, list[int], list[int]]] = {}
    vehicle = state.assignment
    # A multi step's later docks into one waiting part make a structure holding the dockers
    # latched before: such a dock is of the first step after which the plan has its whole
    # structure in one part, its sides the two structures it joined.
    parts = nx.Graph()
    parts.add_nodes_from(vehicle.values())
    part_after: list[tuple[int, dict[int, frozenset[int]], set[frozenset[int]]]] = []
    for number, step in enumerate(state.plan.steps, start=1):
        dockers = set()
        for action in step.actions:
            if isinstance(action, DockAction):
                docking = sorted(vehicle[m] for m in action.docking if m in vehicle)
                waiting = sorted(vehicle[m] for m in action.waiting if m in vehicle)
                planned[frozenset(docking + waiting)] = (number, docking, waiting)
                nx.add_path(parts, docking + waiting)
                dockers.add(frozenset(docking))
        part_of = {v: frozenset(c) for c in nx.connected_components(parts) for v in c}
        part_after.append((number, part_of, dockers))
    t0 = observer.first_t or 0.0
    out = []
    made: dict[int, frozenset[int]] = {}  # vehicle -> the structure its last dock made
    for e in observer.docks():
        structure = frozenset(e.get("structure", []))
        joined = [made.get(v, frozenset([v])) for v in e.get("ids", [])]
        step, docking, waiting = planned.get(
            structure, (None, [e.get("docking")], [e.get("waiting")])
        )
        if step is None and structure and len(set(joined)) == 2:
            for number, part_of, dockers in part_after:
                part = part_of.get(next(iter(structure)))
                if part is not None and structure <= part:
                    moving = next((j for j in joined if j in dockers), joined[0])
                    (stayed,) = set(joined) - {moving}
                    step, docking, waiting = number, sorted(moving), sorted(stayed)
                    break
        for v in structure:
            made[v] = structure
        out.append(
            {
                "step": step,
                "docking": docking,
                "waiting": waiting,
                "structure": e.get("structure", []),
                "lateral_error_mm": round(float(e.get("lateral_mm", math.nan)), 3),
                "vertical_error_mm": round(float(e.get("vertical_mm", math.nan)), 3),
                "yaw_error_deg": round(float(e.get("yaw_error_deg", math.nan)), 3),
                "time_s": round(float(e.get("t", 0.0)) - t0, 3),
                "connections": len(e.get("latched", [])) or 1,  # face pairs latched by it
            }
        )
    return out


def _collisions(observer: WorldObserver | None) -> list[dict[str, Any]]:
    """Contacts that did not snap, with the tolerance that failed (the simulator's reasons)."""
    if observer is None:
        return []
    t0 = observer.first_t or 0.0
    with observer._lock:
        events = [e for e in observer.events if e.get("type") == "collision"]
    return [
        {
            "ids": e.get("ids", []),
            "reasons": e.get("reasons", []),
            "time_s": round(float(e.get("t", 0.0)) - t0, 3),
        }
        for e in events
    ]


def write_report(report: dict[str, Any], path: str | Path) -> None:
    """Write then rename, so an interrupted run never leaves half a report."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent or ".")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(report, f, indent=1)
        f.write("\n")
    Path(tmp).replace(target)


def plot_connections(report: dict[str, Any], path: str | Path, total: int | None) -> None:
    """Magnetic connections over (simulated) time, one step per dock event."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    made = sorted((d["time_s"], d.get("connections", 1)) for d in report["dockings"])
    fig = Figure(figsize=(6, 3.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    xs, ys = [0.0], [0]
    for t, count in made:
        xs += [t, t]
        ys += [ys[-1], ys[-1] + count]
    end = report.get("sim_time_s") or (made[-1][0] if made else 0.0)
    xs.append(max(end, xs[-1]))
    ys.append(ys[-1])
    ax.plot(xs, ys, color="#4e79a7")
    if total is not None:
        ax.axhline(total, color="grey", linestyle="--", linewidth=1)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("docks made")
    ax.set_title(
        f"{report['shape']}: docks over time ({'success' if report['success'] else 'failed'})"
    )
    fig.tight_layout()
    fig.savefig(str(path))
