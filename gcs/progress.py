"""Progress of an assembly. On a terminal, a live rich view: per step the barrier's done/total,
per vehicle its module, role, agent phase and link health. Otherwise (CI, a log file) one plain
line per phase change, step start and end, dock and failure, e.g.
``assembly: step 2 started (0/4 docks)``, ``assembly: step 2 dock 1/4``,
``assembly: step 2 ended 4/4 in 31.2 s``, ``assembly: FAILURE module 5 (vehicle 7) at step 2:
no tag``."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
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


def _step_label(step: int) -> str:
    return "staging" if step == 0 else f"step {step}"


@dataclass
class PlainProgress:
    """What was already said, so each poll prints only what changed (``lines``)."""

    phase: str | None = None
    steps: list[tuple[int, bool]] = field(default_factory=list)  # (done, ended) per record
    failures: int = 0

    def lines(self, assembly: Assembly) -> list[str]:
        s = assembly.state
        out: list[str] = []
        records = list(s.steps)
        for i, record in enumerate(records):
            label = _step_label(record.step)
            if i >= len(self.steps):
                out.append(f"assembly: {label} started (0/{record.total} docks)")
                self.steps.append((0, False))
            done, ended = self.steps[i]
            for k in range(done + 1, record.done + 1):
                out.append(f"assembly: {label} dock {k}/{record.total}")
            if record.ended is not None and not ended:
                took = record.ended - record.started
                out.append(f"assembly: {label} ended {record.done}/{record.total} in {took:.1f} s")
            self.steps[i] = (max(done, record.done), ended or record.ended is not None)
        for failure in s.failures[self.failures :]:
            replaced = f", replaced by vehicle {failure.replaced_by}" if failure.replaced_by else ""
            out.append(
                f"assembly: FAILURE module {failure.module} (vehicle {failure.vehicle}) at "
                f"{_step_label(failure.step)}: {failure.reason}{replaced}"
            )
        self.failures = len(s.failures)
        phase = s.phase
        # Step phases are said by the step lines above; say the others (planning, assembled..).
        if phase != self.phase and not phase.startswith(("step ", "staging")):
            out.append(f"assembly: {phase}" + (f": {s.message}" if s.message else ""))
        self.phase = phase
        return out


class ProgressView:
    """Runs the live view in a thread while the assembly runs: rich on a terminal, else plain
    lines (``PlainProgress``) on the same console."""

    def __init__(
        self,
        assembly: Assembly,
        console: Console | None = None,
        write: Callable[[str], None] | None = None,
    ) -> None:
        self.assembly = assembly
        self.console = console or Console(stderr=True)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._plain: PlainProgress | None = None
        self._write: Callable[[str], None] = write or self._print

    def _print(self, line: str) -> None:
        # Plain text: no markup, no wrapping, flushed (a log file is read while it grows).
        self.console.file.write(line + "\n")
        self.console.file.flush()

    def __enter__(self) -> ProgressView:
        target = self._run if self.console.is_terminal else self._run_plain
        self._thread = threading.Thread(target=target, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._plain is not None:
            self._say(self._plain.lines(self.assembly))  # what happened since the last poll

    def _say(self, lines: list[str]) -> None:
        for line in lines:
            self._write(line)

    def _run_plain(self) -> None:
        self._plain = PlainProgress()
        while True:
            self._say(self._plain.lines(self.assembly))
            if self._stop.wait(1.0 / REFRESH_HZ):
                return

    def _run(self) -> None:
        with Live(view(self.assembly), console=self.console, transient=False) as live:
            while not self._stop.wait(1.0 / REFRESH_HZ):
                live.update(view(self.assembly))
