"""Master selection (betweenness, degree-4 exclusion, tie-breaks) and ORIENTMASTER."""

from __future__ import annotations

import pytest

from planner.geometry import Direction, step
from planner.master import EXACT_BETWEENNESS_MAX_MODULES, orient_master, select_master
from planner.shapes import load_shape, parse_shape


def cells(ascii_art: str) -> set[tuple[int, int]]:
    return set(parse_shape(ascii_art, "test").cells)


def test_line_master_is_the_middle_module() -> None:
    assert select_master(cells("#####\n")) == (2, 0)


def test_cross_centre_is_excluded_for_having_no_free_face() -> None:
    plus = cells(".#.\n###\n.#.\n")
    master = select_master(plus)
    # The centre is the most central module but all four faces are taken; the four arms tie
    # (same betweenness, one neighbour each) and the lower median in reading order wins:
    # reading order is top (1,2), left (0,1), right (2,1), bottom (1,0).
    assert master != (1, 1)
    assert master == (0, 1)


def test_square_master_is_an_edge_middle_not_the_centre() -> None:
    master = select_master(load_shape("square3").cells)
    assert master in {(1, 2), (0, 1), (2, 1), (1, 0)}
    assert master == (0, 1)


def test_betweenness_tie_goes_to_the_fewest_neighbours() -> None:
    # I-beam: the stem's middle and the two flange middles have equal betweenness; the stem
    # has two neighbours, the flange middles three.
    assert select_master(cells("###\n.#.\n###\n")) == (1, 1)


def test_tie_on_everything_takes_the_lower_median_in_reading_order() -> None:
    assert select_master(cells("##\n")) == (0, 0)
    assert select_master(cells("#\n")) == (0, 0)


def test_large_shapes_get_a_reproducible_master_near_an_edge_middle() -> None:
    width, height = 20, 21
    square = {(x, y) for x in range(width) for y in range(height)}
    assert len(square) > EXACT_BETWEENNESS_MAX_MODULES  # the coarsened estimate is used
    master = select_master(square)
    assert select_master(square) == master
    # Interior modules have four neighbours; of the boundary, edge middles are most central.
    assert master[0] in (0, width - 1) or master[1] in (0, height - 1)
    middles = [(0, 10), (19, 10), (9.5, 0), (9.5, 20)]
    assert min(abs(master[0] - mx) + abs(master[1] - my) for mx, my in middles) <= 3


@pytest.mark.parametrize("name", ["square3", "line5", "l6", "t5", "plus5", "ring12", "bridge24"])
def test_orient_master_points_at_an_empty_cell(name: str) -> None:
    shape = load_shape(name).cells
    master = select_master(shape)
    assert step(master, orient_master(shape, master)) not in shape


def test_orient_master_prefers_a_face_looking_out_of_the_shape() -> None:
    plus = cells(".#.\n###\n.#.\n")
    assert orient_master(plus, (0, 1)) == Direction.NX
    ring = cells("####\n#..#\n#..#\n####\n")
    # (0, 1) looks out of the ring (-x) or into its hole (+x): outward wins.
    assert orient_master(ring, (0, 1)) == Direction.NX
    hourglass = load_shape("hourglass41").cells
    # (1, 5) has a free face only towards the hole, so that is the heading.
    assert orient_master(hourglass, (1, 5)) == Direction.PX


def test_orient_master_refuses_a_module_with_four_neighbours() -> None:
    with pytest.raises(ValueError, match="all four faces"):
        orient_master(cells(".#.\n###\n.#.\n"), (1, 1))
