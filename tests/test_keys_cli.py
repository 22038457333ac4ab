"""`modquad-gcs keys install`: where the copy goes, and that no writer's file is ever replaced.

The key file's format and modes are tested in tests/test_signing.py; here: DEST as a directory
(with or without a trailing slash), a trailing slash naming no directory, and the race between
"does the file exist?" and putting the new one in place.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

import onboard.interfaces.signing as signing
from onboard.interfaces.signing import KeyFileError, load_key, new_key, write_key
from tests.support.cli import run_main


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
