"""Reading JSON input files with one-line errors (the one place for it)."""

from __future__ import annotations

import json
from typing import Any

from planner.errors import InputError


def decode_json(text: str, source: str, error: type[InputError]) -> Any:
    """json.loads, with every decoder failure raised as `error` in one line naming `source`."""
    text = text.removeprefix("\ufeff")  # a UTF-8 byte-order mark is not content
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{source}:{exc.lineno}:{exc.colno}: invalid JSON: {exc.msg}") from None
    except RecursionError:
        raise error(f"{source}: cannot be read: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal beyond Python's digit limit
        raise error(f"{source}: cannot be read: {str(exc).splitlines()[0]}") from None
