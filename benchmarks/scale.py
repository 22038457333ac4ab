"""Scale benchmark: the 100-module demo (bundled square10) by camera docking on this machine at
`--speed max`: success, docks, lateral p95 and worst, simulated and wall time, and where the
CPU goes, per docking step and per module.

    python3 -m benchmarks.scale [--shape square10] [--seed 0] [--speed max]
                                [--agents-per-process K] [--profile-s 20]

The run is `modquad-gcs demo SHAPE --speed max` without its recording (as the suite flies:
the recording asks every camera for frames). CPU is read from /proc: every process the run
starts (the simulator, the agent hosts) is sampled once a second, so each step's window
(from its start to the next one's) gets the CPU its processes used in it. The agents' CPU
per docker is an upper bound: it charges the hovering modules' share to the dockers (a
hovering agent alone costs 0.5 % of a core: benchmarks/results/agent_idle.md). With
--profile-s, py-spy samples the simulator and one agent host for that long as step 0 docks.
Prints the tables and writes benchmarks/results/scale.md (text after its NOTES marker is kept).
"""

from __future__ import annotations

import argparse
import collections
import math
import os
import re
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks.agent_cpu import WAITING, cpu_seconds, py_spy_stacks
from benchmarks.tables import kept_notes, percentile
from gcs.demo import DemoOptions, DemoRun, default_agents_per_process, run_demo
from planner.shapes import load_shape
from sitl_mock.sim import Options as SimOptions
from sitl_mock.sim import speed_argument, speed_text

RESULTS = Path(__file__).resolve().parent / "results" / "scale.md"
NOTES_MARKER = "<!-- NOTES: kept by benchmarks/scale.py -->"


def top_functions(stacks: list[tuple[str, int]], k: int = 8) -> list[tuple[str, float]]:
    """The functions py-spy's samples were in (the innermost Python frame: time in a C call
    counts to its caller), the largest share first; waiting in select or on an event as one."""
    counts: collections.Counter[str] = collections.Counter()
    for stack, count in stacks:
        leaf = stack.split(";")[-1]
        if WAITING.search(leaf):
            leaf = "waiting (select, events)"
        else:  # "name (path/to/file.py:123)" -> "name (to/file.py)"
            leaf = re.sub(r"\(([^()]*/)?([^/()]+/[^/()]+?):\d+\)$", r"(\2)", leaf)
        counts[leaf] += count
    total = sum(counts.values())
    return [(name, n / total) for name, n in counts.most_common(k)] if total else []


def _children() -> dict[int, str]:
    """Every descendant process of this one: {pid: 'simulator' | 'agents' | 'other'}."""
    parent: dict[int, int] = {}
    command: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            command[int(entry.name)] = (entry / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        parent[int(entry.name)] = int(stat[stat.rindex(")") + 2 :].split()[1])
    ours = {os.getpid()}
    grew = True
    while grew:
        grew = False
        for pid, ppid in parent.items():
            if ppid in ours and pid not in ours:
                ours.add(pid)
                grew = True
    ours.discard(os.getpid())
    kinds = {}
    for pid in ours:
        cmd = command.get(pid, "")
        if "sitl_mock.sim" in cmd:
            kinds[pid] = "simulator"
        elif "onboard.agent" in cmd:
            kinds[pid] = "agents"
        else:
            kinds[pid] = "other"
    return kinds


@dataclass
class CpuSampler:
    """CPU seconds used so far by kind of process, sampled once a second (a thread)."""

    interval_s: float = 1.0
    last: dict[int, tuple[str, float]] = field(default_factory=dict)
    samples: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)

    def totals(self) -> dict[str, float]:
        out = {"simulator": 0.0, "agents": 0.0, "other": 0.0}
        for kind, seconds in self.last.values():
            out[kind] += seconds
        return out

    def sample(self) -> None:
        for pid, kind in _children().items():
            try:
                seconds = cpu_seconds(pid)
            except (OSError, ValueError, IndexError):
                continue  # gone meanwhile: its last sample stands
            # an exited, unreaped process reads 0: keep what it had used
            self.last[pid] = (kind, max(seconds, self.last.get(pid, (kind, 0.0))[1]))
        self.samples.append((time.monotonic(), self.totals()))

    def run(self) -> None:
        while not self.stop.wait(self.interval_s):
            self.sample()

    def at(self, t: float) -> dict[str, float]:
        """The totals of the last sample at or before `t`."""
        best = {"simulator": 0.0, "agents": 0.0, "other": 0.0}
        for when, totals in self.samples:
            if when > t:
                break
            best = totals
        return best

    def agent_hosts(self) -> list[int]:
        return [pid for pid, (kind, _) in self.last.items() if kind == "agents"]

    def simulator(self) -> int | None:
        return next((pid for pid, (kind, _) in self.last.items() if kind == "simulator"), None)


@dataclass
class StepWatch:
    """on_step hook: when each step starts (wall), how many dock in it; the optional profile."""

    sampler: CpuSampler
    profile_s: float
    profile_delay_s: float
    log_dir: Path
    starts: list[tuple[int, float, int | None, float | None]] = field(default_factory=list)
    profiles: dict[str, list[tuple[str, float]]] = field(default_factory=dict)

    def __call__(self, run: DemoRun, k: int) -> None:
        assembly = run.assembly
        plan = assembly.state.plan if assembly is not None else None
        # after the last docking step the fleet lands: no dockers (None)
        dockers = len(plan.steps[k].actions) if plan is not None and k < len(plan.steps) else None
        sim_t = assembly.session.fleet.vehicle_time if assembly is not None else None
        self.starts.append((k, time.monotonic(), dockers, sim_t))
        if k == 0 and self.profile_s > 0:
            threading.Thread(target=self._profile, daemon=True).start()

    def _profile(self) -> None:
        time.sleep(self.profile_delay_s)  # into the first step's camera approaches (staging first)
        sim, hosts = self.sampler.simulator(), self.sampler.agent_hosts()
        # one after the other: two samplers at once would take a core from the flight
        if sim is not None:
            self.profiles["simulator"] = top_functions(
                py_spy_stacks(sim, self.profile_s, self.log_dir)
            )
        if hosts:
            self.profiles["one agent host"] = top_functions(
                py_spy_stacks(hosts[0], self.profile_s, self.log_dir)
            )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shape", default="square10")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--speed", type=speed_argument, default=math.inf)
    p.add_argument("--agents-per-process", type=int, default=None)
    p.add_argument("--step-timeout", type=float, default=240.0)
    p.add_argument("--profile-s", type=float, default=0.0, help="py-spy for this long (0: no)")
    p.add_argument("--profile-delay-s", type=float, default=30.0, help="after step 0 starts")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    n = len(load_shape(args.shape))
    per_process = args.agents_per_process or default_agents_per_process(n)
    sampler = CpuSampler()
    with tempfile.TemporaryDirectory(prefix="scale-bench-") as tmp:
        watch = StepWatch(sampler, args.profile_s, args.profile_delay_s, Path(tmp))
        thread = threading.Thread(target=sampler.run, daemon=True)
        thread.start()
        t0 = time.monotonic()
        load0 = os.getloadavg()[0]
        report = run_demo(
            DemoOptions(
                shape=args.shape,
                simulator=SimOptions(speed=args.speed, seed=args.seed),
                report=os.path.join(tmp, "report.json"),
                log_dir=os.path.join(tmp, "logs"),
                step_timeout_s=args.step_timeout,
                agents_per_process=per_process,
                record=False,
            ),
            on_step=watch,
            log=lambda line: print(line, file=sys.stderr, flush=True),
        )
        sampler.sample()
        t_end = time.monotonic()
        sampler.stop.set()
        thread.join(5.0)
    wall = t_end - t0
    lateral = [d["lateral_error_mm"] for d in report["dockings"]]
    totals = sampler.totals()
    sim_s = report.get("assembly_sim_time_s")
    asm_wall = report.get("assembly_wall_time_s")
    summary = (
        "| shape | modules | agents/process | success | steps | docks | failures | lateral p50 mm "
        "| p95 mm | max mm | assembly sim s | assembly wall s | rtf | run wall s | simulator CPU "
        "(cores) | agents CPU (cores) | per module (% of a core) |\n"
        "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
        f"| {args.shape} | {n} | {per_process} | {'yes' if report['success'] else 'no'} | "
        f"{report['docking_steps']} | {len(lateral)} | {len(report['failures'])} | "
        f"{percentile(lateral, 50):.2f} | {percentile(lateral, 95):.2f} | {max(lateral, default=math.nan):.2f} | "
        f"{sim_s} | {asm_wall} | {report['simulator'].get('rtf')} | {wall:.0f} | "
        f"{totals['simulator'] / wall:.2f} | {totals['agents'] / wall:.2f} | "
        f"{100 * totals['agents'] / wall / n:.2f} |"
    )
    step_rows = [
        "| step | dockers | wall s | sim s | simulator CPU (cores) | agents CPU (cores) | "
        "agents CPU per docker (% of a core, upper bound) | per docker, CPU s per sim s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    ends = [(start, sim_t) for _, start, _, sim_t in watch.starts[1:]]
    ends.append((t_end, None))  # the report's clock starts elsewhere: no sim span for landing
    for (k, start, dockers, sim0), (end, sim1) in zip(watch.starts, ends, strict=True):
        a, b = sampler.at(start), sampler.at(end)
        span = max(end - start, 1e-9)
        agents_cpu = b["agents"] - a["agents"]
        sim_span = sim1 - sim0 if sim0 is not None and sim1 is not None else None
        per = f"{100 * agents_cpu / span / dockers:.1f}" if dockers else "-"
        per_sim = f"{agents_cpu / sim_span / dockers:.3f}" if dockers and sim_span else "-"
        step_rows.append(
            f"| {k if dockers is not None else 'landing'} | {dockers or '-'} | {span:.0f} | "
            f"{sim_span if sim_span is None else round(sim_span)} | "
            f"{(b['simulator'] - a['simulator']) / span:.2f} | {agents_cpu / span:.2f} | "
            f"{per} | {per_sim} |"
        )
    profile_lines = [
        f"- {who}: " + "; ".join(f"{name} {share:.0%}" for name, share in parts)
        for who, parts in watch.profiles.items()
    ]
    command = f"python3 -m benchmarks.scale --shape {args.shape} --seed {args.seed} --speed {speed_text(args.speed)}"
    if args.profile_s:
        command += f" --profile-s {args.profile_s:g}"
    text = "\n".join(
        [
            "# Scale: the 100-module demo on two cores",
            "",
            f"`{command}` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
            f"{os.cpu_count()} cores; 1-minute load {load0:.1f} at the start, "
            f"{os.getloadavg()[0]:.1f} at the end). Result: {report['message']}",
            "",
            summary,
            "",
            "Per docking step (its window runs from its start to the next step's):",
            "",
            *step_rows,
            "",
            *(
                [
                    "Where the time goes (py-spy, share of samples, as step 0 docks):",
                    "",
                    *profile_lines,
                ]
                if profile_lines
                else []
            ),
            "",
            NOTES_MARKER,
        ]
    )
    text += kept_notes(args.out, NOTES_MARKER)
    print(text)
    args.out.write_text(text)
    return 0 if report["success"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
