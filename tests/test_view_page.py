"""The live page in a real headless browser: `modquad-sitl` publishes its world on Zenoh,
`modquad-gcs view` serves the page, Debian's chromium (driven by Playwright through its
executable path; nothing downloads a browser) opens it, and the page itself must show the three
modules and follow one as it takes off. Every request leaving 127.0.0.1 is refused and listed.

Needs /usr/bin/chromium (`apt-get install -y chromium`) and the `playwright` package; skips
with the reason otherwise. MODQUAD_VIEW_SCREENSHOT=PATH also saves a screenshot of the page.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs.view.readback import read_recording
from tests.support.ground_station import GroundStation
from tests.support.plans import pair_plan
from tests.support.ports import free_tcp_port
from tests.support.processes import wait_for_line
from tests.support.sitl import ROOT, running_sitl
from tests.support.waiting import wait_for

CHROMIUM = Path(os.environ.get("MODQUAD_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]
# Rerun's bundled viewer asks Google Fonts for its typeface and app.rerun.io for the list of
# examples on its welcome screen; refused (as on a machine with no internet) it goes on with its
# own font and no list. Anything else leaving the machine fails the test.
ALLOWED_REFUSALS = (
    "https://fonts.googleapis.com/",
    "https://fonts.gstatic.com/",
    "https://app.rerun.io/version/",
)
UP_TIMEOUT_S = 30.0
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
NAN = float("nan")

pytestmark = [
    pytest.mark.skipif(not CHROMIUM.exists(), reason=f"no chromium at {CHROMIUM}"),
    pytest.mark.slow(60),
]


def read_line_with(process: subprocess.Popen[str], prefix: str, timeout_s: float) -> str:
    return (
        wait_for_line(process, prefix, timeout_s, "modquad-gcs view").removeprefix(prefix).strip()
    )


def test_the_page_shows_the_modules_and_follows_a_takeoff(tmp_path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(pair_plan()))
    with running_sitl(3, "--zenoh", endpoint) as sitl, GroundStation(sitl.gcs_port) as gcs:
        view = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "gcs.cli",
                "view",
                "--zenoh",
                endpoint,
                "--duration",
                "300",
                "--plan",
                str(plan),
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        refused: list[str] = []
        try:
            url = read_line_with(view, "view:", UP_TIMEOUT_S)
            with sync_api.sync_playwright() as p:
                browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
                try:
                    page = browser.new_page(viewport={"width": 1400, "height": 850})

                    def only_local(route) -> None:
                        address = route.request.url
                        if address.startswith(("http://127.0.0.1", "data:", "blob:")):
                            route.continue_()
                        else:
                            refused.append(address)
                            route.abort()

                    page.route("**/*", only_local)
                    page.goto(url + "?no-viewer")  # the table first, with no renderer beside it
                    page.wait_for_function(
                        "document.querySelectorAll('#modules tr').length === 3",
                        timeout=UP_TIMEOUT_S * 1000,
                    )
                    ids = page.eval_on_selector_all(
                        "#modules tr", "rows => rows.map(r => r.dataset.id)"
                    )
                    assert ids == ["1", "2", "3"]
                    sources = page.eval_on_selector_all(
                        "#modules tr", "rows => rows.map(r => r.dataset.source)"
                    )
                    assert sources == ["truth"] * 3  # a simulator: its truth, and the page says so
                    assert "truth" in page.inner_text("#source")
                    assert page.inner_text("#counts").startswith("docks 0/1,")  # of the plan
                    z_of_1 = "Number(document.querySelector('#modules tr[data-id=\"1\"]')" \
                        ".children[5].textContent)"  # fmt: skip
                    assert page.evaluate(z_of_1) == 0.0
                    gcs.discover([1, 2, 3])
                    assert (
                        gcs.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
                    )
                    takeoff = gcs.command(1, mavlink.MAV_CMD_NAV_TAKEOFF, *([NAN] * 7))
                    assert takeoff.result == ACCEPTED
                    page.wait_for_function(f"{z_of_1} > 0.5", timeout=UP_TIMEOUT_S * 1000)
                    # The whole page: Rerun's viewer (wasm, served from the wheel) in its frame.
                    page.goto(url)
                    viewer = page.frame_locator("#viewer")
                    viewer.locator("canvas").first.wait_for(state="attached", timeout=60_000)
                    shot = os.environ.get("MODQUAD_VIEW_SCREENSHOT")
                    if shot:
                        page.wait_for_timeout(10_000)  # let the software renderer draw a frame
                        page.screenshot(path=shot, timeout=120_000)
                finally:
                    browser.close()
        finally:
            view.send_signal(signal.SIGINT)
            code = view.wait(15)
        assert code == 0, view.stderr.read()
    assert all(address.startswith(ALLOWED_REFUSALS) for address in refused), refused


def test_a_demo_with_its_view_shows_the_modules_and_the_step_and_records_the_run(
    tmp_path,
) -> None:
    """`modquad-gcs demo --view` of a pair: the page lists both modules and the assembly's
    step as it goes; the run's recording holds both tracks and the dock."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    shape = tmp_path / "pair.txt"
    shape.write_text("##\n")
    logs = tmp_path / "logs"
    output = tmp_path / "demo.out"  # a file, not a pipe nobody drains while the demo flies
    prefix = "modquad-gcs demo: live view at "
    with output.open("w") as out:
        demo = subprocess.Popen(
            [sys.executable, "-m", "gcs.cli", "demo", str(shape), "--view", "--speed", "2",
             "--logs", str(logs), "--report", str(tmp_path / "report.json"),
             "--plot", str(tmp_path / "plan.png"), "--connections", str(tmp_path / "c.png")],
            cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip

    def view_url() -> str | None:
        lines = output.read_text().splitlines()
        return next((x.removeprefix(prefix) for x in lines if x.startswith(prefix)), None)

    try:
        wait_for(lambda: view_url() or demo.poll() is not None, "the demo's live view", 120.0)
        url = view_url()
        assert url, output.read_text()
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                page = browser.new_page()
                page.goto(url + "?no-viewer")
                page.wait_for_function(
                    "document.querySelectorAll('#modules tr').length === 2", timeout=120_000
                )
                # The step label moves on from staging to the docking step as the run goes.
                page.wait_for_function(
                    "document.getElementById('step').textContent.startsWith('step 1')",
                    timeout=240_000,
                )
            finally:
                browser.close()
        assert demo.wait(300) == 0, output.read_text()[-2000:]
    finally:
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            demo.wait(30)
    record = read_recording(logs)
    assert sorted(record.tracks) == [1, 2]
    assert len(record.events["dock"]) == 1
