"""`modquad-sitl` real-time factor and CPU by fleet size.

Each row starts the simulator as a subprocess (as tests and the demo do) with UDP sockets bound on
every port it sends to (ground-station port(s) and, unless light, the offboard ports), so the
sends are the real thing; the sockets are not read (the kernel drops what overflows, as it would
for a slow client). After a warm-up, the simulator's own stderr report lines give sim time vs
wall time (the achieved real-time factor, RTF) and /proc gives its CPU use.

Two runs per fleet size: `--speed 1` (does it keep real time, and at what CPU cost?) and
`--speed 1000` (as fast as the CPU allows: the headroom). Telemetry is scheduled on wall time,
so at high speed the MAVLink cost per wall second stays the same while physics grows.

    python3 -m benchmarks.sitl [--window 10] [--quick]

Prints a table and writes benchmarks/results/sitl.md (RTF section; other sections of that file,
e.g. camera frames/s, are kept).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from onboard.interfaces.calibration import default_calibration
from onboard.interfaces.faces import MODULE_WIDTH_M
from sitl_mock.autopilot import GCS_LINK_RATES, OFFBOARD_LINK_RATES
from sitl_mock.bodies import ModulePose, WorldSnapshot
from sitl_mock.renderer import Renderer
from sitl_mock.sensor_model import SensorModel
from sitl_mock.sim import READY_PREFIX, SYSIDS_PER_GCS_PORT

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "sitl.md"
SECTION_START = "<!-- sitl-rtf:start -->"
SECTION_END = "<!-- sitl-rtf:end -->"
REPORT = re.compile(r"t=([\d.]+) s wall=([\d.]+) s rtf=")
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


@dataclass
class Row:
    vehicles: int
    light: bool
    speed: float
    rtf: float
    cpu_percent: float
    startup_s: float
    load: float  # 1-minute load average of the machine when the row was measured

    @property
    def mode(self) -> str:
        return "light" if self.light else "full"


def _bind_block(first: int, count: int) -> list[socket.socket] | None:
    sockets = []
    try:
        for port in range(first, first + count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sockets.append(s)
            s.bind(("127.0.0.1", port))
        return sockets
    except OSError:
        for s in sockets:
            s.close()
        return None


def _receivers(vehicles: int, offboard: bool) -> tuple[int, int, list[socket.socket]]:
    """Bind the ports the simulator will send to; returns (offboard base, gcs port, sockets)."""
    gcs_ports = (vehicles - 1) // SYSIDS_PER_GCS_PORT + 1
    need = (vehicles if offboard else 0) + gcs_ports
    for base in range(20000, 60000, 1111):
        sockets = _bind_block(base + 1, need)
        if sockets is not None:
            gcs = base + 1 + (vehicles if offboard else 0)
            return (base if offboard else 0), gcs, sockets
    raise RuntimeError("no free port block")


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # utime + stime


def _reports(path: Path) -> list[tuple[float, float]]:
    return [(float(t), float(w)) for t, w in REPORT.findall(path.read_text())]


def measure(vehicles: int, light: bool, speed: float, window: float) -> Row:
    offboard_base, gcs_port, sockets = _receivers(vehicles, offboard=not light)
    args = [
        sys.executable, "-m", "sitl_mock.sim", "--vehicles", str(vehicles),
        "--offboard-port-base", str(offboard_base), "--gcs-port", str(gcs_port),
        "--speed", str(speed),
    ]  # fmt: skip
    if light:
        args.append("--light")
    with tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False) as log:
        log_path = Path(log.name)
    started = time.monotonic()
    with open(log_path, "w") as stderr:
        process = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=stderr, text=True)
    try:
        assert process.stdout is not None
        line = process.stdout.readline()
        if not line.startswith(READY_PREFIX):
            raise RuntimeError(f"simulator failed: {line!r} {log_path.read_text()[-500:]}")
        startup = time.monotonic() - started
        # Reports come every 5 s of wall time; use the span between the first and the last.
        deadline = time.monotonic() + window + 6.0
        while time.monotonic() < deadline and len(_reports(log_path)) < 1:
            time.sleep(0.2)
        cpu0, wall0 = _cpu_seconds(process.pid), time.monotonic()
        first = _reports(log_path)[-1]
        time.sleep(window)
        while len(_reports(log_path)) < 2 or _reports(log_path)[-1][1] - first[1] < window:
            time.sleep(0.2)
        cpu1, wall1 = _cpu_seconds(process.pid), time.monotonic()
        last = _reports(log_path)[-1]
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        for s in sockets:
            s.close()
        with contextlib.suppress(OSError):
            log_path.unlink()
    rtf = (last[0] - first[0]) / (last[1] - first[1])
    cpu = 100.0 * (cpu1 - cpu0) / (wall1 - wall0)
    return Row(vehicles, light, speed, rtf, cpu, startup, os.getloadavg()[0])


def telemetry_rate(light: bool) -> float:
    """MAVLink messages per second one vehicle sends (default rates; light: GCS link only)."""
    gcs = sum(GCS_LINK_RATES.values())
    return gcs + (0.0 if light else sum(OFFBOARD_LINK_RATES.values()))


def table(rows: list[Row]) -> str:
    lines = [
        "| vehicles | mode | --speed | achieved RTF | CPU (% of one core) "
        "| MAVLink msg/s sent | startup s | machine load |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        rate = telemetry_rate(r.light) * r.vehicles
        lines.append(
            f"| {r.vehicles} | {r.mode} | {r.speed:g} | {r.rtf:.2f} | {r.cpu_percent:.0f} | "
            f"{rate:,.0f} | {r.startup_s:.1f} | {r.load:.1f} |"
        )
    return "\n".join(lines)


def write_results(rows: list[Row], window: float) -> None:
    section = "\n".join(
        [
            "## Real-time factor (`benchmarks/sitl.py`)",
            "",
            f"{platform.python_implementation()} {platform.python_version()}, "
            f"{os.cpu_count()} cores shared with other engineers' work (machine load = 1-minute "
            "load average during the row: above 2 the simulator does not get a whole core, so "
            "CPU % is what it got, not what it wanted); window "
            f"{window:g} s per row after warm-up. Physics 100 Hz "
            "(light: 50 Hz, no wind), autopilot control 50 Hz, telemetry at PX4-like default "
            "rates on both links (light: GCS link only, offboard links off). `--speed 1000` "
            "means as fast as the CPU allows.",
            "",
            table(rows),
        ]
    )
    write_section(SECTION_START, SECTION_END, section)


def write_section(start: str, end: str, body: str) -> None:
    """Replace (or append) one marked section of the results file; others' sections stay."""
    section = f"{start}\n{body}\n{end}"
    text = RESULTS.read_text() if RESULTS.exists() else "# Simulator benchmarks\n"
    if start in text and end in text:
        before, rest = text.split(start, 1)
        after = rest.split(end, 1)[1]
        text = before + section + after
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)


CAMERA_START, CAMERA_END = "<!-- sitl-camera:start -->", "<!-- sitl-camera:end -->"


def camera_scenes() -> dict[str, WorldSnapshot]:
    """Module 1 looks east at the back-face tags of: one module 1 m ahead; a 3x3 block of modules 1.5-2.5 m ahead."""
    viewer = ModulePose(1, 0.0, 0.0, 1.0, 0.0)
    one = [viewer, ModulePose(2, 1.0 + MODULE_WIDTH_M, 0.0, 1.0, 0.0)]
    block = [viewer] + [
        ModulePose(2 + i, 1.5 + 0.5 * (i % 3), 0.5 * (i // 3 - 1), 1.0, 0.0) for i in range(9)
    ]
    return {
        "1 module in view": WorldSnapshot(0.0, one, [[m.id] for m in one]),
        "3x3 block in view": WorldSnapshot(0.0, block, [[m.id] for m in block]),
    }


def camera_rows(frames: int) -> list[tuple[str, float]]:
    """Frames rendered per CPU second (= per core) of module 1's front camera, per scene."""
    renderer = Renderer(default_calibration(), SensorModel(seed=1))
    rows = []
    for name, snapshot in camera_scenes().items():
        renderer.render(snapshot, 1)  # warm-up: tag templates
        cpu = time.process_time()
        for _ in range(frames):
            renderer.render(snapshot, 1)
        rows.append((name, frames / (time.process_time() - cpu)))
    return rows


def write_camera_results(rows: list[tuple[str, float]], frames: int) -> None:
    lines = [
        "## Camera frames rendered per second per core (`benchmarks/sitl.py --camera`)",
        "",
        f"`sitl_mock.renderer.Renderer`, 640x480 grey with sensor noise, {frames} frames per scene,"
        " CPU time of this process (one core). Tag detection speed is in docking_vision.md.",
        "",
        "| scene | frames/s per core |",
        "|---|---:|",
        *(f"| {name} | {rate:,.0f} |" for name, rate in rows),
    ]
    write_section(CAMERA_START, CAMERA_END, "\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--window", type=float, default=10.0, help="seconds measured per row")
    parser.add_argument("--quick", action="store_true", help="only 1 and 41 vehicles")
    parser.add_argument("--camera", action="store_true", help="only the camera rendering rate")
    parser.add_argument("--frames", type=int, default=300, help="camera frames per scene")
    args = parser.parse_args()
    camera = camera_rows(args.frames)
    for name, rate in camera:
        print(f"camera, {name}: {rate:,.0f} frames/s per core", flush=True)
    write_camera_results(camera, args.frames)
    if args.camera:
        print(f"wrote {RESULTS.relative_to(ROOT)}")
        return
    sizes = [1, 41] if args.quick else [1, 9, 41, 100]
    plan = [(n, False, s) for n in sizes for s in (1.0, 1000.0)]
    if not args.quick:
        plan += [(500, True, 1.0), (500, True, 1000.0), (1000, True, 1.0)]
    rows = []
    for vehicles, light, speed in plan:
        row = measure(vehicles, light, speed, args.window)
        summary = f"rtf {row.rtf:.2f} cpu {row.cpu_percent:.0f}%"
        print(f"{vehicles} {row.mode} speed {speed:g}: {summary}", flush=True)
        rows.append(row)
    print(table(rows))
    write_results(rows, args.window)
    print(f"wrote {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
