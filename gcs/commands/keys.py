"""`modquad-gcs keys new|show|install`: the fleet's MAVLink signing key (one per fleet).

    modquad-gcs keys new [--key FILE] [--force]      a new random 32-byte key, file mode 0600
    modquad-gcs keys show [--key FILE]               path and fingerprint (never the key)
    modquad-gcs keys install DEST [--key FILE] [--force]
                                                     copy it for a vehicle or companion (0600):
                                                     DEST/fleet.key if DEST is a directory or
                                                     ends in /, else the file DEST

FILE defaults to ~/.config/modquad/fleet.key. The format and the checks (0600, refused when
group or others may read it) are in onboard/interfaces/signing.py; docs/SECURITY.md says how to provision a
fleet. The key itself is never printed or logged. Bad arguments or a missing, open or malformed
key file: one line, exit 2.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from onboard.interfaces.signing import (
    DEFAULT_KEY_PATH,
    FleetKey,
    key_path,
    load_key,
    new_key,
    write_key,
)
from planner.errors import InputError


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "keys",
        help="create, show or install the fleet's MAVLink signing key",
        description="The fleet's MAVLink 2 signing key: one 32-byte secret per fleet, kept in "
        f"a 0600 file (default {DEFAULT_KEY_PATH}).",
    )
    actions = parser.add_subparsers(dest="keys_action", required=True, metavar="ACTION")
    where = f"key file (default {DEFAULT_KEY_PATH})"
    new = actions.add_parser("new", help="create a new random key")
    new.add_argument("--key", metavar="FILE", help=where)
    new.add_argument("--force", action="store_true", help="replace an existing key file")
    new.set_defaults(func=run_new)
    show = actions.add_parser("show", help="print the key file's path and fingerprint")
    show.add_argument("--key", metavar="FILE", help=where)
    show.set_defaults(func=run_show)
    install = actions.add_parser("install", help="copy the key for a vehicle or companion")
    install.add_argument(
        "dest",
        metavar="DEST",
        help="file, or directory (DIR or DIR/: gets fleet.key; DIR/ must exist)",
    )
    install.add_argument("--key", metavar="FILE", help=where)
    install.add_argument("--force", action="store_true", help="replace an existing file")
    install.set_defaults(func=run_install)


def describe(key: FleetKey, path: Path) -> str:
    return f"{path}: fleet key, fingerprint {key.fingerprint} (sha256 prefix), mode 0600"


def run_new(args: argparse.Namespace) -> int:
    key = new_key()
    path = write_key(key, key_path(args.key), overwrite=args.force)
    print(f"created {describe(key, path)}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    key = load_key(args.key)
    assert key.path is not None
    print(describe(key, key.path))
    return 0


def install_path(dest: str) -> Path:
    """Where `keys install DEST` writes: DEST/fleet.key when DEST is a directory or ends in a
    slash, else the file DEST. A slash naming no directory is an error, not a new directory:
    a mistyped or unmounted card must not put the key on the local disk instead."""
    path = Path(dest).expanduser()
    if path.is_dir():
        return path / DEFAULT_KEY_PATH.name
    if dest.endswith(("/", os.sep)):
        what = "is not a directory" if path.exists() else "no such directory"
        raise InputError(f"keys install {dest}: {what} (create or mount it first)")
    return path


def run_install(args: argparse.Namespace) -> int:
    key = load_key(args.key)
    path = write_key(key, install_path(args.dest), overwrite=args.force)
    print(f"installed {describe(key, path)}")
    return 0
