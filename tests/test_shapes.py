"""Shape reading (planner/shapes.py): ASCII and JSON forms, bundled shapes, structures, and
every bad input giving one line and exit code 2 through the command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import planner
from planner.errors import ShapeError
from planner.geometry import Direction, is_connected
from planner.shapes import (
    Shape,
    bundled_shape_names,
    load_shape,
    load_structure,
    parse_shape,
)
from tests.support.cli import run_gcs, run_main

BUNDLED_SIZES = {
    "bridge24": 24,
    "hourglass41": 41,
    "l6": 6,
    "line5": 5,
    "plus5": 5,
    "ring12": 12,
    "square3": 9,
    "t5": 5,
}


def test_ascii_first_line_is_the_top_row() -> None:
    shape = parse_shape("#..\n###\n", "t.txt")
    assert shape.cells == frozenset({(0, 1), (0, 0), (1, 0), (2, 0)})
    assert shape.name == "t.txt"


def test_ascii_ignores_trailing_blanks_and_dots() -> None:
    shape = parse_shape(".#.  \r\n##.\n\n\n", "s", name="bent")
    assert shape.cells == frozenset({(1, 1), (0, 0), (1, 0)})
    assert shape.name == "bent"


def test_to_ascii_round_trips() -> None:
    shape = parse_shape(".#.\n###\n.#.\n", "plus")
    assert shape.to_ascii() == ".#.\n###\n.#.\n"
    assert parse_shape(shape.to_ascii(), "again").cells == shape.cells


def test_sorted_cells_is_reading_order() -> None:
    shape = parse_shape("##\n#.\n", "s")
    assert shape.sorted_cells() == [(0, 1), (1, 1), (0, 0)]
    assert len(shape) == 3


def test_json_cells_form() -> None:
    shape = parse_shape('{"cells": [[0, 0], [1, 0], [1, -1]]}', "s.json")
    assert shape.cells == frozenset({(0, 0), (1, 0), (1, -1)})


def test_json_modules_form_gives_the_structure_shape() -> None:
    text = json.dumps(
        {"modules": [{"id": 1, "cell": [0, 0], "heading": "+x"}, {"id": 2, "cell": [0, 1], "heading": "-y"}]}
    )  # fmt: skip
    assert parse_shape(text, "s.json").cells == frozenset({(0, 0), (0, 1)})


@pytest.mark.parametrize("name", sorted(BUNDLED_SIZES))
def test_bundled_shapes_load_by_name(name: str) -> None:
    shape = load_shape(name)
    assert len(shape) == BUNDLED_SIZES[name]
    assert shape.name == name
    assert is_connected(shape.cells)


def test_bundled_names_are_the_shape_files() -> None:
    folder = Path(planner.__file__).parent / "shapes"
    files = sorted(p.stem for p in folder.iterdir() if p.suffix in (".txt", ".json"))
    assert bundled_shape_names() == files
    assert set(BUNDLED_SIZES) <= set(files)  # the paper's shapes and our small ones
    for name in files:
        assert is_connected(load_shape(name).cells), name


def test_hourglass_has_its_hole() -> None:
    shape = load_shape("hourglass41")
    assert (4, 5) not in shape.cells  # the middle of the hole, third row from the top
    assert (0, 6) in shape.cells and (8, 6) in shape.cells


def test_shape_file_by_path(tmp_path: Path) -> None:
    ascii_file = tmp_path / "corner.txt"
    ascii_file.write_text("#.\n##\n", encoding="utf-8")
    assert load_shape(str(ascii_file)) == Shape(frozenset({(0, 1), (0, 0), (1, 0)}), "corner")
    json_file = tmp_path / "pair.json"
    json_file.write_text('{"cells": [[5, 5], [6, 5]]}', encoding="utf-8")
    assert load_shape(str(json_file)).cells == frozenset({(5, 5), (6, 5)})


def test_load_structure_from_modules_and_from_a_plan(tmp_path: Path) -> None:
    modules = [
        {"id": 2, "cell": [1, 0], "heading": "+x"},
        {"id": 1, "cell": [0, 0], "heading": "+y"},
    ]
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"modules": modules}), encoding="utf-8")
    structure = load_structure(str(path))
    assert [(m.id, m.cell, m.heading) for m in structure.modules] == [
        (1, (0, 0), Direction.PY),
        (2, (1, 0), Direction.PX),
    ]
    plan = tmp_path / "plan.json"
    plan.write_text(
        json.dumps({"format": "modquad-plan/1", "modules": modules, "steps": []}), encoding="utf-8"
    )
    assert load_structure(str(plan)).shape.cells == frozenset({(0, 0), (1, 0)})


@pytest.mark.parametrize(
    ("modules", "expected"),
    [
        ([], '"modules" must be a non-empty list'),
        ([{"id": 0, "cell": [0, 0], "heading": "+x"}], '"id" must be a positive integer'),
        ([{"id": 1, "cell": [0, 0], "heading": "+x"}] * 2, "duplicate module id 1"),
        (
            [
                {"id": 1, "cell": [0, 0], "heading": "+x"},
                {"id": 2, "cell": [0, 0], "heading": "+x"},
            ],
            "cell [0, 0] already holds module 1",
        ),
        ([{"id": 1, "cell": [0, 0], "heading": "up"}], "unknown direction 'up'"),
        ([{"id": 1, "cell": [0, True], "heading": "+x"}], "expected a cell [x, y]"),
        (
            [
                {"id": 1, "cell": [0, 0], "heading": "+x"},
                {"id": 2, "cell": [1, 0], "heading": "+x"},
                {"id": 3, "cell": [3, 0], "heading": "+x"},
            ],
            "structure is not 4-connected: module 3 at [3, 0] is cut off",
        ),
    ],
)
def test_bad_structures(tmp_path: Path, modules: list[object], expected: str) -> None:
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"modules": modules}), encoding="utf-8")
    with pytest.raises(ShapeError) as info:
        load_structure(str(path))
    assert expected in str(info.value)
    assert str(info.value).startswith(str(path))


# ---------------------------------------------------------------- bad shapes via the CLI

# A valid 4-module plan, so that only the target can be at fault.
PLAN = {
    "format": "modquad-plan/1",
    "algorithm": "steps",
    "modules": [
        {"id": 1, "cell": [0, 0], "heading": "+x"},
        {"id": 2, "cell": [1, 0], "heading": "+x"},
    ],
    "master": 2,
    "steps": [
        {
            "index": 1,
            "kind": "dock",
            "actions": [
                {"docking": [1], "waiting": [2], "docking_master": 1, "tag_module": 2, "direction": "+x"}
            ],
        }
    ],
    "metrics": {"docking_steps": 1},
}  # fmt: skip

BAD_SHAPES: dict[str, tuple[str | bytes, str]] = {
    "empty": ("", "empty shape (no '#' cells)"),
    "only-dots": ("...\n...\n", "empty shape (no '#' cells)"),
    "unknown-char": ("##\n#x\n", ":2:2: unknown character 'x'"),
    "not-connected-ascii": ("#.\n.#\n", ":2:2: shape is not 4-connected"),
    "duplicate-json": ('{"cells": [[0, 0], [0, 0]]}', "cells[1]: duplicate cell [0, 0]"),
    "not-connected-json": ('{"cells": [[0, 0], [2, 0]]}', "shape is not 4-connected"),
    "empty-json": ('{"cells": []}', "empty shape (no cells)"),
    "wrong-form": ('{"shape": [[0, 0]]}', 'expected {"cells": [[x, y], ...]}'),
    "wrong-cell": ('{"cells": [[0, "a"]]}', "cells[0]: expected a cell [x, y]"),
    "invalid-json": ('{"cells": [[0, 0],\n  ]}', ":2:3: invalid JSON"),
    "binary": (b"\x89PNG\r\n\x1a\n\x00\xff", "not a text file"),
    "deep-json": ('{"cells": ' + "[" * 50_000 + "]" * 50_000 + "}", "nested too deeply"),
    "huge-int": ('{"cells": [[1' + "0" * 5000 + ", 0]]}", "cannot be read"),
}


@pytest.mark.parametrize("name", sorted(BAD_SHAPES))
def test_bad_target_gives_one_line_and_exit_2(tmp_path: Path, name: str) -> None:
    content, expected = BAD_SHAPES[name]
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(PLAN), encoding="utf-8")
    shape = tmp_path / f"{name}.txt"
    if isinstance(content, bytes):
        shape.write_bytes(content)
    else:
        shape.write_text(content, encoding="utf-8")
    result = run_main("validate", str(plan), "--target", str(shape))
    assert result.returncode == 2, result
    assert result.stdout == ""
    assert result.stderr.startswith(f"modquad-gcs: error: {shape}"), result.stderr
    assert result.stderr.count("\n") == 1 and expected in result.stderr, result.stderr


def test_missing_target_lists_the_bundled_shapes(tmp_path: Path) -> None:
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(PLAN), encoding="utf-8")
    result = run_main("validate", str(plan), "--target", str(tmp_path / "nope.txt"))
    assert result.returncode == 2
    assert "no such shape file or bundled shape" in result.stderr
    assert "square3" in result.stderr and result.stderr.count("\n") == 1


def test_directory_as_target(tmp_path: Path) -> None:
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(PLAN), encoding="utf-8")
    result = run_main("validate", str(plan), "--target", str(tmp_path))
    assert result.returncode == 2 and "cannot read" in result.stderr
    assert result.stderr.count("\n") == 1


def test_good_target_file_through_the_cli(tmp_path: Path) -> None:
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(PLAN), encoding="utf-8")
    shape = tmp_path / "pair.txt"
    shape.write_text("##\n", encoding="utf-8")
    assert run_gcs("validate", str(plan), "--target", str(shape)).returncode == 0
    shape.write_text("#\n#\n", encoding="utf-8")  # same size, turned: not a translation
    result = run_main("validate", str(plan), "--target", str(shape))
    assert result.returncode == 1 and result.stdout.startswith("target-shape: ")


# Known bugs in planner/shapes.py (reported to the lead): the JSON decoder's RecursionError and
# ValueError escape as tracebacks. The CLI guards against them (above); parse_shape does not.
# Strict: these start failing once shapes.py is fixed, so the marks get removed.
@pytest.mark.parametrize("name", ["deep-json", "huge-int"])
def test_parse_shape_raises_shape_error_for_undecodable_json(name: str) -> None:
    content, _ = BAD_SHAPES[name]
    with pytest.raises(ShapeError):
        parse_shape(str(content), "s.json")


# The same bad shapes reach `modquad-gcs plan` through load_shape (except the two undecodable
# JSON cases above).
@pytest.mark.parametrize("name", sorted(set(BAD_SHAPES) - {"deep-json", "huge-int"}))
def test_bad_shape_to_plan_gives_one_line_and_exit_2(tmp_path: Path, name: str) -> None:
    content, expected = BAD_SHAPES[name]
    shape = tmp_path / f"{name}.txt"
    if isinstance(content, bytes):
        shape.write_bytes(content)
    else:
        shape.write_text(content, encoding="utf-8")
    result = run_main("plan", str(shape), "--out", str(tmp_path / "p.json"))
    assert result.returncode == 2, result
    assert result.stderr.count("\n") == 1 and expected in result.stderr, result.stderr
    assert not (tmp_path / "p.json").exists()


def test_planned_bundled_shape_validates_against_itself(tmp_path: Path) -> None:
    out = tmp_path / "plan.json"
    planned = run_gcs("plan", "t5", "--out", str(out))
    assert planned.returncode == 0, planned.stderr
    result = run_gcs("validate", str(out), "--target", "t5")
    assert result.returncode == 0, result.stdout
    assert run_main("validate", str(out), "--target", "plus5").returncode == 1
