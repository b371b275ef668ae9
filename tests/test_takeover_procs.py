"""Dead process or silent cut, with real processes: a kill -9 of a holder is seen as its links
closing and its sub-task is re-auctioned by the survivors; a SIGSTOP is a silent cut, and the
thawed holder does no work on the sub-task re-auctioned meanwhile.  Liveness is token and status:
with a stranger holding a copy of the holder's token (Zenoh then sends no DELETE for it), a kill -9
or a SIGSTOP is seen as the holder's status stopping, the copy is reported and the work is taken
over all the same.  Asserted from what the proxies say and publish (their coordinators' log lines,
claims, statuses, events), not from time."""

from __future__ import annotations

import json
import signal
import threading
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest
import zenoh

from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Event, EventType, RobotState, Status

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


@contextmanager
def ghost_token(sw: Swarm, rid: str) -> Iterator[None]:
    """A stranger (a plain ``zenoh.open`` session, no ubswarm code) holds a copy of ``rid``'s token."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", json.dumps([loopback_endpoint(free_port())]))
    cfg.insert_json5("connect/endpoints", json.dumps(sw.endpoints()))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    evil = zenoh.open(cfg)
    try:
        token = evil.liveliness().declare_token(sw.keys.alive(rid))
        try:
            yield
        finally:
            token.undeclare()
    finally:
        evil.close()


@contextmanager
def ghost_reports(sw: Swarm, rid: str) -> Iterator[list[Event]]:
    """The error events robots publish about a second token for ``rid``."""
    got: list[Event] = []
    lock = threading.Lock()

    def on_event(key: str, payload: bytes) -> None:
        env = codec.decode(payload)
        if isinstance(env.body, Event) and env.body.event == EventType.ERROR and f"two tokens for {rid}" in env.body.detail:
            with lock:
                got.append(env.body)

    sw.tool()
    sub = sw.session.subscribe(sw.keys.robots("event"), on_event)
    try:
        yield got
    finally:
        sub.close()


def test_a_killed_holder_is_taken_over_though_a_stranger_holds_a_copy_of_its_token(swarm: Swarm) -> None:
    mission = load_mission(RESCUE)
    start_verbose(swarm)
    ctl = swarm.tool()
    with ghost_reports(swarm, "R3") as reports, ghost_token(swarm, "R3"):
        ctl.start(mission)
        wait_claim(swarm, "navigate", "R3")
        before = _status(swarm, "R1").dropped
        swarm.procs["R3"].kill(signal.SIGKILL)
        # no DELETE comes for alive/R3 (the copy lives): its status stopping is what counts
        swarm.procs["R1"].expect("R3 left (silent): its token stays")
        c = _taken_over(swarm, "navigate", "R3")
        assert c.epoch >= 2 and "R3" not in c.holders
        swarm.procs["R1"].expect("two tokens for R3")
        summary = ctl.follow(mission.id, timeout=180.0)
        assert summary["complete"], summary
        assert "R3" not in summary["claims"]["navigate"]["holders"]
        after = _status(swarm, "R1").dropped
    assert reports and {e.robot for e in reports} <= set(ROBOTS) - {"R3"}, reports
    assert after >= before + 1  # the copy is counted in R1's status


def _status(sw: Swarm, rid: str, timeout: float = 60.0) -> Status:
    import time
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = sw.tool().statuses(timeout=2.0).get(rid)
        if st is not None:
            return st
    raise AssertionError(f"no status of {rid} in {timeout} s")


@pytest.mark.parametrize("copy", [False, True], ids=["token-alone", "copy-of-its-token"])
def test_a_thawed_holder_does_no_work_on_its_reauctioned_subtask(swarm: Swarm, copy: bool) -> None:
    """SIGSTOP: a silent cut.  With a copy of the holder's token held by a stranger, its token never
    goes; its status stopping is the silence, and everything else is as before."""
    mission = load_mission(RESCUE)
    start_verbose(swarm)
    ctl = swarm.tool()
    with ExitStack() as stack:
        if copy:
            stack.enter_context(ghost_token(swarm, "R3"))
        _thawed_holder(swarm, mission, ctl)


def _thawed_holder(swarm: Swarm, mission, ctl) -> None:  # type: ignore[no-untyped-def]
    statuses: list[tuple[float, Status]] = []  # (sent at, on the mission clock; the status)
    lock = threading.Condition()

    def on_status(key: str, payload: bytes) -> None:
        env = codec.decode(payload)
        if isinstance(env.body, Status):
            with lock:
                statuses.append((env.ts, env.body))
                lock.notify_all()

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
        # frozen past the take-over, so about as long as the others wait for a silent holder: it
        # gives up what it held as it thaws, whatever claim reaches it first
        r3.expect("as long as the others wait for a silent holder: giving up what it held", timeout=60.0)
        summary = ctl.follow(mission.id, timeout=180.0)
        assert summary["complete"], summary
        with lock:  # built after the thaw (one sent before the freeze may be flushed only after it);
            # on a loaded machine the mission can end before R3's links to this tool are back
            lock.wait_for(lambda: any(ts >= thawed for ts, _ in statuses), timeout=60.0)
            after = [st for ts, st in statuses if ts >= thawed]
    finally:
        sub.close()
    assert after, "R3 sent no status in 60 s after it thawed"
    worked = [s for s in after if s.state in (RobotState.WORKING, RobotState.NAVIGATING)
              and any(h.mission == "rescue" and h.subtask == "navigate" and h.epoch < new.epoch for h in s.held)]
    assert not worked, worked[:3]
