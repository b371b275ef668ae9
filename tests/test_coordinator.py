"""The coordinator's rules, one handler call at a time (no Zenoh, no threads, no clock)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.mesh import effects as fx
from ubswarm_mesh.mesh.coordinator import Coordinator, Params, Phase, bid_from
from ubswarm_mesh.wire.messages import (
    Action,
    Bid,
    Claim,
    ClaimState,
    Command,
    MissionSpec,
    Outcome,
    RobotState,
)

from .meshproc import PAPER, RESCUE

FLEET = load_fleet(PAPER)
IDS = frozenset(FLEET.ids)
MISSION = load_mission(RESCUE)
SPEC = MissionSpec(MISSION)



def acts(effects: list) -> list:
    """What the effects do, but for log lines."""
    return [e for e in effects if not isinstance(e, fx.Log)]


def refused(effects: list, match: str) -> None:
    """The input was refused (one Refused effect whose detail matches) and did nothing else."""
    import re
    assert [type(e) for e in effects] == [fx.Refused], effects
    assert re.search(match, effects[0].detail), effects[0].detail

def coord(rid: str, live=IDS, **kw) -> Coordinator:
    """A coordinator of the paper's fleet; an honest fleet's file (``liars = 0``) unless ``liars`` is given."""
    kw.setdefault("liars", 0)
    c = Coordinator(FLEET.robot(rid), Params(IDS, fence_s=1.0, orphan_wait_s=5.0, **kw))
    for r in live:
        c.on_join(r, 0.0)
    return c


def decided(c: Claim, by: str) -> Claim:
    """``c`` as its decider ``by`` publishes it: with a bid of each holder at the claim's utility."""
    return replace(c, by=by, bids=tuple(Bid(h, c.mission, c.subtask, c.utility, 1.0) for h in c.holders))


def of(effects, kind):
    return [e for e in effects if isinstance(e, kind)]


def bids_for(cs: dict[str, Coordinator], e: fx.CallForBids, t: float) -> list[Bid]:
    return [bid_from(c.snapshot(), e.mission, e.subtask, e.call, t) for c in cs.values()]


def planned(cs: dict[str, Coordinator], t: float = 0.5) -> list:
    """Everyone gets the spec; the auctioneer gathers and publishes the plan to all."""
    PLAN_STARTS.clear()
    for c in cs.values():
        c.on_spec(SPEC, 0.0)
    auct = cs["R1"]
    (g,) = of(auct.tick(t), fx.Gather)
    table = {r: dict(c.runs["rescue"].utilities) for r, c in cs.items()}
    out = auct.on_gathered(g.token, table, t)
    PLAN_STARTS[id(auct)] = of(out, fx.StartJob)
    for claim in (e.body for e in of(out, fx.Publish) if isinstance(e.body, Claim)):
        for r, c in cs.items():
            if r != "R1":
                PLAN_STARTS.setdefault(id(c), []).extend(of(c.on_claim(claim, "R1", t), fx.StartJob))
    return out


PLAN_STARTS: dict[int, list] = {}  # the jobs the plan's claims started (a job starts as its claim is applied)


def starts(c: Coordinator, t: float) -> list:
    """The jobs ``c`` started: when the plan reached it, or at its tick at ``t``."""
    return PLAN_STARTS.pop(id(c), []) + of(c.tick(t), fx.StartJob)


def test_params_refuse_an_orphan_wait_no_longer_than_the_fence() -> None:
    with pytest.raises(ValueError, match="orphan_wait_s"):
        Params(IDS, fence_s=2.0, orphan_wait_s=2.0)
    with pytest.raises(ValueError, match="fleet"):
        Params(frozenset())


def test_only_the_auctioneer_with_quorum_gathers_for_the_initial_plan() -> None:
    lonely = coord("R1", live={"R1", "R2"})  # 2 of 5: no quorum
    lonely.on_spec(SPEC, 0.0)
    assert not of(lonely.tick(1.0), fx.Gather)
    r2 = coord("R2")
    r2.on_spec(SPEC, 0.0)
    assert not of(r2.tick(1.0), fx.Gather)  # R1 is live and smaller: R2 is not the auctioneer
    r1 = coord("R1")
    r1.on_spec(SPEC, 0.0)
    (g,) = of(r1.tick(1.0), fx.Gather)
    assert g.call.reason == "plan" and g.call.caller == "R1" and g.expected == IDS


def test_a_plan_from_fewer_answers_than_a_majority_is_not_made() -> None:
    r1 = coord("R1")
    r1.on_spec(SPEC, 0.0)
    (g,) = of(r1.tick(1.0), fx.Gather)
    two = {"R1": dict(r1.runs["rescue"].utilities), "R3": {s: (1.0, 1.0) for s in MISSION.ids}}
    # t_out long past, still no plan: the others may hold its claims already (they leave a planned
    # mission out of their answers), so it re-reads them
    assert acts(r1.on_gathered(g.token, two, 100.0)) == [fx.CatchUp("rescue")]
    assert r1.runs["rescue"].phase == Phase.PLANNING


def test_robots_that_hold_a_mission_s_claims_leave_it_out_of_a_plan_s_gathering() -> None:
    from ubswarm_mesh.mesh.bids import gather_reply

    call = fx.Call(fx.CallReason.PLAN, "R1")
    fresh = {r: coord(r) for r in FLEET.ids}
    for c in fresh.values():
        c.on_spec(SPEC, 0.0)
    assert {v.mission for v in gather_reply(fresh["R2"].snapshot(), call).values} == {"rescue"}
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    assert cs["R2"].claims.mission("rescue")
    assert [v for v in gather_reply(cs["R2"].snapshot(), call).values if v.mission == "rescue"] == []


def test_the_initial_plan_is_published_by_the_auctioneer_and_taken_by_everyone() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    out = planned(cs)
    claims = [e.body for e in of(out, fx.Publish) if isinstance(e.body, Claim)]
    assert {c.subtask for c in claims} == set(MISSION.ids) and all(c.epoch == 1 for c in claims)
    tables = {r: tuple(c.claims.all()) for r, c in cs.items()}
    assert len(set(tables.values())) == 1
    assert cs["R3"].claims.get("rescue", "detect").holders == ("R3",)


def test_a_non_auctioneer_call_is_vetoed_by_robots_that_see_a_smaller_id() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    call = fx.Call("unassigned", "R2")
    b = bid_from(cs["R4"].snapshot(), "rescue", "grip", call, 1.0)
    assert b.veto and not b.available
    assert not bid_from(cs["R4"].snapshot(), "rescue", "grip", fx.Call("unassigned", "R1"), 1.0).veto


def test_orphans_are_reauctioned_only_after_the_orphan_wait_and_by_the_auctioneer() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r1 = cs["R1"]
    r1.on_leave("R3", 10.0)  # R3 held navigate and detect
    assert not of(r1.tick(10.0), fx.CallForBids)
    assert not of(r1.tick(14.9), fx.CallForBids)
    calls = of(r1.tick(15.1), fx.CallForBids)
    assert calls and all(c.call.reason == "crash" and c.call.dead == {"R3"} for c in calls)
    cs["R2"].on_leave("R3", 10.0)
    assert not of(cs["R2"].tick(20.0), fx.CallForBids)


def test_the_next_deadline_is_where_an_orphans_wait_and_the_fence_end() -> None:
    cs = {r: coord(r, republish_s=100.0) for r in FLEET.ids}
    planned(cs)
    r1, r3 = cs["R1"], cs["R3"]
    r1.tick(9.0)  # the re-read after the joins is done: only the republication is left
    assert r1.next_deadline(9.0) == 109.0
    r1.on_leave("R3", 10.0)
    r1.tick(10.0)
    assert r1.next_deadline(10.0) == 15.0  # the orphan wait (5 s) from the leave
    assert not of(r1.tick(14.999), fx.CallForBids)
    assert of(r1.tick(15.0), fx.CallForBids)  # a host ticking at the deadline calls at once
    assert r1.next_deadline(15.0) == 15.0 + MISSION.gains.t_out  # only future timers
    r3.tick(9.0)
    for r in ("R1", "R2", "R4"):
        r3.on_leave(r, 10.0)
    r3.tick(10.0)
    assert r3.jobs and r3.next_deadline(10.0) == 11.0  # the fence (1 s)
    assert of(r3.tick(11.0), fx.StopJob)


def test_a_crash_auction_is_vetoed_by_a_bidder_that_still_sees_the_holder() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r1 = cs["R1"]
    r1.on_leave("R3", 10.0)  # R1 lost its link to R3; the others still see R3
    r1.tick(10.0)
    (call, *_) = of(r1.tick(20.0), fx.CallForBids)
    bids = bids_for({r: c for r, c in cs.items() if r != "R3"}, call, 20.0)
    assert any(b.veto for b in bids)
    out = r1.on_bids(call.token, bids, 1.0, 20.0)
    assert not of(out, fx.Publish)  # no new epoch
    assert r1.claims.get(call.mission, call.subtask).epoch == 1
    assert of(out, fx.CatchUp)


def test_with_a_liar_tolerated_one_veto_is_outweighed_only_by_a_majority_that_answered_without_one() -> None:
    """A fleet file tolerating one liar; R3 holds work and R5 (honest, or the liar) still sees it.
    With R1, R2 and R4 saying R3 is gone (a majority without the veto) the crash auction goes on; with
    only R1 and R2 (R4 silent) R5's veto stands: R5, R3 and one more may be a quorum of their own
    across a cut that is not a clean split."""
    for answering, new_epoch in ((("R1", "R2", "R4", "R5"), True), (("R1", "R2", "R5"), False)):
        cs = {r: coord(r, liars=1) for r in FLEET.ids}
        planned(cs)
        r1 = cs["R1"]
        for r in answering:
            if r != "R5":
                cs[r].on_leave("R3", 10.0)
        r1.tick(10.0)
        (call, *_) = of(r1.tick(20.0), fx.CallForBids)
        bids = bids_for({r: cs[r] for r in answering}, call, 20.0)
        assert [b.robot for b in bids if b.veto] == ["R5"], bids
        out = r1.on_bids(call.token, bids, 1.0, 20.0)
        claims = [e.body for e in of(out, fx.Publish) if isinstance(e.body, Claim)]
        assert bool(claims) == new_epoch, (answering, out)
        if new_epoch:
            assert "R3" not in claims[0].holders and claims[0].epoch == 2
        else:
            assert r1.claims.get(call.mission, call.subtask).epoch == 1 and of(out, fx.CatchUp)


def test_a_crash_auction_with_fewer_than_a_majority_of_answers_makes_no_epoch() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r1 = cs["R1"]
    r1.on_leave("R3", 10.0)
    r1.tick(10.0)
    (call, *_) = of(r1.tick(20.0), fx.CallForBids)
    for c in cs.values():
        c.on_leave("R3", 10.0)
    bids = bids_for({"R2": cs["R2"]}, call, 20.0)  # only R2 answered: R1 + R2 is 2 of 5
    assert acts(r1.on_bids(call.token, bids, 1.0, 20.0)) == []
    bids = bids_for({r: cs[r] for r in ("R1", "R2", "R5")}, call, 20.0)
    (again, *_) = [c for c in of(r1.tick(30.0), fx.CallForBids) if c.subtask == call.subtask]
    out = r1.on_bids(again.token, bids, 1.0, 30.0)
    new = [e.body for e in of(out, fx.Publish) if isinstance(e.body, Claim)]
    assert new and new[0].epoch == 2 and "R3" not in new[0].holders


def test_without_quorum_jobs_pause_at_once_and_are_abandoned_after_the_fence() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    (start,) = starts(r3, 1.0)
    assert start.subtask == "navigate" and not r3.paused
    for r in ("R1", "R2", "R4"):
        r3.on_leave(r, 2.0)  # R3 and R5 alone: 2 of 5
    assert of(r3.tick(2.0), fx.StopJob) == [] and r3.paused
    assert bid_from(r3.snapshot(), "rescue", "grip", fx.Call("sensor_failed", "R5"), 2.0).available is False
    stops = of(r3.tick(3.1), fx.StopJob)
    assert [(s.subtask, s.reason) for s in stops] == [("navigate", "fenced")]
    for r in ("R1", "R2", "R4"):
        r3.on_join(r, 4.0)
    out = r3.tick(4.0)  # quorum back: re-read the claims before working again
    assert of(out, fx.CatchUp) and r3.paused and not of(out, fx.StartJob)
    r3.on_caught_up(4.1)
    assert of(r3.tick(4.2), fx.StartJob)


def test_a_reread_after_a_join_or_heal_asks_only_the_records_of_missions_still_running_here() -> None:
    # every proxy asking every other for all its records after each join once slowed a crash auction by a second
    r3 = coord("R3")
    assert r3.start(0.0)[-1] == fx.CatchUp()  # at start it knows nothing: every record
    r3.on_spec(SPEC, 0.0)
    r3.on_spec(MissionSpec(replace(MISSION, id="old")), 0.0)
    r3.on_spec(MissionSpec(replace(MISSION, id="old"), stopped=True), 0.5)
    for r in ("R1", "R2", "R4"):
        r3.on_leave(r, 1.0)
    r3.tick(1.0)
    for r in ("R1", "R2", "R4"):
        r3.on_join(r, 2.0)
    regained = of(r3.tick(2.0), fx.CatchUp)  # quorum back
    later = of(r3.tick(2.0 + r3.p.resync_s), fx.CatchUp)  # the joins' own re-read
    assert regained and later
    assert all(c.records == ("rescue",) and not c.mission for c in regained + later), regained + later


def test_a_join_s_reread_asks_the_robots_there_for_the_first_time_and_a_return_a_reconnection_or_a_quorum_back_asks_everyone(monkeypatch) -> None:
    # every live robot asking all N robots at each of N joins made a start-up cost N^3 answers
    from ubswarm_mesh.mesh.coordinator import timers

    r1 = coord("R1", live=("R2", "R3"))
    wait = r1.p.resync_s
    assert of(r1.tick(wait), fx.CatchUp) == [fx.CatchUp(records=(), only=frozenset({"R2", "R3"}))]
    r1.on_join("R4", 5.0)
    assert not of(r1.tick(5.0), fx.CatchUp)
    assert of(r1.tick(5.0 + wait), fx.CatchUp) == [fx.CatchUp(records=(), only=frozenset({"R4"}))]
    r1.on_spec(SPEC, 6.0)  # a mission running here: its record too, of the robot that came alone
    r1.on_join("R5", 7.0)
    assert of(r1.tick(7.0 + wait), fx.CatchUp) == [fx.CatchUp(records=("rescue",), only=frozenset({"R5"}))]
    # a return (a heal, a thaw, a restart): the robots here all along may disagree by now, too
    r1.on_leave("R4", 8.0)
    r1.tick(8.0)
    r1.on_join("R4", 9.0)
    r1.on_join("R5", 9.0)  # (a duplicate token event: nothing came)
    assert [c.only for c in of(r1.tick(9.0 + wait), fx.CatchUp)] == [None]
    # cut off (every link lost, no majority in its own session), then back: it may have missed anything
    r1.on_transport(True, 10.0)
    assert r1.cut_off
    r1.on_transport(False, 11.0)
    back = of(r1.tick(11.0 + wait), fx.CatchUp)  # (and its quorum back: that one asks everyone too)
    assert back and all(c.only is None for c in back), back
    # more robots there for the first time at once than are asked one by one: one get to everyone
    monkeypatch.setattr(timers, "MAX_ASKED_ALONE", 1)
    r9 = coord("R1", live=("R2", "R3"))
    assert [c.only for c in of(r9.tick(wait), fx.CatchUp)] == [None]


def test_a_reread_of_the_robots_there_for_the_first_time_ends_no_resync_while_the_reread_of_everyone_is_out() -> None:
    # a start's re-read (of everyone) is out when the first joins' re-read (of those robots alone)
    # comes back: that one proves nothing of what a quorum holds, whatever it brought
    r3 = coord("R3", live=())
    assert r3.start(0.0)[-1] == fx.CatchUp()
    for r in ("R1", "R2"):
        r3.on_join(r, 0.1)
    (fresh,) = of(r3.tick(0.1 + r3.p.resync_s), fx.CatchUp)
    assert fresh.only == frozenset({"R1", "R2"})
    assert r3.on_caught_up(0.2 + r3.p.resync_s, "", frozenset({"R1", "R2"}), everyone=False) == []
    assert r3.paused and not r3.can_decide(1.0)
    r3.on_caught_up(1.0, "", frozenset({"R1", "R2"}))  # the start's re-read, of everyone
    assert not r3.paused and r3.can_decide(1.0)


def test_a_non_auctioneer_asks_for_an_orphans_claims_only_after_the_wait_and_one_call() -> None:
    # at the wait's end itself every robot asked at once, just as the auctioneer's call went out
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r2 = cs["R2"]
    r2.on_leave("R3", 10.0)  # R3 held navigate and detect; R1 is the auctioneer
    r2.tick(10.0)
    wait, t_out = r2.p.orphan_wait_s, MISSION.gains.t_out
    assert not of(r2.tick(10.0 + wait), fx.CatchUp)
    assert not of(r2.tick(10.0 + wait + t_out - 0.01), fx.CatchUp)
    assert of(r2.tick(10.0 + wait + t_out), fx.CatchUp) == [fx.CatchUp("rescue")]


def published_claims(effects) -> list[Claim]:
    return [e.body for e in of(effects, fx.Publish) if isinstance(e.body, Claim)]


def deliver(cs: dict[str, Coordinator], writer: str, effects, t: float, to=None) -> list:
    """The claims ``writer`` published reach the others (or ``to``); their effects."""
    out = []
    for claim in published_claims(effects):
        for r, c in cs.items():
            if r != writer and (to is None or r in to):
                out += c.on_claim(claim, writer, t)
    return out


def test_a_finish_needs_a_majority_of_acceptances_each_published_by_its_acceptor() -> None:
    cs = {r: coord(r, liars=1) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    starts(r3, 1.0)
    fin = r3.on_job_done("rescue", "navigate", 50.0)
    (conf,) = of(fin, fx.Confirm)
    assert conf.call.reason == "done" and conf.call.epoch == 1 and conf.call.holders == ("R3",)
    (proposal,) = published_claims(fin)  # its own fact first: R3 says it finished, on its own key
    assert proposal.state == ClaimState.DONE and proposal.holders == ("R3",)
    unheard = bid_from(cs["R4"].snapshot(), "rescue", "navigate", conf.call, 50.0)
    assert not unheard.available and not unheard.veto  # no finish heard from its holder yet: abstains
    acc = deliver(cs, "R3", fin, 50.0, to={"R4"})  # only R4 hears it (the others are cut off from R3)
    assert [c.state for c in published_claims(acc)] == [ClaimState.DONE]  # R4 accepts, in its own name
    one = bid_from(cs["R4"].snapshot(), "rescue", "navigate", conf.call, 50.0)
    assert one.available and not one.veto
    deliver(cs, "R4", acc, 50.05, to={"R1"})
    assert acts(r3.on_confirmed(conf.token, [one], 50.1)) == []  # R3 + R4: not a majority
    assert all(c.claims.get("rescue", "navigate").state == ClaimState.HELD for c in cs.values())
    # R3 is cut off; R1 re-auctions navigate: R4's report and R3's own word are two of five, not a
    # majority, so the work is redone rather than taken as finished on their word
    r1 = cs["R1"]
    for r in ("R1", "R2", "R4", "R5"):
        cs[r].on_leave("R3", 60.0)
    r1.tick(60.0)
    (call,) = [c for c in of(r1.tick(70.0), fx.CallForBids) if c.subtask == "navigate"]
    bids = bids_for({r: cs[r] for r in ("R1", "R2", "R4", "R5")}, call, 70.0)
    assert any(b.done_epoch == 1 for b in bids)
    out = r1.on_bids(call.token, bids, 1.0, 70.0)
    (again,) = published_claims(out)
    assert again.state == ClaimState.HELD and again.epoch == 2 and "R3" not in again.holders


def test_a_finish_that_a_majority_accepted_is_done_everywhere_without_its_finisher() -> None:
    cs = {r: coord(r, liars=1) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    starts(r3, 1.0)
    fin = r3.on_job_done("rescue", "navigate", 50.0)
    accepted = {r: cs[r].on_claim(published_claims(fin)[0], "R3", 50.0) for r in ("R1", "R2", "R4", "R5")}
    for r, acc in accepted.items():  # R3 is cut off right after: the acceptors tell each other
        deliver(cs, r, acc, 50.2, to={"R1", "R2", "R4", "R5"})
    for r in ("R1", "R2", "R4", "R5"):
        assert cs[r].claims.get("rescue", "navigate").state == ClaimState.DONE, r


def test_a_finish_of_work_that_moved_on_is_vetoed() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    moved = decided(Claim("rescue", "navigate", ("R5",), 1.0, 2), "R1")
    assert of(cs["R4"].on_claim(moved, "R1", 60.0), fx.Refused)  # R3 is live here: nobody takes its work away
    cs["R4"].on_leave("R3", 59.0)  # once R3 is gone, the auctioneer's hand-over is taken
    assert not of(cs["R4"].on_claim(moved, "R1", 60.0), fx.Refused)
    call = fx.Call("done", "R3", 1, ("R3",))
    b = bid_from(cs["R4"].snapshot(), "rescue", "navigate", call, 61.0)
    assert b.veto and not b.available


def test_done_is_final_whatever_the_epoch() -> None:
    c = coord("R2")
    c.on_spec(SPEC, 0.0)
    c.on_claim(decided(Claim("rescue", "grip", ("R5",), 1.0, 1), "R1"), "R1", 0.5)
    for w in ("R5", "R3", "R4"):  # the holder's word and two acceptances: a majority's
        c.on_claim(decided(Claim("rescue", "grip", ("R5",), 1.0, 1, ClaimState.DONE), "R1"), w, 1.0)
    c.on_claim(Claim("rescue", "grip", ("R1",), 9.0, 7), "R1", 2.0, late=True)
    assert c.claims.get("rescue", "grip").state == ClaimState.DONE


@pytest.mark.parametrize("claim, why", [
    (Claim("rescue", "grip", ("EVIL",), 1e300, 1), "not in the fleet"),
    (Claim("rescue", "grip", ("R1",), 1.0, 2**64 - 1), "epoch"),
    (Claim("rescue", "grip", (), 1.0, 3), "no holder"),
    (Claim("rescue", "nosuch", ("R1",), 1.0, 1), "no sub-task"),
])
def test_bad_claims_are_refused_and_change_nothing(claim, why) -> None:
    c = coord("R2")
    c.on_spec(SPEC, 0.0)
    before = tuple(c.claims.all())
    refused(c.on_claim(claim, "X", 1.0), why)
    assert tuple(c.claims.all()) == before


def test_a_completed_mission_leaves_a_record_and_forget_removes_it() -> None:
    c = coord("R2")
    c.on_spec(SPEC, 0.0)
    out = []
    for i, sid in enumerate(MISSION.ids):
        for w in ("R1", "R3", "R4"):  # a majority's acceptances, relayed by a catch-up
            out += c.on_claim(Claim("rescue", sid, ("R1",), 1.0, 1, ClaimState.DONE), w, 10.0 + i, late=True)
    rec = c.records["rescue"]
    assert rec.outcome == Outcome.COMPLETE and rec.ended_at == 13.0 and len(rec.handovers) == 4
    assert c.runs["rescue"].phase == Phase.COMPLETE
    c.on_command(Command("R2", Action.FORGET, "rescue"), 20.0, "tool")
    assert "rescue" not in c.records and "rescue" not in c.runs


def test_a_stop_ends_the_mission_with_a_stopped_record_and_stops_jobs() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    starts(r3, 1.0)
    out = r3.on_spec(replace(SPEC, stopped=True), 5.0)
    assert [s.subtask for s in of(out, fx.StopJob)] == ["navigate"]
    assert r3.records["rescue"].outcome == Outcome.STOPPED
    assert not of(r3.tick(6.0), fx.StartJob)


def test_bids_come_from_the_snapshot_and_a_busy_robot_declines_help() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r5 = cs["R5"]
    starts(r5, 1.0)
    snap = r5.snapshot()
    r5.on_leave("R1", 2.0)  # later changes do not touch an existing snapshot
    assert "R1" in snap.live
    assert not bid_from(snap, "rescue", "pull", fx.Call("help", "R2"), 2.0).available
    assert bid_from(snap, "rescue", "detect", fx.Call("sensor_failed", "R3"), 2.0).fitness > 0
    assert bid_from(snap, "other", "x", fx.Call(""), 2.0) == Bid("R5", "other", "x", 0.0, 0.0, available=False)
    assert snap.state in (RobotState.IDLE, RobotState.WORKING)


@pytest.mark.parametrize("payload", [None, b"", b"\xff\xfe", b"crash|R1|x|R2|R3", b"a|b|c", b"done|R/1|1|R1|", b"x" * 5000])
def test_malformed_call_payloads_read_as_no_reason(payload) -> None:
    assert fx.Call.decode(payload).reason in ("", "a|b|c"[:32]) or fx.Call.decode(payload).caller == ""


def test_call_payloads_round_trip() -> None:
    c = fx.Call("crash", "R1", 3, ("R2", "R4"), frozenset({"R2"}))
    assert fx.Call.decode(c.encode()) == c


def test_a_robot_that_learns_every_claim_done_before_the_spec_ends_the_mission() -> None:
    c = coord("R2", liars=1)  # one liar tolerated: a finish needs 4 of 5 acceptances, a relayed spec 2 relayers
    for sid in MISSION.ids:
        for w in ("R1", "R3", "R4", "R5"):
            c.on_claim(Claim("rescue", sid, ("R1",), 1.0, 1, ClaimState.DONE), w, 5.0, late=True)
    assert c.on_spec(SPEC, 6.0, late=True, origin="R1") == [] and "rescue" not in c.runs  # one robot's relay
    c.on_spec(SPEC, 6.0, late=True, origin="R3")  # a second relayer: liars + 1
    assert c.runs["rescue"].phase == Phase.COMPLETE and c.records["rescue"].outcome == Outcome.COMPLETE


def test_an_acceptance_that_lost_the_tie_break_is_forgotten() -> None:
    c = coord("R2")
    c.on_spec(SPEC, 0.0)
    c.on_claim(decided(Claim("rescue", "grip", ("R5",), 1.0, 1), "R1"), "R1", 1.0)
    c.on_claim(decided(Claim("rescue", "grip", ("R5",), 1.0, 1, ClaimState.DONE), "R1"), "R5", 1.5)  # R5's finish
    c.on_done_proposed("rescue", "grip", fx.Call("done", "R5", 1, ("R5",)), 2.0)
    assert c.snapshot().accepted
    other = decided(Claim("rescue", "grip", ("R1",), 2.0, 1), "R1")  # same epoch, wins the tie-break
    assert of(c.on_claim(other, "R1", 3.0), fx.Refused) and c.snapshot().accepted  # not while R5 lives here
    c.on_leave("R5", 3.0)
    c.on_claim(other, "R1", 3.0)
    assert not c.snapshot().accepted
    c.on_claim(decided(Claim("rescue", "grip", ("R1",), 2.0, 1, ClaimState.DONE), "R1"), "R1", 3.5)  # R1's finish
    ok = bid_from(c.snapshot(), "rescue", "grip", fx.Call("done", "R1", 1, ("R1",)), 4.0)
    assert ok.available and not ok.veto


def test_a_record_is_a_hint_to_re_read_and_the_counted_acceptances_end_the_mission() -> None:
    c = coord("R2")
    c.on_spec(SPEC, 0.0)
    other = coord("R4")
    other.on_spec(SPEC, 0.0)
    for sid in MISSION.ids:
        for w in ("R1", "R3", "R5"):
            other.on_claim(Claim("rescue", sid, ("R1",), 1.0, 1, ClaimState.DONE), w, 10.0, late=True)
    out = c.on_record(other.records["rescue"], 20.0)
    assert of(out, fx.CatchUp) == [fx.CatchUp("rescue")] and c.runs["rescue"].active  # one writer's record: a hint
    for w in ("R4", "R1", "R3"):  # the re-read: robots answer with the DONE claims they hold, ended or not
        for claim in cs_answer(other):
            c.on_claim(claim, w, 21.0, late=True)
    assert c.runs["rescue"].phase == Phase.COMPLETE and c.records["rescue"].outcome == Outcome.COMPLETE
    assert c.held() == []


def cs_answer(c: Coordinator) -> list[Claim]:
    return [x for x in c.answerable_claims() if x.state == ClaimState.DONE]


def test_held_claims_of_a_stopped_mission_are_not_reported_as_held() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    assert cs["R3"].held()
    cs["R3"].on_spec(replace(SPEC, stopped=True), 5.0)
    assert cs["R3"].held() == [] and cs["R3"].snapshot().holding == frozenset()


@pytest.mark.parametrize("t_out, speed, wall", [(2.0, 1.0, 2.0), (2.0, 40.0, 1.0), (1e7, 1.0, 30.0), (float("inf"), 1.0, 30.0),
                                                (float("nan"), 1.0, 30.0), (120.0, 2.0, 30.0)])
def test_a_get_waits_between_the_floor_and_the_cap_whatever_t_out_says(t_out, speed, wall) -> None:
    from ubswarm_mesh.clock import ScaledClock
    from ubswarm_mesh.mesh.proxy import wait_wall_s

    assert wait_wall_s(ScaledClock(speed, epoch=0.0), t_out, 1.0) == pytest.approx(wall)
    # the cap is the proxy's own configuration (ProxyOptions.max_wait_s), never the spec's
    assert wait_wall_s(ScaledClock(speed, epoch=0.0), t_out, 1.0, 5.0) == pytest.approx(min(wall, 5.0))


def test_a_claim_is_taken_only_from_its_holder_or_the_auctioneer_one_epoch_at_a_time() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r4 = cs["R4"]
    cur = r4.claims.get("rescue", "navigate")  # held by R3 at epoch 1
    assert cur.holders == ("R3",) and cur.epoch == 1
    moved = decided(Claim("rescue", "navigate", ("R5",), 1.0, 2), "R3")
    refused(r4.on_claim(replace(moved, by="R2"), "R2", 5.0), "neither its holder nor the auctioneer")
    refused(r4.on_claim(moved, "R2", 5.0), "only its decider publishes it")  # R2 holds nothing here and R1 is live
    refused(r4.on_claim(replace(moved, epoch=3), "R3", 5.0), "jumps from epoch 1 to 3")
    refused(r4.on_claim(replace(moved, holders=("R4",)), "R4", 5.0), "own name")
    refused(r4.on_claim(moved, "EVIL", 5.0), "not a robot of the fleet")
    assert r4.claims.get("rescue", "navigate") == cur
    assert of(r4.tick(6.0), fx.CatchUp)  # the jump may mean it missed claims: it re-reads them
    r4.on_claim(moved, "R3", 7.0)  # the holder hands it over
    assert r4.claims.get("rescue", "navigate") == moved
    away = decided(replace(moved, holders=("R2",), epoch=3), "R1")
    refused(r4.on_claim(away, "R1", 8.0), "dropped R5 from navigate, live")  # not while its holder lives
    r4.on_leave("R5", 8.0)
    r4.on_claim(away, "R1", 8.0)  # the auctioneer moves a departed holder's work
    assert r4.claims.get("rescue", "navigate").holders == ("R2",)


def test_done_is_one_writers_acceptance_and_a_majority_of_them_finishes_the_claim() -> None:
    cs = {r: coord(r, liars=1) for r in FLEET.ids}
    planned(cs)
    r4 = cs["R4"]
    cur = r4.claims.get("rescue", "navigate")
    done = replace(cur, state=ClaimState.DONE)
    refused(r4.on_claim(replace(done, holders=("R2",)), "R2", 5.0), "does not finish")
    refused(r4.on_claim(replace(done, epoch=2), "R3", 5.0), "does not finish")
    refused(r4.on_claim(replace(done, holders=()), "R3", 5.0), "no holder")
    refused(r4.on_claim(done, "EVIL", 5.0), "not a robot of the fleet")
    assert r4.on_claim(done, "R2", 5.5) == [] and r4.claims.get("rescue", "navigate") == cur  # not its holder's
    out = r4.on_claim(done, "R3", 6.0)  # its holder's word: R4 accepts it, in its own name; three now
    assert published_claims(out)[0] == done
    assert r4.claims.get("rescue", "navigate") == cur  # three of the four a finish needs with one liar tolerated
    out = r4.on_claim(done, "R5", 6.5)  # a fourth acceptance
    assert r4.claims.get("rescue", "navigate") == replace(done, counted=True)
    assert replace(done, counted=True) in published_claims(out)  # and says it counted a majority's


def test_commands_come_only_from_the_supervisor_or_an_operator_and_assign_only_in_centralized_runs() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    starts(r3, 1.0)
    release = Command("R3", Action.RELEASE, "rescue", "navigate")
    for origin in ("EVIL", "R1", ""):
        refused(r3.on_command(release, 2.0, origin), "only from the supervisor or an operator")
    assign = Command("R3", Action.ASSIGN, "rescue", "grip", 2, (("holders", "R3"),))
    refused(r3.on_command(assign, 2.0, "tool"), "only the supervisor assigns")
    refused(r3.on_command(assign, 2.0, "supervisor"), "centralized")  # a decentralized mission: no assign, no claim published
    assert r3.jobs  # still working
    out = r3.on_command(release, 3.0, "tool")  # an operator's release: stop and hand over, once
    assert of(out, fx.StopJob) and of(out, fx.CallForBids)
    assert not of(r3.on_command(release, 3.5, "tool"), fx.CallForBids)
    assert not of(r3.tick(4.0), fx.StartJob)  # a repeated release does not restart the work


def test_claims_of_unknown_missions_are_kept_for_a_few_missions_only() -> None:
    from ubswarm_mesh.limits import MAX_UNKNOWN_MISSIONS

    c = coord("R2")
    for i in range(3 * MAX_UNKNOWN_MISSIONS):
        c.on_claim(decided(Claim(f"x{i}", "s", ("R3",), 1.0, 1), "R1"), "R1", float(i))
    assert len(c.claims.missions()) == MAX_UNKNOWN_MISSIONS
    assert c.evicted["unknown_missions"] == 2 * MAX_UNKNOWN_MISSIONS
    assert c.claims.get(f"x{3 * MAX_UNKNOWN_MISSIONS - 1}", "s") is not None  # the newest kept


def test_a_removed_robot_auctions_what_it_holds_bids_for_nothing_and_comes_back_when_added() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    starts(r3, 1.0)  # navigate runs
    out = r3.on_command(Command("R3", Action.REMOVE, args=(("reassign", "1"),)), 2.0, "tool")
    events = [e.body for e in of(out, fx.Publish) if type(e.body).__name__ == "Event"]
    assert events[0].event.value == "left" and events[0].detail.startswith("removed by the operator")
    assert [s.subtask for s in of(out, fx.StopJob)] == ["navigate"]
    calls = of(out, fx.CallForBids)
    assert {c.subtask for c in calls} == {"navigate", "detect"} and {c.call.reason for c in calls} == {"removed"}
    assert all(u.utility == 0.0 and u.fitness == 0.0 for u in r3.utility_message().values)
    assert not bid_from(r3.snapshot(), "rescue", "grip", fx.Call("sensor_failed", "R5"), 2.0).available
    refused(r3.on_command(Command("R3", Action.ASSIGN, "rescue", "grip", 9, (("holders", "R3"),)), 2.0, "tool"), "out of service")
    nav = next(c for c in calls if c.subtask == "navigate")
    won = r3.on_bids(nav.token, bids_for({r: c for r, c in cs.items() if r != "R3"}, nav, 2.0), 1.0, 2.1)
    (claim,) = [e.body for e in of(won, fx.Publish) if isinstance(e.body, Claim)]
    assert "R3" not in claim.holders and claim.holders and claim.epoch == 2
    out = r3.on_command(Command("R3", Action.ADD), 3.0, "tool")
    assert [e.body.event.value for e in of(out, fx.Publish) if type(e.body).__name__ == "Event"] == ["joined"]
    assert not r3.removed and any(u.fitness > 0 for u in r3.utility_message().values)


def test_a_robot_removed_without_reassigning_keeps_its_work_and_takes_no_more() -> None:
    cs = {r: coord(r) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    starts(r3, 1.0)
    out = r3.on_command(Command("R3", Action.REMOVE, args=(("reassign", "0"),)), 2.0, "tool")
    assert not of(out, fx.StopJob) and not of(out, fx.CallForBids)
    assert r3.jobs and not of(r3.tick(3.0), fx.CallForBids)


def test_the_version_moves_whenever_the_snapshot_or_the_answers_change() -> None:
    """A host rebuilds its query answers only when ``version`` moved: after every call, an
    unchanged version must mean an unchanged snapshot, specs, claims and records."""
    cs = {r: coord(r) for r in sorted(IDS)}

    def state(c: Coordinator):
        return c.snapshot(), c.known_specs(), c.answerable_claims(), dict(c.records)

    seen = {r: (c.version, state(c)) for r, c in cs.items()}
    moved = 0

    def check() -> None:
        nonlocal moved
        for r, c in cs.items():
            now = (c.version, state(c))
            if now[0] == seen[r][0]:
                assert now[1] == seen[r][1], f"{r}: the answers changed but the version did not"
            moved += now[0] != seen[r][0]
            seen[r] = now

    def deliver(writer: str, effects, t: float) -> None:
        for claim in (e.body for e in of(effects, fx.Publish) if isinstance(e.body, Claim)):
            for c in cs.values():
                c.on_claim(claim, writer, t)
                check()

    deliver("R1", planned(cs), 0.5)
    check()
    t = 0.5
    for k in range(60):
        t += 0.1
        for r, c in cs.items():
            out = c.tick(t)
            check()
            deliver(r, out, t)
            if k % 5 == 0:
                c.on_view(replace(c.view, battery_mah=c.view.battery_mah - k), t)
                check()
        if k == 30:
            for c in cs.values():
                c.on_leave("R4", t)  # an orphan, an auction call by the auctioneer
                check()
    assert moved > 20
    held = next(cl for cl in cs["R1"].claims.all() if cl.state == ClaimState.HELD)
    before = cs["R2"].version
    cs["R2"].on_claim(cs["R2"].claims.get(held.mission, held.subtask), cs["R2"].writers[(held.mission, held.subtask)], t)
    assert cs["R2"].version == before  # a re-publication changes nothing: no rebuild


def test_a_supervisor_s_claim_that_comes_before_its_spec_is_re_read_not_lost() -> None:
    """Seen on a loaded clean clone: R1 and R3 got the supervisor's plan before the centralized
    spec, refused it for good ("claims come from the supervisor only in a centralized
    mission"), and the mission never ran.  Now the mission is re-read (spec and claims), and
    the claim is taken once the spec is known."""
    from ubswarm_mesh.wire.messages import Mode

    r3 = coord("R3")
    claim = Claim("rescue", "navigate", ("R3",), 1.0, 1, ClaimState.HELD, by="supervisor")
    out = r3.on_claim(claim, "supervisor", 1.0)
    assert [e.reason for e in of(out, fx.Refused)] == [fx.Refusal.LAGGING], out
    asked = [e for t in (1.1, 2.5, 4.0) for e in of(r3.tick(t), fx.CatchUp)]
    assert asked, "the mission unknown here was never re-read"
    r3.on_spec(replace(SPEC, mode=Mode.CENTRALIZED), 4.1)
    r3.on_claim(claim, "supervisor", 4.2)
    assert r3.claims.get("rescue", "navigate") == claim
