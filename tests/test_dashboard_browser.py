"""The dashboard page in a real browser (Debian's chromium driven by Playwright) on a live virtual swarm.

Five robot proxies on a real loopback mesh (kinematic bodies, clock x10), the
dashboard server on its own peer of that mesh, and a headless chromium that
does what an operator does: sees five robots, covers R3's camera from the
robot drawer (with confirmation), starts the rescue mission from its file, and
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
import json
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

from .dashboard_util import get_json, post_json, wait_for
from .meshproc import PAPER, RESCUE, ROOT

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
SPEED = 10.0
SWARM = "dashweb"
OUT = Path(os.environ.get("UBSWARM_TEST_OUTPUT", ROOT / "test-output"))


def compare_results(folder: Path) -> Path:
    """A compare.json as `ubswarm compare` writes it: its groups aggregated by the compare module itself."""
    from ubswarm_sim.run import compare as cmp

    records = [{"team": team, "mode": mode, "fault": "camera", "mass_g": 800.0, "trial": k, "status": "ok",
                "success": True, "completion_time_s": t0 + 9.0 * k, "pulled_m": 2.6, "team_utility_mean": u + k,
                "wall_s": 3.0}
               for team, mode, t0, u in (("R2,R3,R5", "centralized", 266.0, 13.3), ("R2,R3,R5", "decentralized", 259.0, 13.6),
                                         ("R1,R2,R3,R5", "centralized", 250.0, 17.0), ("R1,R2,R3,R5", "decentralized", 247.0, 17.4))
               for k in (1, 2, 3)]
    path = folder / "ubswarm-compare-rescue" / "compare.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"grid": {"scenario": "rescue"}, "groups": cmp.aggregate(records), "runs": records}))
    return path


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
    def __init__(self, compare_dir: Path) -> None:
        self.compare_dir = compare_dir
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
                              mission_dirs=[RESCUE.parent], stale_s=3.0, compare_dirs=[self.compare_dir])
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
def swarm(tmp_path: Path) -> Iterator[Swarm]:
    compare_results(tmp_path)
    s = Swarm(tmp_path)
    yield s
    s.close()


def test_operator_covers_r3_camera_starts_rescue_sees_the_handover_then_commands_the_swarm(browser, swarm: Swarm) -> None:
    from playwright.sync_api import expect

    OUT.mkdir(parents=True, exist_ok=True)
    page = browser.new_page(viewport={"width": 1440, "height": 1100}, color_scheme="light")
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if "Content Security Policy" in m.text else None)
    page.goto(swarm.server.login_url(swarm.dash.token))  # the URL the dashboard prints: it logs the page in
    assert page.url == swarm.server.url + "/"  # and the token leaves the address bar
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

    # cover R3's camera from its drawer, with confirmation, before the mission: R3 finds out at its
    # first frame.  (Covered mid-mission, a loaded machine let R3 finish its camera work before the
    # browser got the click through, at x10; the mesh's own tests cover a mid-mission failure.)
    # the robot table re-renders at each status and every second (the ages), and its cells stay the
    # same nodes: a cell rebuilt between a press and its release is a lost click on the row
    cell = t("robot-seen-R3").element_handle()
    page.wait_for_function("() => { const c = document.querySelector('[data-testid=\"robot-seen-R3\"]');"
                           " if (window.__seen === undefined) { window.__seen = c.textContent; return false; }"
                           " return c.textContent !== window.__seen; }", timeout=30_000)
    assert cell.evaluate("c => c.isConnected")
    t("robot-row-R3").click()
    expect(t("robot-drawer")).to_be_visible()
    expect(t("device-row-cam")).to_be_visible()
    # the drawer re-renders at R3's statuses, and its buttons stay the same nodes (one detached
    # under the pointer is a lost click)
    button = t("fault-cover-cam").element_handle()
    page.wait_for_function("() => { const p = document.querySelector('.drawer-body p');"
                           " if (!window.__info) { window.__info = p; return false; } return p !== window.__info; }",
                           timeout=30_000)
    assert button.evaluate("b => b.isConnected")
    t("fault-cover-cam").click()
    expect(t("confirm-dialog")).to_be_visible()
    expect(t("confirm-text")).to_have_text("Cover device cam of R3?")
    t("confirm-ok").click()
    expect(t("fault-badge-R3-cam")).to_contain_text("(cover)", timeout=30_000)  # sent from here
    wait_for(lambda: {d.name: d.state for d in swarm.proxies["R3"].hal.scan()}["cam"] == "covered", 30,
             "R3's camera covered on its HAL")
    t("drawer-close").click()

    # start the mission from its file: the plan gives R3 the search (nothing tells a covered lens
    # before a frame), R3 reports the camera failed, and the search is handed over
    t("mission-file").set_input_files(str(RESCUE))
    t("mission-start").click()
    expect(t("mission-message")).to_contain_text("mission rescue started", timeout=30_000)
    expect(t("mission-status-rescue")).to_have_text("running", timeout=30_000)
    expect(t("fault-badge-R3-cam")).to_contain_text("cam failed", timeout=30_000)  # the robot reports it
    expect(page.locator('[data-testid^="seg-rescue-navigate-"]').first).to_be_visible(timeout=30_000)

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
    page.screenshot(path=str(OUT / "dashboard-rescue.png"), full_page=True)

    # the severity filter keeps warnings and errors only
    t("event-filter").select_option("warn")
    expect(page.locator('[data-testid="event-row"][data-severity="info"]')).to_have_count(0)

    # centralized against decentralized, from the compare results the server found
    expect(t("compare-title")).to_contain_text("ubswarm-compare-rescue", timeout=30_000)
    for mode in ("centralized", "decentralized"):
        expect(t(f"compare-bar-time-R2,R3,R5-{mode}")).to_be_visible()
        expect(t(f"compare-bar-success-R1,R2,R3,R5-{mode}")).to_have_attribute("data-value", "100")
    assert float(t("compare-bar-time-R2,R3,R5-centralized").get_attribute("data-value") or 0) == pytest.approx(284.0)

    # a second mission, started from an uploaded file and assigned to a group of robots
    t("event-filter").select_option("info")
    text = RESCUE.read_text().replace('id = "rescue"', 'id = "rescue2"', 1)
    assert 'id = "rescue2"' in text
    t("mission-file").set_input_files(files=[{"name": "rescue2.toml", "mimeType": "text/plain", "buffer": text.encode()}])
    t("mission-robots").fill("R1,R2,R4,R5")  # not R3, whose camera is still covered
    t("mission-start").click()
    expect(t("mission-message")).to_contain_text("mission rescue2 started", timeout=30_000)
    expect(t("mission-rescue2")).to_contain_text("team R1,R2,R4,R5", timeout=30_000)

    def holder() -> str:  # an arm robot holding some of rescue2: another arm robot can take its place
        claims = get_json(swarm.server.url, "/api/state")["missions"]["rescue2"]["claims"]
        held = {h for c in claims.values() if c["state"] == "held" for h in c["holders"]}
        return next((r for r in ("R2", "R1") if r in held), "")

    # take a holder out of service, reassigning its sub-tasks: they are re-auctioned to the others
    rid = wait_for(holder, 60, "an arm robot holding a sub-task of rescue2")
    t(f"robot-row-{rid}").click()
    expect(t("drawer-title")).to_contain_text(rid)
    expect(t("robot-reassign")).to_be_checked()
    t("robot-remove").click()
    expect(t("confirm-text")).to_have_text(f"Remove {rid} from service and reassign its sub-tasks?")
    t("confirm-ok").click()
    expect(t(f"removed-badge-{rid}")).to_have_text("removed", timeout=30_000)  # the robot's own LEFT event
    removed_round = page.locator('[data-testid^="round-"][data-reason="removed"]')
    expect(removed_round.first).to_be_visible(timeout=60_000)
    assert removed_round.first.get_attribute("data-winner") not in ("", rid)
    expect(t(f"robot-mission-{rid}")).not_to_contain_text("rescue2/", timeout=60_000)
    marker = page.locator('[data-testid^="handover-rescue2-"]')
    expect(marker.first).to_be_attached(timeout=30_000)
    t("robot-add").click()
    expect(t("confirm-text")).to_have_text(f"Add {rid} back into service?")
    t("confirm-ok").click()
    expect(t(f"removed-badge-{rid}")).to_have_count(0, timeout=30_000)

    # drain a battery: the active-fault badge, and the robot reports the charge
    t("robot-row-R4").click()
    expect(t("drawer-title")).to_contain_text("R4")
    t("drain-mah").fill("120")
    t("fault-drain").click()
    expect(t("confirm-text")).to_have_text("Drain the battery of R4 to 120 mAh?")
    t("confirm-ok").click()
    expect(t("fault-badge-R4-battery")).to_have_text("battery drained", timeout=30_000)
    expect(t("robot-row-R4").locator("td").nth(3)).to_have_text(re.compile(r"^(1[01]\d|120) mAh$"), timeout=30_000)

    # kill R1 from the page: it turns grey and keeps its last values
    t("robot-row-R1").click()
    try:  # a click that lands while the table re-renders hits the row that was there: click once more
        expect(t("drawer-title")).to_contain_text("R1", timeout=5_000)
    except AssertionError:
        t("robot-row-R1").click()
    expect(t("drawer-title")).to_contain_text("R1")
    t("fault-kill").click()
    expect(t("confirm-text")).to_contain_text("Kill R1?")
    t("confirm-ok").click()
    expect(t("robot-row-R1")).to_have_class(re.compile(r"\bsilent\b"), timeout=30_000)
    expect(t("fault-badge-R1-robot")).to_have_text("killed")
    # its last status's charge stays in the row (R1 may have sent one more between the click and its end)
    last = get_json(swarm.server.url, "/api/state")["robots"]["R1"]["status"]["battery_mah"]
    shown = t("robot-row-R1").locator("td").nth(3).text_content() or ""
    assert re.fullmatch(r"\d+ mAh", shown) and abs(int(shown.split()[0]) - last) <= 0.5, (shown, last)
    shot = OUT / "dashboard.png"
    page.screenshot(path=str(shot), full_page=True)
    if os.environ.get("UBSWARM_UPDATE_DOCS") == "1":
        shutil.copyfile(shot, ROOT / "docs" / "dashboard.png")

    # dark mode
    t("dark-toggle").click()
    assert "dark" in (page.locator("body").get_attribute("class") or "")
    page.screenshot(path=str(OUT / "dashboard-dark.png"), full_page=True)

    # stop all missions
    t("stop-all").click()
    expect(t("confirm-text")).to_have_text("Stop every running mission?")
    t("confirm-ok").click()
    expect(t("mission-status-rescue2")).to_have_text("stopped", timeout=60_000)
    assert not errors, errors
    page.close()


ATTACK_PAGE = """<!doctype html><html><body>
<iframe name="sink" id="sink"></iframe>
<form id="f" method="POST" enctype="text/plain" target="sink" action="DASH/api/stop-all">
<input name='{"x":"' value='"}'></form>
<script>
const dash = "DASH";
const drain = JSON.stringify({action: "drain", mah: 0});
const tries = [
  fetch(dash + "/api/robots/R2/fault", {method: "POST", mode: "no-cors", credentials: "include",
                                        headers: {"content-type": "text/plain"}, body: drain}),
  fetch(dash + "/api/stop-all", {method: "POST", mode: "no-cors", credentials: "include",
                                 headers: {"content-type": "application/json"}, body: "{}"}),
  fetch(dash + "/api/missions", {method: "POST", mode: "no-cors", credentials: "include",
                                 body: JSON.stringify({file: "rescue.toml"})}),
];
for (const path of ["/api/stop-all", "/api/robots/R2/fault"]) {
  tries.push(new Promise((done) => { const i = new Image(); i.onload = i.onerror = done; i.src = dash + path; }));
}
tries.push(new Promise((done) => { document.getElementById("sink").onload = done; document.getElementById("f").submit(); }));
Promise.allSettled(tries).then(() => { document.title = "tried"; });
</script></body></html>"""


def test_a_hostile_page_on_another_origin_cannot_command_the_swarm(browser, swarm: Swarm) -> None:
    """The report's attack, by a real browser whose operator is logged in: fetch no-cors, a form, images."""
    import http.server
    import threading

    code, out = post_json(swarm.server.url, "/api/missions", {"file": "rescue.toml"})
    assert code == 200, out
    wait_for(lambda: get_json(swarm.server.url, "/api/state")["missions"].get("rescue", {}).get("status") == "running",
             60, "the rescue running")
    page_html = ATTACK_PAGE.replace("DASH", swarm.server.url).encode()

    class Evil(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the stdlib's name
            self.send_response(200)
            self.send_header("content-type", "text/html")
            self.end_headers()
            self.wfile.write(page_html)

        def log_message(self, *args: object) -> None:
            pass

    evil = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Evil)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    context = browser.new_context()
    try:
        page = context.new_page()
        page.goto(swarm.server.login_url(swarm.dash.token))  # the operator is logged in: the cookie is set
        page.wait_for_selector('[data-testid^="robot-row-"]', timeout=30_000)
        refused0 = swarm.dash.refused_total
        def commands() -> list[str]:  # what the swarm logged of commands: missions stopped, faults, the dashboard's
            evs = get_json(swarm.server.url, "/api/state")["events"]
            return [e["text"] for e in evs if "stopped" in e["text"] or "dashboard:" in e["text"] or "drain" in e["text"]]
        commands0 = commands()
        attack = context.new_page()  # then visits another origin's page (another port: the same site)
        attack.goto(f"http://127.0.0.1:{evil.server_address[1]}/")
        attack.wait_for_function("document.title === 'tried'", timeout=30_000)
        wait_for(lambda: swarm.dash.refused_total - refused0 >= 6, 30, "six refusals")
        tried = swarm.dash.refused[-(swarm.dash.refused_total - refused0):]
        assert len(tried) == 6, tried
        assert {status for status, *_ in tried} <= {401, 403}, tried
        assert all(reason and "\n" not in reason for *_, reason in tried)
        assert sorted(path for _, _, path, _ in tried) == sorted(
            ["/api/robots/R2/fault", "/api/stop-all", "/api/missions", "/api/stop-all", "/api/robots/R2/fault",
             "/api/stop-all"]), tried
    finally:
        context.close()
        evil.shutdown()
    snap = get_json(swarm.server.url, "/api/state")
    assert snap["missions"]["rescue"]["status"] == "running"  # not stopped
    assert commands() == commands0  # no command went out
    assert all(r["status"]["battery_mah"] > 0 for r in snap["robots"].values() if r.get("status")), snap["robots"]
