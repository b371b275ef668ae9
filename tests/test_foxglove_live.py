"""``ubswarm foxglove`` on a live swarm, seen by a plain WebSocket client speaking the SDK's subprotocol.

Five kinematic robot proxies (``ubswarm peer``, one process) run the rescue
mission on a loopback mesh; ``ubswarm foxglove`` (another process) joins it and
serves Foxglove's WebSocket protocol on 127.0.0.1.  The client (the
``websockets`` package, subprotocol ``foxglove.sdk.v1``) gets ``serverInfo``,
then ``advertise`` with a ``foxglove.SceneUpdate`` channel; it subscribes and
decodes the binary message frames with the advertised protobuf schema into the
entities of all five robots, moving and with their state, and reads log lines.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.control import MissionControl
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
from ubswarm_mesh.mesh.session import MeshConfig, open_session

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "deploy" / "fleets" / "paper.toml"
RESCUE = ROOT / "sim" / "scenarios" / "rescue.toml"
ROBOTS = {"R1", "R2", "R3", "R4", "R5"}
SPEED = 4.0
SUBPROTOCOL = "foxglove.sdk.v1"


def _proc(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    out = open(log, "wb")  # noqa: SIM115 - closed with the process (the test's tmp dir)
    return subprocess.Popen([sys.executable, "-m", "ubswarm_mesh.cli.main", *argv], cwd=ROOT, stdout=out,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _stop(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _wait_for(log: Path, text: str, proc: subprocess.Popen[bytes], timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while text not in log.read_text(errors="replace"):
        assert proc.poll() is None, f"{proc.args} ended ({proc.returncode}):\n{log.read_text()[-3000:]}"
        assert time.monotonic() < deadline, f"never saw {text!r} in {log}:\n{log.read_text()[-3000:]}"
        time.sleep(0.1)


def _protobuf_class(name: str, fds: bytes) -> Any:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(fds).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


@pytest.fixture
def live(tmp_path: Path):  # type: ignore[no-untyped-def]
    swarm = f"fx{tmp_path.name[-8:].replace('_', '')}"
    robots_port, tool_port, fox_port, ws_port = free_port(), free_port(), free_port(), free_port()
    mesh = ["--swarm", swarm, "--lease", "2"]
    robots = _proc(["peer", "--fleet", str(PAPER), "--speed", str(SPEED), "--status-hz", "4",
                    "--listen", loopback_endpoint(robots_port), *mesh], tmp_path / "peer.log")
    fox = _proc(["foxglove", "--port", str(ws_port), "--listen", loopback_endpoint(fox_port),
                 "--connect", loopback_endpoint(robots_port), *mesh], tmp_path / "foxglove.log")
    session = None
    try:
        _wait_for(tmp_path / "foxglove.log", "Foxglove WebSocket server", fox)
        session = open_session(MeshConfig(listen=(loopback_endpoint(tool_port),), lease_s=2.0,
                                          connect=(loopback_endpoint(robots_port), loopback_endpoint(fox_port))))
        ctl = MissionControl(session, Keys(swarm), ScaledClock(SPEED, epoch=0.0))
        deadline = time.monotonic() + 90
        while not ROBOTS <= ctl.robots(timeout=1.0):
            assert robots.poll() is None, (tmp_path / "peer.log").read_text()[-3000:]
            assert time.monotonic() < deadline, f"robots never alive: {(tmp_path / 'peer.log').read_text()[-3000:]}"
        ctl.start(load_mission(RESCUE))
        yield f"ws://127.0.0.1:{ws_port}", tmp_path
    finally:
        if session is not None:
            session.close()
        _stop(fox)
        _stop(robots)


def watch(url: str, done: Any, timeout: float = 180.0) -> dict[str, Any]:
    """Connect to ``url`` as a Foxglove client, subscribe to /robots and /log, decode until ``done(seen)``."""
    from websockets.sync.client import connect

    seen: dict[str, Any] = {"channels": {}, "entities": {}, "logs": [], "info": None}
    with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=30, max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        seen["info"] = info = json.loads(ws.recv(timeout=30))
        assert info["op"] == "serverInfo" and info["name"].startswith("ubswarm")
        subs: dict[int, dict[str, Any]] = {}
        classes: dict[int, Any] = {}
        deadline = time.monotonic() + timeout
        while not done(seen):
            assert time.monotonic() < deadline, f"not done after {timeout} s: {sorted(seen['entities'])}"
            msg = ws.recv(timeout=60)
            if isinstance(msg, str):
                m = json.loads(msg)
                if m["op"] == "advertise":
                    new = []
                    for ch in m["channels"]:
                        seen["channels"][ch["id"]] = ch
                        if ch["topic"] in ("/robots", "/log"):
                            sid = len(subs) + 1
                            subs[sid] = ch
                            new.append({"id": sid, "channelId": ch["id"]})
                            classes[sid] = _protobuf_class(ch["schemaName"], base64.b64decode(ch["schema"]))
                    if new:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            assert msg[0] == 0x01, f"unexpected binary opcode {msg[0]}"  # message data
            sid, _log_time = struct.unpack_from("<IQ", msg, 1)
            decoded = classes[sid].FromString(msg[13:])
            if subs[sid]["topic"] == "/robots":
                for e in decoded.entities:
                    state = {kv.key: kv.value for kv in e.metadata}["state"]
                    pos = e.cubes[0].pose.position
                    seen["entities"].setdefault(e.id, []).append((state, pos.x, pos.y))
                    assert e.frame_id == "world" and e.texts[0].text.startswith(f"{e.id} {state}")
            else:
                seen["logs"].append(decoded.message)
    seen["topics"] = {ch["topic"] for ch in seen["channels"].values()}
    return seen


def moved(seen: dict[str, Any]) -> set[str]:
    return {r for r, pts in seen["entities"].items() if len({(round(x, 2), round(y, 2)) for _, x, y in pts}) > 1}


def test_a_websocket_client_sees_five_moving_robots_with_their_state_and_log_lines(live) -> None:  # type: ignore[no-untyped-def]
    url, tmp = live
    seen = watch(url, lambda s: set(s["entities"]) == ROBOTS and moved(s) and s["logs"])
    assert seen["topics"] >= {"/robots", "/tf", "/log"}
    scene = [ch for ch in seen["channels"].values() if ch["topic"] == "/robots"][0]
    assert scene["schemaName"] == "foxglove.SceneUpdate" and scene["encoding"] == "protobuf"
    assert set(seen["entities"]) == ROBOTS and moved(seen), f"see {tmp}"
    assert all(s in {"idle", "reasoning", "auctioning", "navigating", "working", "failed", "gone"}
               for pts in seen["entities"].values() for s, _, _ in pts)
    assert all(line for line in seen["logs"])
    assert "/sim/truth/tf" not in seen["topics"]  # a real swarm has no simulator truth


def test_foxglove_secure_joins_a_mutual_tls_mesh_as_the_operator(tmp_path: Path) -> None:
    pki = tmp_path / "pki"
    p = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "certs", "--fleet", str(PAPER), "--out", str(pki),
                        "--swarm", f"fs{tmp_path.name[-8:].replace('_', '')}"], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    robots_port, ws_port = free_port(), free_port()
    robots = _proc(["peer", "--fleet", str(PAPER), "--secure", str(pki), "--listen", loopback_endpoint(robots_port)],
                   tmp_path / "peer.log")
    fox = _proc(["foxglove", "--secure", str(pki), "--port", str(ws_port), "--connect", loopback_endpoint(robots_port)],
                tmp_path / "foxglove.log")
    try:
        _wait_for(tmp_path / "foxglove.log", "Foxglove WebSocket server", fox)
        seen = watch(f"ws://127.0.0.1:{ws_port}", lambda s: set(s["entities"]) == ROBOTS, timeout=120)
    finally:
        _stop(fox)
        _stop(robots)
    assert set(seen["entities"]) == ROBOTS


def test_demo_foxglove_serves_the_run_with_its_arena_and_the_simulator_s_truth(tmp_path: Path) -> None:
    port = free_port()
    demo = _proc(["demo", "--no-fault", "--max-time", "60", "--foxglove", "--foxglove-port", str(port), "--pace", "4",
                  "--linger", "60", "--out", str(tmp_path / "report")], tmp_path / "demo.log")
    try:
        _wait_for(tmp_path / "demo.log", "Foxglove WebSocket server of swarm", demo)
        seen = watch(f"ws://127.0.0.1:{port}", lambda s: set(s["entities"]) == ROBOTS and moved(s)
                     and {"/arena", "/sim/truth/tf", "/sim/truth/scene"} <= {c["topic"] for c in s["channels"].values()})
    finally:
        _stop(demo)
    truth = [c for c in seen["channels"].values() if c["topic"] == "/sim/truth/tf"][0]
    assert truth["schemaName"] == "foxglove.FrameTransform"


def test_replay_foxglove_serves_a_recorded_run(tmp_path: Path) -> None:
    rec = tmp_path / "run.mcap"
    p = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "demo", "--no-fault", "--max-time", "15",
                        "--record", str(rec), "--out", str(tmp_path / "report")], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode in (0, 1), p.stderr[-2000:]
    port, replay_port = free_port(), free_port()
    swarm = f"rp{tmp_path.name[-8:].replace('_', '')}"
    player = _proc(["replay", str(rec), "--speed", "0.5", "--hold", "--foxglove", "--foxglove-port", str(port), "--swarm", swarm,
                    "--listen", loopback_endpoint(replay_port)], tmp_path / "replay.log")
    live_rec = tmp_path / "live.mcap"
    recorder = None
    try:
        _wait_for(tmp_path / "replay.log", "Foxglove WebSocket server on", player)
        seen = watch(f"ws://127.0.0.1:{port}", lambda s: set(s["entities"]) == ROBOTS and s["logs"])
        # `ubswarm record` on the live (replayed: 30 s at half speed) mesh writes the Foxglove channels too
        recorder = _proc(["record", "-o", str(live_rec), "--duration", "6", "--swarm", swarm,
                          "--connect", loopback_endpoint(replay_port)], tmp_path / "record.log")
        assert recorder.wait(timeout=120) == 0, (tmp_path / "record.log").read_text()[-2000:]
    finally:
        if recorder is not None:
            _stop(recorder)
        _stop(player)
    assert seen["topics"] >= {"/robots", "/tf", "/log", "/battery"}
    assert not seen["topics"] & {"/sim/truth/tf", "/arena"}  # replay republishes the raw channels only
    from mcap.reader import make_reader

    with open(live_rec, "rb") as f:
        topics = {ch.topic: ch.metadata.get("ubswarm") for _, ch, _ in make_reader(f).iter_messages()}
    assert topics.get("/robots") == topics.get("/tf") == "foxglove"
    assert any(t.startswith(f"ubswarm/{swarm}/robot/") for t in topics)


@pytest.mark.parametrize("argv, words", [
    (["foxglove", "--port", "70000"], "--port must be 0..65535"),
    (["foxglove", "--duration", "0"], "--duration must be > 0 seconds"),
    (["demo", "--foxglove", "--foxglove-port", "70000"], "--foxglove-port must be 0..65535"),
    (["demo", "mapping", "--foxglove"], "--foxglove works with the rescue demo"),
    (["demo", "--foxglove", "--secure"], "--foxglove does not run over --secure yet"),
])
def test_bad_foxglove_arguments_are_one_line_and_exit_2(argv: list[str], words: str) -> None:
    p = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", *argv], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0 and words in p.stderr, p.stderr


def test_a_taken_port_is_one_clear_error(tmp_path: Path) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "foxglove", "--port", str(port),
                            "--duration", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and f"cannot serve Foxglove on 127.0.0.1:{port}" in p.stderr and "--port 0" in p.stderr
