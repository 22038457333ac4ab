"""Reading input files (shapes, structures, plans, starts) with one-line errors: the one place
for it."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from planner.errors import InputError


def read_text(path: str | Path, error: type[InputError]) -> str:
    """The file's UTF-8 text; every failure raised as `error` in one line naming the file."""
    source = str(path)
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{source}: no such file") from None
    except IsADirectoryError:
        raise error(f"{source}: cannot read (is a directory)") from None
    except UnicodeDecodeError as exc:
        raise error(f"{source}: not a text file ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise error(f"{source}: cannot read ({exc.strerror})") from None


def decode_json(
    text: str,
    source: str,
    error: type[InputError],
    object_pairs_hook: Callable[[list[tuple[str, Any]]], Any] | None = None,
) -> Any:
    """json.loads, with every decoder failure raised as `error` in one line naming `source`."""
    text = text.removeprefix("\ufeff")  # a UTF-8 byte-order mark is not content
    try:
        return json.loads(text, object_pairs_hook=object_pairs_hook)
    except json.JSONDecodeError as exc:
        raise error(f"{source}:{exc.lineno}:{exc.colno}: invalid JSON: {exc.msg}") from None
    except RecursionError:
        raise error(f"{source}: cannot be read: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal beyond Python's digit limit
        if isinstance(exc, InputError):  # raised by the caller's object_pairs_hook
            raise
        raise error(f"{source}: cannot be read: {str(exc).splitlines()[0]}") from None
