"""Which module goes to which target cell, and where the target sits: the distance reference.

A placement is a translation T (metres, 3-D) of the target: cell c sits at T + w*(c, 0).
For a fixed placement the cheapest module-to-cell assignment, each module flying straight,
is a linear assignment problem (scipy.optimize.linear_sum_assignment on Euclidean costs).

The reference (`reference_placement`) is the minimum of that cost over placements: a lower
bound on every plan's total distance, since a module's flight ends at its final place and is
never shorter than the straight line, and every plan's final structure is some translation of
the target. The minimum over all translations is not computed exactly (it is a minimum of
convex Weber problems over n! assignments); we search
  1. the candidates "target cell c on module i's start" (T = s_i - w*c) for every (i, c) when
     n * n <= FULL_CANDIDATES_MAX, else for the NEAR modules nearest the geometric median of
     the starts and the NEAR cells nearest the target's centroid, the CANDIDATES_LARGE best
     of those by a cheap proxy (the target shrunk to its centroid); plus "centroid on the
     geometric median";
  2. from the best REFINE_FROM of those, alternating refinement: the best continuous T for
     the current assignment (minimise the sum of distances, scipy.optimize.minimize), then
     the best assignment for that T, until the cost stops falling.
The result can only overestimate the true minimum (it is attained by an actual placement),
so a plan/reference ratio below 1 is impossible and a ratio near 1 means near-optimal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment, minimize
from scipy.spatial.distance import cdist

from planner.geometry import Cell

FULL_CANDIDATES_MAX = 64 * 64
CANDIDATES_LARGE = 24
NEAR = 12  # large instances: modules nearest the median x cells nearest the centroid
REFINE_FROM = 3
MAX_REFINE_ROUNDS = 12
IMPROVEMENT_TOL = 1e-9


@dataclass(frozen=True)
class Placement:
    """A translation of the target and the best assignment for it."""

    translation: np.ndarray  # (3,) metres
    cell_of_module: np.ndarray  # (n,) index into the cell list, per module index
    cost_m: float  # sum of straight-line distances


def cell_positions(cells: list[Cell], width: float) -> np.ndarray:
    """(n, 3) positions of the cells relative to the translation (z = 0)."""
    array = np.asarray(cells, dtype=float) * width
    return np.column_stack([array, np.zeros(len(cells))])


def assign(starts: np.ndarray, offsets: np.ndarray, translation: np.ndarray) -> Placement:
    """The cheapest assignment of modules (rows of `starts`) to cells at `translation`."""
    costs = cdist(starts, offsets + translation)
    rows, cols = linear_sum_assignment(costs)
    cell_of = np.empty(len(starts), dtype=int)
    cell_of[rows] = cols
    return Placement(np.asarray(translation, float), cell_of, float(costs[rows, cols].sum()))


def assign_fixing(
    starts: np.ndarray, offsets: np.ndarray, translation: np.ndarray, module: int, cell: int
) -> Placement:
    """As `assign`, with module index `module` forced onto cell index `cell`."""
    costs = cdist(starts, offsets + translation)
    big = costs.max() * len(starts) + 1.0
    costs[module, :] = big
    costs[:, cell] = big
    costs[module, cell] = 0.0
    rows, cols = linear_sum_assignment(costs)
    cell_of = np.empty(len(starts), dtype=int)
    cell_of[rows] = cols
    true = cdist(starts, offsets + translation)
    return Placement(np.asarray(translation, float), cell_of, float(true[rows, cols].sum()))


def best_translation(points: np.ndarray, start: np.ndarray) -> np.ndarray:
    """The T minimising sum |points_i - T| (a Weber point), from `start`."""
    if len(points) == 1:
        return points[0].copy()
    eps = 1e-9  # smooths the norm at the points so the gradient is defined everywhere

    def objective(t: np.ndarray) -> tuple[float, np.ndarray]:
        diff = t - points
        norms = np.sqrt((diff * diff).sum(axis=1) + eps)
        return float(norms.sum()), (diff / norms[:, None]).sum(axis=0)

    result = minimize(objective, start, jac=True, method="L-BFGS-B")
    best = result.x if result.fun <= objective(start)[0] else start
    return np.asarray(best, float)


def refine(starts: np.ndarray, offsets: np.ndarray, placement: Placement) -> Placement:
    """Alternate best translation and best assignment until the cost stops falling."""
    best = placement
    for _ in range(MAX_REFINE_ROUNDS):
        implied = starts - offsets[best.cell_of_module]
        translation = best_translation(implied, best.translation)
        candidate = assign(starts, offsets, translation)
        if candidate.cost_m >= best.cost_m - IMPROVEMENT_TOL:
            break
        best = candidate
    return best


def candidate_translations(starts: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Translations putting some cell on some module's start, best-looking first."""
    n = len(starts)
    # T = s_i - offset_c for every (i, c).
    all_t = (starts[:, None, :] - offsets[None, :, :]).reshape(-1, 3)
    centroid = offsets.mean(axis=0)
    median = best_translation(starts, starts.mean(axis=0))
    extra = (median - centroid)[None, :]
    if n * n <= FULL_CANDIDATES_MAX:
        return np.vstack([extra, all_t])
    # Large: modules near the median on cells near the centroid (the rest cannot be best by
    # much), ranked by a proxy: the whole target shrunk to its centroid.
    near_modules = np.argsort(np.linalg.norm(starts - median, axis=1))[:NEAR]
    near_cells = np.argsort(np.linalg.norm(offsets - centroid, axis=1))[:NEAR]
    some_t = (starts[near_modules][:, None, :] - offsets[near_cells][None, :, :]).reshape(-1, 3)
    proxy = cdist(some_t + centroid, starts).sum(axis=1)
    keep = np.argsort(proxy, kind="stable")[:CANDIDATES_LARGE]
    return np.vstack([extra, some_t[keep]])


def reference_placement(starts: np.ndarray, cells: list[Cell], width: float) -> Placement:
    """The best placement found (see the module docstring): the distance reference."""
    offsets = cell_positions(cells, width)
    scored = [assign(starts, offsets, t) for t in candidate_translations(starts, offsets)]
    scored.sort(key=lambda p: p.cost_m)
    refined = [refine(starts, offsets, p) for p in scored[:REFINE_FROM]]
    return min(refined, key=lambda p: p.cost_m)
