"""Hostile peers against a live swarm: each attack of issue 8 leaves the swarm's state unchanged.

One swarm for the whole module: the paper's five robots as real RobotProxy peers
(kinematic bodies) on a loopback Zenoh mesh, a tool session, and an attacker: a
plain Zenoh session (``zenoh.open``, no ubswarm code in the path) that writes
MessagePack envelopes made with the repository's own codec, or edited by hand
with msgpack where the codec itself would refuse to write them.  Without TLS an
attacker can still write in a robot's name; these are the structural checks
that hold whatever name it uses.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import msgpack
import pytest
import zenoh

from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.hal.kinematic import KinematicHal
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.limits import MAX_STATUS_HELD, MAX_UNKNOWN_MISSIONS
from ubswarm_mesh.mesh.control import MissionControl
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint, open_loopback_mesh
from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import (
    Action,
    Bid,
    Claim,
    ClaimState,
    Command,
    MissionSpec,
    Round,
    Utility,
    UtilityValue,
)

from .meshproc import PAPER, RESCUE

SPEED = 40.0
ROBOTS = ("R1", "R2", "R3", "R4", "R5")
STRANGERS = ("A0", "EVIL")  # A0 sorts before R1: it would be the auctioneer if tokens counted


class Swarm:
    def __init__(self) -> None:
        self.fleet = load_fleet(PAPER)
        self.mission = load_mission(RESCUE)
        self.clock = ScaledClock(SPEED, epoch=0.0)
        self.mesh = open_loopback_mesh(len(ROBOTS) + 1)
        self.keys = Keys("attacks")
        self.proxies: dict[str, RobotProxy] = {}
        for i, rid in enumerate(ROBOTS):
            r = self.fleet.robot(rid)
            p = RobotProxy(r, self.mesh[i], KinematicHal(r, self.clock, seed=i), self.clock,
                           ProxyOptions(swarm="attacks", status_hz=5, lease_s=1.0), fleet=self.fleet)
            p.start()
            self.proxies[rid] = p
        self.ctl = MissionControl(self.mesh[len(ROBOTS)], self.keys, self.clock)
        assert self.ctl.wait_for_peers(30, n=len(ROBOTS))
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("listen/endpoints", json.dumps([loopback_endpoint(free_port())]))
        cfg.insert_json5("connect/endpoints", json.dumps(list(self.mesh.endpoints)))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        self.evil = zenoh.open(cfg)
        self.held_queries: list[Any] = []
        self._decls: list[Any] = []
        self._seq = 0

    # -- the attacker's tools
    def raw(self, key: str, payload: bytes) -> None:
        self.evil.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def envelope(self, body: Any, origin: str = "EVIL") -> bytes:
        self._seq += 1
        return codec.encode(codec.envelope(body, origin, self._seq, self.clock.now()))

    def put(self, key: str, body: Any, origin: str = "EVIL") -> None:
        self.raw(key, self.envelope(body, origin))

    def edited(self, body: Any, edit: Callable[[dict[str, Any]], None], origin: str = "EVIL") -> bytes:
        """A valid envelope, unpacked, edited by hand and packed again (what the codec would not write)."""
        m = msgpack.unpackb(self.envelope(body, origin))
        edit(m)
        return msgpack.packb(m)

    def declare(self, decl: Any) -> None:
        self._decls.append(decl)

    # -- observing
    def drops(self) -> dict[str, int]:
        return {rid: p.drops.total for rid, p in self.proxies.items()}

    def wait(self, pred: Callable[[], Any], what: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.05)

    def settled(self, before: dict[str, int], n: int, rids: tuple[str, ...] = ROBOTS) -> None:
        """Wait until each robot in ``rids`` dropped ``n`` more messages and handled its queue."""
        self.wait(lambda: all(self.proxies[r].drops.total >= before[r] + n and self.proxies[r]._q.empty() for r in rids),
                  f"{n} drops on {rids}: {self.drops()} (before {before})")

    def close(self) -> None:
        for d in self._decls:
            d.undeclare()
        self.held_queries.clear()
        self.evil.close()
        for p in self.proxies.values():
            p.stop()
        self.mesh.close()


def arm_strangers(s: Swarm) -> None:
    """What every attack below runs against: tokens of robots outside the fleet (one sorting before
    R1), bids at 1e8 and 1e300, a bid in another robot's name, utilities for the plan, and a
    queryable that never answers; declared until the swarm closes."""
    k = s.keys
    for rid in STRANGERS:
        s.declare(s.evil.liveliness().declare_token(k.alive(rid)))

    def bids(q: Any) -> None:
        parts = str(q.key_expr).split("/")
        mid, sid = parts[3], parts[4]
        with q:
            q.reply(k.bid(mid, sid, "A0"), s.envelope(Bid("A0", mid, sid, 1e8, 1e8)))  # a stranger
            q.reply(k.bid(mid, sid, "EVIL"), s.envelope(Bid("R4", mid, sid, 1e8, 1e8)))  # R4's bid on EVIL's key
            q.reply(k.bid(mid, sid, "EVIL"), s.edited(Bid("EVIL", mid, sid, 1.0, 1.0),
                                                      lambda m: m["body"].update(utility=1e300)))

    def utilities(q: Any) -> None:
        with q:
            q.reply(k.utility("A0"), s.envelope(Utility("A0", tuple(
                UtilityValue("rescue", sid, 1e8, 1e8) for sid in s.mission.ids))))

    s.declare(s.evil.declare_queryable(f"{k.prefix}/auction/*/*/*", bids))
    s.declare(s.evil.declare_queryable(k.robots("utility"), utilities))
    # a queryable that never answers (holds every query it gets): gets end once the fleet answered
    s.declare(s.evil.declare_queryable(f"{k.prefix}/robot/*/*", s.held_queries.append))
    s.wait(lambda: set(STRANGERS) <= {x.rsplit("/", 1)[-1] for x in s.ctl.session.alive(k.alive_all, timeout=0.5)},
           "the strangers' tokens")
    # liveliness is handled in order: a fleet robot's own later token change would show; the
    # strangers' were seen by the tool, so give the proxies' loops the same chance
    s.wait(lambda: all(p._q.empty() for p in s.proxies.values()), "the proxies' queues")


@pytest.fixture
def swarm() -> Iterator[Swarm]:
    """A fresh swarm per test, the strangers already there: no test depends on another's traces
    (each passes alone and in any order)."""
    s = Swarm()
    try:
        arm_strangers(s)
        yield s
    finally:
        s.close()


def state(s: Swarm) -> dict[str, Any]:
    """What the attacks must not change: every robot's claims, missions, live set and auctioneer."""
    return {rid: (tuple(p.claims.all()), tuple(sorted(p.coord.runs)), frozenset(p.coord.live), p.coord.auctioneer())
            for rid, p in s.proxies.items()}


def test_stranger_tokens_and_bidders_count_for_nothing(swarm: Swarm) -> None:
    """The strangers' tokens and answers (:func:`arm_strangers`) are on the mesh: no robot counts them."""
    s = swarm
    assert set(STRANGERS) <= {x.rsplit("/", 1)[-1] for x in s.ctl.session.alive(s.keys.alive_all, timeout=0.5)}
    for p in s.proxies.values():
        assert p.coord.live == set(ROBOTS) and p.coord.auctioneer() == "R1"


def test_a_200_mb_message_is_refused_by_the_transport(swarm: Swarm) -> None:
    """Zenoh's own limit is lowered: a 200 MB put is never reassembled; the link stays up."""
    s = swarm
    key = s.keys.claim("rescue", "grip", "EVIL")
    seen: list[int] = []
    got = threading.Event()

    def rx(_key: str, payload: bytes) -> None:
        seen.append(len(payload))
        if payload == b"after":
            got.set()

    sub = s.mesh[0].subscribe(key, rx)  # R1's own session
    rss0 = _rss_mib()
    sender = (
        "import json, sys, zenoh\n"
        "c = zenoh.Config()\n"
        "c.insert_json5('mode', '\"peer\"')\n"
        "c.insert_json5('connect/endpoints', json.dumps(sys.argv[1].split(',')))\n"
        "c.insert_json5('scouting/multicast/enabled', 'false')\n"
        "s = zenoh.open(c)\n"
        "import time; time.sleep(1.0)\n"  # the session's links come up (no readiness signal in plain zenoh)
        "b = zenoh.CongestionControl.BLOCK\n"
        "s.put(sys.argv[2], b'x' * (200 << 20), congestion_control=b)\n"
        "s.put(sys.argv[2], b'after', congestion_control=b)\n"
        "s.close()\n"
    )
    try:
        proc = subprocess.run([sys.executable, "-c", sender, ",".join(s.mesh.endpoints), key], timeout=120)
        assert proc.returncode == 0
        assert got.wait(30), f"the message after the big one never came: {seen}"
    finally:
        sub.close()
    assert seen == [len(b"after")], seen
    assert _rss_mib() - rss0 < 100, f"the receiving process grew from {rss0:.0f} to {_rss_mib():.0f} MiB"


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / (1 << 20)


def test_out_of_range_overlong_and_unauthorised_messages_are_dropped_and_counted(swarm: Swarm) -> None:
    s, k = swarm, swarm.keys
    m = s.mission
    before, snap = s.drops(), state(s)
    bad_for_all = [
        # a spec naming t_out = 1e7 s (it held each proxy's single worker for days)
        (k.spec("rescue"), s.edited(MissionSpec(m), lambda e: e["body"]["mission"]["gains"].update(t_out=1e7), "tool")),
        # a well-formed spec from a stranger: only the supervisor and operators announce missions
        (k.spec("rescue"), s.envelope(MissionSpec(m), "EVIL")),
        # a spec from a robot's name, live (robots only relay specs in catch-up answers)
        (k.spec("rescue"), s.envelope(MissionSpec(m), "R2")),
        # an epoch of 2^64-1 (the next hand-over failed to encode) and one of 2^53 + 1
        (k.claim("rescue", "grip", "R1"), s.edited(Claim("rescue", "grip", ("R1",), 1.0, 1),
                                                   lambda e: e["body"].update(epoch=2**64 - 1), "R1")),
        (k.claim("rescue", "grip", "R1"), s.edited(Claim("rescue", "grip", ("R1",), 1.0, 1),
                                                   lambda e: e["body"].update(epoch=2**53 + 1), "R1")),
        # a mission id of 60 kB
        (k.claim("rescue", "grip", "R1"), s.edited(Claim("rescue", "grip", ("R1",), 1.0, 1),
                                                   lambda e: e["body"].update(mission="m" * 60_000), "R1")),
        # a round by a stranger, and a claim of a stranger's
        (k.round("rescue", "grip", "EVIL"), s.envelope(Round("rescue", "grip", "EVIL", "crash", (), "EVIL", 2))),
        (k.claim("rescue", "grip", "EVIL"), s.envelope(Claim("rescue", "grip", ("R1",), 1.0, 1))),
    ]
    for key, payload in bad_for_all:
        s.raw(key, payload)
    # 200 stop commands with 60 kB mission names (1000 took a proxy to 118 MiB), and commands
    # from a stranger and from a robot's name
    stop = s.edited(Command("R2", Action.STOP, "rescue"), lambda e: e["body"].update(mission="m" * 60_000), "tool")
    for _ in range(200):
        s.raw(k.cmd("R2"), stop)
    forged = [Command("R2", Action.STOP, "rescue"), Command("R2", Action.FAIL_DEVICE, args=(("device", "gripper"),)),
              Command("R2", Action.ASSIGN, "rescue", "grip", 1, (("holders", "R2"),))]
    for cmd in forged:
        s.put(k.cmd("R2"), cmd, "EVIL")
        s.put(k.cmd("R2"), cmd, "R1")
    s.settled(before, len(bad_for_all))
    s.settled(before, len(bad_for_all) + 200 + 2 * len(forged), ("R2",))
    assert state(s) == snap
    assert all(d.state == "ok" for d in s.proxies["R2"].hal.scan())
    assert s.ctl.claims(timeout=1.0) == {}


def test_claims_for_unknown_missions_are_bounded_rejected_early_and_status_still_encodes(swarm: Swarm) -> None:
    """5000 claims naming R2 for 5000 missions nobody announced: the robots keep at most a few
    such missions, drop the rest before decoding, and R2's status still encodes and publishes."""
    s, k = swarm, swarm.keys
    r2 = s.proxies["R2"]
    idle0 = _idle_cpu_s(2.0)
    before = s.drops()
    evicted0 = {rid: p.coord.evicted["unknown_missions"] for rid, p in s.proxies.items()}
    payloads = [(k.claim(f"x{i}", "grip", "R1"), s.envelope(Claim(f"x{i}", "grip", ("R2",), 1.0, 1), "R1"))
                for i in range(5000)]
    for key, payload in payloads:
        s.raw(key, payload)
    def unknown(p: RobotProxy) -> list[str]:
        return [mid for mid in p.claims.missions() if mid not in p.coord.runs]

    def accounted(p: RobotProxy) -> int:  # each claim was dropped, or kept, or kept and evicted since
        return p.drops.total - before[p.rid] + p.coord.evicted["unknown_missions"] - evicted0[p.rid] + len(unknown(p))

    s.wait(lambda: all(accounted(p) >= 5000 and p._q.empty() for p in s.proxies.values()),
           f"the flood handled: {[accounted(p) for p in s.proxies.values()]}")
    for p in s.proxies.values():
        assert len(unknown(p)) <= MAX_UNKNOWN_MISSIONS, len(unknown(p))
        early = p.drops.snapshot().count(source=f"{k.prefix}/mission/* (unknown missions)")
        assert early >= 2500, p.drops.snapshot()  # most were dropped before decoding
    # R2's status still encodes and lists a bounded number of held claims
    r2_seq = r2.outbox.seq
    s.wait(lambda: r2.outbox.seq > r2_seq + 2, "R2 publishing again")
    st = s.ctl.statuses(timeout=2.0)["R2"]
    assert len(st.held) <= MAX_STATUS_HELD and st.dropped >= 2500
    idle1 = _idle_cpu_s(2.0)
    assert idle1 < 3 * idle0 + 0.2, f"idle CPU went from {idle0:.2f} s to {idle1:.2f} s per 2 s"


def _idle_cpu_s(wall_s: float) -> float:
    t0 = time.process_time()
    time.sleep(wall_s)
    return time.process_time() - t0


def test_the_mission_completes_with_its_own_holders_under_forged_done_assign_release_and_claims(swarm: Swarm) -> None:
    s, k, m = swarm, swarm.keys, swarm.mission
    before = s.drops()
    # four forged "done" claims (they made `mission start --wait` report complete while every
    # robot was idle), from a stranger and in a robot's name, just before the mission starts
    for sid in m.ids:
        s.put(k.claim("rescue", sid, "EVIL"), Claim("rescue", sid, ("R4",), 1.0, 1, ClaimState.DONE), "EVIL")
        s.put(k.claim("rescue", sid, "R4"), Claim("rescue", sid, ("R4",), 1.0, 1, ClaimState.DONE), "R4")
    spec = s.ctl.start(m)
    stop = threading.Event()
    harassed: list[tuple[str, int, str]] = []  # (grip's holder, its epoch, the other) of each round sent

    def harass() -> None:
        while not stop.wait(0.5):  # a release every 0.5 s made grip restart until 788 s instead of 203 s
            for p in s.proxies.values():
                c = p.claims.get("rescue", "grip")
                if c is None or c.state != ClaimState.HELD:
                    continue
                h, e = c.holders[0], c.epoch
                other = next(r for r in ROBOTS if r not in c.holders and r != "R1")
                s.put(k.cmd(h), Command(h, Action.RELEASE, "rescue", "grip"), "EVIL")
                s.put(k.cmd(h), Command(h, Action.RELEASE, "rescue", "grip"), other)
                # an assign (even in the supervisor's name: the mission is decentralized)
                s.put(k.cmd(other), Command(other, Action.ASSIGN, "rescue", "grip", e + 1, (("holders", other),)),
                      "supervisor")
                # a claim in a non-holder's name at the next epoch, a jump in the holder's name,
                # and a claim held by nobody
                s.put(k.claim("rescue", "grip", other), Claim("rescue", "grip", (other,), 1e9, e + 1), other)
                s.put(k.claim("rescue", "grip", h), Claim("rescue", "grip", (other,), 1.0, e + 5), h)
                s.put(k.claim("rescue", "grip", other), Claim("rescue", "grip", (), 0.0, e + 1, ClaimState.RELEASED),
                      other)
                # "done" in a non-holder's name, and in the holder's name at another epoch
                s.put(k.claim("rescue", "grip", other), Claim("rescue", "grip", (other,), 1.0, e, ClaimState.DONE), other)
                s.put(k.claim("rescue", "grip", h), Claim("rescue", "grip", c.holders, 1.0, e + 6, ClaimState.DONE), h)
                harassed.append((h, e, other))
                break

    t = threading.Thread(target=harass, daemon=True)
    t.start()
    try:
        summary = s.ctl.follow(m.id, timeout=120)
    finally:
        stop.set()
        t.join()
    assert summary["complete"] and summary["outcome"] == "complete", summary
    # the harassment happened, round after round, aimed at grip's real holder: grip is held from the
    # plan through navigate, detect and its own 40 s (190 mission s, some 5 wall s at 40x: ~10 rounds)
    assert len(harassed) >= 3, harassed
    # and the robots saw it: each round's two releases reached the holder, its assign the other, and
    # each was dropped (a fresh swarm: nothing else is sent to their command keys)
    sent = Counter(r for h, _, o in harassed for r in (h, h, o))

    def refused() -> dict[str, int]:
        return {r: s.proxies[r].drops.snapshot().count(source=k.cmd(r)) for r in sent}

    s.wait(lambda: all(refused()[r] >= n for r, n in sent.items()), f"the robots to drop {dict(sent)}")
    assert refused() == dict(sent)
    # the tool did not believe the forged claims: the robots really worked that long
    assert summary["mission_s"] >= max(st.duration_s for st in m.subtasks), summary["mission_s"]
    # every robot ends with the same table: each sub-task held once, at epoch 1, done by its holders
    s.wait(lambda: len({tuple(p.claims.mission("rescue").items()) for p in s.proxies.values()}) == 1
           and all(p.coord.runs["rescue"].phase.value == "complete" for p in s.proxies.values()), "agreement")
    table = s.proxies["R1"].claims.mission("rescue")
    assert {c.state for c in table.values()} == {ClaimState.DONE}
    assert table["grip"].epoch == 1, table  # grip never moved: no release, assign or claim took
    assert {(h, e) for h, e, _ in harassed} == {(h, 1) for h in table["grip"].holders}, harassed
    assert not {h for c in table.values() for h in c.holders} & set(STRANGERS)
    rec = s.proxies["R1"].coord.records["rescue"]
    grip = [h for h in rec.handovers if h.subtask == "grip"]
    assert [h.state for h in grip] == [ClaimState.HELD, ClaimState.DONE], grip
    assert abs(rec.started_at - spec.started_at) < 1e-6
    # no round was won by a stranger, the auctioneer stayed R1, and every robot counted drops
    assert all(p.coord.auctioneer() == "R1" and p.coord.live == set(ROBOTS) for p in s.proxies.values())
    assert all(s.drops()[r] > before[r] for r in ROBOTS), (before, s.drops())


def test_a_crash_is_re_auctioned_by_the_fleet_auctioneer_while_a_stranger_sorts_first(swarm: Swarm) -> None:
    """A0's token (it sorts before R1) made it the auctioneer, and a real robot's crash was
    never re-auctioned.  Here R3 stops mid-mission (its token goes at once) and R1 re-auctions."""
    s, k, m = swarm, swarm.keys, swarm.mission
    rounds: list[Round] = []
    sub = s.ctl.session.subscribe(k.rounds("rescue"), lambda key, p: rounds.append(codec.decode(p).body))
    try:
        s.ctl.start(m)
        r3 = s.proxies["R3"]
        s.wait(lambda: ("rescue", "navigate") in r3._jobs, "R3 working on navigate")
        r3.stop()
        summary = s.ctl.follow(m.id, timeout=120)
    finally:
        sub.close()
    assert summary["complete"], summary
    crash = [r for r in rounds if r.reason == "crash"]
    assert crash and {r.caller for r in crash} == {"R1"}, rounds
    assert {r.subtask for r in crash} >= {"navigate"} and all(r.winner and "R3" not in r.winner for r in crash)
    assert not {b.robot for r in rounds for b in r.bids} & set(STRANGERS)
    assert all(b.utility < 1e8 for r in rounds for b in r.bids), rounds  # R4's "bid" on EVIL's key counted for nothing
    assert summary["claims"]["navigate"]["holders"] != ["R3"]
