"""Decisions stand on what a quorum holds: pure rules of the coordinator, one handler call at a
time, each found by replaying a failing seed of the liar chaos simulator (docs/threat-model.md)."""

from __future__ import annotations

from dataclasses import replace

from ubswarm_mesh.mesh import effects as fx
from ubswarm_mesh.mesh.bids import answer_call, bid_from
from ubswarm_mesh.mesh.claims import decision_refusal
from ubswarm_mesh.wire.messages import Bid, Claim, ClaimState

from .test_coordinator import FLEET, MISSION, SPEC, of, planned, starts
from .test_coordinator import coord as honest_coord
from .test_liars import MID, held, published_claims_of, r5s_turn, world

NAV = "navigate"  # R3's first sub-task in the paper's plan


def crash_call_on(cs, caller: str, t: float) -> fx.CallForBids:
    """R3 (navigate's holder) and R1 leave everyone but R3's peers by silence; the orphan wait
    later ``caller`` calls a crash auction of navigate."""
    for c in cs.values():
        if c.rid not in ("R1", "R3"):
            c.on_leave("R1", t)
            c.on_leave("R3", t)
    cs[caller].tick(t)  # the orphan seen
    calls = [e for e in of(cs[caller].tick(t + 5.1), fx.CallForBids) if e.subtask == NAV]
    assert calls and calls[0].call.reason == fx.CallReason.CRASH and calls[0].call.dead == {"R3"}
    return calls[0]


def answers(cs, call: fx.CallForBids, t: float) -> list[Bid]:
    return [bid_from(c.snapshot(), MID, NAV, call.call, t) for r, c in cs.items() if r not in ("R1", "R3")]


def test_an_auction_decides_nothing_once_a_smaller_id_is_back_as_auctioneer() -> None:
    """Seed 7553: R02, auctioneer while R01 was closed off, decided after R01 was back; the others
    refused its claim, and R01 gave the same sub-task to another robot at the same epoch."""
    for back in (False, True):
        cs = world()
        call = crash_call_on(cs, "R2", 10.0)
        bids = answers(cs, call, 15.2)
        if back:
            cs["R2"].on_join("R1", 15.3)
        out = cs["R2"].on_bids(call.token, bids, 1.0, 15.4)
        assert bool([c for c in published_claims_of(out) if c.epoch > 1]) is not back, out


def test_a_crash_auction_is_vetoed_by_a_robot_that_sees_the_holder_live_even_over_an_accepted_finish() -> None:
    """Seed 7974: a restarted holder took its sub-task up again; robots that had accepted its
    earlier finish answered the crash auction with that finish, which is no veto, and the caller
    redid the work beside it."""
    cs = world()
    snap = replace(cs["R4"].snapshot(), accepted={(MID, NAV): (1, ("R3",))})
    crash = fx.Call(fx.CallReason.CRASH, snap.auctioneer, dead=frozenset({"R3"}))
    seen = bid_from(snap, MID, NAV, crash, 20.0)
    assert seen.veto and not seen.done_epoch  # R3 is live here: "it lives"
    gone = bid_from(replace(snap, live=snap.live - {"R3"}), MID, NAV, crash, 20.0)
    assert gone.done_epoch == 1 and gone.done_holders == ("R3",)  # gone: the finish it accepted


def test_a_holder_that_overran_its_own_work_stops_it_and_takes_the_next_robot_for_the_auctioneer() -> None:
    """Seeds 6487 and 7402: a holder that overran by its own clock worked on until the re-auction's
    claim reached it (a lost claim: two workers for 3 s), and, the smallest id left, refused the
    others' auctioneer's claim as not the auctioneer's."""
    cs = world()
    r3 = cs["R3"]
    r3.jobs[(MID, NAV)] = held(cs, NAV).epoch  # its job runs (the host started it)
    due = r3.overrun_due(MID, NAV)
    assert not of(r3.tick(due - 1.0), fx.StopJob)
    stops = of(r3.tick(due + 0.1), fx.StopJob)
    assert [(s.subtask, s.reason) for s in stops] == [(NAV, "overran")] and not r3.jobs
    assert not of(r3._start_jobs(due + 0.2), fx.StartJob)  # nor starts it again
    r3.on_leave("R1", due + 0.2)
    r3.on_leave("R2", due + 0.2)  # R3 the smallest id left
    assert r3.is_auctioneer()  # it still calls, if the others expect it to
    assert r3.may_auction("R4")  # but takes R4's decisions for the auctioneer's


def test_a_tie_break_takes_no_work_from_a_holder_live_here_even_a_suspect() -> None:
    """Seed 1017: two initial plans; R03 took the tie-break winner, which dropped R05, a suspect to
    R03 alone, while R05 refused it and worked on."""
    cs = world()
    cur = held(cs, NAV)  # R3's, decided by R1 at epoch 1
    other = Claim(MID, NAV, ("R4",), 1.0, cur.epoch, by="R1", bids=(Bid("R4", MID, NAV, 1.0, 1.0),))
    r4 = cs["R4"]
    r4._suspected_at["R3"] = 1.0  # R3 a suspect here
    assert r4.departed((MID, NAV)) >= {"R3"}
    assert "R3" not in r4.departed((MID, NAV), tie=True)
    assert "dropped R3" in decision_refusal(other, cur, "R1", auctioneer=True, departed=r4.departed((MID, NAV), tie=True))


def test_an_earlier_sub_task_given_preempts_a_later_job_of_its_mission() -> None:
    """Seed 672: R04, working s2, won s0 (earlier in the mission) and kept on with s2 while the
    others timed its overrun of s0, its turn."""
    cs = world()
    r5 = cs["R5"]
    sid = r5s_turn(cs)  # grip, after detect
    later = MISSION.ids[MISSION.ids.index(sid) + 1]  # pull, which R5 co-holds
    r5.jobs = {(MID, later): held(cs, later).epoch}  # running the later one (given first, say)
    out = r5._start_jobs(200.0)
    assert [(e.subtask, e.reason) for e in of(out, fx.StopJob)] == [(later, "preempted")]
    assert [e.subtask for e in of(out, fx.StartJob)] == [sid] and set(r5.jobs) == {(MID, sid)}


def test_an_auction_decides_only_when_a_quorum_of_its_answers_hold_its_epoch() -> None:
    """Seeds 3624 and 171: a decider ahead of its bidders by an epoch they had missed made a jump
    they could not check, and a cut-off holder re-reading the claims from them never learnt it
    had lost the work."""
    for behind in (False, True):
        cs = world()
        call = crash_call_on(cs, "R2", 10.0)
        bids = answers(cs, call, 15.2)
        if behind:
            bids = [replace(b, held_epoch=0) if b.robot != "R2" else b for b in bids]
        out = cs["R2"].on_bids(call.token, bids, 1.0, 15.4)
        assert bool([c for c in published_claims_of(out) if c.epoch > 1]) is not behind, out
        if behind:
            assert [e.body for e in of(out, fx.Publish)] == [held(cs, NAV)]  # it republishes what they missed


def test_a_suspect_is_no_auctioneer_whose_decisions_are_taken() -> None:
    """Seed 321: the liar, a suspect to R04 (as was R01), gave itself s0 at a new epoch as if the
    auctioneer, and R04 took it."""
    cs = world()
    r4 = cs["R4"]
    r4._suspected_at.update({"R1": 1.0, "R2": 1.0})
    assert r4.auctioneer() == "R3"
    assert not r4.may_auction("R2") and not r4.may_auction("R1") and r4.may_auction("R3")


def test_a_decision_whose_winner_bid_above_its_fleet_entry_is_refused() -> None:
    """Seed 3816: the liar, auctioneer, gave itself s2 with a bid of 1e9 at a new epoch."""
    cs = world()
    cur = held(cs, NAV)
    bound = {"R1": 12.0}.get  # what R1's fleet entry makes possible for navigate, say
    for u, ok in ((12.0, True), (1e9, False)):
        steal = Claim(MID, NAV, ("R1",), u, cur.epoch + 1, by="R1", bids=(Bid("R1", MID, NAV, u, u),))
        why = decision_refusal(steal, cur, "R1", auctioneer=True, departed={"R3"}, bound=bound)
        assert (why is None) is ok, why


def test_an_auction_drops_only_the_holders_its_call_named() -> None:
    """Seed 1643: a crash auction of one holder's share also dropped a co-holder the caller had
    lost since its call; the others, still seeing that co-holder, refused the claim."""
    cs = world()
    r1 = cs["R1"]
    for c in cs.values():
        c.on_leave("R5", 10.0)  # pull's first holder goes silent
    r1.tick(10.0)
    calls = [e for e in of(r1.tick(15.1), fx.CallForBids) if e.subtask == "pull"]
    assert calls and calls[0].call.dead == {"R5"}
    r1.on_leave("R2", 15.2)  # the co-holder of pull leaves while the call is out
    bids = [bid_from(c.snapshot(), MID, "pull", calls[0].call, 15.3) for r, c in cs.items() if r in ("R3", "R4")]
    (claim,) = [c for c in published_claims_of(r1.on_bids(calls[0].token, bids, 1.0, 15.4)) if c.subtask == "pull"]
    assert "R2" in claim.holders and "R5" not in claim.holders


def test_a_re_read_that_a_minority_answered_is_read_again_before_work_resumes() -> None:
    """Seed 3597: a robot back from a close re-read the claims as a silent partition began; only
    one robot answered, and it resumed its job beside that robot's new holder."""
    cs = world()
    r3 = cs["R3"]
    r3._resyncing = True
    out = r3.on_caught_up(30.0, "", frozenset({"R4"}))
    assert r3.paused and r3._resync_at is not None and not of(out, fx.StartJob)
    r3.on_caught_up(30.5, "", frozenset({"R2", "R4"}))  # a quorum with itself
    assert not r3._resyncing


def test_a_holder_pauses_and_re_reads_on_a_claim_over_its_job_it_cannot_check_once_per_epoch_and_writer() -> None:
    """Seed 3892: a decider that had been the majority's auctioneer a moment before gave a holder's
    job away; the holder refused the claim and worked on beside the new holder."""
    cs = world()
    r3 = cs["R3"]
    r3.jobs[(MID, NAV)] = 1
    cur = held(cs, NAV)
    taken = Claim(MID, NAV, ("R4",), 1.0, cur.epoch + 1, by="R2", bids=(Bid("R4", MID, NAV, 1.0, 1.0),))
    out = r3.on_claim(taken, "R2", 40.0)
    assert of(out, fx.Refused) and of(out, fx.CatchUp) and of(out, fx.StopWheels) and r3.paused
    r3.on_caught_up(40.1, "", frozenset(FLEET.ids) - {"R3"})
    again = r3.on_claim(taken, "R2", 41.0)
    assert of(again, fx.Refused) and not of(again, fx.CatchUp) and not r3.paused  # a stream pauses it once


def watch_of(c, sid=NAV) -> float:
    return c._held_since[(MID, sid)][2]


def test_a_holder_s_overrun_watch_restarts_once_when_it_returns_to_a_robot_that_kept_its_quorum() -> None:
    """Seed 4447: a holder killed and restarted began its work again, but the others' watches ran
    on from before, and they suspected it for the time it was dead."""
    cs = world()
    r1 = cs["R1"]
    first = watch_of(r1)
    r1.on_leave("R3", 10.0)
    r1.on_join("R3", 12.0)
    assert watch_of(r1) == 12.0 > first
    r1.on_leave("R3", 20.0)
    r1.on_join("R3", 22.0)
    assert watch_of(r1) == 12.0  # once: a holder that comes and goes cannot keep it from firing


def test_a_robot_cut_off_while_a_holder_was_away_restarts_no_watch_of_it() -> None:
    """Seed 8146: R07, cut off from the liar's side, restarted its watch of the liar when both came
    back; the others, whose watches ran on, suspected the liar, R07 did not."""
    cs = world()
    r2 = cs["R2"]
    first = watch_of(r2)
    for r in ("R3", "R1", "R4"):
        r2.on_leave(r, 10.0)  # R2 is left with R5: no quorum
    r2.tick(10.1)
    for r in ("R1", "R4"):
        r2.on_join(r, 12.0)
    r2.tick(12.1)  # quorum back
    r2.on_join("R3", 13.0)
    assert watch_of(r2) == first  # R3 may have worked with the majority all along


def test_the_watches_of_holders_cut_off_with_a_robot_restart_when_its_quorum_comes_back() -> None:
    """Seed 5221: R04 and R06, cut off with R01 (no quorum: it was paused as they were), suspected
    it for the time of the cut; the others did not, and the two auctioneers vetoed each other."""
    cs = world()
    r2 = cs["R2"]
    first = watch_of(r2)
    for r in ("R1", "R4"):
        r2.on_leave(r, 10.0)  # R2 is left with R3 (navigate's holder) and R5
    r2.on_leave("R5", 10.0)
    r2.tick(10.1)
    assert r2.paused
    for r in ("R1", "R4", "R5"):
        r2.on_join(r, 12.0)
    r2.tick(12.1)  # quorum back: R3 was with it, paused too
    assert watch_of(r2) == 12.1 > first


def test_a_decision_a_quorum_refused_is_taken_back_when_the_holder_it_dropped_returns() -> None:
    """Seeds 2276 and 5109: the majority's auctioneer decided a crash auction just before it saw
    the holder return; the others had seen the return first and refused the claim, and the
    decider worked under a claim only it held, beside the holder working under the old one.
    Seed 540: answers sent before their robots took the new claim, followed by the new claim
    itself, are no refusal; taking it back then left the decider alone on the old claim."""
    for case in ("refused", "taken", "stale answers"):
        refused = case == "refused"
        cs = world()
        r2 = cs["R2"]
        old = held(cs, NAV)
        call = crash_call_on(cs, "R2", 10.0)
        (new,) = [c for c in published_claims_of(r2.on_bids(call.token, answers(cs, call, 15.2), 1.0, 15.3))
                  if c.subtask == NAV]
        assert "R3" not in new.holders and r2.claims.get(MID, NAV) == new
        for c in cs.values():
            if c.rid not in ("R1", "R2", "R3"):
                c.on_join("R3", 15.4)  # R3 back from its close: seen by R4 and R5 before the claim
        out = r2.on_join("R3", 15.4)  # and by its decider just after deciding
        assert r2.paused and of(out, fx.CatchUp), out
        for c in cs.values():
            if c.rid not in ("R2", "R3"):
                c.on_claim(new, "R2", 15.5)  # refused by R4 and R5, as R3 is live for them
        relayed = new if case == "taken" else old
        for w in ("R3", "R4", "R5"):
            r2.on_claim(relayed, w, 15.6, late=True)
        if case == "stale answers":
            for w in ("R4", "R5"):  # as if they took the new claim after answering (relayed twice: liars = 1)
                r2.on_claim(new, w, 15.65, late=True)
        out = r2.on_caught_up(15.7, "", frozenset({"R3", "R4", "R5"}))
        assert not r2.paused
        assert r2.claims.get(MID, NAV) == (old if refused else new), (case, out)
        assert all(c.claims.get(MID, NAV) == old for r, c in cs.items() if r in ("R3", "R4", "R5"))


def test_a_re_read_with_no_running_mission_s_claims_here_needs_no_quorum_of_answers() -> None:
    """Claims of a stopped mission are answered by nobody: a robot paused to re-read (a holder
    back, say) with only those must not wait for a quorum of answers that never comes (seen in
    ``bench failover``: the next mission was never planned)."""
    from ubswarm_mesh.mesh.coordinator import Phase

    cs = world()
    r3 = cs["R3"]
    r3.runs[MID].phase = Phase.STOPPED
    r3._resyncing = True
    r3.on_caught_up(30.0, "", frozenset())
    assert not r3.paused


def test_an_honest_fleet_s_crash_auction_adopts_a_finish_one_bidder_accepted_instead_of_redoing_it() -> None:
    """Seeds 2270, 2456 and 6580 (honest): the finisher counted a majority's acceptances and was
    cut off right after, with most of them; the majority's crash auction knew fewer, redid the
    work and declared it done at a second epoch.  A finish counted done needs a majority's
    acceptances, and any majority answering the crash auction shares a robot with it: so one
    acceptance among the answers is enough (liars = 0), as a Paxos proposer adopts the value a
    quorum member accepted.  With a liar tolerated, liars + 1 such answers are needed."""
    for liars in (0, 1):
        cs = {r: honest_coord(r, liars=liars) for r in FLEET.ids}
        planned(cs)
        r3 = cs["R3"]
        starts(r3, 1.0)
        fin = r3.on_job_done(MID, NAV, 9.0)
        (conf,) = of(fin, fx.Confirm)
        for c in published_claims_of(fin):  # with a liar tolerated, its own DONE first (to R4 only)
            cs["R4"].on_claim(c, "R3", 9.05)
        cs["R4"].on_answered(MID, NAV, conf.call, 9.1)  # R4 accepted; R3 is cut off with the rest
        assert cs["R4"].snapshot().accepted.get((MID, NAV)) == (1, ("R3",))
        call = crash_call_on(cs, "R2", 10.0)
        out = cs["R2"].on_bids(call.token, answers(cs, call, 15.2), 1.0, 15.3)
        claims = [c for c in published_claims_of(out) if c.subtask == NAV]
        if liars == 0:
            assert NAV in cs["R2"].claims.done(MID) and not [c for c in claims if c.epoch > 1], out
        else:
            assert NAV not in cs["R2"].claims.done(MID) and [c for c in claims if c.epoch == 2], out


def test_a_robot_that_knows_a_mission_by_its_claims_only_asks_for_its_record_when_peers_come_back() -> None:
    """Seed 5673: R01 restarted cut off and frozen while the mission ended; it heard its DONE
    claims, never its spec or record, and once the claims stopped coming nothing asked again:
    the mission never ended there."""
    done = [replace(held(world(), s), state=ClaimState.DONE, counted=True) for s in MISSION.ids]
    r1 = honest_coord("R1", live=())  # restarted, alone
    r1.start(0.0)
    for c in done:
        r1.on_claim(c, "R3", 1.0)
    assert MID not in r1.runs
    r1.tick(30.0)
    r1.on_join("R3", 40.0)  # the cut heals
    asked = [e for e in r1.tick(40.0 + r1.p.resync_s) if isinstance(e, fx.CatchUp)]
    assert any(MID in (e.records or ()) for e in asked), asked


def test_a_robot_that_vouched_a_holder_dead_takes_the_crash_auction_s_outcome_though_the_holder_came_back() -> None:
    """Seed 7940 (honest): R07 and R12, linked to both sides of a cut, answered R02's crash auction
    of R01's sub-task (R01 killed) without a veto, saw R01 restart before R02's claim came, and
    refused it; R01, re-reading from a quorum on its side that included them, read its old claim
    and worked it beside R02.  An answer without a veto vouched that the holder was gone: the
    decision from it is taken, and until it comes that holder's re-reads get no claims here (the
    vouchers are a majority: it cannot re-read from a quorum before they know the outcome)."""
    for vouched in (False, True):
        cs = world()
        r2, r4 = cs["R2"], cs["R4"]
        call = crash_call_on(cs, "R2", 10.0)
        answer = answer_call(r4.snapshot(), MID, NAV, call.call, 15.2)
        assert answer.remember and not answer.bid.veto
        if vouched:
            r4.on_answered(MID, NAV, call.call, 15.2)
            assert r4.withheld_from() == {"R3"}
        (new,) = [c for c in published_claims_of(r2.on_bids(call.token, answers(cs, call, 15.2), 1.0, 15.3))
                  if c.subtask == NAV]
        r4.on_join("R3", 15.35)  # R3 back (a restart) before the claim reaches R4
        out = r4.on_claim(new, "R2", 15.4)
        assert (r4.claims.get(MID, NAV) == new) is vouched, out
        assert r4.withheld_from() == frozenset()  # the outcome came (or nothing was vouched)


def test_a_vouch_lasts_only_until_the_outcome_could_have_come() -> None:
    """A crash auction that decides nothing (or whose claim is lost) must not leave the holder
    unable to re-read for ever, nor let a decision published much later (a liar's) take the work
    of a holder seen back: after the call's wait and a margin the re-reads are answered again and
    the decision is checked as any other."""
    cs = world()
    r2, r4 = cs["R2"], cs["R4"]
    call = crash_call_on(cs, "R2", 10.0)
    r4.on_answered(MID, NAV, call.call, 15.2)
    (new,) = [c for c in published_claims_of(r2.on_bids(call.token, answers(cs, call, 15.2), 1.0, 15.3))
              if c.subtask == NAV]
    assert r4.withheld_from() == {"R3"}
    until = 15.2 + MISSION.gains.t_out + r4.p.resync_s
    assert r4.next_deadline(15.3) <= until
    r4.tick(until - 0.01)
    assert r4.withheld_from() == {"R3"}
    r4.tick(until)
    assert r4.withheld_from() == frozenset()
    r4.on_join("R3", until + 0.1)
    assert of(r4.on_claim(new, "R2", until + 0.2), fx.Refused) and r4.claims.get(MID, NAV) != new


def test_a_robot_that_starts_works_on_no_claim_until_a_quorum_answered_its_re_read() -> None:
    """Seed 7940: the restarted R01 started its old sub-task as soon as one robot relayed its old
    claim, before any quorum answered its re-read."""
    from .test_coordinator import coord as fresh

    old = held(world(), NAV)  # navigate, held by R3 in the plan
    r3 = fresh("R3")
    r3.on_spec(SPEC, 0.0)
    r3.start(20.0)
    assert r3.paused
    out = r3.on_claim(old, "R4", 20.1, late=True)
    out += r3.on_claim(old, "R5", 20.1, late=True)
    assert r3.claims.get(MID, NAV) == old and not of(out, fx.StartJob), out
    out = r3.on_caught_up(20.2, "", frozenset({"R4"}))  # two of the three needed
    assert r3.paused and not of(out, fx.StartJob)
    out = r3.on_caught_up(21.3, "", frozenset({"R4", "R5"}))
    assert not r3.paused and of(out + r3.tick(21.4), fx.StartJob)


def test_a_crash_call_that_decided_nothing_is_called_again_a_t_out_later_and_a_new_claim_is_not_held_back() -> None:
    """A crash call that comes back at once without a decision (its bidders do not hold the claim
    it decides from yet) is called again a ``t_out`` later, not on each tick; a call that decided
    moved the claim on, and the wait does not hold back a call about the new claim."""
    cs = world()
    r2 = cs["R2"]
    call = crash_call_on(cs, "R2", 10.0)
    t_out = MISSION.gains.t_out
    behind = [replace(b, held_epoch=0) for b in answers(cs, call, 15.2)]
    out = r2.on_bids(call.token, behind, 1.0, 15.2)
    assert not [c for c in published_claims_of(out) if c.epoch > 1] and not of(out, fx.CatchUp)
    ticks = [15.3 + i * t_out / 20 for i in range(18)]
    assert not [e for t in ticks for e in of(r2.tick(t), fx.CallForBids) if e.subtask == NAV]
    assert r2.next_deadline(ticks[-1]) <= 15.1 + t_out + 1e-6  # the retry is a deadline of its own
    (again,) = [e for e in of(r2.tick(15.1 + t_out), fx.CallForBids) if e.subtask == NAV]
    out = r2.on_bids(again.token, answers(cs, again, 15.2 + t_out), 1.0, 15.2 + t_out)
    (claim,) = [c for c in published_claims_of(out) if c.subtask == NAV]
    assert claim.epoch == 2 and "R3" not in claim.holders
    run = r2.runs[MID]  # the claim's next crash call is not held back by the old claim's
    assert r2._may_call(run, claim, 15.3 + t_out) and not r2._may_call(run, held(cs, NAV), 15.3 + t_out)
