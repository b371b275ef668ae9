"""A lying fleet member is bounded: pure rules first (one handler call at a time), then a real
Zenoh swarm attacked from a plain ``zenoh.open`` session writing only the liar's own keys."""

from __future__ import annotations

from dataclasses import replace

from ubswarm_mesh.mesh import effects as fx
from ubswarm_mesh.mesh.claims import decision_refusal, supersedes
from ubswarm_mesh.wire.messages import Bid, Claim, ClaimState

from .test_coordinator import FLEET, MISSION, of, planned
from .test_coordinator import coord as _coord


def coord(rid: str, **kw):
    """A coordinator of a fleet that tolerates one liar (the default for five robots)."""
    return _coord(rid, **{"liars": 1, **kw})

MID = "rescue"


def held(cs, sid="navigate") -> Claim:
    return cs["R4"].claims.get(MID, sid)


# -- attack 1: the same-epoch steal ------------------------------------------------------------

def test_a_same_epoch_steal_at_a_huge_utility_is_refused_and_changes_nothing() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    for sid in MISSION.ids:
        cur = held(cs, sid)
        if "R5" in cur.holders:  # what it holds, it cannot raise in place
            for up in (replace(cur, utility=1e9), replace(cur, utility=1e9, by="R5")):
                cs["R4"].on_claim(up, "R5", 5.0)
                assert held(cs, sid) == cur
            continue
        for steal in (
            Claim(MID, sid, ("R5",), 1e9, cur.epoch),  # what the attack wrote: R5 at the current epoch
            Claim(MID, sid, ("R5",), 1e9, cur.epoch, by="R5", bids=(Bid("R5", MID, sid, 1e9, 1e9),)),
            Claim(MID, sid, ("R5",), 1e9, cur.epoch, by="R1", bids=(Bid("R5", MID, sid, 1e9, 1e9),)),  # "R1 decided"
            Claim(MID, sid, ("R5",), 1e9, cur.epoch + 1, by="R5", bids=(Bid("R5", MID, sid, 1e9, 1e9),)),
        ):
            out = cs["R4"].on_claim(steal, "R5", 5.0)
            if supersedes(steal, cur):
                assert [type(e) for e in out] == [fx.Refused] and out[0].reason == fx.Refusal.NOT_WRITER, out
            else:  # it loses the tie-break (R1 decided the plan, and "R5" sorts after its holders)
                assert out == [], out
            assert held(cs, sid) == cur
        # and the DONE that followed it finishes nothing
        out = cs["R4"].on_claim(Claim(MID, sid, ("R5",), 1e9, cur.epoch, ClaimState.DONE), "R5", 5.0)
        assert of(out, fx.Refused)
        assert held(cs, sid) == cur


def test_a_holder_may_release_but_never_add_itself_or_raise_its_utility_in_place() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    cur = held(cs, "navigate")  # R3 at epoch 1
    h = cur.holders[0]
    raised = replace(cur, utility=cur.utility * 10 + 1, epoch=2, by=h, bids=())
    assert "raised the utility" in decision_refusal(raised, cur, h, auctioneer=False)
    assert cs["R4"].on_claim(raised, h, 5.0)[0].reason == fx.Refusal.NOT_WRITER
    # a same-epoch re-write at a higher utility does not even supersede: utility breaks no tie
    assert not supersedes(replace(cur, utility=1e9), cur)
    # a co-holder it adds without a round's bid
    grown = replace(cur, holders=(h, "R5"), epoch=2, by=h, bids=())
    assert "without a valid bid" in decision_refusal(grown, cur, h, auctioneer=False)
    # R5 adding itself to R3's claim, with a bid of its own
    joined = replace(cur, holders=(h, "R5"), epoch=2, by="R5", bids=(Bid("R5", MID, "navigate", 1.0, 1.0),))
    assert "neither its holder nor the auctioneer" in decision_refusal(joined, cur, "R5", auctioneer=False)
    # the release is taken
    rel = Claim(MID, "navigate", (), 0.0, 2, ClaimState.RELEASED, by=h)
    assert decision_refusal(rel, cur, h, auctioneer=False) is None
    cs["R4"].on_claim(rel, h, 6.0)
    assert held(cs, "navigate") == rel


def test_a_hand_over_must_go_to_the_best_bid_its_round_carries() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    cur = held(cs, "navigate")
    h = cur.holders[0]
    bids = (Bid("R2", MID, "navigate", 5.0, 1.0), Bid("R5", MID, "navigate", 1.0, 1.0))
    to_r5 = Claim(MID, "navigate", ("R5",), 1.0, 2, by=h, bids=bids)
    assert "R2 rank above a winner" in decision_refusal(to_r5, cur, h, auctioneer=False)
    assert "exceeds its winners' bids" in decision_refusal(replace(to_r5, holders=("R2",), utility=9.0), cur, h,
                                                           auctioneer=False)
    to_r2 = replace(to_r5, holders=("R2",), utility=5.0)
    assert decision_refusal(to_r2, cur, h, auctioneer=False) is None
    cs["R4"].on_claim(to_r2, h, 5.0)
    assert held(cs, "navigate") == to_r2


def test_equal_epoch_decisions_are_settled_by_the_decider_id_not_by_anything_a_writer_picks() -> None:
    a = Claim(MID, "grip", ("R4",), 1.0, 3, by="R1")
    b = Claim(MID, "grip", ("R2",), 1e9, 3, by="R2")
    assert supersedes(a, b) and not supersedes(b, a)
    assert not supersedes(replace(b, holders=("A",)), a)  # no holder tuple beats a smaller decider
    assert supersedes(a, replace(a, by=""))  # an undecided claim loses every tie


def test_the_coordinators_own_rounds_pass_the_check_every_receiver_makes() -> None:
    """The auction path itself: a hand-over decided by the holder, applied by another robot."""
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    (call,) = of(r3.on_job_failed(MID, "navigate", "camera", 5.0), fx.CallForBids)
    from ubswarm_mesh.mesh.coordinator import bid_from

    bids = [bid_from(c.snapshot(), MID, "navigate", call.call, 5.1) for r, c in cs.items() if r != "R3"]
    out = r3.on_bids(call.token, bids, 1.0, 5.2)
    (claim,) = [e.body for e in of(out, fx.Publish) if isinstance(e.body, Claim)]
    assert claim.by == "R3" and claim.epoch == 2 and "R3" not in claim.holders
    assert not of(cs["R4"].on_claim(claim, "R3", 5.3), fx.Refused)
    assert held(cs, "navigate") == claim


# -- attack 3: one veto blocks every finish -----------------------------------------------------

def finishing(cs, sid="navigate"):
    """The holder of ``sid`` finishes it and asks the others to confirm: (holder, its Confirm)."""
    cur = held(cs, sid)
    h = cs[cur.holders[0]]
    from .test_coordinator import starts

    starts(h, 1.0)
    fin = h.on_job_done(MID, sid, 100.0)
    (conf,) = of(fin, fx.Confirm)
    for e in of(fin, fx.Publish):  # its own DONE reaches the others: they may accept it now
        for c in cs.values():
            if c is not h:
                c.on_claim(e.body, h.rid, 100.0)
    return h, conf


def world():
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    return cs


def test_one_veto_does_not_outweigh_a_majority_of_acceptances() -> None:
    from ubswarm_mesh.mesh.coordinator import bid_from

    for held_epoch in (0, 10**6):  # a veto naming nothing, and one naming an epoch far ahead
        cs = world()
        h, conf = finishing(cs)
        honest = [bid_from(c.snapshot(), MID, "navigate", conf.call, 100.1) for r, c in cs.items()
                  if r not in (h.rid, "R5")]
        assert all(b.available for b in honest)
        lie = Bid("R5", MID, "navigate", 0.0, 0.0, available=False, veto=True, held_epoch=held_epoch)
        out = h.on_confirmed(conf.token, [*honest, lie], 100.2)
        assert h.claims.get(MID, "navigate").state == ClaimState.DONE, out


def test_a_veto_without_a_majority_is_checked_by_re_reading_not_taken_as_a_verdict() -> None:
    cs = world()
    h, conf = finishing(cs)
    newer = [Bid(r, MID, "navigate", 0.0, 0.0, available=False, veto=True, held_epoch=2) for r in ("R1", "R2")]
    out = h.on_confirmed(conf.token, newer, 100.2)
    assert of(out, fx.CatchUp)  # it checks the newer claim they name
    assert h.claims.get(MID, "navigate").state == ClaimState.HELD
    assert (MID, "navigate") in h._finished  # and keeps its finish until the re-read shows otherwise
    cs = world()
    h, conf = finishing(cs)
    nothing = [Bid(r, MID, "navigate", 0.0, 0.0, available=False, veto=True) for r in ("R1", "R2")]
    assert not of(h.on_confirmed(conf.token, nothing, 100.2), fx.CatchUp)  # naming nothing: an abstention
    assert h.claims.get(MID, "navigate").state == ClaimState.HELD and (MID, "navigate") in h._finished


# -- attacks 2 and 5: catch-up answers, records and specs on one robot's word ---------------------

def test_a_relayed_spec_or_unverifiable_claim_needs_more_than_one_relayer() -> None:
    from ubswarm_mesh.wire.messages import MissionSpec

    c = coord("R2")
    bogus = MissionSpec(replace(MISSION, id="bogus"))
    assert c.on_spec(bogus, 1.0, late=True, origin="R5") == [] and "bogus" not in c.runs  # the liar alone
    refused = c.on_spec(bogus, 1.0, origin="R5")
    assert refused and refused[0].reason == fx.Refusal.ORIGIN and "bogus" not in c.runs
    c.on_spec(bogus, 2.0, late=True, origin="R3")  # a second relayer of the same spec: taken
    assert "bogus" in c.runs
    # a catch-up claim this robot cannot check (an epoch jump), relayed by the liar only
    cs = world()
    r4 = cs["R4"]
    cur = r4.claims.get(MID, "navigate")
    jump = Claim(MID, "navigate", ("R5",), 1e9, cur.epoch + 7, by="R5", bids=(Bid("R5", MID, "navigate", 1e9, 1e9),))
    assert r4.on_claim(jump, "R5", 5.0, late=True) == [] and r4.claims.get(MID, "navigate") == cur
    assert r4.on_claim(jump, "R5", 5.5, late=True) == [] and r4.claims.get(MID, "navigate") == cur  # twice: once
    r4.on_claim(jump, "R1", 6.0, late=True)  # an honest robot relays the same: liars + 1
    assert r4.claims.get(MID, "navigate") == jump


def test_a_record_alone_ends_nothing_and_a_done_relayed_by_one_robot_finishes_nothing() -> None:
    from ubswarm_mesh.wire.messages import Mode, Outcome, Record

    from .test_coordinator import SPEC

    cs = world()
    r4 = cs["R4"]
    rec = Record(MID, MISSION.task, Mode.DECENTRALIZED, Outcome.COMPLETE, SPEC.started_at, 3.0, MISSION.ids, writer="R5")
    out = r4.on_record(rec, 3.0)
    assert of(out, fx.CatchUp) and r4.runs[MID].active
    for sid in MISSION.ids:  # the liar answers the re-read with DONE claims, even "counted" ones
        c = r4.claims.get(MID, sid)
        r4.on_claim(replace(c, state=ClaimState.DONE, counted=True), "R5", 4.0, late=True)
        r4.on_claim(replace(c, state=ClaimState.DONE), "R5", 4.0, late=True)
    assert not r4.claims.done(MID) and r4.runs[MID].active


# -- the same attacks on a real swarm --------------------------------------------------------------

import json  # noqa: E402 - the real-swarm half of the module
import time  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from typing import Any  # noqa: E402

import pytest  # noqa: E402
import zenoh  # noqa: E402

from ubswarm_mesh.chaos.liar_proxy import LyingProxy  # noqa: E402
from ubswarm_mesh.clock import ScaledClock  # noqa: E402
from ubswarm_mesh.hal.kinematic import KinematicHal  # noqa: E402
from ubswarm_mesh.kb import load_fleet, load_mission  # noqa: E402
from ubswarm_mesh.keys import Keys  # noqa: E402
from ubswarm_mesh.mesh.control import MissionControl  # noqa: E402
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint, open_loopback_mesh  # noqa: E402
from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy  # noqa: E402
from ubswarm_mesh.wire import codec  # noqa: E402

from .meshproc import PAPER, RESCUE  # noqa: E402

SPEED = 10.0  # the shortest sub-task takes seconds of wall time: the attacks land before any real finish
ROBOTS = ("R1", "R2", "R3", "R4", "R5")
LIAR = "R5"


class Swarm:
    """The paper's five robots as real proxies on a loopback Zenoh mesh, and a plain Zenoh session
    that writes, in the liar's name, only the keys the liar's certificate would allow."""

    def __init__(self, name: str, behaviour: str | None = None) -> None:
        self.fleet = load_fleet(PAPER)
        self.mission = load_mission(RESCUE)
        self.clock = ScaledClock(SPEED, epoch=0.0)
        self.mesh = open_loopback_mesh(len(ROBOTS) + 1)
        self.keys = Keys(name)
        self.proxies: dict[str, RobotProxy] = {}
        for i, rid in enumerate(ROBOTS):
            r = self.fleet.robot(rid)
            # with a behaviour, the liar is itself a lying proxy (chaos.liar_proxy), not only a session
            cls, kw = (LyingProxy, {"behaviour": behaviour}) if behaviour and rid == LIAR else (RobotProxy, {})
            p = cls(r, self.mesh[i], KinematicHal(r, self.clock, seed=i), self.clock,
                    ProxyOptions(swarm=name, status_hz=5, lease_s=1.0), fleet=self.fleet, **kw)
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
        self._seq = 10**6

    def put(self, key: str, body: Any, origin: str = LIAR) -> None:
        self._seq += 1
        self.evil.put(key, codec.encode(codec.envelope(body, origin, self._seq, self.clock.now())),
                      congestion_control=zenoh.CongestionControl.BLOCK)

    def honest(self) -> dict[str, RobotProxy]:
        return {r: p for r, p in self.proxies.items() if r != LIAR}

    def drops(self) -> dict[str, int]:
        return {rid: p.drops.total for rid, p in self.proxies.items()}

    def wait(self, pred: Callable[[], Any], what: str, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.05)

    def close(self) -> None:
        self.evil.close()
        for p in self.proxies.values():
            p.stop()
        self.mesh.close()


@pytest.fixture()
def swarm(request: pytest.FixtureRequest) -> Iterator[Swarm]:
    s = Swarm(f"liars{abs(hash(request.node.name)) % 10**6}", getattr(request, "param", None))
    yield s
    s.close()


def planned_everywhere(s: Swarm) -> dict[str, Claim]:
    """Wait for every robot to hold the same epoch-1 plan of the whole mission; return it."""
    def plan() -> dict[str, Claim] | None:
        tables = [p.claims.mission(MID) for p in s.proxies.values()]
        if len(tables[0]) != len(s.mission.ids) or any(t != tables[0] for t in tables):
            return None
        return tables[0]

    s.wait(lambda: plan() is not None, "the plan on every robot")
    return plan()


def test_a_same_epoch_steal_on_a_real_swarm_is_not_believed_and_the_work_is_done(swarm: Swarm) -> None:
    s, k = swarm, swarm.keys
    spec = s.ctl.start(s.mission)
    plan = planned_everywhere(s)
    before = s.drops()
    stolen = [sid for sid, c in plan.items() if LIAR not in c.holders]
    assert stolen

    def attack() -> bool:  # attack 1 as it was run: R5 at the current epoch, utility 1e9, then DONE
        for sid in stolen:
            c = plan[sid]
            s.put(k.claim(MID, sid, LIAR), Claim(MID, sid, (LIAR,), 1e9, c.epoch))
            s.put(k.claim(MID, sid, LIAR), Claim(MID, sid, (LIAR,), 1e9, c.epoch, by=LIAR,
                                                 bids=(Bid(LIAR, MID, sid, 1e9, 1e9),)))
            s.put(k.claim(MID, sid, LIAR), Claim(MID, sid, (LIAR,), 1e9, c.epoch, ClaimState.DONE))
        time.sleep(0.2)  # repeated until it landed: the attacker's session may still be joining the mesh
        return all(p.drops.total >= before[r] + len(stolen) for r, p in s.honest().items())

    s.wait(attack, f"the forged DONEs dropped on every honest robot: {s.drops()} (before {before})")
    assert s.clock.now() - spec.started_at < min(st.duration_s for st in s.mission.subtasks)  # no real finish yet
    for p in s.honest().values():  # nothing forged was believed
        for sid in stolen:
            assert p.claims.get(MID, sid) == plan[sid]
    s.wait(lambda: all(p.coord.runs[MID].phase.value == "complete" for p in s.proxies.values()), "completion",
           timeout=180)
    took = s.clock.now() - spec.started_at
    assert took >= max(st.duration_s for st in s.mission.subtasks), took  # the work really took its time
    for p in s.proxies.values():
        table = p.claims.mission(MID)
        for sid in stolen:
            assert table[sid].state == ClaimState.DONE and LIAR not in table[sid].holders, table[sid]


def test_forged_dones_and_a_forged_record_end_nothing_on_a_real_swarm(swarm: Swarm) -> None:
    """Attack 2: DONE claims of every sub-task in the liar's name, at the real holders and epochs,
    and a record saying "complete" (the attack also answered re-reads with them)."""
    from ubswarm_mesh.wire.messages import Mode, Outcome, Record

    s, k = swarm, swarm.keys
    spec = s.ctl.start(s.mission)
    plan = planned_everywhere(s)
    forged = Record(MID, s.mission.task, Mode.DECENTRALIZED, Outcome.COMPLETE, spec.started_at, spec.started_at + 1.0,
                    s.mission.ids, writer=LIAR, speed=spec.speed)
    sent = {"n": 0}

    # the finishes of the others' work (what it says of its own work is believed: nothing checks work yet)
    plan = {sid: c for sid, c in plan.items() if c.holders[0] != LIAR}

    def attack() -> bool:
        for sid, c in plan.items():
            s.put(k.claim(MID, sid, LIAR), replace(c, state=ClaimState.DONE))
            s.put(k.claim(MID, sid, LIAR), replace(c, state=ClaimState.DONE, counted=True))
        s.put(k.record(MID), forged)
        sent["n"] += 1
        time.sleep(0.2)
        # every honest robot has heard the liar's DONE of each sub-task it does not hold the finish of
        return all(LIAR in who for p in s.honest().values() for sid in plan
                   for who in p.coord._acks.get((MID, sid), {}).values())

    s.wait(attack, "the forged acceptances heard by every honest robot")
    assert s.clock.now() - spec.started_at < min(st.duration_s for st in s.mission.subtasks)  # no real finish yet
    for p in s.honest().values():  # one writer's word ended nothing and finished nothing
        assert p.coord.runs[MID].active, p.rid
        assert not p.claims.done(MID) & set(plan), (p.rid, p.claims.mission(MID))
    s.wait(lambda: all(p.coord.runs[MID].phase.value == "complete" for p in s.proxies.values()), "completion",
           timeout=180)
    took = s.clock.now() - spec.started_at
    assert took >= max(st.duration_s for st in s.mission.subtasks), took
    for p in s.proxies.values():
        assert p.coord.records[MID].writer != LIAR or p.rid == LIAR


# -- attack 4: a hog holds work and never does it ------------------------------------------------

def test_a_holder_that_overruns_is_suspected_by_everyone_and_its_work_re_auctioned_without_it() -> None:
    from ubswarm_mesh.limits import OVERRUN_FACTOR
    from ubswarm_mesh.mesh.coordinator import bid_from
    from ubswarm_mesh.wire.messages import Action, Command, Event, EventType

    from .test_coordinator import deliver

    cs = world()
    sid = r5s_turn(cs)  # the sub-task R5 works on now, as every robot can tell
    due = cs["R1"].overrun_due(MID, sid)  # its watch started with the finish before it, on every robot's clock
    assert due == 100.0 + OVERRUN_FACTOR * MISSION.subtask(sid).duration_s
    before = {r: c.tick(due - 1.0) for r, c in cs.items()}  # not yet: nobody suspects, nobody calls
    assert not any(of(out, fx.CallForBids) for out in before.values())
    assert not any(c.suspects for c in cs.values())
    # an early call in the auctioneer's name is vetoed: the bidders' own clocks say it is not overdue
    early = fx.Call(fx.CallReason.OVERRUN, "R1", dead=frozenset({"R5"}))
    assert all(bid_from(c.snapshot(), MID, sid, early, due - 1.0).veto for r, c in cs.items() if r != "R5")
    after = {r: c.tick(due + 0.1) for r, c in cs.items()}
    assert all(c.suspects == {"R5"} for r, c in cs.items() if r != "R5")
    assert not of(after["R1"], fx.CallForBids)  # the auctioneer suspects first and calls a margin later
    events = [e.body for e in of(after["R1"], fx.Publish) if isinstance(e.body, Event)]
    call_at = due + 0.1 + 2 * MISSION.gains.t_out + cs["R1"].p.resync_s  # a margin after it suspected
    after = {r: c.tick(call_at) for r, c in cs.items()}
    due = call_at
    assert [(e.robot, e.event, e.detail) for e in events if e.event == EventType.SUSPECT] == [("R1", EventType.SUSPECT, "R5")]
    (call,) = [e for e in of(after["R1"], fx.CallForBids) if e.subtask == sid]
    assert call.call.reason == fx.CallReason.OVERRUN and call.call.dead == {"R5"}
    bids = [bid_from(c.snapshot(), MID, sid, call.call, due + 0.2) for r, c in cs.items() if r != "R1"]
    assert not any(b.veto for b in bids if b.robot != "R5")
    out = cs["R1"].on_bids(call.token, bids, 1.0, due + 0.3)
    (claim,) = published_claims_of(out)
    assert "R5" not in claim.holders and claim.state == ClaimState.HELD and claim.epoch == 2
    deliver(cs, "R1", out, due + 0.4)
    assert all(c.claims.get(MID, sid) == claim for c in cs.values())  # R5 too learns it lost it
    # a suspect is left out of later auctions, until the operator restores it everywhere
    assert cs["R2"].on_command(Command("R2", Action.RESTORE, args=(("robot", "R5"),)), due + 1, "R5")  # refused
    assert cs["R2"].suspects == {"R5"}
    cs["R2"].on_command(Command("R2", Action.RESTORE, args=(("robot", "R5"),)), due + 1, "tool")
    assert cs["R2"].suspects == set()


def test_a_vetoed_overrun_call_is_called_again_once_a_t_out_not_on_every_tick() -> None:
    """The others' watches have not fired yet, so they veto the auctioneer's re-auction of a hog:
    the call comes back at once, and the next one goes out a ``t_out`` later, not on each tick
    (a real log showed 17,000 calls in a minute)."""
    from ubswarm_mesh.mesh.coordinator import bid_from

    cs = world()
    sid = r5s_turn(cs)
    a = cs["R1"]
    due = a.overrun_due(MID, sid)
    a.tick(due + 0.1)  # only the auctioneer's watch fires: the others' clocks lag behind
    t = due + 0.1 + a.overrun_margin(MID)
    (call,) = [e for e in of(a.tick(t), fx.CallForBids) if e.subtask == sid]
    vetoes = [bid_from(c.snapshot(), MID, sid, call.call, due - 1.0) for r, c in cs.items() if r not in ("R1", "R5")]
    assert all(b.veto for b in vetoes)
    a.on_bids(call.token, vetoes, 1.0, t + 0.01)  # vetoed: nothing decided
    assert held(cs, sid).holders[:1] == ("R5",)
    t_out = MISSION.gains.t_out
    ticks = [t + 0.02 + i * t_out / 20 for i in range(19)]  # many ticks within one t_out
    assert not [e for at in ticks for e in of(a.tick(at), fx.CallForBids) if e.subtask == sid]
    assert a.next_deadline(ticks[-1]) <= t + t_out  # the retry is a deadline of its own
    assert [e.subtask for e in of(a.tick(t + t_out), fx.CallForBids)] == [sid]


def r5s_turn(cs) -> str:
    """Finish (4 acceptances each, at t=100) what comes before R5's first sub-task: that one is its turn."""
    mine = next(s for s in MISSION.ids if held(cs, s).holders[:1] == ("R5",))
    for before in MISSION.subtask(mine).after:
        cur = held(cs, before)
        for c in cs.values():
            for w in [r for r in FLEET.ids if r != c.rid][:4]:
                c.on_claim(replace(cur, state=ClaimState.DONE), w, 100.0)
        assert all(before in c.claims.done(MID) for c in cs.values())
    return cs["R1"]._turn(MID, "R5")


def test_a_re_award_to_the_same_first_holder_keeps_its_overrun_watch() -> None:
    """An auctioneer that re-awards a hog its own sub-task at each new epoch must not restart the
    others' watch of it (chaos seed 565 of seven: the mission never completed)."""
    cs = world()
    sid = r5s_turn(cs)
    due = cs["R2"].overrun_due(MID, sid)
    cur = held(cs, sid)
    again = replace(cur, epoch=cur.epoch + 1, by="R1")  # the same holders, decided anew by the auctioneer
    assert not of(cs["R2"].on_claim(again, "R1", 150.0), fx.Refused)
    assert cs["R2"].claims.get(MID, sid) == again
    assert cs["R2"].overrun_due(MID, sid) == due  # not 150 + OVERRUN_FACTOR * duration


def test_a_holder_that_cannot_check_a_newer_claim_of_its_own_job_stands_still_until_it_re_reads() -> None:
    """A claim of its own job that jumps epochs (it missed one) may have given the job away: the
    holder stops its wheels and its work at once and re-reads, instead of working on meanwhile
    (chaos seed 209 of nine: two robots worked s2 for 0.75 s)."""
    from .test_coordinator import starts

    cs = world()
    cur = held(cs)
    h = cs[cur.holders[0]]
    starts(h, 1.0)
    assert (MID, cur.subtask) in h.jobs and not h.paused
    other = next(r for r in FLEET.ids if r not in cur.holders)
    writer = next(r for r in FLEET.ids if r != h.rid)
    jump = replace(cur, holders=(other,), epoch=cur.epoch + 2, by=writer,
                   bids=(Bid(other, MID, cur.subtask, 5.0, 5.0),))
    out = h.on_claim(jump, writer, 2.0)
    assert [e.reason for e in of(out, fx.Refused)] == [fx.Refusal.LAGGING]
    assert of(out, fx.StopWheels) and of(out, fx.CatchUp)
    assert h.paused and h.claims.get(MID, cur.subtask) == cur  # refused, and its work stands still
    h.on_caught_up(2.5)
    assert not h.paused  # re-read: it goes on (nothing newer came back)


def published_claims_of(effects) -> list[Claim]:
    return [e.body for e in of(effects, fx.Publish) if isinstance(e.body, Claim)]


def completed_everywhere(s: Swarm, timeout: float = 240.0) -> float:
    s.wait(lambda: all(p.coord.runs[MID].phase.value == "complete" for p in s.proxies.values()), "completion",
           timeout=timeout)
    return s.clock.now()


@pytest.mark.parametrize("swarm", ["veto"], indirect=True)
def test_a_robot_that_vetoes_every_finish_does_not_stop_a_real_swarm(swarm: Swarm) -> None:
    """Attack 3 from a lying proxy: R5 vetoes every confirmation, naming an epoch far ahead."""
    s = swarm
    spec = s.ctl.start(s.mission)
    planned_everywhere(s)
    took = completed_everywhere(s) - spec.started_at
    assert s.proxies[LIAR].lies > 0  # it really vetoed the confirmations it was asked
    for p in s.proxies.values():
        assert set(p.claims.done(MID)) == set(s.mission.ids), p.rid
    assert took >= max(st.duration_s for st in s.mission.subtasks), took


@pytest.mark.parametrize("swarm", ["hog"], indirect=True)
def test_a_hog_is_named_suspect_and_its_work_done_by_the_others_on_a_real_swarm(swarm: Swarm) -> None:
    """Attack 4 from a lying proxy: R5 over-bids for everything and never works on what it wins."""
    s = swarm
    s.ctl.start(s.mission)
    plan = planned_everywhere(s)
    hogged = sorted(sid for sid, c in plan.items() if c.holders[0] == LIAR)
    assert hogged, plan  # its over-bids won it work (capped at its fleet entry's best, still the best)
    completed_everywhere(s, timeout=400.0)
    for p in s.honest().values():
        assert p.coord.suspects == {LIAR}, (p.rid, p.coord.suspects)
        table = p.claims.mission(MID)
        for sid in hogged:  # done by others, at a later epoch
            assert table[sid].state == ClaimState.DONE and LIAR not in table[sid].holders and table[sid].epoch >= 2
    # each honest robot's published status names the suspect (what `ubswarm status` lists)
    s.wait(lambda: all(p._last_sent[0] is not None and p._last_sent[0].suspects == (LIAR,) for p in s.honest().values()),
           "the suspect in every honest robot's status")
