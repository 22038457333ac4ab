"""Start positions of the modules: the STARTS.json file.

Form: {"starts": {"1": [x, y, z], "2": [x, y, z], ...}} -- module id (as a JSON string key,
ids 1..n in the shape's reading order) to its start position in metres (world ENU frame).
Every module of the shape needs exactly one start. Each error is one line naming the file and
the offending key.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from planner.errors import InputError
from planner.jsonio import decode_json, read_text
from planner.plan import Point

MAX_START_M = 1e7  # 10,000 km from the origin: farther is a unit mistake, not a start
FORM = '{"starts": {"1": [x, y, z], ...}} (metres)'


class StartsError(InputError):
    """A STARTS.json file that cannot be used."""


def load_starts(path: str | Path, module_count: int) -> dict[int, Point]:
    return parse_starts(read_text(path, StartsError), str(path), module_count)


def parse_starts(text: str, source: str, module_count: int) -> dict[int, Point]:
    """Start positions by module id; `source` names the file in error messages."""
    data = decode_json(text, source, StartsError, object_pairs_hook=_pairs(source))
    if not isinstance(data, dict) or not isinstance(data.get("starts"), dict):
        raise StartsError(f"{source}: expected {FORM}")
    starts: dict[int, Point] = {}
    for key, value in data["starts"].items():
        module_id = _module_id(key, source, module_count)
        starts[module_id] = _point(value, f'{source}: starts["{key}"]')
    missing = [i for i in range(1, module_count + 1) if i not in starts]
    if missing:
        raise StartsError(
            f"{source}: starts: no start for module{'s' if len(missing) > 1 else ''} "
            f"{_list(missing)} (the shape has {module_count} modules, ids 1..{module_count})"
        )
    return starts


def check_starts(starts: Mapping[int, Point], module_count: int, source: str = "starts") -> None:
    """The same id checks for starts given in code (the API's `starts` argument)."""
    unknown = sorted(i for i in starts if not 1 <= i <= module_count)
    if unknown:
        raise StartsError(
            f"{source}: unknown module {unknown[0]} (the shape has {module_count} modules)"
        )
    missing = [i for i in range(1, module_count + 1) if i not in starts]
    if missing:
        raise StartsError(f"{source}: no start for modules {_list(missing)}")
    for module_id, point in starts.items():
        _point(list(point), f"{source}[{module_id}]")


def _pairs(source: str) -> Callable[[list[tuple[str, Any]]], dict[str, Any]]:
    """A json object_pairs_hook that rejects duplicate keys."""

    def hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        result: dict[str, Any] = {}
        for key, value in pairs:
            if key in result:
                raise StartsError(f'{source}: duplicate key "{key}"')
            result[key] = value
        return result

    return hook


def _module_id(key: str, source: str, module_count: int) -> int:
    where = f'{source}: starts["{key}"]'
    if not key.isdigit() or key != str(int(key)):
        raise StartsError(f"{where}: a key must be a module id 1..{module_count}")
    module_id = int(key)
    if not 1 <= module_id <= module_count:
        raise StartsError(
            f"{where}: unknown module (the shape has {module_count} modules, ids 1..{module_count})"
        )
    return module_id


def _point(value: Any, where: str) -> Point:
    if not isinstance(value, list) or len(value) != 3:
        raise StartsError(f"{where}: expected [x, y, z] in metres, got {_show(value)}")
    coords = []
    for index, v in enumerate(value):
        bad_float = isinstance(v, float) and not math.isfinite(v)
        if not isinstance(v, int | float) or isinstance(v, bool) or bad_float:
            raise StartsError(f"{where}[{index}]: expected a finite number, got {_show(v)}")
        if abs(v) > MAX_START_M:  # sums of such distances overflow (and huge ints float())
            raise StartsError(f"{where}[{index}]: {_show(v)} m is beyond {MAX_START_M:g} m")
        coords.append(float(v))
    return (coords[0], coords[1], coords[2])


def _show(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _list(ids: list[int]) -> str:
    shown = ", ".join(str(i) for i in ids[:8])
    return shown + (f" and {len(ids) - 8} more" if len(ids) > 8 else "")
