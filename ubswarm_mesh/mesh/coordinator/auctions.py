"""Auctions: calls for bids (hand-overs, help, crashes, unassigned work) and their outcome."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace

from ... import auction as rules
from ...wire.messages import (
    Bid,
    Claim,
    ClaimState,
    Event,
    EventType,
    Round,
)
from ..bids import AUCTIONEER_REASONS
from ..effects import (
    Call,
    CallForBids,
    CallReason,
    Effect,
    Journal,
    LogLevel,
    Publish,
)
from .state import State, _Auction, _changes


class Auctions(State):
    @_changes
    def on_job_stuck(self, mid: str, sid: str, now: float) -> list[Effect]:
        """No encoder progress: call for one more robot (once per holder set).  Centralized, the
        ``help`` event is the call: the supervisor adds the fittest free robot."""
        run = self.runs.get(mid)
        k = (mid, sid)
        c = self.claims.get(mid, sid)
        if run is None or k not in self.jobs or c is None or (k, c.holders) in self._helping:
            return []
        self._helping.add((k, c.holders))
        out: list[Effect] = [Publish(Event(self.rid, EventType.HELP, mid, sid, "no encoder progress"))]
        return out if run.centralized else out + self.call_for_help(mid, sid, now)

    @_changes
    def call_for_help(self, mid: str, sid: str, now: float) -> list[Effect]:
        return self._call(mid, sid, CallReason.HELP, frozenset({self.rid}), now, add=True)

    def _hand_over(self, mid: str, sid: str, reason: str, now: float) -> list[Effect]:
        """Give up a held sub-task: release it to the supervisor, or auction it to the team."""
        run = self.runs.get(mid)
        c = self.claims.get(mid, sid)
        if run is None or not run.active or c is None or c.state != ClaimState.HELD or self.rid not in c.holders:
            return []
        if run.centralized:
            return self._release(c, now)
        self._handing_over.add((mid, sid))
        self._handover_why[(mid, sid)] = reason
        return self._call(mid, sid, reason, frozenset({self.rid}), now)

    def _release(self, c: Claim, now: float) -> list[Effect]:
        """Let go of held claim ``c``: a holder's release at the next epoch (co-holders named),
        applied here and published."""
        rel = Claim(c.mission, c.subtask, tuple(h for h in c.holders if h != self.rid), 0.0, c.epoch + 1,
                    ClaimState.RELEASED, by=self.rid)
        return [Journal("release", c.mission, c.subtask, c.epoch, c.holders), *self._apply(rel, self.rid, now),
                Publish(rel)]

    @_changes
    def on_answered(self, mid: str, sid: str, call: Call, now: float) -> list[Effect]:
        """This robot's answer to another's call committed it (:func:`..bids.answer_call`): a
        finish it accepted (:meth:`on_done_proposed`), or a crash auction it answered without a
        veto.  That answer vouched that the holders named dead were gone; the caller's decision
        from it is then taken here even if one of them is seen again before it arrives (a
        restart).  Refusing it would leave the decider working under the new epoch while this
        robot tells the returned holder, re-reading its claims, that it still holds the old one.
        Until then that holder's re-reads get no claims here (:meth:`withheld_from`): the vouchers
        are a majority, so it cannot re-read from a quorum before they learn the outcome."""
        if call.reason == CallReason.DONE:
            return self.on_done_proposed(mid, sid, call, now)
        cur, run = self.claims.get(mid, sid), self.runs.get(mid)
        if call.reason == CallReason.CRASH and run is not None and cur is not None and cur.state == ClaimState.HELD and call.dead:
            # kept until its outcome can have come (the caller's wait, then its claim's delivery):
            # a liar's decision from it, published later, takes nothing from a holder seen back
            until = now + run.spec.mission.gains.t_out + self.p.resync_s
            self._vouched[(mid, sid)] = (cur.epoch, frozenset(call.dead) & self.p.fleet, call.caller, until)
        return []

    def vouched_gone(self, claim: Claim) -> frozenset[str]:
        """The holders this robot vouched gone for ``claim``'s decision: its answer to the crash
        auction (by ``claim.by``, from the epoch before) that decided it.  Pure.  Not empty: the
        answer also took ``claim.by`` for the auctioneer (else it was a veto)."""
        v = self._vouched.get((claim.mission, claim.subtask))
        if v is None or claim.epoch != v[0] + 1 or claim.by != v[2]:
            return frozenset()
        return v[1]

    def _call(self, mid: str, sid: str, reason: str, exclude: frozenset[str], now: float, *, add: bool = False) -> list[Effect]:
        run = self.runs.get(mid)
        if run is None or not run.active or not self.can_decide(now):
            return []
        if any((a.mission, a.subtask) == (mid, sid) for a in self._inflight.values()):
            return []
        self._token += 1
        self._asked_at[self._token] = now
        own = (mid, sid) in self._handing_over
        self._inflight[self._token] = _Auction(mid, sid, reason, exclude, add, self.claims.get(mid, sid), own)
        m = run.spec.mission
        expected = frozenset(r for r in (self.live & self.p.fleet) if r not in exclude and (not m.robots or r in m.robots))
        call = Call(reason, self.rid, dead=exclude if reason in (CallReason.CRASH, CallReason.OVERRUN) else frozenset())
        return [CallForBids(self._token, mid, sid, call, expected, m.gains.t_out)]

    @_changes
    def on_bids(self, token: int, bids: Iterable[Bid], latency_ms: float, now: float) -> list[Effect]:
        a = self._inflight.pop(token, None)
        if a is None:
            return []
        mid, sid = a.mission, a.subtask
        k = (mid, sid)
        run = self.runs.get(mid)
        if a.own:
            self._handing_over.discard(k)
        cur = self.claims.get(mid, sid)
        if run is None or not run.active or (cur is not None and cur.state == ClaimState.DONE):
            return []
        if cur != a.old:
            return []  # someone else settled it meanwhile
        if a.reason == CallReason.CRASH and a.exclude & self.live:
            # a "dead" holder came back while its crash auction was out (a restart soon after a
            # close's short wait): it holds its work again, as when it returns before the wait ends
            run.orphan_since.pop(sid, None)
            return [self._say(LogLevel.INFO, "crash auction %s/%s dropped: %s back", mid, sid,
                              ",".join(sorted(a.exclude & self.live)))]
        if not self.can_decide(now):
            if a.own:
                self._handing_over.add(k)  # retried once quorum is back
            return []
        if a.reason in AUCTIONEER_REASONS and not self.is_auctioneer():
            # a smaller id came back while the call was out (a heal): the others now refuse this
            # robot's decision, and the auctioneer calls its own; deciding anyway would give the
            # sub-task to two holders at one epoch, each side refusing the other's claim
            return [self._say(LogLevel.INFO, "auction %s/%s (%s) dropped: %s is the auctioneer now", mid, sid,
                              a.reason, self.auctioneer())]
        st = run.spec.mission.subtask(sid)
        valid_bidders = ((self.live | {self.rid}) & self.p.fleet) - self.suspects
        bids = [b for b in bids if b.mission == mid and b.subtask == sid and b.robot in valid_bidders]
        bound = {b.robot: self.p.bound(b.robot, run.spec.mission, sid) for b in bids}
        bids = [b if b.utility <= bound[b.robot] and b.fitness <= bound[b.robot]
                else replace(b, utility=min(b.utility, bound[b.robot]), fitness=min(b.fitness, bound[b.robot]))
                for b in bids]  # a bid is capped at what the bidder's fleet entry makes possible
        answered = {b.robot for b in bids} | {self.rid}
        finished = max((b for b in bids if b.done_epoch > 0 and b.done_holders), key=lambda b: b.done_epoch, default=None)
        if finished is not None and a.reason in (CallReason.CRASH, CallReason.UNASSIGNED) and (cur is None or cur.epoch <= finished.done_epoch):
            # someone accepted a finish of it: adopted (redo nothing) when a majority's acceptances
            # are known (each report counts as its bidder's), or when more than ``liars`` bidders
            # other than the finisher report it (one is honest): a finish counted done had a
            # majority's acceptances, and any quorum answering shares a robot with that majority,
            # so redoing it would make it done twice; else the work is redone
            f = (finished.done_epoch, finished.done_holders)
            reports = {b.robot for b in bids if (b.done_epoch, b.done_holders) == f}
            for r in reports:
                self._ack(k, *f, r)
            done = Claim(mid, sid, finished.done_holders, 0.0, finished.done_epoch, ClaimState.DONE, by=self.rid, counted=True)
            if self.refusal(done) is None and (len(self._acked(k, *f)) >= self.p.done_quorum
                                               or len(reports - {f[1][0]}) > self.p.liars):
                return [self._say(LogLevel.INFO, "%s/%s was finished by %s (accepted by %d of its answers); adopting it",
                                  mid, sid, finished.done_holders[0], len(reports)),
                        *self._believe(done, self.rid, now, adopted=True)]
        # a done report was counted above, no veto.  More than ``liars`` vetoes block; fewer (one
        # liar's "the holder lives", when the fleet tolerates a liar) are outweighed only by a
        # majority that answered without one: an honest robot that still sees the holder is not
        # overruled by two others, as the holder may be working with a quorum of its own across
        # a cut that is not a clean split (links of a third robot to both sides)
        vetoers = {b.robot for b in bids if b.veto and not b.done_epoch}
        vetoed = len(vetoers) > self.p.liars or (bool(vetoers) and len(answered - vetoers) < self.p.quorum)
        if len(answered) < self.p.quorum or vetoed:
            # not provably on the majority side, or the "dead" holder is alive to others: no new epoch
            if a.own:
                self._handing_over.add(k)
            if vetoed:
                run.orphan_since[sid] = now
                self._note_asked(mid, now)
                return [self._say(LogLevel.INFO, "auction %s/%s (%s) vetoed; re-reading its claims", mid, sid, a.reason),
                        *self._catch_up(mid, now=now)]
            return [self._say(LogLevel.INFO, "auction %s/%s (%s) decided nothing: %d of %d needed answered", mid, sid,
                              a.reason, len(answered), self.p.quorum)]
        e_cur = cur.epoch if cur is not None else 0
        if len({b.robot for b in bids if b.held_epoch == e_cur and (b.done_epoch or not b.veto)} | {self.rid}) < self.p.quorum:
            # fewer than a quorum hold the claim it decides from: those behind could not check the
            # new epoch (a jump), so the claims a cut-off holder re-reads from them would not say
            # it lost the work; first they catch up (this robot republishes it, or re-reads)
            if any(b.held_epoch > e_cur for b in bids if b.done_epoch or not b.veto):
                self._lagging(mid)
            return [self._say(LogLevel.INFO, "auction %s/%s (%s) decided nothing: fewer than %d hold epoch %d",
                              mid, sid, a.reason, self.p.quorum, e_cur), *([Publish(cur)] if cur is not None else [])]
        gone = frozenset() if a.add else a.exclude
        old = a.old
        # only the holders the call named are dropped (its bidders checked them: a veto if they see
        # one live); one that left since is kept, for a crash auction naming it, as the receivers
        # refuse a decision that takes work from a holder they still see
        keep = tuple(h for h in (old.holders if old and old.state == ClaimState.HELD else ()) if h not in gone)
        need = 1 if a.add else st.robots - len(keep)
        if need <= 0:
            return []
        eligible = [b for b in bids if b.robot not in a.exclude and b.robot not in keep]
        winners = rules.decide_many(eligible, need)
        epoch = (cur.epoch if cur else 0) + 1
        expected = {r for r in (self.live & self.p.fleet) if r not in a.exclude}
        summary = Round(mid, sid, self.rid, str(a.reason), tuple(bids), ",".join(b.robot for b in winners), epoch,
                        tuple(sorted(expected - answered)), latency_ms)
        run.last_retry[sid] = now
        if winners or (keep and a.add):
            claim = Claim(mid, sid, keep + tuple(b.robot for b in winners), max((b.utility for b in winners), default=0.0), epoch,
                          by=self.rid, bids=tuple(bids))
        else:
            if (cur is None or cur.state == ClaimState.RELEASED) and not keep:
                return [Publish(summary)]  # still nobody fit: no new epoch, the retry goes on
            claim = Claim(mid, sid, keep, 0.0, epoch, ClaimState.RELEASED if not keep else ClaimState.HELD, by=self.rid,
                          bids=tuple(bids))
        out: list[Effect] = []
        if old is not None and self.rid in old.holders and self.rid not in claim.holders:
            out.append(Journal("release", mid, sid, old.epoch, old.holders))
        self.on_round(summary)
        out += self._apply(claim, self.rid, now)
        out += [Publish(claim), Publish(summary)]  # the hand-over first; the summary for the tools after it
        out.append(self._say(LogLevel.INFO, "auction %s/%s (%s): %s in %.1f ms", mid, sid, a.reason,
                             summary.winner or "no winner", latency_ms))
        return out + self._start_ready(now)

