"""Target shapes (4-connected polyominoes) and existing structures: reading and the bundled library.

ASCII form: '#' a module, '.' empty, first line is the top row (largest y).
JSON forms: {"cells": [[x, y], ...]} for a shape; {"modules": [{"id", "cell", "heading"}]}
for an existing structure (module ids, cells and camera headings).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from planner.errors import ShapeError
from planner.geometry import Cell, Direction, components
from planner.jsonio import decode_json, read_text

SHAPE_SUFFIXES = (".txt", ".json")


@dataclass(frozen=True)
class Shape:
    """A target structure: a non-empty, 4-connected set of cells."""

    cells: frozenset[Cell]
    name: str = "shape"

    def __len__(self) -> int:
        return len(self.cells)

    def sorted_cells(self) -> list[Cell]:
        """Reading order: top row first, left to right (the order module ids are given in)."""
        return sorted(self.cells, key=lambda c: (-c[1], c[0]))

    def to_ascii(self) -> str:
        xs = [c[0] for c in self.cells]
        ys = [c[1] for c in self.cells]
        rows = []
        for y in range(max(ys), min(ys) - 1, -1):
            rows.append(
                "".join("#" if (x, y) in self.cells else "." for x in range(min(xs), max(xs) + 1))
            )
        return "\n".join(rows) + "\n"


@dataclass(frozen=True)
class StructureModule:
    id: int
    cell: Cell
    heading: Direction


@dataclass(frozen=True)
class Structure:
    """An existing structure: modules with ids, cells and camera headings."""

    modules: tuple[StructureModule, ...]
    name: str = "structure"

    @property
    def shape(self) -> Shape:
        return Shape(frozenset(m.cell for m in self.modules), self.name)


def bundled_shape_names() -> list[str]:
    folder = resources.files("planner") / "shapes"
    return sorted(
        Path(entry.name).stem for entry in folder.iterdir() if entry.name.endswith(SHAPE_SUFFIXES)
    )


def load_shape(name_or_path: str) -> Shape:
    """A bundled shape by name (e.g. 'square3'), else a shape file path (ASCII or JSON)."""
    if name_or_path in bundled_shape_names():
        folder = resources.files("planner") / "shapes"
        for suffix in SHAPE_SUFFIXES:
            entry = folder / f"{name_or_path}{suffix}"
            if entry.is_file():
                return parse_shape(entry.read_text(encoding="utf-8"), name_or_path)
    path = Path(name_or_path)
    if path.is_dir():
        raise ShapeError(f"{name_or_path}: cannot read (is a directory)")
    if not name_or_path or not path.is_file():
        known = ", ".join(bundled_shape_names())
        raise ShapeError(f"{name_or_path}: no such shape file or bundled shape (bundled: {known})")
    return parse_shape(read_text(path, ShapeError), str(path), name=path.stem)


def parse_shape(text: str, source: str, name: str | None = None) -> Shape:
    """Parse shape text; `source` names the file in error messages."""
    shape_name = name or source
    text = text.removeprefix("\ufeff")  # a UTF-8 byte-order mark is not part of the shape
    if text.lstrip().startswith(("{", "[")):
        data = _parse_json(text, source)
        if isinstance(data, dict) and "modules" in data and "cells" not in data:
            return structure_from_data(data, source, shape_name).shape
        return _shape_from_json(data, source, shape_name)
    return _shape_from_ascii(text, source, shape_name)


def load_structure(path_text: str) -> Structure:
    """An existing structure from {"modules": [...]} or from a modquad-plan/1 file (its final
    structure: every module's cell and heading)."""
    path = Path(path_text)
    if not path.exists():
        raise ShapeError(f"{path_text}: no such file")
    data = _parse_json(read_text(path, ShapeError), path_text)
    if not isinstance(data, dict) or "modules" not in data:
        raise ShapeError(
            f'{path_text}: expected a JSON object with "modules" (a structure or a plan)'
        )
    return structure_from_data(data, path_text, path.stem)


def structure_from_data(data: dict[str, Any], source: str, name: str) -> Structure:
    entries = data["modules"]
    if not isinstance(entries, list) or not entries:
        raise ShapeError(f'{source}: "modules" must be a non-empty list')
    modules: list[StructureModule] = []
    seen_ids: set[int] = set()
    seen_cells: dict[Cell, int] = {}
    for index, entry in enumerate(entries):
        where = f"{source}: modules[{index}]"
        if not isinstance(entry, dict):
            raise ShapeError(f'{where}: expected an object with "id", "cell" and "heading"')
        module_id = entry.get("id")
        if not isinstance(module_id, int) or isinstance(module_id, bool) or module_id < 1:
            raise ShapeError(f'{where}: "id" must be a positive integer')
        if module_id in seen_ids:
            raise ShapeError(f"{where}: duplicate module id {module_id}")
        cell = _cell(entry.get("cell"), f"{where}.cell")
        if cell in seen_cells:
            raise ShapeError(f"{where}: cell {list(cell)} already holds module {seen_cells[cell]}")
        heading_text = entry.get("heading")
        if not isinstance(heading_text, str):
            raise ShapeError(f'{where}: "heading" must be one of "+x", "-x", "+y", "-y"')
        try:
            heading = Direction.parse(heading_text)
        except ValueError as exc:
            raise ShapeError(f"{where}.heading: {exc}") from None
        seen_ids.add(module_id)
        seen_cells[cell] = module_id
        modules.append(StructureModule(module_id, cell, heading))
    pieces = components(seen_cells)
    if len(pieces) > 1:
        stray = min(pieces[-1])
        raise ShapeError(
            f"{source}: structure is not 4-connected: module {seen_cells[stray]} at {list(stray)} "
            f"is cut off from the rest ({len(pieces)} pieces)"
        )
    return Structure(tuple(sorted(modules, key=lambda m: m.id)), name)


def _parse_json(text: str, source: str) -> Any:
    return decode_json(text, source, ShapeError)


def _cell(value: Any, where: str) -> Cell:
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        raise ShapeError(
            f"{where}: expected a cell [x, y] of two integers, got {json.dumps(value)}"
        )
    return (value[0], value[1])


def _shape_from_json(data: Any, source: str, name: str) -> Shape:
    if not isinstance(data, dict) or not isinstance(data.get("cells"), list):
        raise ShapeError(f'{source}: expected {{"cells": [[x, y], ...]}} or {{"modules": [...]}}')
    cells: dict[Cell, int] = {}
    for index, value in enumerate(data["cells"]):
        cell = _cell(value, f"{source}: cells[{index}]")
        if cell in cells:
            raise ShapeError(
                f"{source}: cells[{index}]: duplicate cell {list(cell)} (also cells[{cells[cell]}])"
            )
        cells[cell] = index
    if not cells:
        raise ShapeError(f"{source}: empty shape (no cells)")
    pieces = components(cells)
    if len(pieces) > 1:
        stray = min(pieces[-1])
        raise ShapeError(
            f"{source}: cells[{cells[stray]}]: shape is not 4-connected: cell {list(stray)} is cut "
            f"off from the rest ({len(pieces)} pieces)"
        )
    return Shape(frozenset(cells), name)


def _shape_from_ascii(text: str, source: str, name: str) -> Shape:
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    height = len(lines)
    places: dict[Cell, tuple[int, int]] = {}
    for row, line in enumerate(lines):
        for col, char in enumerate(line.rstrip()):
            if char == "#":
                places[(col, height - 1 - row)] = (row + 1, col + 1)
            elif char != ".":
                raise ShapeError(
                    f"{source}:{row + 1}:{col + 1}: unknown character {char!r} "
                    "(use '#' for a module, '.' for empty)"
                )
    if not places:
        raise ShapeError(f"{source}: empty shape (no '#' cells)")
    pieces = components(places)
    if len(pieces) > 1:
        stray = min(pieces[-1], key=lambda c: places[c])
        line_no, col_no = places[stray]
        raise ShapeError(
            f"{source}:{line_no}:{col_no}: shape is not 4-connected: this module is cut off from "
            f"the rest ({len(pieces)} pieces)"
        )
    return Shape(frozenset(places), name)
