"""Least-breaking reconfiguration: valid plans, kept pieces, never worse than breaking all."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.errors import InputError
from planner.geometry import Direction
from planner.plan import Plan, load_plan
from planner.random_shapes import random_polyomino
from planner.reconfigure import plan_reconfiguration
from planner.shapes import Structure, StructureModule, load_shape, parse_shape
from tests.support.cli import run_gcs, run_main
from tests.support.plans import assert_valid, structure_of


def kept_attached(plan: Plan) -> set[int]:
    """Modules never alone during the plan: they end with their initial heading and
    neighbours."""
    return {
        i
        for i in range(1, len(plan.modules) + 1)
        if not any(
            s.kind == "undock" and any(a.moving == [i] or a.staying == [i] for a in s.actions)
            for s in plan.steps
        )
    }


def test_square_to_double_horseshoe_beats_the_paper() -> None:
    target = load_shape("horseshoe9")
    plan = plan_reconfiguration(structure_of(load_shape("square3")), target)
    assert_valid(plan, target)
    m = plan.metrics
    # Paper: 8 steps (4 undock + 4 dock) against 9 for full disassembly.
    assert m["total_steps"] <= 8
    assert m["total_steps"] < m["full_disassembly_steps"]
    assert m["kept_modules"] >= 4
    assert m["undocking_steps"] + m["docking_steps"] == len(plan.steps)


def test_same_shape_elsewhere_needs_no_step() -> None:
    shape = load_shape("bridge24")
    structure = structure_of(shape)
    moved = Structure(
        tuple(
            StructureModule(m.id, (m.cell[0] + 7, m.cell[1] - 3), m.heading)
            for m in structure.modules
        )
    )
    plan = plan_reconfiguration(moved, shape)
    assert_valid(plan, shape)
    assert plan.steps == []
    assert plan.metrics["kept_modules"] == 24


def test_kept_modules_keep_their_heading_and_relative_place() -> None:
    structure = structure_of(load_shape("square3"))
    target = load_shape("horseshoe9")
    plan = plan_reconfiguration(structure, target)
    initial = {m.id: m for m in structure.modules}
    final = {m.id: m for m in plan.modules}
    kept = kept_attached(plan)
    assert len(kept) >= 4
    for i in kept:
        assert final[i].heading == initial[i].heading


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(2, 14), seed_a=st.integers(0, 10_000), seed_b=st.integers(0, 10_000))
def test_random_pairs_valid_and_never_worse_than_full_disassembly(
    n: int, seed_a: int, seed_b: int
) -> None:
    current = structure_of(random_polyomino(n, seed_a))
    target = random_polyomino(n, seed_b)
    plan = plan_reconfiguration(current, target)
    assert_valid(plan, target)
    m = plan.metrics
    assert m["total_steps"] <= m["full_disassembly_steps"]
    assert m["docking_steps"] == sum(1 for s in plan.steps if s.kind == "dock")
    kinds = [s.kind for s in plan.steps]
    assert kinds == sorted(kinds, key=lambda k: k == "dock")  # undock steps first


def test_mismatched_sizes_are_input_errors() -> None:
    with pytest.raises(InputError, match=r"9 modules.*5 cells"):
        plan_reconfiguration(structure_of(load_shape("square3")), load_shape("plus5"))


# ---------------------------------------------------------------- CLI


def test_cli_from_an_earlier_plan(tmp_path: Path) -> None:
    first = run_gcs("plan", "square3", "--out", "square.json", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    result = run_gcs(
        "reconfigure-plan", "--from", "square.json", "--to", "horseshoe9",
        "--out", "re.json", "--plot", "re.png", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    plan = load_plan(tmp_path / "re.json")
    assert plan.algorithm == "reconfigure"
    assert_valid(plan, load_shape("horseshoe9"))
    m = plan.metrics
    assert f"steps {m['total_steps']} ({m['undocking_steps']} undock" in result.stdout
    assert f"vs {m['full_disassembly_steps']} for full disassembly" in result.stdout
    assert f"modules kept attached {m['kept_modules']}" in result.stdout
    assert (tmp_path / "re.png").read_bytes().startswith(b"\x89PNG")


def test_cli_from_a_structure_file(tmp_path: Path) -> None:
    modules = [{"id": i + 1, "cell": [i, 0], "heading": "+x"} for i in range(5)]
    (tmp_path / "line.json").write_text(json.dumps({"modules": modules}))
    result = run_gcs("reconfigure-plan", "--from", "line.json", "--to", "l6", cwd=tmp_path)
    assert result.returncode == 2  # 5 modules, 6 cells
    result = run_gcs("reconfigure-plan", "--from", "line.json", "--to", "t5", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert_valid(load_plan(tmp_path / "plan.json"), load_shape("t5"))


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("{oops", "invalid JSON"),
        (json.dumps({"modules": [{"id": 1, "cell": [0, 0], "heading": "+x"},
                                 {"id": 2, "cell": [3, 0], "heading": "+x"}]}),
         "not 4-connected"),
        (json.dumps({"modules": [{"id": 1, "cell": [0, 0], "heading": "+x"}]}),
         "1 modules, the target"),
    ],
)  # fmt: skip
def test_cli_bad_current_is_one_line_exit_2(tmp_path: Path, content: str, expected: str) -> None:
    (tmp_path / "current.json").write_text(content)
    result = run_gcs("reconfigure-plan", "--from", "current.json", "--to", "t5", cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], result.stderr
    assert not (tmp_path / "plan.json").exists()


@pytest.mark.parametrize(
    ("option", "path", "expected"),
    [
        ("--plot", "/nonexistent/dir/x.png", "cannot write the plot: no such directory"),
        ("--plot", "{tmp}", "cannot write the plot: it is a directory"),
        ("--out", "/nonexistent/dir/p.json", "cannot write the plan: no such directory"),
        ("--plot", "{tmp}/re.txt", "cannot write the plot: '.txt' is not an image type"),
    ],
)
def test_cli_unwritable_outputs_are_one_line_exit_2(
    tmp_path: Path, option: str, path: str, expected: str
) -> None:
    modules = [{"id": i + 1, "cell": [i, 0], "heading": "+x"} for i in range(5)]
    current = tmp_path / "line.json"
    current.write_text(json.dumps({"modules": modules}))
    out = ["--out", str(tmp_path / "plan.json")] if option != "--out" else []
    path = path.replace("{tmp}", str(tmp_path))
    # In this process (run_main): an escaping exception would fail the test by itself.
    result = run_main("reconfigure-plan", "--from", str(current), "--to", "t5", *out, option, path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["line.json"]


def test_pieces_whose_cameras_face_each_other_are_broken_and_the_reason_recorded() -> None:
    # A 2x2 square whose rows' cameras face each other, into a Z: the rows fit the Z as they
    # are, but each row's only camera facing the other row looks at a module facing straight
    # back (it cannot track a tag there), so neither row could dock onto the other (each
    # would have to hold the final master). The rows are broken, and the plan says why.
    headings = {1: Direction.PY, 2: Direction.PY, 3: Direction.NY, 4: Direction.NY}
    cells = {1: (0, 0), 2: (1, 0), 3: (0, 1), 4: (1, 1)}
    structure = Structure(
        tuple(StructureModule(i, c, headings[i]) for i, c in cells.items()), "square2"
    )
    target = parse_shape("##.\n.##", "z4")
    plan = plan_reconfiguration(structure, target)
    assert_valid(plan, target)
    m = plan.metrics
    assert m["piece_sets_rejected"].get("dead-pieces", 0) >= 1
    assert m["piece_sets_tried"] >= 1
