"""`modquad-gcs plan` as a user runs it (subprocess), and the STARTS.json reader."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from planner.errors import InputError
from planner.plan import load_plan
from planner.shapes import load_shape
from planner.starts import parse_starts
from planner.validate import validate_plan
from tests.support.cli import run_gcs, run_main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_readme_command_writes_a_valid_plan_and_a_png(tmp_path: Path) -> None:
    result = run_gcs("plan", "square3", "--out", "plan.json", "--plot", "plan.png", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "9 modules" in result.stdout
    assert "docking steps 4 (lower bound 4)" in result.stdout
    plan = load_plan(tmp_path / "plan.json")
    assert validate_plan(plan, load_shape("square3")) == []
    assert plan.metrics["docking_steps"] == 4
    png = (tmp_path / "plan.png").read_bytes()
    assert png.startswith(PNG_MAGIC) and len(png) > 10_000


def test_default_out_is_plan_json_and_a_shape_file_works(tmp_path: Path) -> None:
    (tmp_path / "zig.txt").write_text("##.\n.##\n..#\n", encoding="utf-8")
    result = run_gcs("plan", "zig.txt", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    plan = load_plan(tmp_path / "plan.json")
    assert len(plan.modules) == 5
    assert not (tmp_path / "plan.png").exists()


def test_starts_add_the_total_distance(tmp_path: Path) -> None:
    starts = {"starts": {str(i): [2.0 * i, 0.0, 1.5] for i in range(1, 6)}}
    (tmp_path / "starts.json").write_text(json.dumps(starts), encoding="utf-8")
    result = run_gcs(
        "plan",
        "line5",
        "--starts",
        "starts.json",
        "--out",
        "p.json",
        "--plot",
        "p.png",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    plan = load_plan(tmp_path / "p.json")
    assert validate_plan(plan) == []
    assert plan.module(3).start == (6.0, 0.0, 1.5)
    assert f"total distance {plan.metrics['total_distance_m']:.2f} m" in result.stdout
    assert (tmp_path / "p.png").read_bytes().startswith(PNG_MAGIC)


def test_list_names_the_bundled_shapes(tmp_path: Path) -> None:
    result = run_gcs("plan", "--list", cwd=tmp_path)
    assert result.returncode == 0
    assert "hourglass41" in result.stdout and "41 modules" in result.stdout


def one_error_line(result: subprocess.CompletedProcess[str]) -> str:
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def test_bad_shape_file_is_one_line_naming_file_line_and_column(tmp_path: Path) -> None:
    (tmp_path / "bad.txt").write_text("###\n#x#\n", encoding="utf-8")
    line = one_error_line(run_gcs("plan", "bad.txt", cwd=tmp_path))
    assert "bad.txt:2:2:" in line and "'x'" in line
    assert not (tmp_path / "plan.json").exists()


def test_bad_starts_is_one_line_naming_file_and_key(tmp_path: Path) -> None:
    (tmp_path / "s.json").write_text('{"starts": {"1": [0, 0, 1], "2": [0, "up", 1]}}')
    line = one_error_line(run_gcs("plan", "l6", "--starts", "s.json", cwd=tmp_path))
    assert 's.json: starts["2"][1]: expected a finite number' in line
    assert not (tmp_path / "plan.json").exists()


def test_unknown_shape_and_unknown_algorithm_exit_2(tmp_path: Path) -> None:
    assert "no such shape file" in one_error_line(run_gcs("plan", "nonesuch", cwd=tmp_path))
    line = one_error_line(run_gcs("plan", "t5", "--algorithm", "fastest", cwd=tmp_path))
    assert "invalid choice: 'fastest'" in line


def test_unwritable_outputs_fail_before_planning_in_one_line(tmp_path: Path) -> None:
    line = one_error_line(run_gcs("plan", "square3", "--out", "nodir/plan.json", cwd=tmp_path))
    assert "nodir/plan.json: cannot write the plan: no such directory" in line
    line = one_error_line(run_gcs("plan", "square3", "--plot", "nodir/p.png", cwd=tmp_path))
    assert "nodir/p.png: cannot write the plot" in line


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--plot", "/nonexistent/dir/x.png"], "x.png: cannot write the plot: no such directory"),
        (["--plot", "{tmp}"], "cannot write the plot: it is a directory"),
        (["--plot", "{tmp}/p.json"], "p.json: cannot write the plot: '.json' is not an image"),
        (["--plot", "{tmp}/picture"], "picture: cannot write the plot: no suffix is not an image"),
        (["--out", "{tmp}/p.png", "--plot", "{tmp}/p.png"], "p.png: cannot write the plot: it is the plan"),
    ],
)  # fmt: skip
def test_bad_plot_paths_fail_before_planning_in_one_line(
    tmp_path: Path, args: list[str], expected: str
) -> None:
    # In this process (run_main): each case is one line, and nothing is written.
    out = ["--out", str(tmp_path / "plan.json")]
    args = out + [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert expected in one_error_line(run_main("plan", "square3", *args))
    assert list(tmp_path.iterdir()) == []
    assert not (tmp_path / "plan.json").exists()


# ---------------------------------------------------------------- STARTS.json reader


def starts_error(text: str, count: int = 3) -> str:
    with pytest.raises(InputError) as info:
        parse_starts(text, "S.json", count)
    message = str(info.value)
    assert "\n" not in message and message.startswith("S.json")
    return message


def test_starts_reader_accepts_the_documented_form() -> None:
    text = '{"starts": {"1": [0, 0, 1], "2": [0.5, -1e1, 2], "3": [1, 1, 1]}}'
    assert parse_starts(text, "S.json", 3) == {
        1: (0.0, 0.0, 1.0),
        2: (0.5, -10.0, 2.0),
        3: (1.0, 1.0, 1.0),
    }


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"starts": {"1": [0, 0, 1],\n "2": [0, 0 1]}}', "S.json:2:13: invalid JSON"),
        ("[[0, 0, 1]]", 'expected {"starts"'),
        ('{"start": {}}', 'expected {"starts"'),
        ('{"starts": {"1": [0, 0]}}', 'starts["1"]: expected [x, y, z]'),
        ('{"starts": {"1": [0, true, 1]}}', 'starts["1"][1]: expected a finite number'),
        ('{"starts": {"1": [0, NaN, 1]}}', 'starts["1"][1]: expected a finite number, got NaN'),
        ('{"starts": {"1": [0, 0, Infinity]}}', 'starts["1"][2]: expected a finite number'),
        ('{"starts": {"1": [0, 0, 1]}}', "no start for modules 2, 3"),
        ('{"starts": {"one": [0, 0, 1]}}', 'starts["one"]: a key must be a module id 1..3'),
        ('{"starts": {"7": [0, 0, 1]}}', 'starts["7"]: unknown module (the shape has 3'),
        ('{"starts": {"1": [0, 0, 1], "1": [1, 1, 1]}}', 'duplicate key "1"'),
    ],
)
def test_starts_reader_errors_are_one_line_naming_the_key(text: str, expected: str) -> None:
    assert expected in starts_error(text)
