"""CPU cost of idle and hovering agents and of the simulator, for N vehicles.

    python3 -m benchmarks.agent_cpu [--vehicles 9 41] [--window 10] [--states idle hover]
                                    [--profile] [--agents-per-process K]

Starts `modquad-sitl` (N vehicles, Zenoh world truth) and N `modquad-agent`s as the demo does
(simulated camera, latch signal and state publishing over Zenoh), each agent with its own
test ground station (tests/support/agents.py) on its own UDP port. States:

- idle: agents up, autopilot connected, no mission (what every agent does while the fleet is
  discovered and missions are uploaded);
- hover: mission [TAKEOFF 2 m, HOLD (barrier)] started: every agent in the air, WAITING at its
  barrier, streaming its hover setpoint at 20 Hz (what most agents do during an assembly).

CPU = (utime + stime) from /proc/<pid>/stat over `--window` wall seconds, in CPU seconds per
second (1.0 = one core busy); the simulator's real-time factor from its stderr report. With
--profile, py-spy (`pip install py-spy`, only for this) samples one agent and the simulator and
the table shows where their time goes (share of samples inside each part).

Prints a table and writes benchmarks/results/agent_cpu.md (text after the NOTES marker in that
file is kept: the before/after history).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from gcs.demo import Processes, sitl_command
from onboard.interfaces.phases import AgentStatus, Hold, Takeoff
from tests.support.agents import AgentHarness
from tests.support.ports import free_tcp_port, free_udp_block
from tests.support.sitl import start_sitl

ROOT = Path(__file__).resolve().parents[1]

RESULTS = ROOT / "benchmarks" / "results" / "agent_cpu.md"
NOTES_MARKER = "<!-- NOTES: kept by benchmarks/agent_cpu.py -->"
CLK_TCK = os.sysconf("SC_CLK_TCK")
UP_TIMEOUT_S = 180.0

# What a py-spy sample's stack ("function (path:line)" frames) is charged to: the outermost
# frame of a specific part, else the innermost frame of a generic one (loop, library).
AGENT_PARTS: list[tuple[str, str]] = [
    ("Zenoh callbacks (world, latch)", r"_on_sample"),
    ("docking loop / camera", r"_do_dock|sitl_mock/camera\.py|onboard/vision\.py"),
    (
        "setpoint stream (offboard)",
        r"(_stream|_send_setpoint|_keep_offboard) \(onboard/autopilot|offboard/offboard\.py",
    ),
    (
        "telemetry callbacks (MAVSDK -> asyncio)",
        r"telemetry/telemetry\.py|_follow \(|_on_(position|heading|in_air|mode) \(",
    ),
    ("ground-station link (poll, send)", r"gcs_link\.py|gcs_loop"),
    ("reports (heartbeat, progress, Zenoh state)", r"report_loop|state_publisher\.py"),
    ("failsafe", r"failsafe\.py"),
]
AGENT_GENERIC: list[tuple[str, str]] = [
    ("MAVSDK (other calls)", r"mavsdk/"),
    ("asyncio loop (select, scheduling)", r"asyncio/|selectors\.py"),
    ("Zenoh callback threads (native part)", r"pyo3-closure"),
]
SIM_PARTS: list[tuple[str, str]] = [
    ("physics (World.step)", r"_step_physics"),
    ("autopilot control (update)", r"Simulator\._control"),
    ("telemetry streams (build, pack, send)", r"_run_telemetry"),
    ("incoming MAVLink (parse, handle)", r"_poll_sockets"),
    ("Zenoh world publishing (snapshot, latches)", r"world_publisher\.py"),
]
SIM_GENERIC: list[tuple[str, str]] = [("select / main loop", r"select|sim\.py")]


@dataclass
class Sample:
    cpu_s: float
    wall_s: float


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all its threads), in seconds."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def thread_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """CPU seconds of each thread of `pid`: {tid: (thread name, seconds)}."""
    threads = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError, ValueError):
            text = (task / "stat").read_text()
            name = text[text.index("(") + 1 : text.rindex(")")]
            fields = text[text.rindex(")") + 2 :].split()
            threads[int(task.name)] = (name, (int(fields[11]) + int(fields[12])) / CLK_TCK)
    return threads


def by_thread_name(pid: int, window_s: float) -> dict[str, float]:
    """CPU seconds per second per thread name (threads of one name summed) over `window_s`."""
    before, t0 = thread_cpu(pid), time.monotonic()
    time.sleep(window_s)  # a measuring window
    after, t1 = thread_cpu(pid), time.monotonic()
    totals: collections.Counter[str] = collections.Counter()
    for tid, (name, seconds) in after.items():
        group = _thread_group(pid, tid, name)
        totals[group] += (seconds - before.get(tid, (name, 0.0))[1]) / (t1 - t0)
    return dict(totals)


def _thread_group(pid: int, tid: int, name: str) -> str:
    if tid == pid:
        return "main thread (Python)"
    if name.startswith("python"):  # threads inherit the process name
        return "other threads (MAVSDK C++, executor, Zenoh callbacks)"
    # Zenoh's tokio workers are "rx-0", "tx-1", "net-2", "acc-0", "app-3"...: one group each kind
    return "zenoh " + (re.sub(r"[-_]?\d+$", "", name) or name)


def measure(pids: list[int], window_s: float) -> dict[int, float]:
    """CPU seconds per wall second of each pid over `window_s`."""
    t0, c0 = time.monotonic(), {p: cpu_seconds(p) for p in pids}
    time.sleep(window_s)  # a measuring window, not a wait for a condition
    t1, c1 = time.monotonic(), {p: cpu_seconds(p) for p in pids}
    return {p: (c1[p] - c0[p]) / (t1 - t0) for p in pids}


def latest_rtf(stderr_log: Path) -> float:
    matches = re.findall(r"rtf=([0-9.]+)", stderr_log.read_text(errors="replace"))
    return float(matches[-1]) if matches else float("nan")


@dataclass
class Fleet:
    processes: Processes
    sitl_pid: int
    sitl_log: Path
    agent_pids: list[int]  # one per agent process
    harnesses: list[AgentHarness]


def _agent_processes(
    processes: Processes,
    ids: list[int],
    harnesses: dict[int, AgentHarness],
    base: int,
    zenoh: str,
    per_process: int,
) -> list[int]:
    pids = []
    for k in range(0, len(ids), per_process):
        group = ids[k : k + per_process]
        if per_process == 1:
            i = group[0]
            command = [
                *(sys.executable, "-m", "onboard.agent", "--id", str(i)),
                *("--autopilot", f"udpin://127.0.0.1:{base + i}"),
                *("--gcs", harnesses[i].url, "--camera", "sim", "--zenoh", zenoh),
            ]
        else:
            command = [
                *(sys.executable, "-m", "onboard.agent", "--id", f"{group[0]}-{group[-1]}"),
                *("--autopilot", f"udpin://127.0.0.1:{base + group[0]}"),
                *("--gcs", ",".join(harnesses[i].url for i in group)),
                *("--camera", "sim", "--zenoh", zenoh),
            ]
        pids.append(processes.start(f"agents{group[0]}", command).process.pid)
    return pids


@contextlib.contextmanager
def fleet(n: int, per_process: int, log_dir: Path) -> Iterator[Fleet]:
    log_dir.mkdir(parents=True, exist_ok=True)
    processes = Processes(log_dir)
    harnesses = {i: AgentHarness(i) for i in range(1, n + 1)}
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the vehicles' GCS link lands here
    sink.bind(("127.0.0.1", 0))
    try:
        base = free_udp_block(n)
        zenoh = f"tcp/127.0.0.1:{free_tcp_port()}"
        sitl = start_sitl(processes, sitl_command(n, base, sink.getsockname()[1], zenoh))
        pids = _agent_processes(processes, list(harnesses), harnesses, base, zenoh, per_process)
        yield Fleet(processes, sitl.process.pid, sitl.log_path, pids, list(harnesses.values()))
    finally:
        processes.stop()
        for h in harnesses.values():
            h.close()
        sink.close()


def wait_all(
    harnesses: list[AgentHarness], what: str, check: Callable[[AgentHarness], bool]
) -> None:
    deadline = time.monotonic() + UP_TIMEOUT_S
    pending = list(harnesses)
    while pending:
        if time.monotonic() > deadline:
            raise TimeoutError(f"{len(pending)} agents not {what} within {UP_TIMEOUT_S:g} s")
        pending = [h for h in pending if not check(h)]


def _connected(h: AgentHarness) -> bool:
    return h.wait_text("autopilot connected", 0.05) is not None


def _waiting_at_1(h: AgentHarness) -> bool:
    return h.wait_status(AgentStatus.WAITING, 1, 0.05) is not None


def to_hover(harnesses: list[AgentHarness]) -> None:
    for h in harnesses:
        if h.upload([Takeoff(altitude_m=2.0), Hold()], timeout=10.0) != 0:
            raise RuntimeError(f"agent {h.agent_id}: mission refused")
        if h.start(0, timeout=6.0) != 0:
            raise RuntimeError(f"agent {h.agent_id}: start refused")
    wait_all(harnesses, "hovering at their barrier", _waiting_at_1)


def py_spy_parts(
    pid: int,
    seconds: float,
    parts: list[tuple[str, str]],
    generic: list[tuple[str, str]],
    log_dir: Path,
) -> dict[str, float]:
    """Share of py-spy samples (all Python threads; time in C calls counts to the Python caller) charged to each part."""
    counts: collections.Counter[str] = collections.Counter()
    total = 0
    for stack, count in py_spy_stacks(pid, seconds, log_dir):
        total += count
        counts[_part_of(stack, parts, generic)] += count
    return {name: counts[name] / total for name in counts} if total else {}


def py_spy_stacks(pid: int, seconds: float, log_dir: Path) -> list[tuple[str, int]]:
    """py-spy's samples of `pid` over `seconds`: (stack, root first, ";"-joined; count); none
    without py-spy."""
    if shutil.which("py-spy") is None:
        return []
    out = log_dir / f"spy-{pid}.txt"
    subprocess.run(
        ["py-spy", "record", "--pid", str(pid), "--duration", str(int(seconds)), "--rate", "100",
         "--format", "raw", "--threads", "--nonblocking", "--output", str(out)],
        check=False, capture_output=True, timeout=seconds + 60,
    )  # fmt: skip
    if not out.exists():
        return []
    stacks = []
    for line in out.read_text(errors="replace").splitlines():
        stack, _, count_text = line.rpartition(" ")
        if count_text.isdigit():
            stacks.append((stack, int(count_text)))
    return stacks


WAITING = re.compile(r"\.select \(selectors\.py|\.poll \(selectors\.py|Event\.wait|Condition\.wait")


def _part_of(stack: str, parts: list[tuple[str, str]], generic: list[tuple[str, str]]) -> str:
    frames = stack.split(";")  # py-spy writes the root first
    if frames and WAITING.search(frames[-1]):
        return "waiting (select, events)"  # py-spy without --native can count a wait as busy
    for frame in frames:
        for name, pattern in parts:
            if re.search(pattern, frame):
                return name
    for frame in reversed(frames):
        for name, pattern in generic:
            if re.search(pattern, frame):
                return name
    return "other"


@dataclass
class Row:
    n: int
    per_process: int
    state: str
    sim_cpu: float
    agent_cpu: list[float]  # per agent process
    rtf: float
    load: float

    def cells(self) -> str:
        sizes = [min(self.per_process, self.n - k) for k in range(0, self.n, self.per_process)]
        per_agent = [c / size for c, size in zip(self.agent_cpu, sizes, strict=True)]
        total = self.sim_cpu + sum(self.agent_cpu)
        return (
            f"| {self.n} | {self.per_process} | {self.state} | {self.sim_cpu:.3f} | "
            f"{statistics.median(per_agent):.3f} | {max(per_agent):.3f} | {sum(self.agent_cpu):.2f} | "
            f"{total:.2f} | {self.rtf:.2f} | {self.load:.1f} |"
        )


HEADER = (
    "| N | agents/process | state | simulator CPU | agent CPU median | agent CPU max | "
    "all agents | total | sim RTF | load |\n|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|"
)


def run_n(
    n: int, per_process: int, args: argparse.Namespace, log_dir: Path
) -> tuple[list[Row], list[str]]:
    rows: list[Row] = []
    profiles: list[str] = []
    with fleet(n, per_process, log_dir / f"n{n}-k{per_process}") as f:
        wait_all(f.harnesses, "connected to their autopilot", _connected)
        for state in args.states:
            if state == "hover":
                to_hover(f.harnesses)
            time.sleep(2.0)  # let start-up transients (imports, first frames) pass
            cpu = measure([f.sitl_pid, *f.agent_pids], args.window)
            rows.append(
                Row(n, per_process, state, cpu[f.sitl_pid],
                    [cpu[p] for p in f.agent_pids], latest_rtf(f.sitl_log), os.getloadavg()[0])
            )  # fmt: skip
            print(rows[-1].cells(), flush=True)
            for who, pid in (("agent process", f.agent_pids[0]), ("simulator", f.sitl_pid)):
                threads = by_thread_name(pid, args.window)
                text = ", ".join(
                    f"{name} {cpu:.3f}"
                    for name, cpu in sorted(threads.items(), key=lambda kv: -kv[1])
                    if cpu >= 0.001
                )
                profiles.append(f"- N={n}, K={per_process}, {state}, {who}, CPU by thread: {text}")
                print(profiles[-1], flush=True)
            if args.profile:
                for who, pid, parts, generic in (
                    ("agent process", f.agent_pids[0], AGENT_PARTS, AGENT_GENERIC),
                    ("simulator", f.sitl_pid, SIM_PARTS, SIM_GENERIC),
                ):
                    shares = py_spy_parts(pid, args.window, parts, generic, log_dir)
                    text = ", ".join(
                        f"{name} {share:.0%}"
                        for name, share in sorted(shares.items(), key=lambda kv: -kv[1])
                    )
                    profiles.append(
                        f"- N={n}, K={per_process}, {state}, {who}, py-spy: "
                        + (text or "py-spy not available")
                    )
                    print(profiles[-1], flush=True)
    return rows, profiles


def write_results(args: argparse.Namespace, rows: list[Row], profiles: list[str]) -> str:
    notes = ""
    if RESULTS.exists() and NOTES_MARKER in RESULTS.read_text():
        notes = RESULTS.read_text().split(NOTES_MARKER, 1)[1]
    command = (
        f"python3 -m benchmarks.agent_cpu --vehicles {' '.join(map(str, args.vehicles))} "
        f"--window {args.window:g} --states {' '.join(args.states)}"
        + (" --profile" if args.profile else "")
        + f" --agents-per-process {' '.join(map(str, args.agents_per_process))}"
    )
    text = "\n".join(
        [
            "# Agent and simulator CPU (idle and hovering fleets)",
            "",
            f"`{command}` on the shared 2-core machine ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())};"
            " load average = 1-minute load when the row was measured: other engineers' work runs"
            " too). CPU in CPU seconds per wall second (1.0 = one core); agent columns are per"
            " agent (a process hosting K agents counts 1/K of its CPU to each); total ="
            " simulator + all agents. sim RTF = the simulator's achieved real-time factor (target 1).",
            "",
            HEADER,
            *(r.cells() for r in rows),
            "",
            *(
                [
                    "Where the time goes (py-spy, share of samples of all threads):",
                    "",
                    *profiles,
                    "",
                ]
                if profiles
                else []
            ),
            NOTES_MARKER + notes.rstrip("\n") if notes else NOTES_MARKER,
            "",
        ]
    )
    RESULTS.write_text(text)
    return text


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, nargs="+", default=[9, 41])
    p.add_argument("--window", type=float, default=10.0)
    p.add_argument("--states", nargs="+", choices=("idle", "hover"), default=["idle", "hover"])
    p.add_argument("--profile", action="store_true", help="py-spy one agent and the simulator")
    p.add_argument(
        "--agents-per-process",
        type=int,
        nargs="+",
        default=[1],
        help="agents hosted per modquad-agent process (`--id A-B`); several values: each",
    )
    p.add_argument("--no-write", action="store_true", help="print only")
    args = p.parse_args()
    rows: list[Row] = []
    profiles: list[str] = []
    with tempfile.TemporaryDirectory(prefix="agent-cpu-") as tmp:
        for per_process in args.agents_per_process:
            for n in args.vehicles:
                if per_process > 1 and n <= per_process:
                    continue  # one process for all: shown by the larger fleet
                r, pr = run_n(n, per_process, args, Path(tmp))
                rows += r
                profiles += pr
    if not args.no_write:
        print(write_results(args, rows, profiles))
    return 0


if __name__ == "__main__":
    sys.exit(main())
