"""Missions over a real loopback mesh, proxies in this process (threads), kinematic bodies.

Sensor failure hand-over, a robot joining, a call for help, a late joiner, and
the runtime interpreter's bookkeeping.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace

import pytest

from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.hal.kinematic import KinematicHal
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.control import MissionControl
from ubswarm_mesh.mesh.net import open_loopback_mesh
from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Action, ClaimState, Command, Event, Round
from ubswarm_mesh.wire.qos import qos_for

from .meshproc import PAPER, RESCUE

SPEED = 40.0


class Run:
    def __init__(self, robots: list[str], swarm: str, *, spare: int = 2, fleet=None) -> None:
        self.fleet = fleet or load_fleet(PAPER)
        self.clock = ScaledClock(SPEED, epoch=0.0)
        self.mesh = open_loopback_mesh(len(self.fleet.robots) + spare)
        self.swarm = swarm
        self.proxies: dict[str, RobotProxy] = {}
        self.slots = {r.id: i for i, r in enumerate(self.fleet.robots)}
        for rid in robots:
            self.add(rid)
        self.ctl = MissionControl(self.mesh[len(self.fleet.robots)], Keys(swarm), self.clock)

    def add(self, rid: str) -> RobotProxy:
        r = self.fleet.robot(rid)
        p = RobotProxy(r, self.mesh[self.slots[rid]], KinematicHal(r, self.clock, seed=self.slots[rid]),
                       self.clock, ProxyOptions(swarm=self.swarm, status_hz=5), fleet=self.fleet)
        p.start()
        self.proxies[rid] = p
        return p

    def command(self, cmd: Command) -> None:
        env = codec.envelope(cmd, "tool", 1, self.clock.now())
        self.ctl.session.publish(Keys(self.swarm).cmd(cmd.target), codec.encode(env), qos_for(env.category, env.priority))

    def wait(self, pred, timeout: float = 60.0, what: str = "condition") -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.02)

    def close(self) -> None:
        for p in self.proxies.values():
            p.stop()
        self.mesh.close()


@pytest.fixture
def run(request) -> Iterator:
    runs: list[Run] = []

    def make(robots, **kw) -> Run:
        r = Run(robots, f"m{len(runs)}{request.node.name[-6:].replace('_', '').replace('[', '').replace(']', '')}", **kw)
        runs.append(r)
        r.ctl.wait_for_peers(30, n=len(robots))
        return r

    yield make
    for r in runs:
        r.close()


def held(run: Run, rid: str, sid: str) -> bool:
    c = run.proxies[rid].claims.get("rescue", sid)
    return c is not None and c.state == ClaimState.HELD and rid in c.holders


def test_decentralized_rescue_completes_and_agrees(run) -> None:
    r = run(["R1", "R2", "R3", "R4", "R5"])
    mission = load_mission(RESCUE)
    r.ctl.start(mission)
    summary = r.ctl.follow(mission.id, timeout=120)
    assert summary["complete"], summary
    # every proxy ends with the same table (once the last claim has reached everyone)
    def tables():
        return {rid: {c.subtask: (c.holders, c.epoch, c.state) for c in p.claims.all()} for rid, p in r.proxies.items()}

    r.wait(lambda: len({repr(sorted(t.items())) for t in tables().values()}) == 1, what=f"agreement: {tables()}")
    tables = tables()
    # the initial plan made without a coordinator: the camera robot searches, arms grip and pull
    assert tables["R1"]["detect"][0] == ("R3",)
    assert len(tables["R1"]["pull"][0]) == 2


def test_sensor_failure_hands_over_by_auction(run) -> None:
    r = run(["R1", "R2", "R3", "R4", "R5"])
    mission = load_mission(RESCUE)
    r.ctl.start(mission)
    r.wait(lambda: held(r, "R3", "navigate"), what="R3 to hold navigate")
    seen = []  # events and round summaries, subscribed before the fault so none is missed
    k = Keys(r.swarm)
    subs = [r.ctl.session.subscribe(sel, lambda key, p: seen.append(codec.decode(p).body))
            for sel in (k.robots("event"), k.rounds("rescue"))]
    r.command(Command("R3", Action.COVER_DEVICE, args=(("device", "cam"),)))
    summary = r.ctl.follow(mission.id, timeout=120)
    for sub in subs:
        sub.close()
    assert summary["complete"], summary
    rounds = [e for e in seen if isinstance(e, Round) and e.reason == "sensor_failed"]
    assert {x.subtask for x in rounds} == {"navigate", "detect"}, rounds
    assert all(x.caller == "R3" for x in rounds), rounds
    # R5 wins each.  On a loaded machine R5 may miss a hand-over's window, or answer it before its
    # first re-read is done (unavailable): that call then decides nothing, R3 lets the sub-task go,
    # and the auctioneer's retry of the unassigned sub-task gives it to R5
    r5_bid = lambda x: any(b.robot == "R5" and b.available for b in x.bids)  # noqa: E731
    assert all(x.winner == "R5" or (not x.winner and not r5_bid(x)) for x in rounds), rounds
    won = [e for e in seen if isinstance(e, Round) and e.subtask in ("navigate", "detect") and e.winner]
    assert {x.subtask for x in won} == {"navigate", "detect"} and {x.winner for x in won} == {"R5"}, won
    # the caller declines its own sub-task; a call ends as soon as every live peer answered,
    # well before its window (on a loaded machine a peer may miss one call: not both)
    assert all(not b.available for x in rounds for b in x.bids if b.robot == "R3")
    complete = [x for x in rounds if len(x.bids) == 5 and not x.timeouts]
    assert complete, rounds
    assert min(x.latency_ms for x in complete) < 1000.0 * r.proxies["R3"].opts.min_wait_s
    failed = [e for e in seen if isinstance(e, Event) and e.event.value == "sensor_failed"]
    assert failed and {e.robot for e in failed} == {"R3"} and {e.detail for e in failed} == {"cam"}
    assert summary["claims"]["detect"]["holders"] == ["R5"]


def test_joining_robot_takes_what_nobody_could(run, tmp_path) -> None:
    mission = load_mission(RESCUE)
    # grip may only be done by R1: without R1, nobody can take it
    subs = tuple(replace(s, allowed=("R1",)) if s.id == "grip" else s for s in mission.subtasks)
    mission = replace(mission, subtasks=subs)
    r = run(["R2", "R3", "R4", "R5"])
    r.ctl.start(mission)
    r.wait(lambda: r.proxies["R2"].claims.get("rescue", "navigate") is not None, what="the initial plan")
    assert r.proxies["R2"].claims.get("rescue", "grip") is None
    rounds: list[Round] = []  # heard from before R1 joins: its round may come before follow() listens
    sub = r.ctl.session.subscribe(Keys(r.swarm).rounds(mission.id),
                                  lambda _k, p: rounds.append(codec.decode(p).body))
    r.add("R1")
    summary = r.ctl.follow(mission.id, timeout=120)
    sub.close()
    assert summary["complete"], summary
    assert summary["claims"]["grip"]["holders"] == ["R1"]
    joins = [b for b in rounds if b.subtask == "grip"]
    # no grip round gave it to anyone else (the subscription may reach the publishers only after the
    # join's round, and an earlier auctioneer's round without a winner may arrive after it)
    assert all(b.winner in ("R1", "") for b in joins), joins


def test_call_for_help_adds_a_robot(run) -> None:
    r = run(["R1", "R2", "R3", "R4", "R5"])
    mission = load_mission(RESCUE)
    r.ctl.start(mission)
    r.wait(lambda: held(r, "R2", "pull"), what="the plan")
    before = r.proxies["R2"].claims.get("rescue", "pull")
    r.proxies["R2"].call_for_help("rescue", "pull")
    def pullers() -> int:
        c = r.proxies["R4"].claims.get("rescue", "pull")
        return 0 if c is None else len(c.holders)

    r.wait(lambda: pullers() == 3, what="a third puller")
    after = r.proxies["R4"].claims.get("rescue", "pull")
    assert set(before.holders) < set(after.holders) and after.epoch == before.epoch + 1
    summary = r.ctl.follow(mission.id, timeout=120)
    assert summary["complete"], summary


def test_late_joiner_catches_up_without_replanning(run) -> None:
    r = run(["R1", "R2", "R3", "R5"])
    mission = load_mission(RESCUE)
    r.ctl.start(mission)
    r.wait(lambda: r.proxies["R1"].claims.get("rescue", "navigate") is not None, what="the initial plan")
    table = {c.subtask: c for c in r.proxies["R1"].claims.all()}
    late = r.add("R4")
    r.wait(lambda: "rescue" in late._runs and {c.subtask for c in late.claims.all()} >= set(table), what="catch-up")
    for sid, c in table.items():
        lc = late.claims.get("rescue", sid)
        assert lc.epoch >= c.epoch and "R4" not in lc.holders
    assert late.interpreter.describe()["mission"]["calls"] >= 1


def test_realtime_command_past_its_deadline_is_dropped_and_counted(run) -> None:
    r = run(["R1", "R3"])
    r3 = r.proxies["R3"]
    before = r3.drops.total
    late = Command("R3", Action.COVER_DEVICE, args=(("device", "cam"),))
    env = codec.envelope(late, "tool", 1, r.clock.now(), deadline=r.clock.now() - 1.0)
    r.ctl.session.publish(Keys(r.swarm).cmd("R3"), codec.encode(env), qos_for(env.category, env.priority))
    r.wait(lambda: r3.drops.total > before, what="the late command to be dropped")
    assert r3.hal.scan()[next(i for i, d in enumerate(r3.robot.devices) if d.name == "cam")].state == "ok"
    on_time = codec.envelope(late, "tool", 2, r.clock.now(), deadline=r.clock.now() + 3600.0)
    r.ctl.session.publish(Keys(r.swarm).cmd("R3"), codec.encode(on_time), qos_for(on_time.category, on_time.priority))
    r.wait(lambda: any(d.name == "cam" and d.state == "covered" for d in r3.hal.scan()), what="the command in time")


def test_bid_response_times_are_tracked_in_status(run) -> None:
    r = run(["R1", "R2", "R3", "R4", "R5"])
    mission = load_mission(RESCUE)
    r.ctl.start(mission)
    r.wait(lambda: held(r, "R3", "navigate"), what="the plan")
    r.command(Command("R3", Action.COVER_DEVICE, args=(("device", "cam"),)))
    r.wait(lambda: held(r, "R5", "navigate") or held(r, "R5", "detect"), what="the hand-over")

    def services():
        st = r.ctl.statuses(timeout=2.0).get("R5")
        return dict(st.services) if st else {}

    r.wait(lambda: "auction" in services(), what="auction response times in R5's status")
    assert services()["auction"] >= 0.0


def test_a_robot_removed_in_centralized_mode_releases_its_work_and_the_supervisor_plans_without_it(run) -> None:
    from ubswarm_mesh.mesh.supervisor import Supervisor
    from ubswarm_mesh.wire.messages import Mode

    r = run(["R1", "R2", "R3", "R4", "R5"], spare=3)
    sup = Supervisor(r.fleet, r.mesh[len(r.fleet.robots) + 1], r.clock, swarm=r.swarm)
    sup.start()
    try:
        mission = load_mission(RESCUE)
        r.ctl.start(mission, Mode.CENTRALIZED)
        r.wait(lambda: held(r, "R3", "navigate"), what="R3 to hold navigate")
        r.command(Command("R3", Action.REMOVE, args=(("reassign", "1"),)))

        def moved() -> bool:
            c = r.proxies["R1"].claims.get("rescue", "navigate")
            return c is not None and c.state != ClaimState.RELEASED and bool(c.holders) and "R3" not in c.holders

        r.wait(moved, what="navigate planned again without R3")
        assert r.proxies["R3"].coord.removed and not r.proxies["R3"].coord.held()
        assert r.proxies["R1"].claims.get("rescue", "navigate").holders == ("R5",)  # the other camera robot
    finally:
        sup.stop()


def test_a_supervisor_started_after_a_centralized_mission_was_announced_plans_it(run) -> None:
    """Nobody publishes a spec again: a supervisor that missed it (started late, or in the instant
    its subscription took to reach the mesh) re-reads it from the robots that run it."""
    from ubswarm_mesh.mesh.supervisor import Supervisor
    from ubswarm_mesh.wire.messages import Mode

    r = run(["R1", "R2", "R3", "R4", "R5"], spare=3)
    r.ctl.start(load_mission(RESCUE), Mode.CENTRALIZED)
    r.wait(lambda: all(p.coord.mode() == Mode.CENTRALIZED for p in r.proxies.values()), what="every robot to run it")
    assert not any(held(r, rid, "navigate") for rid in r.proxies)  # no supervisor yet: nobody assigned
    sup = Supervisor(r.fleet, r.mesh[len(r.fleet.robots) + 1], r.clock, swarm=r.swarm)
    sup.start()
    try:
        r.wait(lambda: "rescue" in sup.plans, what="the late supervisor to plan the mission")
        r.wait(lambda: held(r, "R3", "navigate"), what="R3 to hold navigate")
    finally:
        sup.stop()


def test_a_late_supervisor_takes_a_relayed_spec_only_from_more_robots_than_the_fleet_tolerates_liars() -> None:
    from ubswarm_mesh.mesh.supervisor import Supervisor
    from ubswarm_mesh.wire.messages import MissionSpec, Mode

    fleet = load_fleet(PAPER)
    assert fleet.tolerated_liars == 1
    sup = Supervisor(fleet, None, ScaledClock(SPEED, epoch=0.0), swarm="relay")  # not started: no session needed
    spec = MissionSpec(load_mission(RESCUE), started_at=1.0, mode=Mode.CENTRALIZED, run="r1")
    forged = replace(spec, run="r2")
    sup._relayed("stranger", spec)  # not a fleet robot
    sup._relayed("R1", spec)
    sup._relayed("R2", forged)  # another spec: a second relayer of the first does not count it
    sup._relayed("R1", spec)  # the same robot twice is one relayer
    assert "rescue" not in sup._missions
    sup._relayed("R4", spec)
    assert sup._missions["rescue"] == spec


def test_a_drained_kinematic_battery_reads_its_charge_and_stops_the_wheels() -> None:
    from ubswarm_mesh.errors import DeviceFailed
    from ubswarm_mesh.hal.base import BATTERY, WHEELS

    robot = load_fleet(PAPER).robot("R1")
    hal = KinematicHal(robot, ScaledClock(SPEED, epoch=0.0), seed=0)
    hal.open()
    hal.write(WHEELS, (0.1, 0.0))
    hal.drain(120.0)
    assert hal.read(BATTERY) == pytest.approx(120.0, abs=1.0)
    hal.drain(500.0)  # draining never charges
    assert hal.read(BATTERY) <= 120.0
    with pytest.raises(ValueError, match=">= 0 mAh"):
        hal.drain(-1.0)
    hal.drain(0.0)
    assert hal.read(WHEELS) == (0.0, 0.0)
    with pytest.raises(DeviceFailed, match="battery is flat"):
        hal.write(WHEELS, (0.1, 0.0))


def test_queries_of_one_mission_are_answered_with_that_mission_only(run, caplog) -> None:
    # a catch-up of one mission once got every record each proxy kept, each refused by Zenoh (an error apiece)
    r = run(["R1", "R2", "R3"])
    base = load_mission(RESCUE)
    for mid in ("qa", "qb"):
        r.ctl.start(replace(base, id=mid))
        r.wait(lambda mid=mid: r.proxies["R1"].claims.get(mid, "navigate") is not None, what=f"the plan of {mid}")
        r.ctl.stop(mid)
    r.wait(lambda: all(set(p.coord.records) >= {"qa", "qb"} for p in r.proxies.values()), what="both records")
    caplog.set_level("ERROR", logger="ubswarm_mesh.mesh.session")
    keys = Keys(r.swarm)
    replies = r.ctl.session.get(keys.record("qa"), timeout=2.0, expected=3)
    assert sorted(k for k, _ in replies) == [keys.record("qa")] * 3  # one record from each proxy, of qa only
    assert set(r.ctl.records().keys()) >= {"qa", "qb"}  # the wildcard still gets both
    assert not [m for m in caplog.messages if "cannot reply" in m], caplog.messages
