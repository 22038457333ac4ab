"""The idle cost of an agent: CPU of idle (on the ground) and hovering agents, per agent, for N
vehicles, with the agents hosted as the demo hosts them.

    python3 -m benchmarks.agent_idle [--vehicles 10 40] [--window 30] [--states idle hover]
                                     [--agents-per-process K] [--label after] [--no-write]

Starts `modquad-sitl` (N vehicles, Zenoh world truth) and N `modquad-agent`s (simulated camera,
latch sensor and state publishing over Zenoh), grouped per process as `modquad-gcs demo` groups
them (gcs.demo.default_agents_per_process: one process each up to 16 vehicles, 8 per process
above; `--agents-per-process K`: K instead), each agent with its own test ground station (tests/support/agents.py). States:

- idle: agents up, autopilot connected, no mission, on the ground;
- hover: mission [TAKEOFF 2 m, HOLD (barrier)] started: every agent in the air, WAITING at its
  barrier, holding its hover setpoint in offboard mode (what most agents do in an assembly).

CPU = utime + stime of each agent process's whole tree (psutil: the process and any children,
e.g. a mavsdk_server if MAVSDK ran one; MAVSDK 4 runs in-process) over `--window` wall seconds,
in CPU seconds per second (1.0 = one core). The fleet-building machinery is
benchmarks/agent_cpu.py's (which also profiles by thread and with py-spy).

Prints a table and appends it to benchmarks/results/agent_idle.md under `--label` (rows of an
earlier run under another label are kept: the before/after history).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import psutil

from benchmarks.agent_cpu import _connected, fleet, latest_rtf, to_hover, wait_all
from gcs.demo import default_agents_per_process

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "agent_idle.md"
SETTLE_S = 3.0  # start-up transients (imports, first frames, the climb's tail) pass first
GOAL_PER_AGENT = 0.002  # issue 19: 0.2 % of a core per hovering agent


def tree_cpu_seconds(pid: int) -> float:
    """utime + stime of a process and all its descendants, in seconds (children that ended
    and were waited for count through the parent's children_* times)."""
    root = psutil.Process(pid)
    total = 0.0
    for proc in [root, *root.children(recursive=True)]:
        try:
            t = proc.cpu_times()
        except psutil.Error:
            continue
        total += t.user + t.system
        if proc is root:
            total += t.children_user + t.children_system
    return total


def measure_trees(pids: list[int], window_s: float) -> dict[int, float]:
    """CPU seconds per wall second of each pid's tree over `window_s`."""
    t0, c0 = time.monotonic(), {p: tree_cpu_seconds(p) for p in pids}
    time.sleep(window_s)  # a measuring window, not a wait for a condition
    t1, c1 = time.monotonic(), {p: tree_cpu_seconds(p) for p in pids}
    return {p: (c1[p] - c0[p]) / (t1 - t0) for p in pids}


@dataclass
class Row:
    label: str
    state: str
    n: int
    per_process: int
    agents_cores: float
    sim_cores: float
    rtf: float
    load: float

    @property
    def per_agent(self) -> float:
        return self.agents_cores / self.n

    def cells(self) -> str:
        return (
            f"| {self.label} | {self.state} | {self.n} | {self.per_process} | "
            f"{self.agents_cores:.3f} | {100 * self.per_agent:.2f} % | {self.sim_cores:.3f} | "
            f"{100 * self.sim_cores / self.n:.2f} % | {self.rtf:.2f} | {self.load:.1f} |"
        )


HEADER = (
    "| run | state | N | agents/process | agents, cores total | per agent, % of a core | "
    "simulator, cores | simulator per vehicle | sim RTF | load |\n"
    "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"
)


def run_n(n: int, args: argparse.Namespace, log_dir: Path) -> list[Row]:
    per_process = args.agents_per_process or default_agents_per_process(n)
    rows = []
    with fleet(n, per_process, log_dir / f"n{n}") as f:
        wait_all(f.harnesses, "connected to their autopilot", _connected)
        for state in args.states:
            if state == "hover":
                to_hover(f.harnesses)
            time.sleep(SETTLE_S)  # see SETTLE_S
            cpu = measure_trees([f.sitl_pid, *f.agent_pids], args.window)
            agents = sum(cpu[p] for p in f.agent_pids)
            rows.append(
                Row(args.label, state, n, per_process, agents, cpu[f.sitl_pid],
                    latest_rtf(f.sitl_log), os.getloadavg()[0])
            )  # fmt: skip
            print(rows[-1].cells(), flush=True)
    return rows


def write_results(args: argparse.Namespace, rows: list[Row]) -> str:
    """The file's table with this run's rows added (an earlier run's rows of the same label
    replaced); the text after the table is kept."""
    old = RESULTS.read_text() if RESULTS.exists() else ""
    kept = [
        line
        for line in old.splitlines()
        if re.match(r"\| [^|]+ \| (idle|hover) \|", line)
        and not line.startswith(f"| {args.label} |")
    ]
    tail = old.split("<!-- NOTES -->", 1)[1] if "<!-- NOTES -->" in old else "\n"
    command = (
        f"python3 -m benchmarks.agent_idle --vehicles {' '.join(map(str, args.vehicles))} "
        f"--window {args.window:g} --states {' '.join(args.states)}"
        + (f" --agents-per-process {args.agents_per_process}" if args.agents_per_process else "")
        + f" --label {args.label}"
    )
    text = "\n".join(
        [
            "# The idle cost of an agent (issue 19)",
            "",
            f"Last run: `{command}` on the shared 2-core machine"
            f" ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). CPU = utime + stime of"
            " each agent process's whole tree (psutil) in CPU seconds per wall second (1.0 = one"
            " core); per agent = all agents / N; agents grouped per process as the demo groups"
            " them. load = the 1-minute load average when the row was measured (other work runs"
            f" too). Goal: {100 * GOAL_PER_AGENT:.1f} % of a core per hovering agent.",
            "",
            HEADER,
            *kept,
            *(r.cells() for r in rows),
            "",
            "<!-- NOTES -->" + tail.rstrip("\n"),
            "",
        ]
    )
    RESULTS.write_text(text)
    return text


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, nargs="+", default=[10, 40])
    p.add_argument("--window", type=float, default=30.0)
    p.add_argument("--states", nargs="+", choices=("idle", "hover"), default=["idle", "hover"])
    p.add_argument(
        "--agents-per-process",
        type=int,
        metavar="K",
        help="agents hosted per process (default: as the demo hosts them)",
    )
    p.add_argument("--label", default="now", help="the run's name in the table (before, after)")
    p.add_argument("--no-write", action="store_true", help="print only")
    args = p.parse_args()
    if "|" in args.label or not args.label.strip():
        print("agent_idle: error: --label must be a non-empty word without '|'", file=sys.stderr)
        return 2
    if args.agents_per_process is not None and args.agents_per_process < 1:
        print("agent_idle: error: --agents-per-process must be >= 1", file=sys.stderr)
        return 2
    rows: list[Row] = []
    print(HEADER, flush=True)
    with tempfile.TemporaryDirectory(prefix="agent-idle-") as tmp:
        for n in args.vehicles:
            rows += run_n(n, args, Path(tmp))
    if not args.no_write:
        write_results(args, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
