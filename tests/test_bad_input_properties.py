"""Property tests: any bad file or argument gives one error line on stderr and exit code 2.

Covers what tests/test_validate.py and tests/test_plan_format.py do not: shape files and start
files through `modquad-gcs plan`, plan and structure files through `modquad-gcs
reconfigure-plan --from`, and the command lines of `modquad-gcs`, `modquad-sitl` and
`modquad-agent`. The entry points' `main()` run in this process (fast); a few cases also run as
real processes. For files the library reader is the oracle: where it refuses the file, the
command must exit 2 with one line; where it accepts, the command must not crash either (exit 0,
or 2 with one line when a later check refuses).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any
from unittest import mock

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gcs import cli as gcs_cli
from gcs.link import parse_link_url
from onboard import agent as agent_cli
from onboard.autopilot import AutopilotUrlError, check_autopilot_url
from onboard.gcs_link import LinkUrlError, parse_gcs_url
from planner.errors import InputError
from planner.shapes import load_shape, load_structure
from planner.starts import load_starts
from sitl_mock import sim as sitl_cli
from tests.support.cli import run_gcs, run_main

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def run_entry(main: Callable[[Sequence[str]], int], argv: Sequence[str]) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of an entry point's main(), run in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(argv))
        except SystemExit as exc:  # argparse's way out
            code = exc.code if isinstance(exc.code, int) else 2
    return int(code or 0), out.getvalue(), err.getvalue()


def assert_one_line_exit_2(code: int, stderr: str, what: object) -> None:
    assert code == 2, (what, code, stderr)
    assert "Traceback" not in stderr, (what, stderr)
    lines = stderr.strip("\n").split("\n")  # not splitlines(): \x1c-\x1e are not line ends here
    assert len(lines) == 1 and "error" in lines[0], (what, stderr)


@pytest.fixture(scope="module")
def workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="modquad-props-") as name:
        yield Path(name)


def write(path: Path, content: str | bytes) -> Path:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8", errors="surrogatepass")
    return path


def refused(reader: Callable[[], object]) -> bool:
    try:
        reader()
    except InputError:
        return True
    return False


# ---------------------------------------------------------------- shape files

finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
any_number = st.one_of(st.integers(-(10**12), 10**12), st.floats(), st.just(True))
json_leaf = st.one_of(st.none(), st.booleans(), any_number, st.text(max_size=4))
json_values = st.recursive(
    json_leaf,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4)
    ),
    max_leaves=15,
)
ascii_shapes = st.text(alphabet="#.  \n\t\r\x00Xo#\u2588\ufeff", max_size=40)
cell = st.one_of(
    st.lists(st.integers(-3, 3), min_size=2, max_size=2),
    st.lists(any_number, min_size=0, max_size=3),
    json_leaf,
)
json_shapes = st.one_of(
    st.builds(lambda cells: json.dumps({"cells": cells}), st.lists(cell, max_size=8)),
    st.builds(
        lambda modules: json.dumps({"modules": modules}),
        st.lists(
            st.fixed_dictionaries(
                {"id": st.one_of(st.integers(-1, 12), json_leaf), "cell": cell},
                optional={"heading": st.one_of(st.sampled_from("NESW"), json_leaf)},
            ),
            max_size=6,
        ),
    ),
    st.builds(json.dumps, json_values),
)
shape_files = st.one_of(ascii_shapes, json_shapes, st.binary(max_size=60))


@SETTINGS
@given(content=shape_files)
def test_any_shape_file_plans_or_fails_in_one_line(workdir: Path, content: str | bytes) -> None:
    path = write(workdir / "shape.txt", content)
    result = run_main("plan", str(path), "--out", str(workdir / "plan.json"))
    if refused(lambda: load_shape(str(path))) or result.returncode != 0:
        assert_one_line_exit_2(result.returncode, result.stderr, content)


# ---------------------------------------------------------------- start files

point = st.one_of(
    st.lists(finite, min_size=3, max_size=3),
    st.lists(st.one_of(st.floats(), any_number, json_leaf), max_size=4),
    json_values,
)
start_keys = st.one_of(st.integers(-1, 11).map(str), st.text(max_size=3))
starts_files = st.one_of(
    st.builds(
        lambda starts: json.dumps({"starts": starts}),
        st.dictionaries(start_keys, point, max_size=10),
    ),
    st.builds(lambda p: json.dumps({"starts": {str(i): p for i in range(1, 10)}}), point),
    st.builds(json.dumps, json_values),
    st.text(max_size=40),
    st.binary(max_size=40),
)


@SETTINGS
@given(content=starts_files)
def test_any_starts_file_plans_or_fails_in_one_line(workdir: Path, content: str | bytes) -> None:
    path = write(workdir / "starts.json", content)
    result = run_main("plan", "square3", "--starts", str(path), "--out", str(workdir / "p.json"))
    if refused(lambda: load_starts(path, 9)):
        assert_one_line_exit_2(result.returncode, result.stderr, content)
    else:
        assert result.returncode == 0, (content, result.stderr)


@pytest.mark.parametrize("far", ["1e300", "1" + "0" * 400, "-12000000.5"])
def test_starts_absurdly_far_are_refused_in_one_line(workdir: Path, far: str) -> None:
    """Found by the property above: 1e300 m made the plan's total distance infinite (exit 1,
    "planner bug"), and a 400-digit integer overflowed float() (a traceback)."""
    starts = ",".join(f'"{i}": [{far}, 0, 0]' for i in range(1, 10))
    path = write(workdir / "far.json", '{"starts": {' + starts + "}}")
    result = run_main("plan", "square3", "--starts", str(path), "--out", str(workdir / "far.plan"))
    assert_one_line_exit_2(result.returncode, result.stderr, far)
    assert "beyond" in result.stderr


# ---------------------------------------------------------------- plan / structure files


@pytest.fixture(scope="module")
def planned(workdir: Path) -> dict[str, Any]:
    out = workdir / "square3.plan.json"
    assert run_main("plan", "square3", "--out", str(out)).returncode == 0
    return json.loads(out.read_text())


def mutate(draw: st.DrawFn, data: Any) -> Any:
    """The value with one field somewhere inside replaced by random JSON (or deleted)."""
    data = json.loads(json.dumps(data))
    target = data
    while True:
        keys = list(target) if isinstance(target, dict) else list(range(len(target)))
        if not keys:
            return data
        key = draw(st.sampled_from(keys))
        child = target[key]
        if isinstance(child, dict | list) and child and draw(st.booleans()):
            target = child
            continue
        if isinstance(target, dict) and draw(st.integers(0, 4)) == 0:
            del target[key]
        else:
            target[key] = draw(json_values)
        return data


@SETTINGS
@given(data=st.data())
def test_any_current_structure_file_reconfigures_or_fails_in_one_line(
    workdir: Path, planned: dict[str, Any], data: st.DataObject
) -> None:
    mutated = data.draw(st.composite(lambda draw: mutate(draw, planned))())
    path = write(workdir / "current.json", json.dumps(mutated))
    result = run_main("reconfigure-plan", "--from", str(path), "--to", "line9", "--out", str(workdir / "r.json"))  # fmt: skip
    if refused(lambda: load_structure(str(path))) or result.returncode != 0:
        assert_one_line_exit_2(result.returncode, result.stderr, mutated)


# ---------------------------------------------------------------- command lines

bad_numbers = st.one_of(
    st.sampled_from(["", "x", "1e", "--", "nan", "inf", "-inf", "0x10", "1,5", "\u0661", " "]),
    st.text(max_size=6),
)


def bad_float_for(valid: Callable[[float], bool]) -> st.SearchStrategy[str]:
    """Text that is not a number, or a number (NaN and infinities included) `valid` refuses."""
    numbers = st.floats().filter(lambda x: not valid(x)).map(repr)
    text = bad_numbers.filter(lambda t: not _parses_as(t, valid))
    return st.one_of(numbers, text)


def _parses_as(text: str, valid: Callable[[float], bool]) -> bool:
    try:
        return valid(float(text))
    except ValueError:
        return False


def bad_int_for(low: int, high: int) -> st.SearchStrategy[str]:
    outside = st.one_of(st.integers(max_value=low - 1), st.integers(min_value=high + 1))
    return st.one_of(outside.map(str), bad_numbers.filter(lambda t: not _int_in(t, low, high)))


def _int_in(text: str, low: int, high: int) -> bool:
    try:
        return low <= int(text) <= high
    except ValueError:
        return False


def rejected_by(check: Callable[[str], object], errors: tuple[type[Exception], ...]) -> Callable[[str], bool]:  # fmt: skip
    def bad(text: str) -> bool:
        try:
            check(text)
        except errors:
            return True
        return False

    return bad


urls = st.one_of(
    st.text(max_size=30),
    st.builds(
        lambda scheme, host, port: f"{scheme}{host}:{port}",
        st.sampled_from(["udpin:", "udp:", "udpout:", "tcp:", "udpin://", "serial:", ""]),
        st.sampled_from(["127.0.0.1", "localhost", "", "1.2.3", "256.1.1.1", "::1", "0.0.0.0"]),
        st.one_of(st.integers(-5, 70000).map(str), st.text(max_size=4)),
    ),
)
unknown_flags = st.text(alphabet="abcdefghijklmnopqrstuvwxyz-", min_size=1, max_size=12).map(
    lambda t: "--x" + t
)

# modquad-sitl: a runnable base command line; one option made bad
SITL_BASE = ["--vehicles", "2", "--gcs-port", "0", "--offboard-port-base", "0"]
SITL_BAD_OPTIONS = st.one_of(
    st.tuples(st.just("--vehicles"), bad_int_for(1, 5000)),
    st.tuples(st.just("--speed"), bad_float_for(lambda x: math.isfinite(x) and x > 0)),
    st.tuples(st.just("--spacing"), bad_float_for(lambda x: math.isfinite(x) and x > 0.5)),
    st.tuples(st.just("--gps-noise"), bad_float_for(lambda x: math.isfinite(x) and x >= 0)),
    st.tuples(st.just("--gps-common"), bad_float_for(lambda x: 0 <= x <= 1)),
    st.tuples(st.just("--seed"), bad_int_for(0, 10**1000).filter(lambda t: not t.isdigit())),
    st.tuples(st.just("--gcs-port"), bad_int_for(0, 65535)),
    st.tuples(st.just("--offboard-port-base"), bad_int_for(0, 65533)),
    st.tuples(
        st.just("--layout"), st.text(max_size=8).filter(lambda t: t not in ("grid", "random"))
    ),
    st.tuples(st.just("--bind"), st.sampled_from(["0.0.0.0", "10.0.0.1", "::1", "localhost", ""])),
    st.tuples(
        st.sampled_from(["--zenoh", "--zenoh-connect"]),
        st.text(max_size=10).filter(lambda t: "/" not in t),
    ),
    st.tuples(unknown_flags, st.just("1")),
)


@SETTINGS
@given(option=SITL_BAD_OPTIONS)
def test_sitl_bad_option_is_one_line_and_exit_2(option: tuple[str, str]) -> None:
    argv = [*SITL_BASE, f"{option[0]}={option[1]}"]
    # In this process, a simulator that accepted the input must neither run nor take the
    # test process's signal handlers.
    with (
        mock.patch.object(sitl_cli.Simulator, "run", side_effect=AssertionError("it ran")),
        mock.patch.object(sitl_cli.signal, "signal"),
    ):
        code, stdout, stderr = run_entry(sitl_cli.main, argv)
    assert_one_line_exit_2(code, stderr, argv)
    assert stdout == ""


# modquad-agent: a runnable base command line; one option made bad
AGENT_BASE = {"--id": "3", "--autopilot": "udpin://127.0.0.1:1", "--gcs": "udpout:127.0.0.1:2"}
bad_autopilot = urls.filter(rejected_by(check_autopilot_url, (AutopilotUrlError,)))
bad_agent_gcs = urls.filter(rejected_by(parse_gcs_url, (LinkUrlError,)))
AGENT_BAD_OPTIONS = st.one_of(
    st.tuples(st.just("--id"), bad_int_for(1, 255)),
    st.tuples(st.just("--autopilot"), bad_autopilot),
    st.tuples(st.just("--gcs"), bad_agent_gcs),
    st.tuples(st.just("--camera"), st.just("sim")),  # needs --zenoh
    st.tuples(st.sampled_from(["--id", "--autopilot", "--gcs"]), st.none()),  # missing
    st.tuples(unknown_flags, st.just("1")),
)


def agent_argv(option: tuple[str, str | None]) -> list[str]:
    values = dict(AGENT_BASE)
    name, value = option
    if value is None:
        values.pop(name)
    else:
        values[name] = value
    return [f"{k}={v}" for k, v in values.items()]


@SETTINGS
@given(option=AGENT_BAD_OPTIONS)
def test_agent_bad_option_is_one_line_and_exit_2(option: tuple[str, str | None]) -> None:
    argv = agent_argv(option)
    with mock.patch.object(agent_cli, "Agent", side_effect=AssertionError("it started")):
        code, stdout, stderr = run_entry(agent_cli.main, argv)
    assert_one_line_exit_2(code, stderr, argv)
    assert stdout == ""


# modquad-gcs: subcommands that would otherwise listen or plan; one option made bad
LINK0 = "--link=udpin:127.0.0.1:0"  # should a bad case get as far as listening: a free port
bad_link = urls.filter(rejected_by(parse_link_url, (InputError,)))
GCS_BAD_COMMANDS = st.one_of(
    st.builds(
        lambda d: ["fleet", f"--duration={d}"], bad_float_for(lambda x: math.isfinite(x) and x > 0)
    ),
    st.builds(lambda u: ["fleet", f"--link={u}", "--duration=1"], bad_link),
    st.builds(lambda u: ["abort", f"--link={u}"], bad_link),
    st.builds(
        lambda z: ["fleet", f"--zenoh={z}", "--duration=1"],
        st.text(max_size=10).filter(lambda t: "/" not in t),
    ),
    st.builds(
        lambda a: ["plan", "square3", f"--algorithm={a}"],
        st.text(max_size=8).filter(lambda t: t not in ("steps", "distance")),
    ),
    st.builds(
        lambda n: ["plan", "square3", "--algorithm=distance", f"--max-steps={n}"],
        bad_int_for(1, 10**1000),
    ),
    st.builds(
        lambda v: ["plan", "square3", "--algorithm=distance", f"--step-trade={v}"],
        bad_float_for(lambda x: 0.0 <= x <= 100.0),
    ),
    st.builds(
        lambda v: ["plan", "square3", "--algorithm=distance", f"--distance-goal={v}"],
        bad_float_for(lambda x: math.isfinite(x) and x >= 1.0),
    ),
    st.builds(
        lambda v: ["assemble", "square3", LINK0, "--algorithm=distance", f"--step-trade={v}"],
        bad_float_for(lambda x: 0.0 <= x <= 100.0),
    ),
    st.builds(  # the same check as plan's, before the demo starts anything
        lambda v: ["demo", "square3", "--algorithm=distance", f"--distance-goal={v}"],
        bad_float_for(lambda x: math.isfinite(x) and x >= 1.0),
    ),
    st.just(["assemble", "square3", LINK0, "--max-steps=4"]),  # needs --algorithm distance
    st.builds(
        lambda s: ["assemble", "square3", LINK0, f"--spares={s}"],
        bad_int_for(0, 10**1000).filter(lambda t: not t.isdigit()),
    ),
    st.builds(
        lambda v: ["assemble", "square3", f"--altitude={v}"],
        bad_float_for(lambda x: math.isfinite(x) and x > 0),
    ),
    st.builds(lambda f: ["plan", "square3", f], unknown_flags),
    st.builds(
        lambda c: [c],
        st.text(alphabet="abcdefghijklmnopqrstuvwxyz-", max_size=10).filter(
            lambda c: c not in _gcs_commands()
        ),
    ),
)


def _gcs_commands() -> set[str]:
    from gcs.cli import build_parser

    parser = build_parser()
    return set(parser._subparsers._group_actions[0].choices)  # type: ignore[union-attr]


@SETTINGS
@given(argv=GCS_BAD_COMMANDS)
@example(argv=["fleet", "--zenoh=0\n", "--duration=1"])  # zenoh's error quoted the newline
def test_gcs_bad_command_line_is_one_line_and_exit_2(argv: list[str]) -> None:
    result = run_main(*argv)
    assert_one_line_exit_2(result.returncode, result.stderr, argv)


# ---------------------------------------------------------------- a few real processes


def _command(script: str, module: str) -> list[str]:
    exe = shutil.which(script)
    return [exe] if exe else [sys.executable, "-m", module]


@pytest.mark.parametrize(
    ("command", "argv"),
    [
        (("modquad-sitl", "sitl_mock.sim"), [*SITL_BASE, "--gps-noise", "nan"]),
        (("modquad-sitl", "sitl_mock.sim"), [*SITL_BASE, "--spacing", "inf"]),
        (("modquad-agent", "onboard.agent"), agent_argv(("--autopilot", "udp://:14540"))),
        (("modquad-agent", "onboard.agent"), agent_argv(("--id", "256"))),
    ],
)
def test_real_processes_exit_2_with_one_line(command: tuple[str, str], argv: list[str]) -> None:
    result = subprocess.run(
        [*_command(*command), *argv], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert_one_line_exit_2(result.returncode, result.stderr, argv)


def test_real_gcs_process_bad_shape_file_exits_2_with_one_line(workdir: Path) -> None:
    path = write(workdir / "bad-shape.txt", b"\xff\xfe#\x00#")
    result = run_gcs("plan", str(path), "--out", str(workdir / "x.json"))
    assert_one_line_exit_2(result.returncode, result.stderr, path)


@pytest.mark.parametrize(
    ("main", "argv"),
    [
        (gcs_cli.main, ["fleet", LINK0, "--duration=--"]),
        (sitl_cli.main, [*SITL_BASE, "--speed=--"]),
        (agent_cli.main, agent_argv(("--id", "--"))),
    ],
    ids=["modquad-gcs", "modquad-sitl", "modquad-agent"],
)
def test_an_option_given_as_equals_double_dash_is_refused(
    main: Callable[[Sequence[str]], int], argv: list[str]
) -> None:
    """Found by the properties above: argparse turns `--opt=--` into an empty list, which
    crashed all three commands (a traceback), or started the agent with id []."""
    with (
        mock.patch.object(sitl_cli.Simulator, "run", side_effect=AssertionError("it ran")),
        mock.patch.object(sitl_cli.signal, "signal"),
        mock.patch.object(agent_cli, "Agent", side_effect=AssertionError("it started")),
    ):
        code, _, stderr = run_entry(main, argv)
    assert_one_line_exit_2(code, stderr, argv)
    assert "expected one argument" in stderr
