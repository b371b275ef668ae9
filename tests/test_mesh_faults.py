"""Fault tolerance with real processes: kill -9, SIGSTOP/SIGCONT, a hostile peer, the supervisor.

Each robot proxy is its own ``ubswarm peer`` process on loopback.  Every proxy
writes its claim events to a log; the invariants are checked over the merged
logs (ubswarm_mesh.mesh.eventlog), not by eye.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import msgpack
import pytest

from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.mesh.eventlog import Fault, FaultKind, check_all, merge_logs
from ubswarm_mesh.mesh.proxy import ProxyOptions
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Action, Claim, Command, MissionSpec, Mode
from ubswarm_mesh.wire.qos import qos_for

from .meshproc import RESCUE, Swarm

pytestmark = pytest.mark.slow

ROBOTS = ["R1", "R2", "R3", "R4", "R5"]
SPEED = 40.0
LEASE = 3.0  # generous: a loaded 2-core machine must not miss keep-alives for this long
FENCE = ProxyOptions().fence_s  # wall seconds a proxy without quorum waits before abandoning its work


@pytest.fixture
def swarm(tmp_path: Path):
    sw = Swarm(tmp_path, ROBOTS, speed=SPEED, lease=LEASE, swarm=f"f{tmp_path.name[-8:].replace('_', '')}")
    try:
        yield sw
    finally:
        sw.close()


def start_all(sw: Swarm) -> None:
    for r in ROBOTS:
        sw.start_robot(r)
    sw.wait_robots(set(ROBOTS))


def wait_claim(sw: Swarm, subtask: str, holder: str, timeout: float = 60.0) -> Claim:
    ctl = sw.tool()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c = ctl.claims("rescue", timeout=1.0).get(("rescue", subtask))
        if c is not None and holder in c.holders and c.state.value == "held":
            return c
        time.sleep(0.05)
    raise AssertionError(f"{holder} never held {subtask}")


def wait_mission_time(sw: Swarm, spec: MissionSpec, t: float) -> None:
    """Let the mission run until mission time t (the robots are working meanwhile)."""
    left = (spec.started_at + t - sw.clock.now()) / sw.speed
    if left > 0:
        time.sleep(left)


def check_logs(sw: Swarm, faults: list[Fault], until: float, mission) -> None:
    events = [e for e in merge_logs(sorted(sw.eventlog.glob("*.jsonl"))) if e.t <= until]
    claimers = {e.proxy for e in events if e.action.value == "claim"}
    assert len(claimers) >= 2, f"the logs hold too little to check: {claimers}"
    t_out = mission.gains.t_out
    # settled once the orphan wait (lease + fencing delay) and one call for bids are over, with
    # 2 s of wall-clock slack for a loaded machine; conflicting beliefs may last no longer than
    # the fencing delay plus a claim in flight (a thawed proxy re-reads the claims before it works)
    bound = (LEASE + FENCE + 2.0) * SPEED + t_out
    report = check_all(events, faults, bound=bound, missions={mission.id: mission.ids}, grace=(LEASE + 5.0) * SPEED,
                       tolerance=(FENCE + 2.0) * SPEED)
    assert report.ok, str(report)


def test_kill9_holder_mid_mission_is_taken_over(swarm: Swarm) -> None:
    mission = load_mission(RESCUE)
    start_all(swarm)
    ctl = swarm.tool()
    spec = ctl.start(mission)
    wait_claim(swarm, "navigate", "R3")
    wait_mission_time(swarm, spec, 20.0)
    swarm.procs["R3"].kill(signal.SIGKILL)
    faults = [Fault(swarm.clock.now(), "R3", FaultKind.CRASH)]
    summary = ctl.follow(mission.id, timeout=180.0)
    assert summary["complete"], summary
    rounds = [e for e in summary["timeline"] if e["what"] == "round" and e["reason"] == "crash"]
    assert {r["subtask"] for r in rounds} >= {"navigate", "detect"}
    assert all(r["winner"] and "R3" not in r["winner"] for r in rounds)
    assert "R3" not in summary["claims"]["navigate"]["holders"]
    check_logs(swarm, faults, swarm.clock.now(), mission)


def test_sigstop_holder_loses_its_claim_and_nothing_is_held_twice(swarm: Swarm) -> None:
    mission = load_mission(RESCUE)
    start_all(swarm)
    ctl = swarm.tool()
    spec = ctl.start(mission)
    wait_claim(swarm, "navigate", "R3")
    wait_mission_time(swarm, spec, 15.0)
    r3 = swarm.procs["R3"]
    r3.kill(signal.SIGSTOP)
    t_stop = swarm.clock.now()
    # the others declare it gone after its lease and re-auction its sub-tasks
    c = wait_claim(swarm, "navigate", "R5", timeout=60.0)
    assert c.epoch >= 2
    r3.kill(signal.SIGCONT)
    t_cont = swarm.clock.now()
    # frozen past the take-over, so about as long as the others wait for a silent holder: it
    # gives up what it held as it thaws, whatever claim reaches it first
    r3.expect("as long as the others wait for a silent holder: giving up what it held", timeout=60.0)
    faults = [Fault(t_stop, "R3", FaultKind.PARTITION), Fault(t_cont, "R3", FaultKind.HEAL)]
    summary = ctl.follow(mission.id, timeout=180.0)
    assert summary["complete"], summary
    check_logs(swarm, faults, swarm.clock.now(), mission)


def test_hostile_peer_changes_nothing(swarm: Swarm) -> None:
    mission = load_mission(RESCUE)
    start_all(swarm)
    ctl = swarm.tool()
    s = swarm.session
    k = swarm.keys
    before = ctl.statuses(timeout=2.0)
    assert set(before) == set(ROBOTS)
    q = qos_for(codec.envelope(Claim("m", "s", ("R1",), 0.0, 1), "x", 1, 0.0).category, codec.envelope(Claim("m", "s", ("R1",), 0.0, 1), "x", 1, 0.0).priority)
    garbage = [b"", b"\xff\xfe", b"not msgpack at all", msgpack.packb({"v": 1, "type": "claim", "body": {"epoch": "x"}}),
               msgpack.packb([1, 2, 3]), msgpack.packb({"v": 99, "type": "status"})]
    keys = [k.spec("rescue"), k.claim("rescue", "grip", "EVIL"), k.cmd("R1"), k.status("R2"), k.utility("R3"),
            f"{k.prefix}/mission/rescue/progress", f"{k.prefix}/robot/R4/event"]
    for key in keys:
        for g in garbage:
            s.publish(key, g, q)
    # valid messages on the wrong key, or naming robots that are not there
    wrong = [
        (k.spec("other"), MissionSpec(mission)),  # a spec on another mission's key
        (k.claim("rescue", "grip", "EVIL"), Claim("rescue", "pull", ("R1",), 9.0, 50)),  # wrong sub-task for the key
        (k.claim("rescue", "grip", "EVIL"), Claim("rescue", "grip", ("EVIL",), 9.0, 50)),  # an unknown holder
        (k.cmd("R1"), Command("R2", Action.STOP, "rescue")),  # a command for another robot
    ]
    for i, (key, body) in enumerate(wrong):
        env = codec.envelope(body, "EVIL", i + 1, swarm.clock.now())
        s.publish(key, codec.encode(env), qos_for(env.category, env.priority))
    # every proxy counts what it dropped; wait until the counts show up in their statuses
    deadline = time.monotonic() + 60
    while True:
        st = ctl.statuses(timeout=2.0)
        if set(st) == set(ROBOTS) and all(st[r].dropped > 0 for r in ("R1", "R2", "R3")):
            break
        assert time.monotonic() < deadline, {r: x.dropped for r, x in st.items()}
        time.sleep(0.2)
    assert all(x.state.value == "idle" and not x.held for x in st.values())
    assert ctl.claims(timeout=1.0) == {}  # nobody took the bait
    # and the swarm still works
    ctl.start(mission)
    summary = ctl.follow(mission.id, timeout=180.0)
    assert summary["complete"], summary
    assert all("EVIL" not in c["holders"] for c in summary["claims"].values())


@pytest.mark.parametrize("kill_supervisor", [False, True], ids=["supervised", "supervisor-killed"])
def test_centralized_mission(swarm: Swarm, kill_supervisor: bool) -> None:
    """The supervisor plans; a covered camera is re-planned by it, or (once it is dead) auctioned."""
    mission = load_mission(RESCUE)
    start_all(swarm)
    sup = swarm.start_supervisor()
    ctl = swarm.tool()
    deadline = time.monotonic() + 30
    while "supervisor" not in {k.rsplit("/", 1)[-1] for k in swarm.session.alive(swarm.keys.alive_all, timeout=1.0)}:
        assert time.monotonic() < deadline
    spec = ctl.start(mission, Mode.CENTRALIZED)
    wait_claim(swarm, "navigate", "R3")
    wait_mission_time(swarm, spec, 20.0)
    faults = []
    if kill_supervisor:
        sup.kill(signal.SIGKILL)
        faults.append(Fault(swarm.clock.now(), "supervisor", FaultKind.CRASH))
        deadline = time.monotonic() + 30
        while "supervisor" in {k.rsplit("/", 1)[-1] for k in swarm.session.alive(swarm.keys.alive_all, timeout=1.0)}:
            assert time.monotonic() < deadline
    cmd = Command("R3", Action.COVER_DEVICE, args=(("device", "cam"),))
    env = codec.envelope(cmd, "tool", 1, swarm.clock.now())
    swarm.session.publish(swarm.keys.cmd("R3"), codec.encode(env), qos_for(env.category, env.priority))
    faults.append(Fault(swarm.clock.now(), "R3", FaultKind.DEVICE))
    summary = ctl.follow(mission.id, timeout=180.0)
    assert summary["complete"], summary
    assert summary["claims"]["detect"]["holders"] == ["R5"]
    rounds = [e for e in summary["timeline"] if e["what"] == "round"]
    if kill_supervisor:
        assert any(r["reason"] == "sensor_failed" and r["winner"] == "R5" for r in rounds), rounds
    else:
        assert rounds == []  # the supervisor re-planned; nobody auctioned
    check_logs(swarm, faults, swarm.clock.now(), mission)
