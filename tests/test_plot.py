"""The plan picture: a reconfiguration plan shows its initial structure, undocks and docks."""

from __future__ import annotations

from matplotlib.collections import PolyCollection

from planner.api import make_plan
from planner.plan import Plan, UndockAction
from planner.plot import connections_over_steps, plan_figure, undock_pieces
from planner.reconfigure import plan_reconfiguration
from planner.shapes import load_shape
from tests.support.plans import structure_of


def square_to_horseshoe() -> Plan:
    return plan_reconfiguration(structure_of(load_shape("square3")), load_shape("horseshoe9"))


def centroids(collection: PolyCollection, corners: int) -> list[tuple[float, float]]:
    """Centroids of the polygons of a collection (module squares: 4, cameras: 3 corners)."""
    return sorted(
        (round(float(v[:corners, 0].mean()), 3), round(float(v[:corners, 1].mean()), 3))
        for v in (path.vertices for path in collection.get_paths())
    )


def centres(cells: list[tuple[int, int]], width: float) -> list[tuple[float, float]]:
    return sorted((round(x * width, 3), round(y * width, 3)) for x, y in cells)


def test_reconfiguration_plot_draws_the_initial_structure_then_the_final_one() -> None:
    plan = square_to_horseshoe()
    assert plan.initial is not None
    figure = plan_figure(plan, "square3 -> horseshoe9")
    initial_ax, final_ax, _ = figure.axes
    assert initial_ax.get_title().startswith("(a) initial")
    assert final_ax.get_title().startswith("(b) after")
    width = plan.module_width_m
    squares, cameras = initial_ax.collections[:2]
    initial_centres = centres([m.cell for m in plan.initial], width)
    final_centres = centres([m.cell for m in plan.modules], width)
    assert initial_centres != final_centres  # the square is not the horseshoe
    assert centroids(squares, 4) == initial_centres
    assert centroids(final_ax.collections[0], 4) == final_centres
    # One camera per initial module, pointing along its initial heading: the triangle's
    # centroid lies off the square's centre in the heading's direction.
    expected = sorted(
        (round(m.cell[0] * width + m.heading.vector[0] * 0.26 * width, 3),
         round(m.cell[1] * width + m.heading.vector[1] * 0.26 * width, 3))
        for m in plan.initial
    )  # fmt: skip
    assert centroids(cameras, 3) == expected


def test_reconfiguration_plot_has_an_arrow_per_undock_and_per_dock() -> None:
    plan = square_to_horseshoe()
    undocks = sum(len(s.actions) for s in plan.steps if s.kind == "undock")
    docks = sum(len(s.actions) for s in plan.steps if s.kind == "dock")
    assert undocks > 0 and docks > 0
    initial_ax, final_ax, _ = plan_figure(plan).axes
    arrows = [a for a in initial_ax.texts if getattr(a, "arrow_patch", None) is not None]
    assert len(arrows) == undocks
    arrows = [a for a in final_ax.texts if getattr(a, "arrow_patch", None) is not None]
    assert len(arrows) == docks


def test_pieces_and_connections_follow_the_undocks() -> None:
    plan = square_to_horseshoe()
    pieces = undock_pieces(plan)
    assert sum(len(p) for p in pieces) == len(plan.modules)
    assert len(pieces) == plan.metrics["pieces"]
    assert sum(len(p) for p in pieces if len(p) > 1) == plan.metrics["kept_modules"]
    counts, total = connections_over_steps(plan)
    undock_steps = plan.metrics["undocking_steps"]
    assert counts[0] == 12  # a 3x3 square has 12 magnetic joints
    assert counts == sorted(counts[: undock_steps + 1], reverse=True) + counts[undock_steps + 1 :]
    assert counts[-1] == total
    assert all(isinstance(a, UndockAction) for s in plan.steps[:undock_steps] for a in s.actions)


def test_assembly_plot_keeps_two_panels() -> None:
    figure = plan_figure(make_plan(load_shape("square3")))
    assert len(figure.axes) == 2
    assert figure.axes[0].get_title().startswith("(a) meta-modules")
