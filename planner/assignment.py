"""Which module goes to which target cell, and where the target sits: the distance reference.

A placement is a translation T (metres, 3-D) of the target: cell c sits at T + w*(c, 0).
For a fixed placement the cheapest module-to-cell assignment, each module flying straight,
is a linear assignment problem (scipy.optimize.linear_sum_assignment on Euclidean costs).

The reference (`reference_placement`) is the minimum of that cost over placements: a lower
bound on every plan's total distance, since a module's flight ends at its final place and is
never shorter than the straight line, and every plan's final structure is some translation of
the target. The minimum over all translations is not computed exactly (it is a minimum of
convex Weber problems over n! assignments); we search
  1. the candidates "target cell c on module i's start" (T = s_i - w*c) for every (i, c) up
     to EXACT_ROOTS_MAX modules (only the REFINE_FROM cheapest are assigned, found through the
     bound described below), else for the NEAR modules nearest the geometric median of
     the starts and the NEAR cells nearest the target's centroid, the CANDIDATES_LARGE best
     of those by a cheap proxy (the target shrunk to its centroid); plus "centroid on the
     geometric median";
  2. from the best REFINE_FROM of those (1 above EXACT_ROOTS_MAX modules), alternating refinement: the best continuous T for
     the current assignment (minimise the sum of distances, scipy.optimize.minimize), then
     the best assignment for that T, until the cost stops falling.
The result can only overestimate the true minimum (it is attained by an actual placement),
so a plan/reference ratio below 1 is impossible and a ratio near 1 means near-optimal.

The attainable placements (`best_root_placements`). Under the distance model one module of
every plan never moves (the module on the waiting side of every dock it takes part in), so a
plan's final structure sits at T = s_i - w*c for the module i that never moved and its cell c,
and the plan flies at least the optimal assignment with i fixed on c (`assign_fixing`). The
minimum of that over all n*n pairs (i, c) is a tighter lower bound than the one above, and it
is exact: every pair is bounded from below by sum_i min_c |s_i - T - w*c| (each module to its
nearest cell, a KD-tree query), the pairs are evaluated in the order of that bound and the
search stops when the bound reaches the best found (measured: about 5 % of the pairs). Above
EXACT_ROOTS_MAX modules (the bound costs n**3 queries) only ROOTS_POOL_LARGE pairs near the
continuous reference are evaluated, so the value is then an estimate from above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment, minimize
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from planner.geometry import Cell

FULL_CANDIDATES_MAX = 64 * 64
CANDIDATES_LARGE = 8
NEAR = 12  # large instances: modules nearest the median x cells nearest the centroid
REFINE_FROM = 3
MAX_REFINE_ROUNDS = 12
IMPROVEMENT_TOL = 1e-9
IMPROVEMENT_REL = 1e-6  # a round must gain a millionth of the cost to go on
EXACT_ROOTS_MAX = 128
ROOTS_POOL_LARGE = 6
LB_CHUNK = 2**20  # KD-tree queries per chunk (bounds memory)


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
        if candidate.cost_m >= best.cost_m * (1 - IMPROVEMENT_REL) - IMPROVEMENT_TOL:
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


def _cheapest_by_bound(starts: np.ndarray, offsets: np.ndarray, count: int) -> list[Placement]:
    """The `count` cheapest of the candidates T = s_i - offset_c (the same as assigning every
    candidate, without assigning most of them: see `nearest_cell_bounds`)."""
    bounds = nearest_cell_bounds(starts, offsets)
    translations = (starts[:, None, :] - offsets[None, :, :]).reshape(-1, 3)
    found: list[Placement] = []
    for flat in np.argsort(bounds, kind="stable"):
        if len(found) >= count and bounds[flat] >= found[count - 1].cost_m:
            break
        found.append(assign(starts, offsets, translations[flat]))
        found.sort(key=lambda p: p.cost_m)
        del found[count:]
    return found


def reference_placement(starts: np.ndarray, cells: list[Cell], width: float) -> Placement:
    """The best placement found (see the module docstring): the distance reference."""
    offsets = cell_positions(cells, width)
    if len(starts) <= EXACT_ROOTS_MAX:
        scored = _cheapest_by_bound(starts, offsets, REFINE_FROM)
        centroid = offsets.mean(axis=0)
        scored.append(
            assign(starts, offsets, best_translation(starts, starts.mean(axis=0)) - centroid)
        )
    else:
        scored = [assign(starts, offsets, t) for t in candidate_translations(starts, offsets)]
    scored.sort(key=lambda p: p.cost_m)
    # Large: each assignment is a dense n x n problem (about 0.5 s at 1,000 modules).
    count = REFINE_FROM if len(starts) <= EXACT_ROOTS_MAX else 1
    refined = [refine(starts, offsets, p) for p in scored[:count]]
    return min(refined, key=lambda p: p.cost_m)


@dataclass(frozen=True)
class RootPlacement:
    """A placement attained by leaving `module` unmoved on `cell` (indices into the lists)."""

    module: int
    cell: int
    placement: Placement


def nearest_cell_bounds(starts: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(n*n,) lower bounds: for T = s_i - offset_c (index i*n + c), sum_j min_c' |s_j - T - o_c'|."""
    n = len(starts)
    translations = (starts[:, None, :] - offsets[None, :, :]).reshape(-1, 3)
    tree = cKDTree(offsets)
    bounds = np.empty(len(translations))
    per_chunk = max(1, LB_CHUNK // n)
    for lo in range(0, len(translations), per_chunk):
        block = translations[lo : lo + per_chunk]
        queries = (starts[None, :, :] - block[:, None, :]).reshape(-1, 3)
        distances, _ = tree.query(queries)
        bounds[lo : lo + per_chunk] = distances.reshape(len(block), n).sum(axis=1)
    return bounds


def best_root_placements(
    starts: np.ndarray,
    offsets: np.ndarray,
    count: int,
    allowed_cells: set[int] | None = None,
    near: np.ndarray | None = None,
) -> list[RootPlacement]:
    """The `count` cheapest placements T = s_i - offset_c with module i fixed on cell c.

    Exact up to EXACT_ROOTS_MAX modules (bound-ordered search, see the module docstring);
    beyond, the ROOTS_POOL_LARGE pairs whose T lies nearest `near` (a good translation).
    `allowed_cells` restricts c (e.g. to cells where a master's camera can face out).
    """
    n = len(starts)
    cells = np.arange(n) if allowed_cells is None else np.array(sorted(allowed_cells))
    if n <= EXACT_ROOTS_MAX:
        bounds = nearest_cell_bounds(starts, offsets).reshape(n, n)[:, cells].ravel()
    else:
        anchor = starts.mean(axis=0) - offsets.mean(axis=0) if near is None else near
        translations = starts[:, None, :] - offsets[None, cells, :]
        bounds = np.linalg.norm(translations - anchor, axis=2).ravel()
        bounds[np.argsort(bounds, kind="stable")[ROOTS_POOL_LARGE:]] = np.inf
    found: list[tuple[float, int, RootPlacement]] = []
    for flat in np.argsort(bounds, kind="stable"):
        if not np.isfinite(bounds[flat]):
            break
        if len(found) >= count and bounds[flat] >= found[count - 1][0]:
            break  # no later pair can beat the count-th best
        module, cell = int(flat) // len(cells), int(cells[int(flat) % len(cells)])
        placed = assign_fixing(starts, offsets, starts[module] - offsets[cell], module, cell)
        found.append((placed.cost_m, int(flat), RootPlacement(module, cell, placed)))
        found.sort(key=lambda f: (f[0], f[1]))
        del found[count:]
    return [f[2] for f in found]
