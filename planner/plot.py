"""A picture of a plan (headless, matplotlib's Agg canvas; no display needed).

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

A reconfiguration plan (one with `initial`) gets three panels: (a) the initial structure at
its initial cells with its headings, coloured by the piece each module belongs to once every
undock is done, an arrow per undock action along the direction the moving part leaves
(labelled with the step); (b) the final structure as above (meta-modules, docks, cameras);
(c) magnetic connections after each step, undocks and docks alike, starting from the initial
structure's.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from planner.distance_model import module_positions_after
from planner.geometry import Cell
from planner.plan import DockAction, InitialModule, Plan, PlanModule, UndockAction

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
    """The module sets of the meta-modules `depth` splits below the whole structure (a
    multi plan's split: the waiting part and every part docking into it in that step)."""
    parts_of: dict[frozenset[int], list[frozenset[int]]] = {}
    for step in plan.steps:
        dockers: dict[frozenset[int], list[frozenset[int]]] = {}
        for action in step.actions:
            if isinstance(action, DockAction):
                dockers.setdefault(frozenset(action.waiting), []).append(frozenset(action.docking))
        for waiting, docking in dockers.items():
            parts_of[waiting.union(*docking)] = [waiting, *docking]
    groups = [frozenset(m.id for m in plan.modules)]
    for _ in range(depth):
        deeper: list[frozenset[int]] = []
        for group in groups:
            deeper += parts_of.get(group, [group])
        groups = deeper
    return groups


def colour_groups(plan: Plan) -> list[frozenset[int]]:
    """The deepest meta-modules, down to DEPTH splits, that the palette tells apart (a binary
    plan: DEPTH; a multi split makes up to 5 parts, so a multi plan often stops higher)."""
    groups = meta_module_groups(plan, 1)
    for depth in range(2, DEPTH + 1):
        deeper = meta_module_groups(plan, depth)
        if len(deeper) > len(PALETTE):
            break
        groups = deeper
    return groups


def undock_pieces(plan: Plan) -> list[frozenset[int]]:
    """The module sets left once every undock of the plan is done (the initial components
    split by each undock action into its moving and staying parts)."""
    if plan.initial is None:
        return [frozenset(m.id for m in plan.modules)]
    groups = [frozenset(g) for g in _components_of({m.id: m.cell for m in plan.initial})]
    for step in plan.steps:
        for action in step.actions:
            if not isinstance(action, UndockAction):
                continue
            whole = frozenset(action.moving) | frozenset(action.staying)
            if whole in groups:
                groups.remove(whole)
                groups += [frozenset(action.staying), frozenset(action.moving)]
    return groups


def _components_of(cell_of: dict[int, Cell]) -> list[set[int]]:
    by_cell = {c: i for i, c in cell_of.items()}
    left = set(cell_of)
    found = []
    while left:
        seed = left.pop()
        group, frontier = {seed}, [seed]
        while frontier:
            x, y = cell_of[frontier.pop()]
            for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                other = by_cell.get(n)
                if other in left:
                    left.discard(other)
                    group.add(other)
                    frontier.append(other)
        found.append(group)
    return found


def connections_over_steps(plan: Plan) -> tuple[list[int], int]:
    """Reconfiguration: connections held after steps 0..k (an undock breaks the contacts
    between its parts at their initial cells, a dock makes them at the final cells), and
    the target's number of adjacent pairs."""
    counts, total = connections_by_step(plan)
    if plan.initial is None:
        return counts, total
    initial = {m.id: m.cell for m in plan.initial}
    final = {m.id: m.cell for m in plan.modules}
    held = [_adjacent_pairs(set(initial.values()))]
    for step in plan.steps:
        change = 0
        for action in step.actions:
            if isinstance(action, UndockAction):
                change -= _contacts({initial[i] for i in action.moving}, action.staying, initial)
            else:
                change += _contacts({final[i] for i in action.docking}, action.waiting, final)
        held.append(held[-1] + change)
    return held, total


def _adjacent_pairs(occupied: set[Cell]) -> int:
    return sum(1 for x, y in occupied if (x + 1, y) in occupied) + sum(
        1 for x, y in occupied if (x, y + 1) in occupied
    )


def connections_by_step(plan: Plan) -> tuple[list[int], int]:
    """Cumulative connections after steps 0..k, and the target's number of adjacent pairs.

    The connections are the adjacent pairs within each component, so several parts docking
    into one waiting part also count the contacts they make with each other (multi plans)."""
    cell_of = {m.id: m.cell for m in plan.modules}
    total = _adjacent_pairs(set(cell_of.values()))
    group = {i: frozenset((i,)) for i in cell_of}
    counts = [0]
    for step in plan.steps:
        for action in step.actions:
            if isinstance(action, DockAction):
                members = [*action.docking, *action.waiting]
                joined = frozenset().union(*(group[i] for i in members if i in group))
                for i in joined:
                    group[i] = joined
        counts.append(sum(_adjacent_pairs({cell_of[i] for i in g}) for g in set(group.values())))
    return counts, total


def _contacts(docking: set[Cell], waiting: list[int], cell_of: dict[int, Cell]) -> int:
    count = 0
    for module_id in waiting:
        x, y = cell_of[module_id]
        count += sum(1 for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)) if n in docking)
    return count


def plot_plan(plan: Plan, path: str | Path, title: str | None = None) -> None:
    plan_figure(plan, title).savefig(str(path), dpi=110)


def plan_figure(plan: Plan, title: str | None = None) -> Figure:
    """The plan's picture: two panels, three for a reconfiguration plan (initial first)."""
    if plan.initial is not None:
        return _reconfiguration_figure(plan, title)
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
    return figure


def _reconfiguration_figure(plan: Plan, title: str | None) -> Figure:
    figure = Figure(figsize=(17, 5.5), layout="constrained")
    FigureCanvasAgg(figure)
    before, after, progress = figure.subplots(1, 3, width_ratios=(1.3, 1.3, 1))
    _draw_initial(before, plan)
    _draw_structure(after, plan)
    after.set_title("(b) after: meta-modules (colour), docks (arrow: step), cameras")
    _draw_step_connections(progress, plan)
    undocks = sum(1 for s in plan.steps if s.kind == "undock")
    summary = (
        f"{len(plan.modules)} modules, {len(plan.steps)} steps "
        f"({undocks} undock + {plan.docking_steps} dock)"
    )
    full = plan.metrics.get("full_disassembly_steps")
    if full is not None:
        summary += f", {full} for full disassembly"
    figure.suptitle(f"{title}: {summary}" if title else summary)
    return figure


def _draw_initial(ax: Axes, plan: Plan) -> None:
    """The initial structure: pieces after the undocks (colour), undocks, cameras."""
    assert plan.initial is not None
    width = plan.module_width_m
    half = width / 2
    place = {m.id: (m.cell[0] * width, m.cell[1] * width) for m in plan.initial}
    colour: dict[int, str] = {}
    pieces = sorted(undock_pieces(plan), key=lambda g: (-len(g), min(g)))
    for index, group in enumerate(pieces):
        for module_id in group:
            # Modules broken off alone are grey: only pieces of 2 or more are kept.
            colour[module_id] = PALETTE[index % len(PALETTE)] if len(group) > 1 else "#bab0ac"
    detailed = len(plan.initial) <= DETAIL_MAX_MODULES
    ax.add_collection(
        PolyCollection(
            [_square(place[m.id], half) for m in plan.initial],
            facecolors=[colour[m.id] for m in plan.initial],
            edgecolors="white",
            linewidths=0.8 if detailed else 0.1,
        )
    )
    if detailed:
        _draw_cameras(ax, plan.initial, place, width)
        _draw_undocks(ax, plan, place)
    ax.set_aspect("equal")
    # Room around the structure: undock arrows point out of it.
    xs = [p[0] for p in place.values()]
    ys = [p[1] for p in place.values()]
    ax.set_xlim(min(xs) - 2 * half, max(xs) + 2 * half)
    ax.set_ylim(min(ys) - 2 * half, max(ys) + 2 * half)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    kept = sum(len(g) for g in pieces if len(g) > 1)
    ax.set_title(f"(a) initial: kept pieces (colour, {kept} modules), undocks (arrow: step)")


def _square(centre: tuple[float, float], half: float) -> list[tuple[float, float]]:
    x, y = centre
    return [(x - half, y - half), (x + half, y - half), (x + half, y + half), (x - half, y + half)]


def _draw_undocks(ax: Axes, plan: Plan, place: dict[int, tuple[float, float]]) -> None:
    """An arrow per undock action, from the joint (a moving module touching the staying
    part, the one nearest the middle of the joint) along the way the moving part leaves."""
    assert plan.initial is not None
    width = plan.module_width_m
    cell_of = {m.id: m.cell for m in plan.initial}
    for step in plan.steps:
        for action in step.actions:
            if not isinstance(action, UndockAction):
                continue
            dx, dy = action.direction.vector
            x, y = place[_joint_module(action, cell_of)]
            ax.annotate(
                "",
                xy=(x + dx * 0.4 * width, y + dy * 0.4 * width),
                xytext=(x - dx * 0.5 * width, y - dy * 0.5 * width),
                arrowprops={"arrowstyle": "-|>", "color": "#b0182c", "lw": 1.6},
                annotation_clip=False,
                zorder=5,
            )
            if len(plan.initial) <= STEP_LABEL_MAX_MODULES:
                _step_label(ax, step.index, (x, y), (dx, dy), width, len(plan.initial))


def _joint_module(action: UndockAction, cell_of: dict[int, Cell]) -> int:
    dx, dy = action.direction.vector
    staying = {cell_of[i] for i in action.staying}
    at_joint = [i for i in action.moving if (cell_of[i][0] - dx, cell_of[i][1] - dy) in staying]
    if not at_joint:  # the parts touch only where they had moved apart before
        return min(action.moving)
    across = {i: cell_of[i][0] * -dy + cell_of[i][1] * dx for i in at_joint}
    middle = (min(across.values()) + max(across.values())) / 2
    return min(at_joint, key=lambda i: (abs(across[i] - middle), i))


def _step_label(
    ax: Axes,
    index: int,
    at: tuple[float, float],
    direction: tuple[int, int],
    width: float,
    modules: int,
) -> None:
    x, y = at
    dx, dy = direction
    px, py = -dy, dx
    ax.text(
        x + dx * 0.5 * width + px * 0.22 * width,
        y + dy * 0.5 * width + py * 0.22 * width,
        str(index),
        fontsize=7 if modules <= 60 else 5,
        ha="center",
        va="center",
        zorder=6,
        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8},
    )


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
    for index, group in enumerate(colour_groups(plan)):
        for module_id in group:
            colour[module_id] = PALETTE[index % len(PALETTE)]
    squares = [_square(place[m.id], half) for m in plan.modules]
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
        _draw_cameras(ax, plan.modules, place, plan.module_width_m)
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


def _draw_cameras(
    ax: Axes,
    modules: Sequence[PlanModule | InitialModule],
    place: dict[int, tuple[float, float]],
    width: float,
) -> None:
    triangles = []
    for m in modules:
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
            if len(plan.modules) <= STEP_LABEL_MAX_MODULES:
                _step_label(ax, step.index, (x, y), (dx, dy), width, len(plan.modules))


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


def _draw_step_connections(ax: Axes, plan: Plan) -> None:
    counts, total = connections_over_steps(plan)
    steps = list(range(len(counts)))
    undocks = sum(1 for s in plan.steps if s.kind == "undock")
    ax.plot(steps, counts, marker="o", color=PALETTE[0], label="connections held")
    ax.axhline(total, color="black", ls="--", lw=1, label=f"target: {total}")
    if undocks:
        ax.axvspan(0, undocks, color=PALETTE[3], alpha=0.08, label="undock steps")
    ax.set_xlabel("step")
    ax.set_ylabel("magnetic connections")
    ax.set_xticks(steps if len(steps) <= 25 else steps[:: max(1, len(steps) // 20)])
    ax.set_ylim(0, max([total, *counts]) * 1.08 + 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("(c) connections over the undock and dock steps")
