"""`modquad-gcs demo`: simulator + one agent per vehicle + this ground station, one command.

Starts `modquad-sitl` (N vehicles on free UDP ports, its own Zenoh endpoint on a free TCP port),
one `modquad-agent` per vehicle (simulated camera, latch signal over Zenoh), runs the assembly
in-process with the ground station's runner (gcs/runner.py), writes the report and pictures,
and shuts everything down: each child runs in its
own process group; at the end (also on Ctrl-C, failure or interpreter exit) every group gets
SIGINT, then SIGKILL after a timeout. No process is left behind.

Every MAVLink link the demo owns is signed: with --key FILE that fleet key, else a new key for
this run only, given to the simulator and each agent: written (0600) into a private directory
outside the log directory (`demo_key`), removed at the end of the run.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from gcs.assembly import SILENT_AFTER_S, Assembly, AssemblyOptions
from gcs.ports import free_tcp_port, free_udp_block
from gcs.report import WorldObserver, build_report
from gcs.runner import OBSERVER_SETTLE_S, LinkOptions, RunOutputs, fly, ground_station
from gcs.staging import StagingConfig
from gcs.view import RECORDING_NAME, LiveView, Recorder, start_live_view
from onboard.interfaces.signing import FleetKey, load_key, new_key, write_key
from planner.distance import StepTrade
from planner.plan import DEFAULT_MODULE_WIDTH_M
from planner.shapes import load_shape
from sitl_mock.sim import READY_PREFIX  # the simulator defines its ready line
from sitl_mock.sim import Options as SimOptions

SITL_READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0


# ---------------------------------------------------------------- processes


def simulator_command(options: SimOptions) -> list[str]:
    """The simulator process with these options."""
    return [sys.executable, "-m", "sitl_mock.sim", *options.argv()]


def sitl_command(
    vehicles: int, offboard_base: int, gcs_port: int, zenoh: str, extra: list[str] | None = None
) -> list[str]:
    """The simulator process: vehicle i's offboard link on offboard_base + i (`extra`: more of
    its command line)."""
    options = SimOptions(
        vehicles=vehicles, offboard_port_base=offboard_base, gcs_port=gcs_port, zenoh=zenoh
    )
    return [*simulator_command(options), *(extra or [])]


def agent_command(
    module_id: int,
    offboard_base: int,
    gcs_port: int,
    zenoh: str,
    key: str | None = None,
    last_id: int | None = None,
) -> list[str]:
    """The agent of vehicle `module_id`, on its simulated camera (`key`: its fleet key file);
    with `last_id`, one process hosting the agents module_id..last_id (`--id A-B`)."""
    ids = str(module_id) if last_id in (None, module_id) else f"{module_id}-{last_id}"
    return [
        *(sys.executable, "-m", "onboard.agent", "--id", ids),
        *("--autopilot", f"udpin://127.0.0.1:{offboard_base + module_id}"),
        *("--gcs", f"udpout:127.0.0.1:{gcs_port}", "--camera", "sim", "--zenoh", zenoh),
        *(("--key", key) if key else ()),
    ]


# The agents yield the CPU to the simulator: a starved simulator applies commands and
# publishes the world in bursts (frames 0.1-0.4 s apart in hourglass41's step 1: latency real
# autopilots do not have), while a starved agent only sees fewer frames, which its docking
# loop measures and allows for (onboard/docking.py).
AGENT_NICENESS = 5
GROUP_AGENTS_ABOVE = 16  # vehicles; one process per agent up to here
DEFAULT_AGENTS_PER_PROCESS = 8


def default_agents_per_process(n: int) -> int:
    """One process per agent for small fleets (as on real vehicles); grouped above
    GROUP_AGENTS_ABOVE, where one process each costs more than two cores have
    (benchmarks/results/agent_cpu.md)."""
    return 1 if n <= GROUP_AGENTS_ABOVE else DEFAULT_AGENTS_PER_PROCESS


def agent_groups(n: int, per_process: int) -> list[tuple[int, int]]:
    """Vehicles 1..n cut into (first, last) id ranges of at most `per_process` agents."""
    per_process = max(1, per_process)
    return [(first, min(n, first + per_process - 1)) for first in range(1, n + 1, per_process)]


RUN_KEY_PREFIX = "modquad-key-"


def run_key_parent() -> str:
    """Where a run's private key directory goes: $XDG_RUNTIME_DIR (per user, 0700, in memory,
    emptied at logout) if usable, else the system's temporary directory."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isdir(runtime) and os.access(runtime, os.W_OK | os.X_OK):
        return runtime
    return tempfile.gettempdir()


@contextlib.contextmanager
def demo_key(path: str | None) -> Iterator[FleetKey]:
    """The fleet key at `path`, else a new one for this run only: 0600 in a private (0700)
    directory of its own under run_key_parent(), never in a log folder (where it would sit
    beside a tlog to replay), removed with its directory when the run ends."""
    if path:
        yield load_key(path)
        return
    with tempfile.TemporaryDirectory(prefix=RUN_KEY_PREFIX, dir=run_key_parent()) as private:
        key = new_key()
        yield FleetKey(key.secret, write_key(key, Path(private) / "fleet.key"))


@dataclass
class Child:
    name: str
    process: subprocess.Popen[bytes]
    log_path: Path
    command: list[str] = field(default_factory=list)
    nicer_by: int = 0


@dataclass
class Processes:
    """Children in their own process groups; stop() ends them all (idempotent)."""

    log_dir: Path
    children: list[Child] = field(default_factory=list)

    def __post_init__(self) -> None:
        atexit.register(self.stop)

    def start(
        self, name: str, command: list[str], stdout: int | None = None, nicer_by: int = 0
    ) -> Child:
        """`nicer_by`: run the child at that much lower CPU priority (set before it starts any
        thread, so its threads and children inherit it)."""
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "wb") as log:
            process = subprocess.Popen(
                command,
                stdout=stdout if stdout is not None else log,
                stderr=log,
                start_new_session=True,  # its own process group: signals reach its children
            )
        if nicer_by:
            with contextlib.suppress(OSError):  # gone already, or not allowed: run it as is
                own = os.getpriority(os.PRIO_PROCESS, 0)
                os.setpriority(os.PRIO_PROCESS, process.pid, min(19, own + nicer_by))
        child = Child(name, process, log_path, list(command), nicer_by)
        self.children.append(child)
        with open(self.log_dir / "pids", "a", encoding="utf-8") as pids:  # for whoever checks
            pids.write(f"{process.pid} {name}\n")
        return child

    def kill(self, child: Child) -> None:
        """Kill one child at once (a fault injected by a test)."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.process.pid, signal.SIGKILL)
        child.process.wait(STOP_TIMEOUT_S)

    def restart(self, child: Child) -> Child:
        """Start a dead child again with the same command line (a crash then its watchdog's
        restart, as a test injects it); its log goes to `<name>-restart<k>.log`."""
        k = sum(c.name.startswith(f"{child.name}-restart") for c in self.children) + 1
        return self.start(f"{child.name}-restart{k}", child.command, nicer_by=child.nicer_by)

    def stop(self) -> None:
        alive = [c for c in self.children if c.process.poll() is None]
        for child in alive:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.process.pid, signal.SIGINT)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for child in alive:
            try:
                child.process.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.process.pid, signal.SIGKILL)
                child.process.wait(STOP_TIMEOUT_S)
        for child in self.children:
            # A group may outlive its leader (grandchildren): make sure it is gone.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(child.process.pid, signal.SIGKILL)
            if child.process.stdout is not None:
                child.process.stdout.close()


def wait_for_line(
    process: subprocess.Popen, prefix: str, timeout: float, name: str, log_path: Path | None = None
) -> str:
    """The first line `process` writes to its stdout (a pipe) that starts with `prefix`:
    RuntimeError if it exits first (quoting the end of its log at `log_path`), TimeoutError if
    none comes within `timeout` seconds."""
    assert process.stdout is not None, f"{name}: stdout is not a pipe"
    fd = process.stdout.fileno()
    deadline = time.monotonic() + timeout
    buffer = b""
    while time.monotonic() < deadline:
        if process.poll() is not None:
            log = ""
            if log_path is not None:
                log = ": " + log_path.read_text(errors="replace").strip()[-300:]
            raise RuntimeError(f"{name} exited with {process.returncode} before ready{log}")
        readable, _, _ = select.select([fd], [], [], 0.1)
        if not readable:
            continue
        buffer += os.read(fd, 4096)
        for line in buffer.decode(errors="replace").splitlines():
            if line.startswith(prefix):
                return line
    raise TimeoutError(f"{name} not ready within {timeout:g} s")


def wait_for_sitl_ready(child: Child, timeout: float) -> str:
    """The simulator's ready line (sitl_mock/sim.py READY_PREFIX), once it prints it."""
    return wait_for_line(child.process, READY_PREFIX, timeout, "modquad-sitl", child.log_path)


# ---------------------------------------------------------------- the demo


@dataclass
class DemoOptions:
    shape: str = "square3"
    algorithm: str = "steps"
    trade: StepTrade | None = None  # distance: the planner's step budget (default: its own)
    spares: int = 0
    # The simulated world (pace, seed, GPS error, wind) as the simulator takes it; the demo
    # sets the fleet's size, ports, Zenoh endpoint, key and (distance) start layout.
    simulator: SimOptions = field(default_factory=SimOptions)
    report: str | None = "report.json"
    plot: str | None = None
    connections_plot: str | None = None
    events: str | None = None
    tlog: str | None = None
    step_timeout_s: float = 240.0
    # Silence that fails an agent's module; above an agent's restart time (~5-10 s on two busy
    # cores), a killed agent that is started again rejoins instead (gcs/recovery.py).
    silent_after_s: float = SILENT_AFTER_S
    log_dir: str | None = None
    reconfigure_to: str | None = None  # then reconfigure the assembled structure into this
    key: str | None = None  # fleet key file; None: a temporary key for this run
    # Agents hosted per process (`modquad-agent --id A-B`): 1 = one process per agent, as on
    # real vehicles; more fits a big simulated fleet on a small machine (docs/ARCHITECTURE.md).
    agents_per_process: int = 1
    view: bool = False  # serve the live view in the browser
    # Record the run (run.rrd in the log folder) for `modquad-gcs replay`. The suite's docking
    # flights turn it off: on two cores the recording and the agents' camera frames it asks
    # for cost the docking agents frames (hourglass41 and square3 failed docks with it on).
    record: bool = True
    progress: bool = False  # the assembly's progress on stderr (a table, or plain lines)


def start_layout(algorithm: str, config: StagingConfig, simulator: SimOptions) -> SimOptions:
    """The simulator's start layout: a distance plan is about flying from where the modules
    start, so they start scattered (seeded), far enough apart to be staged where they are
    (gcs/staging.py `starts_staging`: a pitch, plus GPS error); else as `simulator` has it
    (the default 2 m grid)."""
    if algorithm != "distance":
        return simulator
    spacing = config.pitch_m(DEFAULT_MODULE_WIDTH_M) + 2 * config.gps_sigma_m
    return replace(simulator, layout="random", spacing=round(spacing, 2))


@dataclass
class DemoRun:
    """What a running demo exposes (to hooks and tests)."""

    processes: Processes
    agents: dict[int, Child]  # vehicle id -> the process hosting its agent (shared when grouped)
    sitl: Child
    assembly: Assembly | None = None


def _start_agents(
    processes: Processes,
    n: int,
    per_process: int,
    base: int,
    gcs_port: int,
    zenoh: str,
    key_file: str,
) -> dict[int, Child]:
    agents: dict[int, Child] = {}
    for first, last in agent_groups(n, per_process):
        name = f"agent{first}" if first == last else f"agents{first}-{last}"
        child = processes.start(
            name,
            agent_command(first, base, gcs_port, zenoh, key_file, last),
            nicer_by=AGENT_NICENESS,
        )
        agents.update(dict.fromkeys(range(first, last + 1), child))
    return agents


def run_demo(
    options: DemoOptions,
    on_step: Callable[[DemoRun, int], None] | None = None,
    log: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True),
    fleet_port: Callable[[int], int] | None = None,
) -> dict[str, Any]:
    """Run the whole demo; returns the report (also written to options.report). `on_step` is
    called as each step starts; `fleet_port`: where the simulator and agents send, given the
    ground station's port (default: there; tests and benchmarks put a fault proxy between,
    tests/support/fault_proxy.py)."""
    shape = load_shape(options.shape)
    n = len(shape) + options.spares
    log_dir = Path(options.log_dir or tempfile.mkdtemp(prefix="modquad-demo-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    processes = Processes(log_dir)
    started = time.monotonic()
    observer: WorldObserver | None = None
    view: Recorder | LiveView | None = None
    with (
        demo_key(options.key) as key,  # removed after the processes that read it are stopped
        ground_station(
            LinkOptions(("udpin:127.0.0.1:0",), str(key.path), options.tlog, options.events)
        ) as (session, agent_link),
    ):
        key_file = str(key.path)
        try:
            gcs_port = session.hub.links[0].address[1]
            if fleet_port is not None:
                gcs_port = fleet_port(gcs_port)
            base = free_udp_block(n)
            zenoh = f"tcp/127.0.0.1:{free_tcp_port()}"
            session.start()
            world = options.simulator
            config = StagingConfig(gps_sigma_m=max(world.gps_noise, 0.3))
            simulator = replace(
                start_layout(options.algorithm, config, world),
                vehicles=n,
                offboard_port_base=base,
                gcs_port=gcs_port,
                zenoh=zenoh,
                key=key_file,
            )
            sitl = processes.start("sitl", simulator_command(simulator), stdout=subprocess.PIPE)
            wait_for_sitl_ready(sitl, SITL_READY_TIMEOUT_S)
            log(f"modquad-gcs demo: simulator up ({n} vehicles, zenoh {zenoh}, logs in {log_dir})")
            observer = WorldObserver(zenoh)
            agents = _start_agents(
                processes, n, options.agents_per_process, base, gcs_port, zenoh, key_file
            )
            run = DemoRun(processes, agents, sitl)
            assembly = Assembly(
                session,
                agent_link,
                AssemblyOptions(
                    shape=shape,
                    algorithm=options.algorithm,
                    trade=options.trade,
                    spares=options.spares,
                    config=config,
                    step_timeout_s=options.step_timeout_s,  # on the vehicle clock
                    # 41 agents importing OpenCV, MAVSDK and Zenoh on two busy cores take a while.
                    wait_timeout_s=60.0 + 4.0 * n,
                    silent_after_s=options.silent_after_s,
                ),
                session.events,
            )
            run.assembly = assembly
            recording = log_dir / RECORDING_NAME if options.record else None
            if options.view:
                view = start_live_view(zenoh, recording=recording)
                log(f"modquad-gcs demo: live view at {view.url}")
            elif recording is not None:
                view = Recorder(recording, zenoh)
            if view is not None:
                view.watch_assembly(assembly)
            if recording is not None:
                log(f"modquad-gcs demo: recording {recording} (modquad-gcs replay {log_dir})")

            def step_started(k: int) -> None:
                if on_step is not None:
                    on_step(run, k)

            assembly.on_step = step_started
            # The assembly's time starts with its first step flying, not with the agents still
            # connecting to their vehicles: that is wall time, which --speed multiplies.
            assembly.on_step_running = lambda k: observer.mark_assembly_start()
            outputs = RunOutputs(
                shape_name=options.shape,
                report=options.report,
                plot=options.plot,
                plot_title=options.shape,
                connections_plot=options.connections_plot,
            )

            def then(assembly: Assembly, report: dict[str, Any]) -> None:
                state = assembly.state
                outcome = "SUCCESS" if report["success"] else "FAILED"
                log(f"modquad-gcs demo: {outcome}: {state.message}")
                if options.reconfigure_to and report["success"]:
                    report["reconfiguration"] = _reconfigure(
                        assembly, options.reconfigure_to, observer, started
                    )
                    log(
                        f"modquad-gcs demo: reconfiguration: {report['reconfiguration']['message']}"
                    )

            _state, report = fly(
                assembly, outputs, started, observer, show_progress=options.progress, then=then
            )
            return report
        finally:
            if view is not None:
                view.close()
            if observer is not None:
                observer.close()
            processes.stop()


def _reconfigure(
    assembly: Assembly, target: str, observer: WorldObserver | None, started: float
) -> dict[str, Any]:
    """Reconfigure what `assembly` built into `target`; its report."""
    from gcs.reconfiguration import reconfigure_assembled

    flown = observer.flown_m() if observer is not None else None
    again = reconfigure_assembled(assembly, load_shape(target))
    time.sleep(OBSERVER_SETTLE_S)
    wall = time.monotonic() - started
    return build_report(again, target, observer, wall, flown_before=flown)
