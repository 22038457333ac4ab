"""The live view and the recorder: both are a ``FleetScene`` fed by a ``ZenohFeed``; the live view
sends it to a Rerun relay and web viewer (``rerun --serve-web``, a child process bundled in the
``rerun-sdk`` wheel: nothing is fetched from the internet) and serves the companion page; the
recorder writes it to an ``.rrd`` file. One stream can do both (``start_live_view(...,
recording=PATH)``), so a run with ``--view`` costs one scene, not two.

Entry points for the demo and the assembly (``--view``):

    view = start_live_view(zenoh_endpoint, plan=plan, recording=log_dir / "run.rrd")
    print(view.url)                 # the companion page (viewer + status table)
    view.watch_assembly(assembly)   # optional: the current step with done/total
    ...
    view.close()

    recorder = Recorder(log_dir / "run.rrd", zenoh_endpoint, plan=plan)   # no page
    ...
    recorder.close()
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb

from gcs.ports import free_tcp_port
from gcs.view.feed import ZenohFeed
from gcs.view.panel import StatusPanel
from gcs.view.scene import DEFAULT_HFOV_DEG, FleetScene

APPLICATION_ID = "modquad-vi"
RECORDING_NAME = "run.rrd"  # the recording's file name in a run's log folder
VIEWER_READY_TIMEOUT_S = 20.0
ASSEMBLY_POLL_HZ = 4.0
# Rerun's viewer binary sends anonymous usage data unless its user config opts out; it never
# does when CI is set (re_analytics' pipeline: "Analytics disabled on CI"). A ground station
# sends nothing, so its viewer child always runs with CI set.
VIEWER_ENV = {"CI": "1"}


def blueprint() -> rrb.Blueprint:
    """The layout: the 3D world left; status, step, events and cameras right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="fleet"),
            rrb.Vertical(
                rrb.TextDocumentView(origin="assembly/step", name="step"),
                rrb.TextDocumentView(origin="fleet/status", name="vehicles"),
                rrb.TextLogView(origin="events", name="events"),
                rrb.Spatial2DView(origin="cameras", name="cameras"),
                row_shares=[1, 4, 3, 3],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _load_plan(plan: Any) -> Any:
    if plan is None or not isinstance(plan, str | Path):
        return plan
    from planner.plan import load_plan

    return load_plan(str(plan))


class _ViewBase:
    def __init__(self, endpoint: str, plan: Any, world_hz: float, recording: Any) -> None:
        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=None)
        self.recording_path = None if recording is None else Path(recording)
        self.scene = FleetScene(self.stream, plan=_load_plan(plan), world_hz=world_hz)
        self.feed: ZenohFeed | None = None
        self.endpoint = endpoint
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def _attach(self, sinks: list[Any]) -> None:
        self.stream.set_sinks(*sinks, default_blueprint=blueprint())
        self.feed = ZenohFeed(self.endpoint, self.scene)
        self.scene.hfov = math.radians(self.feed.query_hfov() or DEFAULT_HFOV_DEG)

    def watch_assembly(self, assembly: Any) -> None:
        """Show ``assembly.state``'s current step (done/total) until ``close()``."""

        def run() -> None:
            while not self._stop.wait(1.0 / ASSEMBLY_POLL_HZ):
                if self.scene.plan is None and assembly.state.plan is not None:
                    self.scene.set_plan(assembly.state.plan)
                steps = assembly.state.steps
                if steps:
                    record = steps[-1]
                    self.scene.assembly_step(record.step, record.done, record.total)

        thread = threading.Thread(target=run, name="view-assembly", daemon=True)
        thread.start()
        self._threads.append(thread)

    def status(self) -> dict[str, Any]:
        return self.scene.snapshot()

    def _close_feed(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        if self.feed is not None:
            self.feed.close()
            self.feed = None
        with contextlib.suppress(Exception):
            self.stream.flush(timeout_sec=5.0)
        with contextlib.suppress(Exception):
            self.stream.disconnect()

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._close_feed()


class Recorder(_ViewBase):
    """Records the fleet at ``endpoint`` into ``path`` (``.rrd``) until ``close()``."""

    def __init__(
        self, path: str | Path, endpoint: str, *, plan: Any = None, world_hz: float = 10.0
    ) -> None:
        super().__init__(endpoint, plan, world_hz, path)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._attach([rr.FileSink(str(path))])


class LiveView(_ViewBase):
    """A live page for the fleet at ``endpoint``; ``url`` is the companion page, ``viewer_url``
    Rerun's web viewer alone. Also records when given ``recording``."""

    def __init__(
        self,
        endpoint: str,
        *,
        plan: Any = None,
        host: str = "127.0.0.1",
        port: int = 0,
        recording: str | Path | None = None,
        world_hz: float = 10.0,
    ) -> None:
        super().__init__(endpoint, plan, world_hz, recording)
        self.viewer: subprocess.Popen[bytes] | None = None
        self.panel: StatusPanel | None = None
        try:
            grpc_port, web_port = free_tcp_port(), free_tcp_port()
            self.relay_url = f"rerun+http://{host}:{grpc_port}/relay"
            self.viewer = start_viewer(host, grpc_port, web_port)
            self.viewer_url = f"http://{host}:{web_port}/?url={self.relay_url}"
            sinks: list[Any] = [rr.GrpcSink(self.relay_url)]
            if recording is not None:
                Path(recording).parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(recording)))
            self._attach(sinks)
            self.panel = StatusPanel(self.status, self.viewer_url, host, port)
            self.url = self.panel.url
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self._close_feed()
        if self.panel is not None:
            self.panel.close()
            self.panel = None
        if self.viewer is not None:
            stop_viewer(self.viewer)
            self.viewer = None


def start_live_view(endpoint: str, **options: Any) -> LiveView:
    """Serve the live view of the fleet on ``endpoint``'s Zenoh (options: ``LiveView``)."""
    return LiveView(endpoint, **options)


def viewer_binary() -> str:
    """The ``rerun`` executable in the ``rerun-sdk`` wheel (``RERUN_CLI_PATH`` overrides it).
    Started directly: ``python -m rerun`` is a wrapper that leaves the binary running when it
    is itself terminated."""
    import rerun_cli

    return os.environ.get("RERUN_CLI_PATH") or str(Path(rerun_cli.__file__).with_name("rerun"))


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM it when the ground station dies, even by SIGKILL."""
    import ctypes
    import signal

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def start_viewer(
    host: str, grpc_port: int, web_port: int, files: list[str] | None = None
) -> subprocess.Popen[bytes]:
    """Rerun's relay and web viewer as a child process; returns once the page answers."""
    command = [viewer_binary(), *(files or []), "--serve-web"]
    command += ["--bind", host, "--port", str(grpc_port), "--web-viewer-port", str(web_port)]
    process = subprocess.Popen(
        command,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, **VIEWER_ENV},
        preexec_fn=_die_with_parent if sys.platform == "linux" else None,
    )
    deadline = time.monotonic() + VIEWER_READY_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the Rerun viewer exited with {process.returncode}")
        with contextlib.suppress(OSError):
            urllib.request.urlopen(f"http://{host}:{web_port}/", timeout=1.0).close()
            with socket.create_connection((host, grpc_port), timeout=1.0):
                return process
        time.sleep(0.1)
    stop_viewer(process)
    raise TimeoutError(f"the Rerun viewer did not answer within {VIEWER_READY_TIMEOUT_S} s")


def stop_viewer(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(5.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5.0)
