"""Running `modquad-gcs` in tests: as a user does (a separate process) or in this process."""

from __future__ import annotations

import contextlib
import io
import shutil
import subprocess
import sys
from pathlib import Path

from gcs.cli import main as cli_main


def gcs_command() -> list[str]:
    """How to start `modquad-gcs`: the installed entry point, else `-m gcs.cli`."""
    exe = shutil.which("modquad-gcs")
    return [exe] if exe else [sys.executable, "-m", "gcs.cli"]


def run_gcs(
    *args: str, cwd: str | Path | None = None, timeout: float = 120.0
) -> subprocess.CompletedProcess[str]:
    """`modquad-gcs ARGS` as its own process."""
    return subprocess.run(
        [*gcs_command(), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
        check=False,
    )  # fmt: skip


def run_main(*args: str) -> subprocess.CompletedProcess[str]:
    """The same entry point in this process (fast, for the many bad-input cases)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli_main(list(args))
        except SystemExit as exc:  # argparse's way out
            code = int(exc.code or 0)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())
