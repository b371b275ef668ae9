"""The small Foxglove-protocol viewer (ubswarm_mesh/foxglove/viewer.html) in headless Debian chromium,
on `demo --foxglove`: it connects with subprotocol foxglove.sdk.v1, decodes the advertised protobuf
schemas itself, and draws the five robots, the arena and the log.  Its screenshot is docs/foxglove.png
(written to test-output/ always, copied into docs/ with UBSWARM_UPDATE_DOCS=1).  The picture is this
viewer's top-down drawing of the 3D scene, not Foxglove's own app (which no registry here ships)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from ubswarm_mesh.mesh.net import free_port

from .test_dashboard_browser import CHROMIUM_ARGS, OUT, ensure_chromium
from .test_foxglove_live import ROOT, _proc, _stop, _wait_for

pytestmark = pytest.mark.slow

VIEWER = ROOT / "ubswarm_mesh" / "foxglove" / "viewer.html"


def test_the_viewer_page_draws_the_live_demo_and_its_screenshot_is_the_docs_picture(tmp_path: Path) -> None:
    chromium = ensure_chromium()
    from playwright.sync_api import expect, sync_playwright

    port = free_port()
    demo = _proc(["demo", "--foxglove", "--foxglove-port", str(port), "--pace", "3", "--max-time", "200",
                  "--linger", "120", "--out", str(tmp_path / "report")], tmp_path / "demo.log")
    try:
        _wait_for(tmp_path / "demo.log", "Foxglove WebSocket server of swarm", demo)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(chromium), headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1220, "height": 820})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(f"{VIEWER.as_uri()}?ws=ws://127.0.0.1:{port}")
                body = page.locator("body")
                expect(body).to_have_attribute("data-server", "ubswarm " + _swarm(tmp_path / "demo.log"), timeout=60_000)
                expect(body).to_have_attribute("data-robots", "5", timeout=90_000)
                expect(body).not_to_have_attribute("data-arena", "0", timeout=30_000)
                # the run goes on until a robot works on the dummy and the log has the story so far
                expect(page.locator("#robots")).to_contain_text("working", timeout=120_000)
                rows = page.locator("#robots div")
                assert [r.split()[0] for r in rows.all_text_contents()] == ["R1", "R2", "R3", "R4", "R5"]
                # the story so far reaches the log as the run goes on (a job may start before its events arrive)
                page.wait_for_function("document.querySelectorAll('#log div').length > 3", timeout=120_000)
                assert not errors, errors
                OUT.mkdir(parents=True, exist_ok=True)
                shot = OUT / "foxglove.png"
                page.screenshot(path=str(shot), full_page=True)
                assert shot.stat().st_size > 10_000
                if os.environ.get("UBSWARM_UPDATE_DOCS") == "1":
                    shutil.copyfile(shot, ROOT / "docs" / "foxglove.png")
            finally:
                browser.close()
    finally:
        _stop(demo)


def _swarm(log: Path) -> str:
    for line in log.read_text().splitlines():
        if "Foxglove WebSocket server of swarm" in line:
            return line.split("of swarm ", 1)[1].split()[0]
    raise AssertionError(f"no swarm name in {log}")
