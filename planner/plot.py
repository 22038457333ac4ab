"""A picture of an assembly plan (headless, matplotlib's Agg canvas; no display needed).

Panel (a), like the paper's Fig. 4: the target cells coloured by the meta-module they are
assembled in (the parts of the top-level splits, down to DEPTH levels: up to 8 colours), an
arrow per dock action from the docking master towards its tag module labelled with the step,
each module's camera as a triangle pointing along its heading, the final master outlined.
If the modules carry start positions, their starts (dots) and straight lines from start to
final place are drawn too. Coordinates are metres (cells times the module width; with starts,
the final places the distance model computes). Panel (b): magnetic connections made so far
(4-adjacent module pairs in one component) after each docking step, the target's total dashed.
Arrows and cameras are left out above DETAIL_MAX_MODULES modules and step labels above
STEP_LABEL_MAX_MODULES, where they would be noise.
"""

from __future__ import annotations

from pathlib import Path

from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from planner.distance_model import module_positions_after
from planner.geometry import Cell
from planner.plan import DockAction, Plan

DEPTH = 3
DETAIL_MAX_MODULES = 300
STEP_LABEL_MAX_MODULES = 100
PALETTE = (
    "#4e79a7",
    "#f28e2b",
    "#59a14f",
    "#e15759",
    "#b07aa1",
    "#76b7b2",
    "#edc948",
    "#9c755f",
)


def meta_module_groups(plan: Plan, depth: int = DEPTH) -> list[frozenset[int]]:
    """The module sets of the meta-modules `depth` splits below the whole structure."""
    by_union: dict[frozenset[int], DockAction] = {}
    for step in plan.steps:
        for action in step.actions:
            if isinstance(action, DockAction):
                by_union[frozenset(action.docking) | frozenset(action.waiting)] = action
    groups = [frozenset(m.id for m in plan.modules)]
    for _ in range(depth):
        deeper: list[frozenset[int]] = []
        for group in groups:
            action = by_union.get(group)
            if action is None:
                deeper.append(group)
            else:
                deeper += [frozenset(action.waiting), frozenset(action.docking)]
        groups = deeper
    return groups


def connections_by_step(plan: Plan) -> tuple[list[int], int]:
    """Cumulative connections after steps 0..k, and the target's number of adjacent pairs."""
    cell_of = {m.id: m.cell for m in plan.modules}
    occupied = set(cell_of.values())
    total = sum(1 for x, y in occupied if (x + 1, y) in occupied) + sum(
        1 for x, y in occupied if (x, y + 1) in occupied
    )
    counts = [0]
    for step in plan.steps:
        made = 0
        for action in step.actions:
            if isinstance(action, DockAction):
                made += _contacts({cell_of[i] for i in action.docking}, action.waiting, cell_of)
        counts.append(counts[-1] + made)
    return counts, total


def _contacts(docking: set[Cell], waiting: list[int], cell_of: dict[int, Cell]) -> int:
    count = 0
    for module_id in waiting:
        x, y = cell_of[module_id]
        count += sum(1 for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)) if n in docking)
    return count


def plot_plan(plan: Plan, path: str | Path, title: str | None = None) -> None:
    figure = Figure(figsize=(12, 5.5), layout="constrained")
    FigureCanvasAgg(figure)
    structure, progress = figure.subplots(1, 2, width_ratios=(1.5, 1))
    _draw_structure(structure, plan)
    _draw_connections(progress, plan)
    n = len(plan.modules)
    lower = plan.metrics.get("lower_bound_steps")
    summary = f"{n} modules, {plan.docking_steps} docking steps"
    if lower is not None:
        summary += f" (lower bound {lower})"
    figure.suptitle(f"{title}: {summary}" if title else summary)
    figure.savefig(str(path), dpi=110)


def _places(plan: Plan) -> dict[int, tuple[float, float]]:
    width = plan.module_width_m
    final = module_positions_after(plan)
    if final is not None:
        return {i: (p[0], p[1]) for i, p in final.items()}
    return {m.id: (m.cell[0] * width, m.cell[1] * width) for m in plan.modules}


def _draw_structure(ax: Axes, plan: Plan) -> None:
    width = plan.module_width_m
    half = width / 2
    place = _places(plan)
    colour: dict[int, str] = {}
    for index, group in enumerate(meta_module_groups(plan)):
        for module_id in group:
            colour[module_id] = PALETTE[index % len(PALETTE)]
    squares = []
    for m in plan.modules:
        x, y = place[m.id]
        squares.append(
            [(x - half, y - half), (x + half, y - half), (x + half, y + half), (x - half, y + half)]
        )
    ax.add_collection(
        PolyCollection(
            squares,
            facecolors=[colour[m.id] for m in plan.modules],
            edgecolors="white",
            linewidths=0.8 if len(plan.modules) <= DETAIL_MAX_MODULES else 0.1,
        )
    )
    detailed = len(plan.modules) <= DETAIL_MAX_MODULES
    if detailed:
        _draw_cameras(ax, plan, place)
        _draw_docks(ax, plan, place)
    if any(m.start is not None for m in plan.modules):
        _draw_starts(ax, plan, place)
    master = place[plan.master]
    ax.add_patch(_square_outline(master, half))
    ax.annotate(
        "master",
        (master[0], master[1] + half),
        xytext=(0, 3),
        textcoords="offset points",
        ha="center",
        va="bottom",
        fontsize=8,
        fontweight="bold",
        zorder=7,
        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "black", "lw": 0.6},
    )
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.margins(0.08)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("(a) meta-modules (colour), docks (arrow: step), cameras (triangles)")


def _square_outline(centre: tuple[float, float], half: float) -> Rectangle:
    return Rectangle(
        (centre[0] - half, centre[1] - half),
        2 * half,
        2 * half,
        fill=False,
        edgecolor="black",
        linewidth=2.5,
        zorder=4,
    )


def _draw_cameras(ax: Axes, plan: Plan, place: dict[int, tuple[float, float]]) -> None:
    width = plan.module_width_m
    triangles = []
    for m in plan.modules:
        x, y = place[m.id]
        dx, dy = m.heading.vector
        px, py = -dy, dx
        tip = (x + dx * 0.42 * width, y + dy * 0.42 * width)
        base = (x + dx * 0.18 * width, y + dy * 0.18 * width)
        side = 0.14 * width
        triangles.append(
            [
                tip,
                (base[0] + px * side, base[1] + py * side),
                (base[0] - px * side, base[1] - py * side),
            ]
        )
    ax.add_collection(PolyCollection(triangles, facecolors="black", edgecolors="none", zorder=3))


def _draw_docks(ax: Axes, plan: Plan, place: dict[int, tuple[float, float]]) -> None:
    width = plan.module_width_m
    fontsize = 7 if len(plan.modules) <= 60 else 5
    for step in plan.steps:
        for action in step.actions:
            if not isinstance(action, DockAction):
                continue
            x, y = place[action.docking_master]
            dx, dy = action.direction.vector
            ax.annotate(
                "",
                xy=(x + dx * 0.95 * width, y + dy * 0.95 * width),
                xytext=(x - dx * 0.15 * width, y - dy * 0.15 * width),
                arrowprops={"arrowstyle": "-|>", "color": "#222222", "lw": 1.2},
                zorder=5,
            )
            if len(plan.modules) > STEP_LABEL_MAX_MODULES:
                continue
            px, py = -dy, dx
            ax.text(
                x + dx * 0.5 * width + px * 0.22 * width,
                y + dy * 0.5 * width + py * 0.22 * width,
                str(step.index),
                fontsize=fontsize,
                ha="center",
                va="center",
                zorder=6,
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8},
            )


def _draw_starts(ax: Axes, plan: Plan, place: dict[int, tuple[float, float]]) -> None:
    for m in plan.modules:
        if m.start is None:
            continue
        end = place[m.id]
        ax.plot([m.start[0], end[0]], [m.start[1], end[1]], color="grey", lw=0.6, ls="--", zorder=1)
    starts = [m.start for m in plan.modules if m.start is not None]
    ax.scatter(
        [s[0] for s in starts], [s[1] for s in starts], s=10, color="grey", zorder=2, label="start"
    )
    ax.legend(loc="upper right", fontsize=7)


def _draw_connections(ax: Axes, plan: Plan) -> None:
    counts, total = connections_by_step(plan)
    steps = list(range(len(counts)))
    ax.plot(steps, counts, marker="o", color=PALETTE[0], label="connections made")
    ax.axhline(total, color="black", ls="--", lw=1, label=f"target: {total}")
    ax.set_xlabel("docking step")
    ax.set_ylabel("magnetic connections")
    ax.set_xticks(steps if len(steps) <= 25 else steps[:: max(1, len(steps) // 20)])
    ax.set_ylim(0, total * 1.08 + 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("(b) connections over the docking steps")
