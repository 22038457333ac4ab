"""The one runner of a ground-station run, for the command line (`assemble`, `reconfigure`,
`resume`: gcs/commands/) and the demo (gcs/demo.py): open the links and logs, run the assembly,
build and write the report and the pictures, close everything.

What it is given is typed (`LinkOptions`, `RunOutputs`), never a command line's namespace: the
commands parse theirs into these.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from gcs.assembly import Assembly
from gcs.events import EventLog
from gcs.fleet import FleetSession
from gcs.link import DEFAULT_URL
from gcs.mission_upload import AgentLink
from gcs.progress import ProgressView
from gcs.report import WorldObserver, build_report, plot_connections, write_report
from gcs.run_context import AssemblyState
from onboard.interfaces.signing import load_key

# The last dock's world event and snapshot are on their way when the run ends.
OBSERVER_SETTLE_S = 0.5


@dataclass(frozen=True)
class LinkOptions:
    """The ground station's links and logs."""

    urls: tuple[str, ...] = (DEFAULT_URL,)
    key: str | None = None  # fleet key file: sign every packet, refuse unsigned ones
    tlog: str | None = None
    events: str | None = None
    # False: append to the event log without taking its lock (`abort`: landing everything never
    # waits for the run that holds it)
    events_exclusive: bool = True


@dataclass(frozen=True)
class ViewOptions:
    """How a run is watched: the live page in the browser, and the recording for replay."""

    live: bool = False  # serve the live view on 127.0.0.1 (its URL is printed)
    recording: str | None = None  # write the run's recording (.rrd) here

    @property
    def wanted(self) -> bool:
        return self.live or self.recording is not None


@dataclass(frozen=True)
class RunOutputs:
    """What a run writes at the end (None: not written)."""

    shape_name: str = "structure"  # the shape as the report names it
    report: str | None = None
    plot: str | None = None  # the plan's picture
    plot_title: str | None = None  # its title, the plan's algorithm after it (None: no title)
    connections_plot: str | None = None  # connections per step, planned and made


def open_session(link: LinkOptions, events: EventLog | None = None) -> FleetSession:
    """A FleetSession on the links with the tlog and event log (`events`: already open, e.g.
    locked by `resume` before it read it). The key is read and the event log locked before any
    socket is bound, so a bad key file, or a log another ground station holds, is one line and
    exit 2 with nothing opened."""
    key = load_key(link.key) if link.key else None
    if events is None and link.events:
        events = EventLog(link.events, exclusive=link.events_exclusive)
    try:
        session = FleetSession.open(list(link.urls), link.tlog, events)
    except BaseException:
        if events is not None:
            events.close()
        raise
    if key is not None:
        session.hub.enable_signing(key)  # before start(): even the first heartbeat is signed
    return session


@contextlib.contextmanager
def ground_station(
    link: LinkOptions, events: EventLog | None = None
) -> Iterator[tuple[FleetSession, AgentLink]]:
    """The session and the agents' link on it, closed at the end (`events` with it)."""
    session = open_session(link, events)
    agents = AgentLink(session)
    try:
        yield session, agents
    finally:
        agents.close()
        session.close()


def fly(
    assembly: Assembly,
    outputs: RunOutputs,
    started: float,
    observer: WorldObserver | None = None,
    show_progress: bool = True,
    then: Callable[[Assembly, dict[str, Any]], None] | None = None,
) -> tuple[AssemblyState, dict[str, Any]]:
    """Run `assembly` (Ctrl-C: every vehicle holds, then lands), build its report (with the
    simulator's truth from `observer`), call `then` with it (it may add to the report), write
    the report and the pictures. `started`: time.monotonic() when the run's wall clock began;
    `show_progress`: the live view on a terminal."""
    try:
        with ProgressView(assembly) if show_progress else contextlib.nullcontext():
            state = assembly.run()
    except KeyboardInterrupt:
        assembly.abort_all()
        raise
    if observer is not None:
        time.sleep(OBSERVER_SETTLE_S)
    report = build_report(state, outputs.shape_name, observer, time.monotonic() - started)
    if then is not None:
        then(assembly, report)
    if outputs.report:
        write_report(report, outputs.report)
    if outputs.plot and state.plan is not None:
        from planner.plot import plot_plan

        title = outputs.plot_title
        plot_plan(state.plan, outputs.plot, title=title and f"{title} ({state.plan.algorithm})")
    if outputs.connections_plot:
        from planner.plot import connections_by_step

        total = connections_by_step(state.plan)[1] if state.plan is not None else None
        plot_connections(report, outputs.connections_plot, total)
    return state, report


MakeAssembly = Callable[[FleetSession, AgentLink], Assembly]


def execute(
    link: LinkOptions,
    outputs: RunOutputs,
    make: MakeAssembly,
    events: EventLog | None = None,
    view: ViewOptions = ViewOptions(),
) -> int:
    """The command line's run: listen on the links, run the assembly `make` builds, report.
    Exit 0 when it succeeded, 1 when it failed. `events`: the event log, already open; `view`:
    the live page and the recording (gcs/view/attach.py)."""
    with ground_station(link, events) as (session, agents):
        urls = ", ".join(hub_link.url for hub_link in session.hub.links)
        print(f"listening on {urls}", file=sys.stderr, flush=True)
        started = time.monotonic()
        session.start()
        with _watched(session, view) as watch:
            assembly = make(session, agents)
            if watch is not None:
                watch.watch_assembly(assembly)
            state, _report = fly(assembly, outputs, started)
        print(f"modquad-gcs: {state.message}", file=sys.stderr)
        return 0 if state.success else 1


@contextlib.contextmanager
def _watched(session: FleetSession, view: ViewOptions) -> Iterator[Any]:
    """The run's live view and recording, if `view` wants either (imported only then: the
    viewer library is large)."""
    if not view.wanted:
        yield None
        return
    from gcs.view.attach import fleet_view

    with fleet_view(session, live=view.live, recording=view.recording) as watch:
        if view.live:
            print(f"live view at {watch.url}", file=sys.stderr, flush=True)
        if view.recording is not None:
            print(f"recording {view.recording} (modquad-gcs replay {view.recording})",
                  file=sys.stderr, flush=True)  # fmt: skip
        yield watch
