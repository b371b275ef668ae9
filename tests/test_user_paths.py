"""What users do that the happy path does not: peers started at once, a gateway on one
endpoint, a mission started before the swarm has settled, a robot dying while the plan is
made, a finished mission asked about, a mission at the wrong speed, tools that must not
listen on every interface.  Real `ubswarm` processes on loopback.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint

from .meshproc import PAPER, RESCUE, ROOT, Proc, Swarm

pytestmark = pytest.mark.slow

UBSWARM = [sys.executable, "-m", "ubswarm_mesh.cli.main"]
ROBOTS = ["R1", "R2", "R3", "R4", "R5"]


def ubswarm(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*UBSWARM, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def listening(pid: int) -> list[str]:
    """Local addresses the process listens on (TCP), from `ss`."""
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    return [line.split()[3] for line in out.splitlines() if f"pid={pid}," in line]


def wait_for(pred, what: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


@pytest.fixture
def defaults_free():
    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", 7447)) == 0:
            pytest.fail("port 7447 is taken: these tests use the embedded default ports; stop what listens there")


def start_at_once(tmp_path: Path, swarm: str) -> list[Proc]:
    """`for r in R1..R5; do ubswarm peer --robot $r & done`: five processes, no waiting in between."""
    return [Proc(r, ["peer", "--fleet", str(PAPER), "--robot", r, "--speed", "40", "--swarm", swarm],
                 tmp_path / f"{r}.log") for r in ROBOTS]


def test_five_peers_started_at_once_each_bind_a_default_port(tmp_path, defaults_free) -> None:
    procs = start_at_once(tmp_path, "atonce")
    try:
        lines = [p.expect("proxies on swarm 'atonce'", timeout=90) for p in procs]
        ports = {line.rsplit("tcp/127.0.0.1:", 1)[1].split(";")[0] for line in lines}
        assert len(ports) == 5, lines  # each its own port of the rendezvous range
        assert all(p.proc.poll() is None for p in procs), [p.log.read_text() for p in procs]
        wait_for(lambda: len(json.loads(ubswarm("status", "--json", "--swarm", "atonce").stdout)["robots"]) == 5,
                 "the five robots in `ubswarm status`", timeout=90)
    finally:
        for p in procs:
            p.stop()


def test_mission_started_right_after_the_peers_completes_with_one_plan(tmp_path, defaults_free) -> None:
    procs = start_at_once(tmp_path, "early")
    try:
        procs[0].expect("peer R1 up", timeout=90)  # a script starts the mission as soon as one peer is up
        r = ubswarm("mission", "start", str(RESCUE), "--speed", "40", "--swarm", "early", "--wait", "--json")
        assert r.returncode == 0, r.stderr + "".join(p.log.read_text() for p in procs)
        out = json.loads(r.stdout)
        assert out["complete"]
        assert out["claims"]["detect"]["holders"][0] in ("R3", "R5")  # a camera robot detected
        initial = [e for e in out["timeline"] if e["what"] == "claim" and e["epoch"] == 1]
        by_subtask: dict[str, set[tuple[str, ...]]] = {}
        for e in initial:
            by_subtask.setdefault(e["subtask"], set()).add(tuple(e["holders"]))
        assert all(len(v) == 1 for v in by_subtask.values()), by_subtask  # one initial plan, not several
    finally:
        for p in procs:
            p.stop()


def test_gateway_with_listen_hosts_every_robot_on_one_endpoint(tmp_path) -> None:
    port = free_port()
    ep = loopback_endpoint(port)
    p = Proc("gw", ["peer", "--fleet", str(PAPER), "--speed", "40", "--swarm", "gw", "--listen", ep], tmp_path / "gw.log")
    try:
        p.expect("5 proxies on swarm 'gw'", timeout=90)
        assert p.proc.poll() is None
        assert listening(p.proc.pid) == [f"127.0.0.1:{port}"]  # one session: one listener
        st = ubswarm("status", "--json", "--swarm", "gw", "--connect", ep)
        assert st.returncode == 0, st.stderr
        assert set(json.loads(st.stdout)["robots"]) == set(ROBOTS)
        r = ubswarm("mission", "start", str(RESCUE), "--speed", "40", "--swarm", "gw", "--connect", ep, "--wait", "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["complete"], r.stderr
    finally:
        p.stop()


def five(tmp_path: Path, swarm: str) -> Swarm:
    """The paper's five robots, one process each, all up."""
    sw = Swarm(tmp_path, ROBOTS, speed=40.0, lease=2.0, swarm=swarm)
    for r in ROBOTS:
        sw.start_robot(r)
    sw.wait_robots(set(ROBOTS))
    return sw


def test_robot_killed_while_the_plan_is_made_is_replaced(tmp_path) -> None:
    sw = five(tmp_path, "earlykill")
    try:
        ctl = sw.tool()
        mission = load_mission(RESCUE)
        spec = ctl.start(mission)
        sw.procs["R3"].kill()
        killed_at = sw.clock.now()  # on the mission clock (the records' too); the kill -9 is done by now
        assert sw.procs["R3"].proc.wait(timeout=30) == -signal.SIGKILL  # R3 really died
        summary = ctl.follow(mission.id, timeout=240.0, started_at=spec.started_at)
        assert summary["complete"], summary
        record = ctl.records(mission.id, timeout=5.0)[mission.id]
        initial = [h for h in record.handovers if h.reason == "initial"]
        assert initial, record.handovers
        # the plan was still being made when R3 died: its first claims came after the kill
        assert min(h.t for h in initial) > killed_at, (killed_at, initial)
        # and R3, dead from before the plan, holds nothing: its part went to others
        assert all("R3" not in c["holders"] for c in summary["claims"].values()), summary["claims"]
        assert all("R3" not in h.holders for h in record.handovers if h.state.value == "done"), record.handovers
    finally:
        sw.close()


def test_finished_mission_stays_queryable_until_removed(tmp_path) -> None:
    sw = five(tmp_path, "records")
    try:
        ctl = sw.tool()
        mission = load_mission(RESCUE)
        ctl.start(mission)
        assert ctl.follow(mission.id, timeout=240.0)["complete"]
        conn = [a for ep in sw.endpoints() for a in ("--connect", ep)]
        wait_for(lambda: ubswarm("mission", "status", "rescue", "--swarm", "records", *conn).returncode == 0,
                 "the record to be answered")
        st = ubswarm("mission", "status", "rescue", "--swarm", "records", *conn)
        assert "complete" in st.stdout and "hand-overs" in st.stdout, st.stdout
        data = json.loads(ubswarm("status", "--json", "--swarm", "records", *conn).stdout)
        (m,) = [m for m in data["missions"] if m["id"] == "rescue"]
        assert m["complete"] and m["outcome"] == "complete" and m["done"] == 4
        rec = ctl.records("rescue")["rescue"]
        assert rec.outcome.value == "complete" and rec.ended_at > rec.started_at and rec.handovers
        assert {h.subtask for h in rec.handovers} == set(mission.ids)
        # a tool that joins after the end still learns the outcome
        again = ctl.follow(mission.id, timeout=30.0)
        assert again["complete"] and again["outcome"] == "complete"
        rm = ubswarm("mission", "rm", "rescue", "--swarm", "records", *conn)
        assert rm.returncode == 0, rm.stderr
        wait_for(lambda: ubswarm("mission", "status", "rescue", "--swarm", "records", *conn).returncode == 1,
                 "the record to be gone")
        gone = ubswarm("mission", "rm", "rescue", "--swarm", "records", *conn)
        assert gone.returncode == 2 and "no robot keeps a record" in gone.stderr
    finally:
        sw.close()


def test_mission_start_at_another_speed_is_refused_naming_both(tmp_path) -> None:
    sw = Swarm(tmp_path, ROBOTS[:2], speed=20.0, lease=2.0, swarm="speeds")
    try:
        for r in ROBOTS[:2]:
            sw.start_robot(r)
        sw.wait_robots(set(ROBOTS[:2]))
        conn = [a for ep in sw.endpoints() for a in ("--connect", ep)]
        r = ubswarm("mission", "start", str(RESCUE), "--speed", "1", "--swarm", "speeds", *conn)
        assert r.returncode == 2, r.stderr
        (line,) = r.stderr.strip().splitlines()[-1:]
        assert "speed 20" in line and "speed 1" in line and "--speed 20" in line
        assert "started" not in r.stderr
    finally:
        sw.close()


def test_mission_wait_gives_up_when_no_proxy_answers(tmp_path) -> None:
    port = free_port()
    r = ubswarm("mission", "start", str(RESCUE), "--swarm", "nobody", "--connect", loopback_endpoint(port),
                "--wait", "--silence", "3", timeout=120)
    assert r.returncode == 1
    assert "no proxy said anything about mission rescue" in r.stderr


@pytest.mark.parametrize("argv", [["watch"], ["status"], ["mission", "status"]])
def test_tools_listen_on_loopback_only(argv, tmp_path) -> None:
    sw = Swarm(tmp_path, ["R1"], speed=1.0, lease=2.0, swarm="loop")
    try:
        sw.start_robot("R1")
        conn = [a for ep in sw.endpoints() for a in ("--connect", ep)]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen([*UBSWARM, *argv, "--swarm", "loop", *conn], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        try:
            seen: list[str] = []
            deadline = time.monotonic() + 60
            while p.poll() is None and not seen and time.monotonic() < deadline:
                seen = listening(p.pid)
                time.sleep(0.05)
            assert seen, "the tool never listened (or ended first)"
            assert all(a.startswith("127.0.0.1:") for a in seen), seen
        finally:
            p.kill()
            p.wait(timeout=10)
    finally:
        sw.close()


def test_replies_do_not_advance_the_publication_sequence(tmp_path) -> None:
    from ubswarm_mesh.clock import ManualClock
    from ubswarm_mesh.keys import Keys
    from ubswarm_mesh.mesh.outbox import Outbox
    from ubswarm_mesh.wire import codec
    from ubswarm_mesh.wire.messages import Event, EventType

    sent: list[bytes] = []

    class Sink:
        def publish(self, key, payload, qos):  # noqa: ANN001 - a real implementation of publish()
            sent.append(payload)

    box = Outbox(Sink(), Keys("s"), "R1", ManualClock())
    box.send(Event("R1", EventType.JOINED))
    reply = codec.decode(box.encode(Event("R1", EventType.JOINED)))
    box.send(Event("R1", EventType.LEFT))
    assert [codec.decode(p).seq for p in sent] == [1, 2]  # no gap for a subscriber to count as a loss
    assert reply.seq == 1


def test_a_publication_is_stamped_with_the_time_its_body_tells_when_given() -> None:
    """A proxy's status is stamped with its tick's time, not the send's: one built just before a
    freeze and sent after it must not look newer than the state it tells."""
    from ubswarm_mesh.clock import ManualClock
    from ubswarm_mesh.keys import Keys
    from ubswarm_mesh.mesh.outbox import Outbox
    from ubswarm_mesh.wire import codec
    from ubswarm_mesh.wire.messages import Event, EventType

    sent: list[bytes] = []

    class Sink:
        def publish(self, key, payload, qos):  # noqa: ANN001 - a real implementation of publish()
            sent.append(payload)

    clock = ManualClock()
    clock.advance(100.0)
    box = Outbox(Sink(), Keys("s"), "R1", clock)
    box.send(Event("R1", EventType.JOINED), at=42.0)
    box.send(Event("R1", EventType.LEFT))
    assert [codec.decode(p).ts for p in sent] == [42.0, 100.0]
