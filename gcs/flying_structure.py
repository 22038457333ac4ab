"""The structure flying now, as the agents and telemetry report it: each agent's latch sensor
(NAMED_VALUE_INT LATCH_*: face -> the module latched there) and each vehicle's heading.

A latch on face F of module A to module B puts B one cell from A in the world direction F faces
(A's heading turned by F's angle). Starting from the lowest id, that gives every latched
module's cell (then shifted so the cells start at 0, as in shapes and plans); its heading is
its own, rounded to the grid. Both sides of a latch must agree (B reports A on the face looking
back at A), and no two modules may share a cell. Modules latched to nobody are loose, not part
of the structure. Module ids are system ids.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import networkx as nx

from gcs.staging import face_direction
from onboard.interfaces.faces import Face
from planner.geometry import Direction, step
from planner.shapes import Structure, StructureModule

_GRID = (Direction.PX, Direction.PY, Direction.NX, Direction.NY)  # ENU yaw 0, 90, 180, 270


class StructureReportError(ValueError):
    """The reports do not describe one structure (yet): the message says what is wrong."""


@dataclass(frozen=True)
class ModuleReport:
    yaw_deg: float  # heading, ENU: 0 = east, counter-clockwise positive
    latches: Mapping[str, int]  # face name -> the module latched there


def grid_direction(yaw_deg: float) -> Direction:
    """The grid direction nearest to an ENU yaw."""
    return _GRID[round(yaw_deg / 90.0) % 4]


def latches_of(structure: Structure) -> dict[int, dict[str, int]]:
    """The latches a structure holds (module -> face name -> partner): the magnets of every face
    that looks at a neighbour's cell hold that neighbour."""
    at = {m.cell: m.id for m in structure.modules}
    held: dict[int, dict[str, int]] = {}
    for m in structure.modules:
        faces = {}
        for face in Face:
            partner = at.get(step(m.cell, face_direction(m.heading, face)))
            if partner is not None:
                faces[face.value] = partner
        held[m.id] = faces
    return held


def structure_from_reports(reports: Mapping[int, ModuleReport], name: str = "flying") -> Structure:
    """The one docked structure the reports describe (StructureReportError otherwise)."""
    headings = {i: grid_direction(r.yaw_deg) for i, r in reports.items()}
    latches = nx.Graph()
    for module, report in reports.items():
        for partner in report.latches.values():
            if partner not in reports:
                raise StructureReportError(
                    f"module {module} is latched to module {partner}, which is not heard"
                )
            latches.add_edge(module, partner)
    structures = [sorted(c) for c in nx.connected_components(latches)]
    if not structures:
        raise StructureReportError("no agent reports a closed latch: nothing is docked")
    if len(structures) > 1:
        listed = "; ".join(str(s) for s in sorted(structures))
        raise StructureReportError(f"the fleet flies {len(structures)} structures ({listed})")
    members = structures[0]
    cells = {members[0]: (0, 0)}
    for a, b in nx.bfs_edges(latches, members[0]):
        cells[b] = step(cells[a], _toward(a, b, reports, headings))
    for a, b in latches.edges:
        _check_latch(a, b, reports, headings, cells)
        _check_latch(b, a, reports, headings, cells)
    taken: dict[tuple[int, int], int] = {}
    for module in members:
        other = taken.setdefault(cells[module], module)
        if other != module:
            raise StructureReportError(
                f"modules {other} and {module} would share a cell: headings and latches disagree"
            )
    # Cells from (0, 0) up, as shapes and plans have them.
    low = (min(c[0] for c in cells.values()), min(c[1] for c in cells.values()))
    modules = tuple(
        StructureModule(i, (cells[i][0] - low[0], cells[i][1] - low[1]), headings[i])
        for i in members
    )
    return Structure(modules, name)


def _toward(
    a: int, b: int, reports: Mapping[int, ModuleReport], headings: Mapping[int, Direction]
) -> Direction:
    """Where B is from A: through A's face latched to B, else back through B's face to A."""
    for face_name, partner in reports[a].latches.items():
        if partner == b:
            return face_direction(headings[a], Face(face_name))
    for face_name, partner in reports[b].latches.items():
        if partner == a:
            return face_direction(headings[b], Face(face_name)).opposite
    raise AssertionError("an edge without a latch")


def _check_latch(
    a: int,
    b: int,
    reports: Mapping[int, ModuleReport],
    headings: Mapping[int, Direction],
    cells: Mapping[int, tuple[int, int]],
) -> None:
    """A's report of B matches where B's cell is, and B reports A back."""
    faces = [Face(f) for f, partner in reports[a].latches.items() if partner == b]
    if not faces:
        raise StructureReportError(
            f"module {b} reports a latch to {a}, but {a} reports none to {b}"
        )
    for face in faces:
        if step(cells[a], face_direction(headings[a], face)) != cells[b]:
            raise StructureReportError(
                f"module {a}'s {face.value} face is latched to {b}, which is not on that side "
                "(headings and latches disagree)"
            )
