"""The dashboard page in a real browser (Debian's chromium driven by Playwright) on a live virtual swarm.

Five robot proxies on a real loopback mesh (kinematic bodies, clock x10), the
dashboard server on its own peer of that mesh, and a headless chromium that
does what an operator does: sees five robots, starts the rescue mission from
its file, covers R3's camera from the robot drawer (with confirmation), and
sees the hand-over in the mission's timeline and the auction round that made
it.  Screenshots go to the test output folder (``UBSWARM_TEST_OUTPUT``,
default ``test-output/``); ``UBSWARM_UPDATE_DOCS=1`` also copies one to
``docs/dashboard.png`` for the README.

Playwright never downloads a browser here: it drives /usr/bin/chromium, which
this module installs with apt-get when it is missing and it runs as root
(under CI=true a missing browser fails the run instead of skipping it).
"""

from __future__ import annotations

import inspect
import os
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.dashboard.server import Dashboard, ServerThread
from ubswarm_mesh.hal.kinematic import KinematicHal
from ubswarm_mesh.kb import load_fleet
from ubswarm_mesh.mesh.net import open_loopback_mesh
from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy

from .meshproc import PAPER, RESCUE, ROOT

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
SPEED = 10.0
SWARM = "dashweb"
OUT = Path(os.environ.get("UBSWARM_TEST_OUTPUT", ROOT / "test-output"))


def ensure_chromium() -> Path:
    """Debian's chromium, installed when missing (root + apt-get); skip elsewhere unless CI=true."""
    if CHROMIUM.exists():
        return CHROMIUM
    why = "Debian's chromium is not installed (apt-get install chromium)"
    if os.geteuid() == 0 and shutil.which("apt-get"):
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(["apt-get", "update", "-qq"], check=True, env=env)
        subprocess.run(["apt-get", "install", "-y", "-qq", "chromium"], check=True, env=env)
        if CHROMIUM.exists():
            return CHROMIUM
        why = "apt-get installed chromium but /usr/bin/chromium is not there"
    if os.environ.get("CI") == "true":
        pytest.fail(f"{why}; the browser tests must run in CI")
    pytest.skip(why)


@pytest.fixture(scope="module")
def browser() -> Iterator:
    path = ensure_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(path), headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Swarm:
    def __init__(self) -> None:
        self.fleet = load_fleet(PAPER)
        self.clock = ScaledClock(SPEED, epoch=0.0)
        self.mesh = open_loopback_mesh(len(self.fleet.robots) + 1)
        self.proxies: dict[str, RobotProxy] = {}
        # the rewritten proxy is told its fleet (the quorum's robot ids); the earlier one took none
        kw = {"fleet": self.fleet} if "fleet" in inspect.signature(RobotProxy.__init__).parameters else {}
        for i, r in enumerate(self.fleet.robots):
            p = RobotProxy(r, self.mesh[i], KinematicHal(r, self.clock, seed=i), self.clock,
                           ProxyOptions(swarm=SWARM, status_hz=5), **kw)
            p.start()
            self.proxies[r.id] = p
        self.server = self._serve(0)

    def _serve(self, port: int) -> ServerThread:
        self.dash = Dashboard(self.mesh[len(self.fleet.robots)], SWARM, speed=SPEED,
                              mission_dirs=[RESCUE.parent], stale_s=3.0)
        return ServerThread(self.dash.app, port=port).start()

    def restart_server(self) -> None:
        port = self.server.port
        self.server.stop()
        self.server = self._serve(port)

    def close(self) -> None:
        self.server.stop()
        for p in self.proxies.values():
            p.stop()
        self.mesh.close()


@pytest.fixture
def swarm() -> Iterator[Swarm]:
    s = Swarm()
    yield s
    s.close()


def test_operator_starts_rescue_covers_r3_camera_and_sees_the_handover(browser, swarm: Swarm) -> None:
    from playwright.sync_api import expect

    OUT.mkdir(parents=True, exist_ok=True)
    page = browser.new_page(viewport={"width": 1440, "height": 1100}, color_scheme="light")
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(swarm.server.url + "/")
    t = page.get_by_test_id

    # five robots, live
    expect(page.locator('[data-testid^="robot-row-"]')).to_have_count(5, timeout=30_000)
    expect(t("live-badge")).to_have_text("live", timeout=30_000)
    expect(t("swarm")).to_have_text(SWARM)
    expect(t("operators")).to_have_text("1", timeout=30_000)
    expect(page.locator('[data-testid^="map-robot-"]')).to_have_count(5)

    # the server restarts (a gateway rebooting): the page reconnects and reloads the snapshot
    with page.expect_request(lambda r: r.url.endswith("/api/state"), timeout=60_000):
        swarm.restart_server()
    expect(t("live-badge")).to_have_text("live", timeout=60_000)
    expect(page.locator('[data-testid^="robot-row-"]')).to_have_count(5, timeout=30_000)

    # start the mission from its file
    t("mission-file").set_input_files(str(RESCUE))
    t("mission-start").click()
    expect(t("mission-message")).to_contain_text("mission rescue started", timeout=30_000)
    expect(t("mission-status-rescue")).to_have_text("running", timeout=30_000)
    expect(t("robot-mission-R3")).to_contain_text("rescue/", timeout=60_000)  # R3 holds navigate (the camera robot)
    expect(page.locator('[data-testid^="seg-rescue-navigate-"]').first).to_be_visible()

    # cover R3's camera from its drawer, with confirmation
    t("robot-row-R3").click()
    expect(t("robot-drawer")).to_be_visible()
    expect(t("device-row-cam")).to_be_visible()
    t("fault-cover-cam").click()
    expect(t("confirm-dialog")).to_be_visible()
    expect(t("confirm-text")).to_have_text("Cover device cam of R3?")
    t("confirm-ok").click()
    expect(t("fault-badge-R3-cam")).to_contain_text("(cover)", timeout=30_000)  # sent from here
    expect(t("fault-badge-R3-cam")).to_contain_text("cam failed", timeout=30_000)  # and the robot reports it

    # the hand-over in the timeline, and the round that made it
    marker = page.locator('[data-testid^="handover-rescue-"]')
    expect(marker.first).to_be_attached(timeout=60_000)
    sensor_round = page.locator('[data-testid^="round-"][data-reason="sensor_failed"]')
    expect(sensor_round.first).to_be_visible(timeout=60_000)
    expect(sensor_round.first).to_have_attribute("data-winner", "R5")
    hover = marker.first.locator("title").text_content() or ""
    assert "R3 -> R5" in hover and "sensor_failed" in hover, hover
    expect(t("map-target-rescue-grip")).to_be_visible()  # grip and pull share the dummy's place
    expect(page.locator('[data-testid="event-row"][data-severity="warn"]').first).to_be_visible()
    # the team finishes without R3's camera; every sub-task's lane ends done
    expect(t("mission-status-rescue")).to_have_text("done", timeout=240_000)
    expect(t("mission-rescue")).to_contain_text("4/4 sub-tasks done")
    shot = OUT / "dashboard.png"
    page.screenshot(path=str(shot), full_page=True)
    if os.environ.get("UBSWARM_UPDATE_DOCS") == "1":
        shutil.copyfile(shot, ROOT / "docs" / "dashboard.png")

    # the severity filter keeps warnings and errors only
    t("event-filter").select_option("warn")
    expect(page.locator('[data-testid="event-row"][data-severity="info"]')).to_have_count(0)

    # dark mode
    t("dark-toggle").click()
    assert "dark" in (page.locator("body").get_attribute("class") or "")
    page.screenshot(path=str(OUT / "dashboard-dark.png"), full_page=True)

    # a robot that goes silent turns grey and keeps its last values
    battery = t("robot-row-R1").locator("td").nth(3).text_content()
    swarm.proxies["R1"].stop()
    expect(t("robot-row-R1")).to_have_class(re.compile(r"\bsilent\b"), timeout=30_000)
    assert t("robot-row-R1").locator("td").nth(3).text_content() == battery
    assert not errors, errors
    page.close()
