"""The module's own definitions (onboard/interfaces/): the flight code runs with no simulator
installed, the packages depend on each other one way only, and every face numbering on the
wire is derived from the one face order."""

from __future__ import annotations

import ast
import math
import subprocess
import sys
from pathlib import Path

import networkx as nx
import pytest

from onboard.interfaces.faces import FACE_ORDER, TAG_FACES, Face
from onboard.interfaces.phases import FACE_BY_CODE, FACE_CODES, LATCH_NAMES
from onboard.interfaces.sensors import (
    CAMERA_GROUP,
    LATCH_SENSOR_GROUP,
    SensorContext,
    open_latch_sensor,
    registered,
)

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("planner", "onboard", "sitl_mock", "gcs")

# Runs in a fresh interpreter: `sitl_mock` cannot be imported at all (a real module has no
# simulator), then onboard and the agent are imported and `python -m onboard.agent --help` run.
_WITHOUT_SIMULATOR = """
import runpy, sys

class NoSimulator:
    def find_spec(self, name, path=None, target=None):
        if name == "sitl_mock" or name.startswith("sitl_mock."):
            raise ImportError(f"{name}: no simulator on this module")
        return None

sys.meta_path.insert(0, NoSimulator())
try:
    import sitl_mock
except ImportError:
    pass
else:
    raise SystemExit("sitl_mock is still importable")
import onboard
import onboard.agent
sys.argv = ["modquad-agent", "--help"]
runpy.run_module("onboard.agent", run_name="__main__")
"""


def test_the_agent_imports_and_runs_without_the_simulator() -> None:
    result = subprocess.run(
        [sys.executable, "-c", _WITHOUT_SIMULATOR],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    assert "--camera" in result.stdout and "--latch-sensor" in result.stdout


def _imports(path: Path) -> set[str]:
    """Every module `path` imports, at its top or inside a function (lazily)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
    return found


def _package_imports(package: str) -> dict[str, set[str]]:
    """file (relative to the root) -> the modules of the four packages it imports."""
    return {
        str(path.relative_to(ROOT)): {m for m in _imports(path) if m.split(".")[0] in PACKAGES}
        for path in sorted((ROOT / package).rglob("*.py"))
    }


def _breaking(package: str, allowed: tuple[str, ...], forbidden: tuple[str, ...]) -> list[str]:
    """Imports of `package`'s files that start with a `forbidden` prefix but no `allowed` one."""
    return [
        f"{file}: {module}"
        for file, modules in _package_imports(package).items()
        for module in sorted(modules)
        if module.startswith(forbidden) and not module.startswith(allowed)
    ]


def test_the_packages_depend_on_each_other_one_way() -> None:
    """planner <- onboard.interfaces <- onboard, sitl_mock, gcs (docs/ARCHITECTURE.md)."""
    others = tuple(f"{p}" for p in PACKAGES if p != "planner")
    assert _breaking("planner", (), others) == []
    assert _breaking("onboard", (), ("sitl_mock", "gcs")) == []
    interfaces = [f for f in _package_imports("onboard") if f.startswith("onboard/interfaces/")]
    assert interfaces, "no onboard/interfaces/ found"
    outside = [
        f"{file}: {module}"
        for file, modules in _package_imports("onboard").items()
        if file in interfaces
        for module in modules
        if not module.startswith(("onboard.interfaces", "planner"))
    ]
    assert outside == []
    assert _breaking("sitl_mock", ("onboard.interfaces",), ("onboard", "gcs")) == []
    assert _breaking("gcs", ("onboard.interfaces",), ("onboard",)) == []


def test_no_import_cycle_inside_gcs_and_its_library_never_imports_its_commands() -> None:
    """gcs's modules import each other one way (lazy imports included), and no library module
    imports the command line (gcs/commands/, gcs/cli.py)."""
    modules = {}
    for path in (ROOT / "gcs").rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = nx.DiGraph()
    for name, path in modules.items():
        for imported in _imports(path):
            target = imported
            while target and target not in modules:  # `from gcs.x import y`: y is a name
                target = target.rpartition(".")[0]
            if target and target not in (name, "gcs"):
                graph.add_edge(name, target)
    assert sorted(nx.simple_cycles(graph)) == []
    library = {n for n in modules if n != "gcs.cli" and not n.startswith("gcs.commands.")}
    into_cli = [f"{a} -> {b}" for a, b in graph.edges if a in library and b not in library]
    assert into_cli == []


def test_every_face_numbering_on_the_wire_comes_from_the_one_face_order() -> None:
    # The order is the definition: counter-clockwise quarter turns from the heading.
    assert FACE_ORDER == (Face.FRONT, Face.LEFT, Face.BACK, Face.RIGHT)
    assert [f.quarter for f in FACE_ORDER] == [0, 1, 2, 3]  # UNDOCK param1 (docs/PROTOCOL.md)
    assert [Face.from_quarter(q) for q in (0, 1, 2, 3, 4, -1)] == [
        *FACE_ORDER,
        Face.FRONT,
        Face.RIGHT,
    ]
    assert [f.yaw_offset for f in FACE_ORDER] == [0.0, math.pi / 2, math.pi, -math.pi / 2]
    # The phase protocol's face codes: the tag faces by tag index from 1, then FRONT.
    assert TAG_FACES == (Face.LEFT, Face.RIGHT, Face.BACK)
    assert FACE_CODES == {Face.LEFT: 1, Face.RIGHT: 2, Face.BACK: 3, Face.FRONT: 4}
    assert all(FACE_BY_CODE[code] is face for face, code in FACE_CODES.items())
    assert list(LATCH_NAMES.items()) == [
        (Face.FRONT, "LATCH_F"),
        (Face.LEFT, "LATCH_L"),
        (Face.BACK, "LATCH_B"),
        (Face.RIGHT, "LATCH_R"),
    ]


def test_the_simulator_registers_its_camera_and_latch_sensor_by_name() -> None:
    """Entry points (pyproject.toml): after a change there, `pip install -e .` again."""
    assert "sim" in registered(CAMERA_GROUP)
    assert "sim" in registered(LATCH_SENSOR_GROUP)
    from onboard.interfaces.calibration import default_calibration

    context = SensorContext(module_id=1, zenoh=None, calibration=default_calibration())
    with pytest.raises(ValueError, match="needs --zenoh"):
        open_latch_sensor("sim", context)
    with pytest.raises(ValueError, match=r"unknown \(registered: .*sim"):
        open_latch_sensor("hall-effect", context)
