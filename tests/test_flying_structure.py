"""Reading the flying structure from the agents' latch reports and the vehicles' headings
(gcs/flying_structure.py), as `modquad-gcs reconfigure SHAPE` without --from does."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.flying_structure import (
    ModuleReport,
    StructureReportError,
    latches_of,
    structure_from_reports,
)
from gcs.staging import face_towards
from planner.geometry import Direction
from planner.random_shapes import random_polyomino
from planner.shapes import Structure, StructureModule


def reports_of(structure: Structure, yaw_noise_deg: float = 0.0, seed: int = 0) -> dict:
    """What each module's latch sensor and heading would say."""
    rng = random.Random(seed)
    held = latches_of(structure)
    return {
        m.id: ModuleReport(
            m.heading.yaw_deg + rng.uniform(-yaw_noise_deg, yaw_noise_deg), held[m.id]
        )
        for m in structure.modules
    }


def normalised(structure: Structure) -> set:
    """Cells relative to the lowest id's, with headings: the same structure anywhere."""
    first = min(structure.modules, key=lambda m: m.id).cell
    return {
        (m.id, (m.cell[0] - first[0], m.cell[1] - first[1]), m.heading) for m in structure.modules
    }


def random_structure(n: int, seed: int) -> Structure:
    rng = random.Random(seed)
    cells = sorted(random_polyomino(n, seed).cells)
    ids = rng.sample(range(1, 3 * n + 1), n)
    return Structure(
        tuple(
            StructureModule(i, c, rng.choice(list(Direction)))
            for i, c in zip(ids, cells, strict=True)
        )
    )


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 40), st.integers(0, 10_000))
def test_any_structure_is_read_back_from_its_reports(n: int, seed: int) -> None:
    structure = random_structure(n, seed)
    read = structure_from_reports(reports_of(structure, yaw_noise_deg=10.0, seed=seed))
    assert normalised(read) == normalised(structure)
    assert min(m.cell[0] for m in read.modules) == min(m.cell[1] for m in read.modules) == 0


def test_the_square_with_a_loose_module_beside_it() -> None:
    cells = [(x, y) for y in range(3) for x in range(3)]
    square = Structure(tuple(StructureModule(i + 1, c, Direction.PY) for i, c in enumerate(cells)))
    reports = reports_of(square)
    reports[10] = ModuleReport(37.0, {})  # flying alone: not part of the structure
    read = structure_from_reports(reports)
    assert sorted(m.id for m in read.modules) == list(range(1, 10))
    assert normalised(read) == normalised(square)


def _pair(heading_b: Direction = Direction.PX) -> dict:
    # Module 1 faces east; its left face (north) holds module 2's back face.
    b_yaw = heading_b.yaw_deg
    return {
        1: ModuleReport(0.0, {"left": 2}),
        2: ModuleReport(b_yaw, {face_towards(heading_b, Direction.NY).value: 1}),
    }


def test_a_structure_holds_a_latch_on_every_face_that_looks_at_a_neighbour() -> None:
    # 1 faces north at (0, 0); 2 faces east at (1, 0), so 1's right face and 2's back face meet.
    pair = Structure(
        (StructureModule(1, (0, 0), Direction.PY), StructureModule(2, (1, 0), Direction.PX))
    )
    assert latches_of(pair) == {1: {"right": 2}, 2: {"back": 1}}


def test_a_pair_gets_cells_from_the_faces_and_headings() -> None:
    read = structure_from_reports(_pair(Direction.NY))
    assert {m.id: (m.cell, m.heading) for m in read.modules} == {
        1: ((0, 0), Direction.PX),
        2: ((0, 1), Direction.NY),
    }


@pytest.mark.parametrize(
    ("reports", "message"),
    [
        ({1: ModuleReport(0.0, {}), 2: ModuleReport(90.0, {})}, "nothing is docked"),
        (
            {1: ModuleReport(0.0, {"left": 5})},
            "module 1 is latched to module 5, which is not heard",
        ),
        ({1: ModuleReport(0.0, {"left": 2}), 2: ModuleReport(0.0, {})}, "but 2 reports none to 1"),
        (
            {**_pair(), 3: ModuleReport(0.0, {"front": 4}), 4: ModuleReport(180.0, {"front": 3})},
            "the fleet flies 2 structures ([1, 2]; [3, 4])",
        ),
        (  # 2 says 1 is on its front, but 1 put it north of itself: 2 faces east, 1 is south
            {1: ModuleReport(0.0, {"left": 2}), 2: ModuleReport(0.0, {"front": 1})},
            "module 2's front face is latched to 1, which is not on that side",
        ),
    ],
)
def test_reports_that_are_not_one_structure_say_why(reports: dict, message: str) -> None:
    with pytest.raises(StructureReportError) as raised:
        structure_from_reports(reports)
    assert message in str(raised.value)


def test_latches_that_do_not_close_on_the_grid_are_refused() -> None:
    # 2 is north of 1 and 3 east of 1, so 2's front (east) face cannot hold 3.
    reports = {
        1: ModuleReport(0.0, {"left": 2, "front": 3}),
        2: ModuleReport(0.0, {"right": 1, "front": 3}),
        3: ModuleReport(0.0, {"back": 1, "left": 2}),
    }
    with pytest.raises(StructureReportError, match="disagree"):
        structure_from_reports(reports)
