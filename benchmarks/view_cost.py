"""What the live view and the recording cost (issue 21): per drawn frame, and the ground
station's CPU with and without them.

1. Per frame: ``FleetScene.world`` (boxes, headings, field-of-view wedges for every module) on a
   Rerun stream to a file, at 9, 41 and 100 modules, unthrottled: microseconds per frame.
2. Ground station: ``modquad-sitl --vehicles N --zenoh`` (no agents) and a ground-station
   process (a ``FleetSession`` on the simulator's GCS port, the MAVLink intake every assembly
   runs) for ``--seconds`` wall seconds, (a) alone, (b) with a ``Recorder`` in the same process,
   (c) with the live view (``start_live_view`` recording too; its relay and web viewer are a
   child process, counted on its own; no browser connected). CPU is the process's user+system
   time over the same wall time, in % of one core.

    python3 -m benchmarks.view_cost [--seconds 10] [--sizes 9 41]

Prints a table and writes benchmarks/results/view_cost.md. The machine is shared (2 cores):
figures are indicative, the simulator runs beside the ground station.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sitl_mock.sim import READY_PREFIX

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "view_cost.md"

GCS_CHILD = r"""
import json, os, sys, time
from pathlib import Path
import psutil
from gcs.fleet import FleetSession
mode, port, endpoint, seconds, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], float(sys.argv[4]), sys.argv[5]
session = FleetSession.open([f"udpin:127.0.0.1:{port}"], None, None)
session.start()
view = None
if mode == "record":
    from gcs.view import Recorder
    view = Recorder(Path(out) / "run.rrd", endpoint)
elif mode == "live":
    from gcs.view import start_live_view
    view = start_live_view(endpoint, recording=Path(out) / "run.rrd")
me = psutil.Process()
time.sleep(2.0)  # connected and drawing before the measured window
t0, c0 = time.monotonic(), me.cpu_times()
child = psutil.Process(view.viewer.pid) if mode == "live" else None
k0 = child.cpu_times() if child else None
time.sleep(seconds)
t1, c1 = time.monotonic(), me.cpu_times()
k1 = child.cpu_times() if child else None
frames = view.status()["frames"] if view else 0
vehicles = len(list(session.fleet))
if view:
    view.close()
session.close()
wall = t1 - t0
result = {"cpu_pct": 100 * ((c1.user - c0.user) + (c1.system - c0.system)) / wall,
          "viewer_pct": 100 * ((k1.user - k0.user) + (k1.system - k0.system)) / wall if child else None,
          "frames_per_s": frames / (wall + 2.0), "vehicles": vehicles}
print("RESULT " + json.dumps(result), flush=True)
"""


def per_frame_us(n: int, frames: int = 200) -> float:
    import rerun as rr

    from gcs.view.scene import FleetScene
    from sitl_mock.bodies import ModulePose, WorldSnapshot

    with tempfile.TemporaryDirectory() as folder:
        stream = rr.RecordingStream("modquad-vi-bench")
        stream.set_sinks(rr.FileSink(str(Path(folder) / "b.rrd")))
        scene = FleetScene(stream, world_hz=0)  # unthrottled
        snaps = []
        for k in range(frames):
            modules = [
                ModulePose(i + 1, i % 7 * 2.0 + k * 0.01, i // 7 * 2.0, 2.0, 0.1 * k)
                for i in range(n)
            ]
            snaps.append(
                WorldSnapshot(t=k * 0.1, modules=modules, structures=[[i + 1] for i in range(n)])
            )
        start = time.perf_counter()
        for snap in snaps:
            scene.world(snap)
        took = time.perf_counter() - start
        stream.flush()
    return took / frames * 1e6


def ground_station_cpu(n: int, mode: str, seconds: float) -> dict:
    from gcs.ports import free_tcp_port, free_udp_block

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    base = free_udp_block(n + 1)
    gcs_port = base + n + 1
    sim = subprocess.Popen(
        [sys.executable, "-m", "sitl_mock.sim", "--vehicles", str(n), "--zenoh", endpoint,
         "--offboard-port-base", str(base), "--gcs-port", str(gcs_port)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        assert sim.stdout is not None
        while not (line := sim.stdout.readline()).startswith(READY_PREFIX) and line:
            pass
        with tempfile.TemporaryDirectory() as folder:
            out = subprocess.run(
                [sys.executable, "-c", GCS_CHILD, mode, str(gcs_port), endpoint, str(seconds), folder],
                cwd=ROOT, capture_output=True, text=True, timeout=seconds + 90,
            )  # fmt: skip
        for line in out.stdout.splitlines():
            if line.startswith("RESULT "):
                return json.loads(line.removeprefix("RESULT "))
        raise RuntimeError(f"ground station child failed: {out.stderr[-2000:]}")
    finally:
        sim.terminate()
        sim.wait(15)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--sizes", type=int, nargs="+", default=[9, 41])
    args = parser.parse_args()
    lines = [
        "# View cost (benchmarks/view_cost.py)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores (shared with other work), "
        f"Python {platform.python_version()}; `python3 -m benchmarks.view_cost --seconds "
        f"{args.seconds:g} --sizes {' '.join(map(str, args.sizes))}`.",
        "",
        "## Per drawn world frame (FleetScene.world to an .rrd file, unthrottled)",
        "",
        "| modules | us per frame | share of one core at 10 frames/s |",
        "|---|---|---|",
    ]
    for n in sorted({*args.sizes, 100}):
        us = per_frame_us(n)
        lines.append(f"| {n} | {us:.0f} | {us * 10 / 1e4:.2f} % |")
        print(lines[-1], flush=True)
    lines += [
        "",
        f"## Ground station CPU over {args.seconds:g} s (simulator beside it, no agents)",
        "",
        "| modules | ground station alone | + recorder | + live view (and recording) | "
        "viewer child (relay + web server) | world frames drawn /s |",
        "|---|---|---|---|---|---|",
    ]
    for n in args.sizes:
        alone = ground_station_cpu(n, "none", args.seconds)
        record = ground_station_cpu(n, "record", args.seconds)
        live = ground_station_cpu(n, "live", args.seconds)
        lines.append(
            f"| {n} | {alone['cpu_pct']:.1f} % | {record['cpu_pct']:.1f} % | "
            f"{live['cpu_pct']:.1f} % | {live['viewer_pct']:.1f} % | {live['frames_per_s']:.1f} |"
        )
        print(lines[-1], flush=True)
    lines += [
        "",
        "CPU in % of one core (user + system time / wall time). The view draws world truth at",
        "most 10 times a wall second (`FleetScene(world_hz=10)`), whatever the simulator sends.",
        "",
    ]
    RESULTS.write_text("\n".join(lines))
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
