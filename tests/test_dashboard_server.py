"""The dashboard server on a real loopback mesh and real HTTP: snapshot, SSE, commands, bad input, records."""

from __future__ import annotations

import threading
import time
from collections.abc import AsyncIterator, Iterator

import pytest

from ubswarm_mesh.dashboard.server import Dashboard, ServerThread
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.coordinator import REMOVED
from ubswarm_mesh.mesh.net import open_loopback_mesh
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import (
    Action,
    ClaimState,
    Command,
    DeviceState,
    Event,
    EventType,
    HandOver,
    MissionSpec,
    Mode,
    Outcome,
    Record,
    RobotState,
    Status,
)

from .dashboard_util import AUTH, SseClient, get_json, post_json, wait_for
from .meshproc import RESCUE

SWARM = "dashsrv"


class Rig:
    def __init__(self, record: Record | None = None) -> None:
        self.mesh = open_loopback_mesh(3)
        self.keys = Keys(SWARM)
        self.tool = self.mesh[1]
        self.seq = 0
        self.recordq = None
        if record is not None:  # a proxy that remembers a finished mission answers on its record key
            rec = codec.encode(codec.envelope(record, "R1", 1, 0.0))
            key = f"{self.keys.prefix}/mission/{record.mission}/record"
            self.recordq = self.mesh[2].queryable(f"{self.keys.prefix}/mission/*/record", lambda k, p: [(key, rec)])
        self.dash = Dashboard(self.mesh[0], SWARM, speed=1.0, mission_dirs=[RESCUE.parent], stale_s=2.0)
        self.server = ServerThread(self.dash.app).start()
        self.base = self.server.url

    def listen(self, key: str, callback) -> None:
        """Subscribe the other peer (mesh[2]) to ``key`` and return once the dashboard's session
        knows it: a put the dashboard makes before then would never reach it.  A session's
        declarations reach a peer in order, so a probe subscription declared after this one
        and heard from the dashboard's session proves it."""
        self.mesh[2].subscribe(key, callback)
        self.through()

    def through(self) -> None:
        """Return once a probe put by the dashboard's session now has reached the other peer: so has
        everything it put before (one link, in order)."""
        heard: list[bytes] = []
        probe = f"ubswarm_test/{SWARM}/probe"  # outside the swarm's keys: the dashboard never reads it
        decl = self.mesh[2].subscribe(probe, lambda k, p: heard.append(p))
        try:
            wait_for(lambda: self.mesh[0].publish(probe, b"") or heard, what="a probe from the dashboard's session")
        finally:
            decl.close()

    def send(self, key: str, body, ts: float | None = None) -> None:
        self.seq += 1
        env = codec.envelope(body, "test", self.seq, time.time() if ts is None else ts)
        self.tool.publish(key, codec.encode(env))

    def status(self, rid: str, x: float = 1.0, state=RobotState.IDLE) -> None:
        self.send(self.keys.status(rid), Status(rid, state, x, 2.0, 0.0, 1000.0, 1.0, Mode.DECENTRALIZED, (),
                                                (("cam", DeviceState.OK),)))

    def close(self) -> None:
        self.server.stop()
        self.mesh.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def test_snapshot_shows_robots_published_on_the_mesh(rig: Rig) -> None:
    for rid in ("R1", "R2"):
        rig.status(rid)
    snap = wait_for(lambda: (s := get_json(rig.base, "/api/state")) and len(s["robots"]) == 2 and s,
                    what="two robots in the snapshot")
    assert snap["meta"]["swarm"] == SWARM and snap["meta"]["live"] is True
    assert snap["robots"]["R1"]["status"]["x"] == 1.0 and isinstance(snap["seq"], int)
    page = rig.server  # the page and its module are served from the package
    import urllib.request

    html = urllib.request.urlopen(urllib.request.Request(page.url + "/", headers=AUTH), timeout=10).read().decode()
    assert 'data-testid="robot-table"' in html
    js = urllib.request.urlopen(page.url + "/static/app.js", timeout=10).read().decode()
    assert "EventSource" in js


def test_sse_ids_increase_and_status_changes_arrive(rig: Rig) -> None:
    sse = SseClient("127.0.0.1", rig.server.port)
    try:
        hello = sse.next(lambda e: e[1] == "hello")
        assert hello[0] is not None
        for i in range(5):
            rig.status("R7", x=float(i))
            time.sleep(0.15)  # over the 0.1 s coalescing interval: each one is sent
        got = []
        while len(got) < 5:
            got.append(sse.next(lambda e: e[1] == "robot" and e[2]["id"] == "R7"))
        ids = [e[0] for e in got]
        assert ids == sorted(ids) and len(set(ids)) == 5
        assert got[-1][2]["status"]["x"] == 4.0
        ops = sse.next(lambda e: e[1] == "meta" and e[2]["operators"] >= 1)
        assert ops[2]["operators"] == 1
    finally:
        sse.close()


def test_a_burst_of_statuses_is_coalesced_to_the_latest(rig: Rig) -> None:
    sse = SseClient("127.0.0.1", rig.server.port)
    try:
        sse.next(lambda e: e[1] == "hello")
        for i in range(50):
            rig.status("R8", x=float(i) / 10)
        last = sse.next(lambda e: e[1] == "robot" and e[2]["status"]["x"] == 4.9)
        assert last[2]["id"] == "R8"
        assert rig.dash.fanout.coalescer.pending == 0
        assert rig.dash.state.messages >= 50 > rig.dash.fanout.sent  # fewer sent than folded
    finally:
        sse.close()


def test_bad_messages_are_dropped_counted_and_shown(rig: Rig) -> None:
    rig.tool.publish(rig.keys.status("R1"), b"\x93not msgpack of ours")
    # a valid status for R2 put on R1's key does not belong there
    rig.seq += 1
    rig.tool.publish(rig.keys.status("R1"), codec.encode(codec.envelope(
        Status("R2", RobotState.IDLE, 0, 0, 0, 1, 1), "x", rig.seq, time.time())))
    wait_for(lambda: rig.dash.drops.total >= 2, what="two drops")
    rig.status("R1")
    snap = wait_for(lambda: (s := get_json(rig.base, "/api/state")) and "R1" in s["robots"] and s, what="R1")
    assert snap["meta"]["drops"] >= 2 and "R2" not in snap["robots"]


def test_fault_injection_publishes_a_command_on_the_robot_cmd_key(rig: Rig) -> None:
    got: list[Command] = []
    rig.listen(rig.keys.cmd("R3"), lambda k, p: got.append(codec.decode(p).body))
    rig.status("R3")
    wait_for(lambda: "R3" in get_json(rig.base, "/api/state")["robots"], what="R3")
    code, body = post_json(rig.base, "/api/robots/R3/fault", {"action": "cover", "device": "cam"})
    assert code == 200 and body["ok"], body
    wait_for(lambda: got, what="the command")
    assert got[0].action == Action.COVER_DEVICE and dict(got[0].args) == {"device": "cam"} and got[0].target == "R3"
    evs = get_json(rig.base, "/api/state")["events"]
    assert any(e["text"] == "dashboard: cover R3/cam" for e in evs)


def test_kill_drain_remove_and_add_are_commands_on_the_robot_cmd_key(rig: Rig) -> None:
    got: list[Command] = []
    rig.listen(rig.keys.cmd("R3"), lambda k, p: got.append(codec.decode(p).body))
    rig.status("R3")
    wait_for(lambda: "R3" in get_json(rig.base, "/api/state")["robots"], what="R3")
    for path, body in (("fault", {"action": "drain", "mah": 120}), ("fault", {"action": "kill"}),
                       ("remove", {"reassign": True}), ("remove", {"reassign": False}), ("add", {})):
        code, out = post_json(rig.base, f"/api/robots/R3/{path}", body)
        assert code == 200 and out["ok"], out
    wait_for(lambda: len(got) == 5, what="five commands")
    assert [(c.action, dict(c.args)) for c in got] == [
        (Action.DRAIN_BATTERY, {"mah": "120"}), (Action.KILL, {}), (Action.REMOVE, {"reassign": "1"}),
        (Action.REMOVE, {"reassign": "0"}), (Action.ADD, {})]
    r3 = get_json(rig.base, "/api/state")["robots"]["R3"]
    assert r3["injected"] == {"battery": "drain", "robot": "kill"} and r3["remove_sent"] is False
    # the badge follows the robot's own word: its LEFT event says it is out of service
    rig.send(rig.keys.event("R3"), Event("R3", EventType.LEFT, detail=REMOVED + "; its sub-tasks reassigned"))
    wait_for(lambda: get_json(rig.base, "/api/state")["robots"]["R3"]["removed"], what="R3 removed")


def test_firmware_upload_runs_the_flash_commands_for_the_robots_board_and_says_why_it_failed(tmp_path) -> None:
    import shutil
    from dataclasses import replace

    from ubswarm_mesh.kb import load_fleet

    from .meshproc import PAPER

    paper = load_fleet(PAPER)
    fleet = replace(paper, robots=(replace(paper.robots[0], url="/dev/ttyUBSWARM-none", board="uno"), *paper.robots[1:]))
    rid = fleet.robots[0].id
    with open_loopback_mesh(1) as mesh:
        dash = Dashboard(mesh[0], SWARM, fleet=fleet, flash=True)
        server = ServerThread(dash.app).start()
        try:
            assert get_json(server.url, "/api/features")["flash"] == {rid: {"board": "uno", "port": "/dev/ttyUBSWARM-none"}}
            code, out = post_json(server.url, f"/api/robots/{fleet.robots[1].id}/firmware/prepare", {})
            assert code == 404 and "no serial board" in out["error"], out
            code, out = post_json(server.url, f"/api/robots/{rid}/firmware/prepare", {"hex": "not hex"})
            assert code == 400 and "Intel HEX" in out["error"], out
            # no upload without the confirmation the page asked about: none, a made-up one, another robot's
            code, out = post_json(server.url, f"/api/robots/{rid}/firmware", {"hex": ":00000001FF\n"})
            assert code == 403 and "needs its confirmation" in out["error"], out
            code, out = post_json(server.url, f"/api/robots/{rid}/firmware", {"confirm": "made-up"})
            assert code == 403 and "needs its confirmation" in out["error"], out
            code, prep = post_json(server.url, f"/api/robots/{rid}/firmware/prepare", {"hex": ":00000001FF\n"})
            assert code == 200 and prep["robot"] == rid and "uno on /dev/ttyUBSWARM-none" in prep["question"], prep
            assert not any("flashing" in e["text"] for e in get_json(server.url, "/api/state")["events"])
            code, out = post_json(server.url, f"/api/robots/{rid}/firmware", {"confirm": prep["confirm"]})
            assert code == 502 and out["error"].startswith(f"flashing {rid} failed: avrdude"), out
            code, again = post_json(server.url, f"/api/robots/{rid}/firmware", {"confirm": prep["confirm"]})
            assert code == 403 and "needs its confirmation" in again["error"], again  # a code works once
            if shutil.which("avrdude") is None:
                assert "avrdude is not installed" in out["error"]
            evs = [e["text"] for e in get_json(server.url, "/api/state")["events"]]
            assert any(t.startswith(f"dashboard: flashing {rid}'s uno on /dev/ttyUBSWARM-none") for t in evs)
        finally:
            server.stop()


def test_compare_results_are_found_in_their_folders_and_a_broken_one_is_skipped(tmp_path) -> None:
    import json

    good = tmp_path / "ubswarm-compare-rescue"
    good.mkdir()
    groups = [{"team": "R2,R3,R5", "mode": "centralized", "fault": "camera", "status": "ok",
               "completion_time_mean_s": 275.3, "successes": 3, "trials": 3}]
    (good / "compare.json").write_text(json.dumps({"grid": {"scenario": "rescue"}, "groups": groups}))
    bad = tmp_path / "broken"
    bad.mkdir()
    (bad / "compare.json").write_text("{not json")
    with open_loopback_mesh(1) as mesh:
        dash = Dashboard(mesh[0], SWARM, compare_dirs=[tmp_path])
        server = ServerThread(dash.app).start()
        try:
            (res,) = get_json(server.url, "/api/compare")["results"]
            assert res["name"] == "ubswarm-compare-rescue" and res["scenario"] == "rescue" and res["groups"] == groups
        finally:
            server.stop()


@pytest.mark.parametrize("path, body, status, words", [
    ("/api/robots/R3/fault", {"action": "melt", "device": "cam"}, 400, "action must be one of cover, fail, restore"),
    ("/api/robots/R3/fault", {"action": "cover", "device": "laser"}, 400, "R3 has no device 'laser'; it has cam"),
    ("/api/robots/R9/fault", {"action": "cover", "device": "cam"}, 404, "no robot 'R9'"),
    ("/api/robots/R3/fault", b"{not json", 400, "must be JSON"),
    ("/api/missions", {"toml": "[mission\nid="}, 400, "bad TOML syntax"),
    ("/api/missions", {"toml": "[mission]\nid = 'x'\n"}, 400, "no sub-task"),
    ("/api/missions", {"file": "nope.toml"}, 400, "choose one of: "),
    ("/api/missions", {}, 400, "give the mission as"),
    ("/api/missions", {"file": "rescue.toml", "mode": "anarchy"}, 400, "mode must be one of"),
    ("/api/missions/ghost/stop", {}, 404, "no robot knows mission 'ghost'"),
    ("/api/robots/R3/fault", {"action": "drain", "mah": -5}, 400, "'mah' must be the charge left, a number >= 0"),
    ("/api/robots/R3/remove", {"reassign": "yes"}, 400, "'reassign' must be true or false"),
    ("/api/robots/R9/remove", {}, 404, "no robot 'R9'"),
    ("/api/robots/R3/firmware", {}, 403, "firmware upload is off; start the dashboard with --flash --fleet F"),
])
def test_bad_requests_get_one_clear_error(rig: Rig, path, body, status, words) -> None:
    rig.status("R3")
    wait_for(lambda: "R3" in get_json(rig.base, "/api/state")["robots"], what="R3")
    code, out = post_json(rig.base, path, body)
    assert code == status and words in out["error"], out


def test_start_mission_from_a_file_publishes_its_spec_for_the_group(rig: Rig) -> None:
    specs: list[MissionSpec] = []
    rig.listen(rig.keys.spec_all, lambda k, p: specs.append(codec.decode(p).body))
    assert "rescue.toml" in get_json(rig.base, "/api/mission-files")["files"]
    code, out = post_json(rig.base, "/api/missions", {"toml": RESCUE.read_text(), "name": "rescue.toml",
                                                      "robots": ["R1", "R3", "R5"]})
    assert code == 200 and out["mission"] == "rescue", out
    wait_for(lambda: specs, what="the spec")
    assert specs[0].mission.robots == ("R1", "R3", "R5") and specs[0].mode == Mode.DECENTRALIZED
    m = wait_for(lambda: get_json(rig.base, "/api/state")["missions"].get("rescue"), what="the mission")
    assert m["status"] == "running" and [s["id"] for s in m["subtasks"]] == ["navigate", "detect", "grip", "pull"]


def test_start_a_shipped_mission_then_stop_all_stops_it_on_the_mesh(rig: Rig) -> None:
    specs: list[MissionSpec] = []
    raw: list[bytes] = []

    def seen(key: str, payload: bytes) -> None:
        specs.append(codec.decode(payload).body)
        raw.append(payload)

    rig.listen(rig.keys.spec_all, seen)
    # like a proxy, the other peer answers spec queries with the last spec it saw
    rig.mesh[2].queryable(rig.keys.spec_all, lambda k, p: [(rig.keys.spec("rescue"), raw[-1])] if raw else [])
    code, out = post_json(rig.base, "/api/missions", {"file": "rescue.toml", "mode": "centralized"})
    assert code == 200 and out["mode"] == "centralized", out
    wait_for(lambda: specs, what="the spec")
    code, out = post_json(rig.base, "/api/missions", {"file": "rescue.toml"})
    assert code == 409 and "already running" in out["error"]
    code, out = post_json(rig.base, "/api/stop-all", {})
    assert code == 200 and out["stopped"] == ["rescue"], out
    wait_for(lambda: specs[-1].stopped, what="the stopped spec")
    m = wait_for(lambda: (m := get_json(rig.base, "/api/state")["missions"]["rescue"])["status"] == "stopped" and m,
                 what="the mission shown stopped")
    assert m["mode"] == "centralized"


def test_two_starts_of_one_mission_at_once_publish_one_spec_and_refuse_the_other(rig: Rig) -> None:
    """Two clicks on start, the second before the first's spec has come back over the mesh (or
    before it was even published): one is started, the other refused with 409."""
    specs: list[MissionSpec] = []
    rig.listen(rig.keys.spec_all, lambda k, p: specs.append(codec.decode(p).body))
    results: list[tuple[int, dict]] = []

    def start() -> None:
        results.append(post_json(rig.base, "/api/missions", {"file": "rescue.toml"}))

    threads = [threading.Thread(target=start) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(code for code, _ in results) == [200, 409], results
    assert "already running" in next(out for code, out in results if code == 409)["error"]
    code, out = post_json(rig.base, "/api/missions", {"file": "rescue.toml"})  # at once: still running
    assert code == 409, out
    rig.through()  # every spec the dashboard published has arrived
    assert len(specs) == 1, specs  # one run was published, not two


def test_finished_missions_come_from_their_records_at_start_up() -> None:
    rec = Record("old1", "human rescue", Mode.DECENTRALIZED, Outcome.COMPLETE, 50.0, 250.0, ("navigate",),
                 (HandOver(0.5, "navigate", 1, ("R3",), ClaimState.HELD, "initial", "R1"),
                  HandOver(90.0, "navigate", 2, ("R5",), ClaimState.HELD, "sensor_failed", "R3")), writer="R1")
    r = Rig(record=rec)
    try:
        m = wait_for(lambda: get_json(r.base, "/api/state")["missions"].get("old1"), what="the record")
        assert m["status"] == "done" and m["record"] and m["lanes"]["navigate"][1]["handover"]
    finally:
        r.close()


def test_silent_robot_turns_silent_in_the_snapshot(rig: Rig) -> None:
    rig.status("R4")
    wait_for(lambda: "R4" in get_json(rig.base, "/api/state")["robots"], what="R4")
    snap = wait_for(lambda: (s := get_json(rig.base, "/api/state")) and s["robots"]["R4"]["silent"] and s,
                    timeout=20, what="R4 to turn silent after 2 s")
    assert snap["robots"]["R4"]["status"]["battery_mah"] == 1000.0 and snap["meta"]["live"] is False


def test_ctrl_c_in_wait_leaves_stop_waiting_for_the_servers_shutdown() -> None:
    """Ctrl-C lands in ``wait()``; ``stop()`` then returns only once the server has shut down (a
    KeyboardInterrupt inside Thread.join marked the thread ended while it still ran, and the CLI
    closed the session and the interpreter under a live server)."""
    import asyncio
    import contextlib
    import signal
    import threading

    from starlette.applications import Starlette

    shut_down = threading.Event()

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        yield
        await asyncio.sleep(0.5)  # a shutdown that takes a while (undeclaring, ending the pages' streams)
        shut_down.set()

    server = ServerThread(Starlette(lifespan=lifespan)).start()
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    ctrl_c = threading.Timer(0.3, signal.pthread_kill, (threading.main_thread().ident, signal.SIGINT))
    try:
        with pytest.raises(KeyboardInterrupt):
            ctrl_c.start()
            server.wait()
    finally:
        ctrl_c.cancel()
        signal.signal(signal.SIGINT, previous)
        server.stop()
    assert shut_down.is_set()


def test_cli_serves_the_dashboard_and_stops_on_ctrl_c() -> None:
    import re
    import signal
    import subprocess
    import sys

    from .meshproc import ROOT, assert_closed_on_its_own, interrupt_env

    with open_loopback_mesh(1) as mesh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "ubswarm_mesh.cli.main", "dashboard", "--swarm", "clidash", "--port", "0",
             "--connect", mesh.endpoints[0]],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT,
            env=interrupt_env())
        try:
            line = proc.stderr.readline()
            m = re.search(r"on (http://127\.0\.0\.1:\d+)/\?token=", line)
            assert m, line
            seq = 0
            def robots():
                nonlocal seq
                seq += 1
                st = Status("R1", RobotState.IDLE, 0, 0, 0, 1, 1)
                mesh[0].publish(Keys("clidash").status("R1"), codec.encode(codec.envelope(st, "R1", seq, time.time())))
                return "R1" in get_json(m.group(1), "/api/state")["robots"]
            wait_for(robots, what="R1 through the CLI's dashboard", every=0.2)
            assert "rescue.toml" in get_json(m.group(1), "/api/mission-files")["files"]
            proc.send_signal(signal.SIGINT)
            code = proc.wait(timeout=60)
            assert_closed_on_its_own(code, line + proc.stderr.read())
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.mark.parametrize("argv, words", [
    (["--port", "70000"], "--port must be 0..65535"),
    (["--missions", "/nonexistent-dir"], "no such folder"),
    (["--stale", "0"], "--stale must be > 0"),
    (["--flash"], "--flash needs --fleet FILE"),
    (["--compare", "/nonexistent-dir"], "--compare /nonexistent-dir: no such folder"),
])
def test_cli_refuses_bad_arguments_with_exit_2(argv, words) -> None:
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "dashboard", *argv],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and words in out.stderr, out.stderr
