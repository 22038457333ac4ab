"""An unsigned link other machines can reach is refused unless the operator says --insecure.

modquad-gcs (`--link udpin:HOST:PORT`) and modquad-agent (`--gcs udpin:/udpout:HOST:PORT`) need
`--key` or `--insecure` off loopback (onboard/interfaces/bindings.py); modquad-sitl (`--bind`)
serves loopback only, key or not. Every refusal is one line and exit 2, before any socket opens.
No test here binds anything but loopback: 192.0.2.1 (TEST-NET-1) is no address of this machine.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.commands.link_args import link_options
from onboard.agent import build_parser as agent_parser
from onboard.agent import hosted_args
from onboard.agent import main as agent_main
from onboard.interfaces.bindings import UnsignedExposureError, is_loopback
from sitl_mock.sim import main as sitl_main
from tests.support.cli import run_gcs, run_main

ROOT = Path(__file__).resolve().parents[1]
EXPOSED = ["0.0.0.0", "192.0.2.1"]  # every interface; an address on a radio network
AUTOPILOT = ("--autopilot", "udpin://127.0.0.1:14541")


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    return lines[0]


def _says_what_to_do(line: str, what: str) -> None:
    assert what in line and "unsigned" in line and "--key" in line and "--insecure" in line


def test_loopback_is_127_slash_8_only() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("127.3.2.1")
    assert not any(map(is_loopback, ["0.0.0.0", "192.0.2.1", "10.0.0.1", "localhost", ""]))


# ------------------------------------------------------------------ modquad-gcs


def test_gcs_refuses_an_unsigned_link_off_loopback_as_a_user_runs_it() -> None:
    url = "udpin:192.0.2.1:14550"
    result = run_gcs("fleet", "--duration", "1", "--link", url, timeout=60)
    assert result.returncode == 2
    _says_what_to_do(_one_line(result.stderr), f"--link {url}")


@pytest.mark.parametrize("host", EXPOSED)
@pytest.mark.parametrize("command", [("fleet", "--duration", "1"), ("abort",), ("assemble", "t5")])
def test_every_gcs_command_refuses_an_unsigned_link_off_loopback(
    command: tuple[str, ...], host: str
) -> None:
    url = f"udpin:{host}:14550"
    result = run_main(*command, "--link", "udpin:127.0.0.1:0", "--link", url)
    assert result.returncode == 2
    _says_what_to_do(_one_line(result.stderr), f"--link {url}")


def _gcs_link_args(*argv: str) -> argparse.Namespace:
    from gcs.cli import build_parser

    return build_parser().parse_args(["fleet", *argv])


@pytest.mark.parametrize("host", EXPOSED)
def test_gcs_takes_a_link_off_loopback_with_a_key_or_insecure(host: str) -> None:
    url = f"udpin:{host}:14550"
    for extra in (("--key", "fleet.key"), ("--insecure",)):
        assert link_options(_gcs_link_args("--link", url, *extra)).urls == (url,)
    with pytest.raises(UnsignedExposureError):
        link_options(_gcs_link_args("--link", url))


def test_gcs_takes_unsigned_loopback_links_without_a_word() -> None:
    options = link_options(_gcs_link_args("--link", "udpin:127.0.0.1:0"))
    assert options.urls == ("udpin:127.0.0.1:0",) and options.key is None
    assert link_options(_gcs_link_args()).urls == ("udpin:127.0.0.1:14550",)  # the default


# ------------------------------------------------------------------ modquad-agent


def _agent_args(*argv: str) -> argparse.Namespace:
    return agent_parser().parse_args(["--id", "1", *AUTOPILOT, *argv])


@pytest.mark.parametrize("scheme", ["udpin", "udpout"])
@pytest.mark.parametrize("host", EXPOSED)
def test_agent_refuses_an_unsigned_gcs_link_off_loopback(scheme: str, host: str) -> None:
    # udpout too: its socket is bound on the address that routes to the ground station, and
    # takes datagrams from anyone who reaches it there.
    url = f"{scheme}:{host}:14550"
    with pytest.raises(UnsignedExposureError) as refused:
        hosted_args(_agent_args("--gcs", url))
    _says_what_to_do(str(refused.value), f"--gcs {url}")
    for extra in (("--key", "fleet.key"), ("--insecure",)):
        assert [one.gcs for one in hosted_args(_agent_args("--gcs", url, *extra))] == [url]


def test_agent_refuses_any_exposed_link_of_the_agents_it_hosts() -> None:
    urls = "udpout:127.0.0.1:14550,udpout:192.0.2.1:14550"
    with pytest.raises(UnsignedExposureError, match=r"--gcs udpout:192\.0\.2\.1:14550"):
        hosted_args(agent_parser().parse_args(["--id", "1-2", *AUTOPILOT, "--gcs", urls]))


def test_agent_main_refuses_with_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert agent_main(["--id", "1", *AUTOPILOT, "--gcs", "udpin:0.0.0.0:14550"]) == 2
    _says_what_to_do(_one_line(capsys.readouterr().err), "--gcs udpin:0.0.0.0:14550")


def test_agent_refuses_as_a_user_runs_it() -> None:
    url = "udpout:192.0.2.1:14550"
    result = subprocess.run(
        [sys.executable, "-m", "onboard.agent", "--id", "3", *AUTOPILOT, "--gcs", url],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert result.returncode == 2
    _says_what_to_do(_one_line(result.stderr), f"--gcs {url}")


# ------------------------------------------------------------------ modquad-sitl


@pytest.mark.parametrize("host", EXPOSED)
@pytest.mark.parametrize("key", [(), ("--key", "fleet.key")])
def test_simulator_refuses_a_bind_off_loopback_key_or_not(
    host: str, key: tuple[str, ...], capsys: pytest.CaptureFixture[str]
) -> None:
    assert sitl_main(["--vehicles", "1", "--bind", host, *key]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"--bind {host}: refused" in line and "loopback" in line


@pytest.mark.parametrize("bind", ["127.0.0.1.5", "127.x", "::1", "localhost"])
def test_simulator_refuses_a_bind_that_is_no_ipv4_address(
    bind: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert sitl_main(["--vehicles", "1", "--bind", bind]) == 2
    assert "not an IPv4 address" in _one_line(capsys.readouterr().err)


def test_simulator_refuses_as_a_user_runs_it() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "sitl_mock.sim", "--vehicles", "1", "--bind", "0.0.0.0"],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert result.returncode == 2 and "refused" in _one_line(result.stderr)
