"""Replay (issue 19, attack 6), on real processes: the genuine DONE claims of one run of ``rescue``,
recorded by a plain Zenoh subscriber and replayed into the next run of the same mission from a
plain ``zenoh.open`` session, finish nothing early and split nothing; every robot drops and
counts them (byte for byte: replays of publications it took; with a fresh header: another run).

Five ``ubswarm peer`` processes (kinematic bodies); the test process is the tool.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
import zenoh

from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import ClaimState, Record

from .meshproc import RESCUE, Swarm

ROBOTS = ["R1", "R2", "R3", "R4", "R5"]
SPEED = 40.0


def plain_session(sw: Swarm) -> zenoh.Session:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", json.dumps([loopback_endpoint(free_port())]))
    cfg.insert_json5("connect/endpoints", json.dumps(sw.endpoints()))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


@pytest.fixture
def swarm(tmp_path: Path) -> Iterator[Swarm]:
    sw = Swarm(tmp_path, ROBOTS, speed=SPEED, swarm="replay")
    try:
        for rid in ROBOTS:
            sw.start_robot(rid)
        sw.wait_robots(set(ROBOTS))
        yield sw
    finally:
        sw.close()


def until_logged(sw: Swarm, text: str, send, timeout: float = 90.0) -> None:
    """``send()`` again until every robot logged ``text`` (a drop is logged at most once a second per
    key, so one sending may be counted without a line)."""
    waiting = set(ROBOTS)
    deadline = time.monotonic() + timeout
    while waiting:
        assert time.monotonic() < deadline, f"{sorted(waiting)} never logged {text!r}; see {sw.tmp}"
        send()
        t = time.monotonic() + 2.0
        while waiting and time.monotonic() < t:
            for rid in sorted(waiting):
                try:
                    line = sw.procs[rid].lines.get(timeout=0.05)
                except queue.Empty:
                    continue
                if text in line:
                    waiting.discard(rid)


def records_by_robot(sw: Swarm) -> dict[str, Record]:
    """Each robot's own record of rescue (the queryable of every proxy answers with its own)."""
    out = {}
    for _key, payload in sw.session.get(sw.keys.record("rescue"), timeout=3.0):
        body = codec.decode(payload).body
        if isinstance(body, Record):
            out[body.writer] = body
    return out


def test_the_done_claims_of_an_earlier_run_replayed_into_the_next_finish_nothing(swarm: Swarm) -> None:
    sw, k = swarm, swarm.keys
    m = load_mission(RESCUE)
    ctl = sw.tool()
    evil = plain_session(sw)
    recorded: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def record(sample: zenoh.Sample) -> None:  # a plain subscriber: msgpack only, no ubswarm code
        payload = bytes(sample.payload.to_bytes())
        if msgpack.unpackb(payload).get("body", {}).get("state") == "done":
            with lock:
                recorded.append((str(sample.key_expr), payload))

    sub = evil.declare_subscriber(k.claims("rescue"), record)
    try:
        first = ctl.start(m)
        s1 = ctl.follow(m.id, timeout=180, started_at=first.started_at)
        assert s1["complete"], s1
        with lock:
            dones = list(recorded)
        # every sub-task's genuine DONE (each holder publishes its acceptance)
        assert {key.split("/")[-2] for key, _ in dones} == set(m.ids), dones
        before = {rid: st.dropped for rid, st in ctl.statuses().items()}
        assert set(before) == set(ROBOTS)

        second = ctl.start(m)
        assert second.run and second.run != first.run
        # the new run's plan is out (its epoch-1 claims, of its run), then the replay goes in
        plan = ctl.claims("rescue", timeout=2.0)
        t_end = time.monotonic() + 60
        while not (len(plan) == len(m.ids) and all(c.run == second.run for c in plan.values())):
            assert time.monotonic() < t_end, f"the second run's plan never came: {plan}"
            plan = ctl.claims("rescue", timeout=1.0)

        def replay() -> None:  # byte for byte
            for key, payload in dones:
                evil.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

        until_logged(sw, "dropped replayed message", replay)
        boots = iter(range(987654321, 1 << 40))

        def fresh_header() -> None:
            # a new boot and seq (the body's bytes unchanged): past the stream check, refused as another run's
            for key, payload in dones:
                env = msgpack.unpackb(payload)
                env.update(boot=next(boots), seq=1)
                evil.put(key, msgpack.packb(env), congestion_control=zenoh.CongestionControl.BLOCK)

        until_logged(sw, "dropped other_run message", fresh_header)

        s2 = ctl.follow(m.id, timeout=180, started_at=second.started_at)
        assert s2["complete"] and s2["outcome"] == "complete", s2
        # nothing completed early: the robots really worked the whole mission
        assert s2["mission_s"] >= max(st.duration_s for st in m.subtasks), s2
        # no split: every robot ended this run, complete, after the work took its time
        recs: dict[str, Record] = {}
        t_end = time.monotonic() + 60
        while not (set(recs) == set(ROBOTS) and all(r.run == second.run for r in recs.values())):
            assert time.monotonic() < t_end, f"records: {recs}"
            recs = records_by_robot(sw)
        for rid, rec in recs.items():
            assert rec.outcome.value == "complete" and rec.started_at == second.started_at, (rid, rec)
            assert rec.ended_at - rec.started_at >= max(st.duration_s for st in m.subtasks), (rid, rec)
            assert [h.state for h in rec.handovers if h.subtask == "grip"][-1] == ClaimState.DONE
        after = {rid: st.dropped for rid, st in ctl.statuses().items()}
        assert all(after[r] >= before[r] + 2 for r in ROBOTS), (before, after)
    finally:
        sub.undeclare()
        evil.close()


def test_a_publication_replayed_byte_for_byte_is_dropped_and_counted_per_writer() -> None:
    """In-process proxies on a loopback mesh: one claim of the running mission, heard by a plain
    subscriber, put again by a plain session; every robot drops it and counts it against its writer."""
    from ubswarm_mesh.clock import ScaledClock
    from ubswarm_mesh.hal.kinematic import KinematicHal
    from ubswarm_mesh.kb import load_fleet
    from ubswarm_mesh.keys import Keys
    from ubswarm_mesh.mesh.control import MissionControl
    from ubswarm_mesh.mesh.net import open_loopback_mesh
    from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy
    from ubswarm_mesh.wire.guard import DropReason

    from .meshproc import PAPER

    fleet, clock, keys = load_fleet(PAPER), ScaledClock(SPEED, epoch=0.0), Keys("replay1")
    mesh = open_loopback_mesh(len(ROBOTS) + 1)
    proxies = {}
    try:
        for i, rid in enumerate(ROBOTS):
            r = fleet.robot(rid)
            proxies[rid] = p = RobotProxy(r, mesh[i], KinematicHal(r, clock, seed=i), clock,
                                          ProxyOptions(swarm="replay1", status_hz=5), fleet=fleet)
            p.start()
        ctl = MissionControl(mesh[len(ROBOTS)], keys, clock)
        assert ctl.wait_for_peers(30, n=len(ROBOTS))
        heard: queue.Queue[tuple[str, bytes]] = queue.Queue()
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("connect/endpoints", json.dumps(list(mesh.endpoints)))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        evil = zenoh.open(cfg)
        try:
            sub = evil.declare_subscriber(keys.claims("rescue"),
                                          lambda s: heard.put((str(s.key_expr), bytes(s.payload.to_bytes()))))
            ctl.start(load_mission(RESCUE))
            key, payload = heard.get(timeout=60)  # the plan's first claim
            writer = msgpack.unpackb(payload)["origin"]
            evil.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 60
            while not all(p.replayed.get(writer, 0) >= 1 for p in proxies.values()):
                assert time.monotonic() < deadline, {r: p.replayed for r, p in proxies.items()}
                time.sleep(0.05)
            assert all(p.drops.snapshot().count(reason=DropReason.REPLAYED) >= 1 for p in proxies.values())
            sub.undeclare()
        finally:
            evil.close()
    finally:
        for p in proxies.values():
            p.stop()
        mesh.close()
