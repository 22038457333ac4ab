"""An assembly's own records of a planned run in an event log, without a fleet: what
`modquad-gcs resume` reads (gcs/run_log.py)."""

from __future__ import annotations

from pathlib import Path

from gcs.assembly import Assembly, AssemblyOptions
from gcs.events import EventLog
from gcs.missions import MissionSet, build_missions
from gcs.run_log import record_missions, record_start
from planner.api import make_plan
from planner.shapes import parse_shape

ORIGIN = (47.397742, 8.545594)
FIRST_VEHICLE = 11  # module m flies on vehicle FIRST_VEHICLE - 1 + m


def logged_run(
    tmp_path: Path, text: str, events: EventLog | None = None, algorithm: str = "steps"
) -> tuple[Assembly, MissionSet, Path]:
    """The plan of shape `text` (by `algorithm`), its assignment, its start and its first mission set recorded
    (mission_start, missions) in tmp_path/events.jsonl (or `events`); the Assembly has no
    fleet."""
    shape = parse_shape(text, "test", "test")
    plan = make_plan(shape, algorithm)
    assignment = {m.id: FIRST_VEHICLE - 1 + m.id for m in plan.modules}
    events = events or EventLog(tmp_path / "events.jsonl")
    assembly = Assembly(None, None, AssemblyOptions(shape=shape), events)  # type: ignore[arg-type]
    missions = build_missions(plan, assignment, ORIGIN, (0.0, 0.0))
    assembly.state.plan, assembly.state.assignment = plan, assignment
    assembly.state.keys = {v: (0, v) for v in assignment.values()}
    assembly.state.missions = missions
    record_start(assembly.context, missions)
    record_missions(assembly.context)
    return assembly, missions, events.path
