"""Dead process or silent cut, with real processes: a kill -9 of a holder is seen as its links
closing and its sub-task is re-auctioned by the survivors; a SIGSTOP is a silent cut, and the
thawed holder does no work on the sub-task re-auctioned meanwhile.  Asserted from what the
proxies say and publish (their coordinators' log lines, claims, statuses), not from time."""

from __future__ import annotations

import signal
import threading
from pathlib import Path

import pytest

from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import RobotState, Status

from .meshproc import RESCUE, Proc, Swarm
from .test_mesh_faults import wait_claim

pytestmark = pytest.mark.slow

ROBOTS = ["R1", "R2", "R3", "R4", "R5"]
SPEED = 40.0
LEASE = 3.0  # generous: a loaded 2-core machine must not miss keep-alives for this long


@pytest.fixture
def swarm(tmp_path: Path):
    sw = Swarm(tmp_path, ROBOTS, speed=SPEED, lease=LEASE, swarm=f"k{tmp_path.name[-8:].replace('_', '')}")
    try:
        yield sw
    finally:
        sw.close()


def start_verbose(sw: Swarm) -> None:
    """Every robot a ``ubswarm -v peer`` (its coordinator's departures are logged at INFO)."""
    for rid in ROBOTS:
        argv = ["-v", "peer", "--fleet", str(sw.fleet), "--robot", rid, "--speed", str(sw.speed),
                "--eventlog", str(sw.eventlog), "--status-hz", "4", *sw.mesh_args(sw.ports[rid])]
        p = Proc(rid, argv, sw.tmp / f"{rid}.log")
        sw.procs[rid] = p
        p.expect(f"peer {rid} up")
    sw.wait_robots(set(ROBOTS))


def test_a_killed_holder_is_seen_leaving_by_a_close_and_its_work_reauctioned(swarm: Swarm) -> None:
    mission = load_mission(RESCUE)
    start_verbose(swarm)
    ctl = swarm.tool()
    ctl.start(mission)
    wait_claim(swarm, "navigate", "R3")
    swarm.procs["R3"].kill(signal.SIGKILL)
    swarm.procs["R1"].expect("R3 left (its links closed)")  # the auctioneer: a close, not a silent cut
    c = _taken_over(swarm, "navigate", "R3")
    assert c.epoch >= 2 and "R3" not in c.holders
    summary = ctl.follow(mission.id, timeout=180.0)
    assert summary["complete"], summary
    assert "R3" not in summary["claims"]["navigate"]["holders"]


def _taken_over(sw: Swarm, subtask: str, old: str, timeout: float = 60.0):  # type: ignore[no-untyped-def]
    import time
    ctl = sw.tool()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c = ctl.claims("rescue", timeout=1.0).get(("rescue", subtask))
        if c is not None and c.state.value == "held" and old not in c.holders and c.epoch >= 2:
            return c
        time.sleep(0.05)
    raise AssertionError(f"{subtask} was never taken over from {old}")


def test_a_thawed_holder_does_no_work_on_its_reauctioned_subtask(swarm: Swarm) -> None:
    mission = load_mission(RESCUE)
    start_verbose(swarm)
    ctl = swarm.tool()
    statuses: list[tuple[float, Status]] = []  # (sent at, on the mission clock; the status)
    lock = threading.Lock()

    def on_status(key: str, payload: bytes) -> None:
        env = codec.decode(payload)
        if isinstance(env.body, Status):
            with lock:
                statuses.append((env.ts, env.body))

    sub = swarm.session.subscribe(swarm.keys.status("R3"), on_status)
    try:
        ctl.start(mission)
        wait_claim(swarm, "navigate", "R3")
        r3 = swarm.procs["R3"]
        r3.kill(signal.SIGSTOP)
        try:
            swarm.procs["R1"].expect("R3 left (silent)")  # a frozen process: its links stay open
            new = _taken_over(swarm, "navigate", "R3")
        finally:
            thawed = swarm.clock.now()
            r3.kill(signal.SIGCONT)
        r3.expect("lost its claim", timeout=60.0)
        summary = ctl.follow(mission.id, timeout=180.0)
        assert summary["complete"], summary
    finally:
        sub.close()
    with lock:  # built after the thaw (one sent before the freeze may be flushed only after it)
        after = [st for ts, st in statuses if ts >= thawed]
    assert after, "R3 sent no status after it thawed"
    worked = [s for s in after if s.state in (RobotState.WORKING, RobotState.NAVIGATING)
              and any(h.mission == "rescue" and h.subtask == "navigate" and h.epoch < new.epoch for h in s.held)]
    assert not worked, worked[:3]
