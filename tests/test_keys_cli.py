"""Keys where they belong: `keys install` and the demo's run key.

The key file's format and modes are tested in tests/test_signing.py; here: `keys install` with
DEST a directory (with or without a trailing slash) or a trailing slash naming no directory, the
race between "does the file exist?" and putting the new one in place, and the demo's key for one
run, which lives in a private directory outside the log folder and goes with the run.
"""

from __future__ import annotations

import errno
import os
import signal
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

import onboard.interfaces.signing as signing
from gcs.demo import RUN_KEY_PREFIX, demo_key
from onboard.interfaces.signing import KEY_FORMAT, KeyFileError, load_key, new_key, write_key
from tests.support.cli import run_main
from tests.support.processes import kill_demo
from tests.support.waiting import wait_for

ROOT = Path(__file__).resolve().parents[1]


def mode_of(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def fleet_key(tmp_path: Path) -> Path:
    return write_key(new_key(), tmp_path / "conf" / "fleet.key")


def test_install_into_a_directory_with_a_trailing_slash(tmp_path: Path, fleet_key: Path) -> None:
    card = tmp_path / "vehicle7"
    card.mkdir()
    result = run_main("keys", "install", f"{card}/", "--key", str(fleet_key))
    assert result.returncode == 0, result.stderr
    assert load_key(card / "fleet.key").secret == load_key(fleet_key).secret


def test_install_to_a_missing_directory_with_a_trailing_slash_is_refused(
    tmp_path: Path, fleet_key: Path
) -> None:
    # Before: the trailing slash was dropped and a key *file* named "vehicle7" written.
    card = tmp_path / "vehicle7"
    result = run_main("keys", "install", f"{card}/", "--key", str(fleet_key))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "no such directory" in lines[0] and str(card) in lines[0]
    assert not card.exists()


def test_install_to_a_file_with_a_trailing_slash_is_refused(
    tmp_path: Path, fleet_key: Path
) -> None:
    there = tmp_path / "notes.txt"
    there.write_text("not a directory\n")
    result = run_main("keys", "install", f"{there}/", "--key", str(fleet_key))
    assert result.returncode == 2 and "is not a directory" in result.stderr
    assert there.read_text() == "not a directory\n"


def test_install_without_a_slash_to_a_new_name_writes_that_file(
    tmp_path: Path, fleet_key: Path
) -> None:
    copy = tmp_path / "vehicle7.key"
    assert run_main("keys", "install", str(copy), "--key", str(fleet_key)).returncode == 0
    assert load_key(copy).secret == load_key(fleet_key).secret


def _racing_writer_before_the_key_is_put_in_place(
    monkeypatch: pytest.MonkeyPatch, target: Path, content: bytes
) -> None:
    """Another writer creates `target` after any "exists?" check, while our temporary file is
    being synced: the moment between the check and the rename of a check-then-rename write."""
    real_fsync = os.fsync

    def fsync_then_race(fd: int) -> None:
        real_fsync(fd)
        if not target.exists():
            target.write_bytes(content)
            target.chmod(0o600)

    monkeypatch.setattr(signing.os, "fsync", fsync_then_race)


def test_a_file_a_racing_writer_created_is_never_replaced(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "fleet.key"
    theirs = write_key(new_key(), tmp_path / "other.key").read_bytes()
    _racing_writer_before_the_key_is_put_in_place(monkeypatch, target, theirs)
    with pytest.raises(KeyFileError, match="exists"):
        write_key(new_key(), target)
    assert target.read_bytes() == theirs
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fleet.key", "other.key"]  # no tmp


def test_without_hard_links_the_key_is_still_created_exclusively(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_hard_links(*args: object, **kwargs: object) -> None:
        raise OSError(errno.EPERM, "Operation not permitted")  # what vfat answers

    monkeypatch.setattr(signing.os, "link", no_hard_links)
    key = new_key()
    path = write_key(key, tmp_path / "fleet.key")
    assert load_key(path).secret == key.secret
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fleet.key"]
    theirs = path.read_bytes()
    with pytest.raises(KeyFileError, match="exists"):
        write_key(new_key(), path)
    assert path.read_bytes() == theirs


def test_force_still_replaces(tmp_path: Path) -> None:
    path = write_key(new_key(), tmp_path / "fleet.key")
    key = new_key()
    write_key(key, path, overwrite=True)
    assert load_key(path).secret == key.secret


# ------------------------------------------------------------------ the demo's run key


def _run_key_dirs(parent: Path) -> list[Path]:
    return sorted(parent.glob(f"{RUN_KEY_PREFIX}*"))


def test_a_run_key_is_private_outside_the_logs_and_removed_after_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runtime = tmp_path / "runtime"
    runtime.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    with demo_key(None) as key:
        assert key.path is not None and key.path.parent.parent == runtime
        assert mode_of(key.path.parent) == 0o700 and mode_of(key.path) == 0o600
        assert load_key(key.path).secret == key.secret
    assert _run_key_dirs(runtime) == []
    with pytest.raises(RuntimeError), demo_key(None):  # a failed run removes it too
        raise RuntimeError("the run failed")
    assert _run_key_dirs(runtime) == []


def test_without_a_runtime_dir_the_run_key_goes_to_the_temp_dir(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with demo_key(None) as key:
        assert key.path is not None and key.path.parent.parent == tmp_path


def test_a_given_key_is_used_where_it_is_and_kept(tmp_path: Path, fleet_key: Path) -> None:
    with demo_key(str(fleet_key)) as key:
        assert key.path == fleet_key
    assert fleet_key.exists()


def test_the_demo_keeps_its_run_key_out_of_the_log_folder(tmp_path: Path) -> None:
    logs, runtime = tmp_path / "logs", tmp_path / "runtime"
    runtime.mkdir(mode=0o700)
    demo = subprocess.Popen(
        [
            *(sys.executable, "-m", "gcs.cli", "demo", "t5", "--logs", str(logs)),
            *("--tlog", str(logs / "run.tlog"), "--events", str(logs / "events.jsonl")),
            *("--report", str(tmp_path / "r.json"), "--plot", str(tmp_path / "p.png")),
        ],
        cwd=ROOT,
        env={**os.environ, "XDG_RUNTIME_DIR": str(runtime)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        pids = logs / "pids"
        wait_for(lambda: pids.exists() and "agent" in pids.read_text(), "an agent started", 60.0)
        in_logs = [p for p in logs.rglob("*") if p.is_file()]
        assert in_logs and not [p for p in in_logs if KEY_FORMAT.encode() in p.read_bytes()]
        (private,) = _run_key_dirs(runtime)
        secret = load_key(private / "fleet.key").secret
        leaked = [p for p in in_logs if _holds(p, secret) or _holds(p, secret.hex().encode())]
        assert not leaked, leaked
        demo.send_signal(signal.SIGINT)
        _, err = demo.communicate(timeout=60)
    finally:
        if demo.poll() is None:
            kill_demo(demo, logs / "pids")
    assert "Traceback" not in err
    assert _run_key_dirs(runtime) == []  # gone with the run


def _holds(path: Path, needle: bytes) -> bool:
    return needle in path.read_bytes()
