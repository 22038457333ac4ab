"""Live view of an assembly (rich): per step the barrier's done/total, per vehicle its module,
role, agent phase and link health. Refreshes on a terminal; prints nothing otherwise."""

from __future__ import annotations

import threading
import time
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from gcs.assembly import Assembly

REFRESH_HZ = 4.0


def steps_table(assembly: Assembly) -> Table:
    s = assembly.state
    table = Table(title=f"assembly: {s.phase}")
    for name in ("step", "done/total", "time s"):
        table.add_column(name, justify="right")
    now = time.monotonic()
    for record in s.steps:
        label = "stage" if record.step == 0 else str(record.step)
        elapsed = (record.ended or now) - record.started
        table.add_row(label, f"{record.done}/{record.total}", f"{elapsed:.1f}")
    return table


def vehicles_table(assembly: Assembly) -> Table:
    s = assembly.state
    fleet = assembly.session.fleet
    table = Table()
    for name in ("vehicle", "module", "role", "agent", "heartbeat", "msg/s", "loss"):
        table.add_column(name)
    module_of = {v: m for m, v in s.assignment.items()}
    missions = s.missions.missions if s.missions else {}
    now = fleet.clock()
    for vid, key in sorted(s.keys.items()):
        v = fleet.get(*key)
        module = module_of.get(vid)
        role = "spare"
        if module is not None and module in missions:
            role = missions[module].roles.get(s.step, "-")
        if v is None:
            table.add_row(str(vid), str(module or "-"), role, "-", "-", "-", "-")
            continue
        age = now - (v.agent.last_heartbeat if v.agent else v.last_heartbeat)
        table.add_row(
            str(vid),
            str(module or "-"),
            role,
            v.agent.phase if v.agent else "-",
            f"{'LOST ' if age > 3 else ''}{age:.1f}s",
            f"{v.message_rate:.0f}",
            f"{100 * v.loss_ratio:.1f}%",
        )
    return table


def view(assembly: Assembly) -> Group:
    return Group(steps_table(assembly), vehicles_table(assembly))


class ProgressView:
    """Runs the live view in a thread while the assembly runs (only on a terminal)."""

    def __init__(self, assembly: Assembly, console: Console | None = None) -> None:
        self.assembly = assembly
        self.console = console or Console(stderr=True)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> ProgressView:
        if self.console.is_terminal:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        with Live(view(self.assembly), console=self.console, transient=False) as live:
            while not self._stop.wait(1.0 / REFRESH_HZ):
                live.update(view(self.assembly))
