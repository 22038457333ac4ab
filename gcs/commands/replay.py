"""`modquad-gcs replay RUN [--port N] [--native] [--summary]`: open a run's recording with a
timeline (seek, play at any speed) in Rerun's viewer.

RUN is the recording (`.rrd`) or the run's log folder (its `run.rrd`). By default serves Rerun's
web viewer with the recording on 127.0.0.1 and prints `replay: URL` on stdout (until Ctrl-C);
--native opens the desktop viewer instead; --summary prints each module's track length and the
events recorded, and exits. Exit 0; 2 if RUN holds no recording (one line on stderr).
"""

from __future__ import annotations

import argparse
import os
import subprocess
from typing import Any

from planner.errors import InputError


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="replay a run's recording with a timeline (Rerun's viewer)",
        description="Open the recording of a demo or assembly (the .rrd, or its log folder).",
    )
    parser.add_argument("run", metavar="RUN", help="a recording (.rrd) or a run's log folder")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to serve on (default %(default)s)"
    )
    parser.add_argument(
        "--port", type=int, default=0, help="the viewer's port (default: a free one)"
    )
    parser.add_argument("--native", action="store_true", help="open the desktop viewer instead")
    parser.add_argument("--summary", action="store_true", help="print what it holds and exit")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gcs.ports import free_tcp_port
    from gcs.view.live import VIEWER_ENV, start_viewer, stop_viewer, viewer_binary
    from gcs.view.readback import read_recording, recording_path

    try:
        path = recording_path(args.run)
    except FileNotFoundError as exc:
        raise InputError(str(exc)) from None
    if args.summary:
        record = read_recording(path)
        print(f"{path}: {len(record.tracks)} module tracks")
        for module, track in sorted(record.tracks.items()):
            span = f"{track[0][0]:.1f}-{track[-1][0]:.1f} s" if track else "-"
            print(f"  module {module}: {len(track)} poses, sim time {span}")
        for kind, texts in sorted(record.events.items()):
            print(f"  events/{kind}: {len(texts)}")
        frames = sum(record.camera_frames.values())
        print(f"  camera frames: {frames} ({sum(record.camera_detections.values())} with a tag)")
        return 0
    if args.native:
        command = [viewer_binary(), str(path)]
        return subprocess.call(command, env={**os.environ, **VIEWER_ENV})
    grpc_port = free_tcp_port()
    web_port = args.port or free_tcp_port()
    viewer = start_viewer(args.host, grpc_port, web_port, files=[str(path)])
    relay = f"rerun+http://{args.host}:{grpc_port}/relay"
    print(f"replay: http://{args.host}:{web_port}/?url={relay}", flush=True)
    try:
        viewer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        stop_viewer(viewer)
    return 0
