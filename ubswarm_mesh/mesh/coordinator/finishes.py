"""Finishes: a job's end, its confirmation by a majority, failures."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace

from ...limits import (
    MAX_ACTIVE_MISSIONS,
    MAX_EPOCH,
    MAX_SUBTASKS,
    MAX_UNKNOWN_MISSIONS,
)
from ...wire.messages import (
    Bid,
    Claim,
    ClaimState,
    Event,
    EventType,
)
from ..behaviours import name_for
from ..effects import (
    Call,
    CallReason,
    Confirm,
    Effect,
    Journal,
    LogLevel,
    Publish,
    Refusal,
    Refused,
)
from .state import State, _changes

MAX_ACK_KEYS = MAX_SUBTASKS * (MAX_ACTIVE_MISSIONS + MAX_UNKNOWN_MISSIONS)  # sub-tasks whose acceptances are kept
MAX_ACK_FINISHES = 4  # distinct finishes (epoch, holders) kept per sub-task


class Finishes(State):
    @_changes
    def on_job_done(self, mid: str, sid: str, now: float) -> list[Effect]:
        """The job finished: the first holder asks a majority to confirm before declaring done."""
        k = (mid, sid)
        self.jobs.pop(k, None)
        self._helping = {h for h in self._helping if h[0] != k}
        c = self.claims.get(mid, sid)
        if c is None or c.state != ClaimState.HELD or self.rid not in c.holders:
            return []
        self._finished[k] = c.epoch
        if c.holders[0] != self.rid:
            return []  # the first holder declares a shared sub-task done; the others wait for it
        return self._confirm(k, now)

    def _confirm(self, k: tuple[str, str], now: float) -> list[Effect]:
        run = self.runs.get(k[0])
        if run is None or not run.active or not self.can_decide(now):
            return []
        if any(t == k for t in self._confirming.values()):
            return []
        self._token += 1
        self._asked_at[self._token] = now
        self._confirming[self._token] = k
        m = run.spec.mission
        expected = frozenset(r for r in self.live & self.p.fleet if r != self.rid)
        c = self.claims.get(*k)
        call = Call(CallReason.DONE, self.rid, self._finished[k], c.holders if c else (self.rid,))
        out: list[Effect] = []
        if self.p.liars and c is not None and c.state == ClaimState.HELD and c.epoch == self._finished[k]:
            # its own fact first, on its own key: the others accept only a finish its holder published
            # (an honest fleet, liars = 0, takes the confirmation call's word: the behaviours, which
            # hear claims as they come, see the finish only once it is decided)
            out.append(Publish(replace(c, state=ClaimState.DONE)))
        return [*out, Confirm(self._token, k[0], k[1], call, expected, m.gains.t_out)]

    # -- acceptances: a DONE claim is its writer's acceptance; a majority's make it done here

    def _acked(self, k: tuple[str, str], epoch: int, holders: tuple[str, ...]) -> set[str]:
        """The fleet robots whose own acceptance of this finish this robot knows (itself included)."""
        who = set(self._acks.get(k, {}).get((epoch, holders), ()))
        if self._accepted.get(k) == (epoch, holders) or (self._finished.get(k) == epoch and self.rid in holders):
            who.add(self.rid)
        return who

    def _ack(self, k: tuple[str, str], epoch: int, holders: tuple[str, ...], writer: str, counted: bool = False) -> None:
        self.version += 1  # the snapshot's ``proposed`` may change: the answers are rebuilt
        table = self._acks.get(k)
        if table is None:
            if len(self._acks) >= MAX_ACK_KEYS:
                del self._acks[next(iter(self._acks))]
                self.evicted["acceptances"] += 1
            table = self._acks[k] = {}
        if (epoch, holders) not in table and len(table) >= MAX_ACK_FINISHES:
            del table[next(iter(table))]
            self.evicted["acceptances"] += 1
        who = table.setdefault((epoch, holders), {})
        who[writer] = who.get(writer, False) or counted

    def on_done(self, claim: Claim, writer: str, now: float) -> list[Effect]:
        """A DONE claim written by fleet robot ``writer`` (not this one): its acceptance of that
        finish, never a verdict.  The sub-task is done here once a majority of the fleet accepted
        the same finish (epoch and holders), each on its own key.  One that does not finish the
        claim known here is also refused as a sign this robot may lag (it re-reads)."""
        k = (claim.mission, claim.subtask)
        cur = self.claims.get(*k)
        if cur is not None and cur.state == ClaimState.DONE:
            return []
        self._ack(k, claim.epoch, claim.holders, writer, claim.counted)
        mine = cur is not None and cur.state == ClaimState.HELD and cur.epoch == claim.epoch and cur.holders == claim.holders
        out: list[Effect] = []
        if (mine and self.p.liars and writer == claim.holders[0] and not self.paused
                and self.rid not in self._acked(k, cur.epoch, cur.holders)):
            # its holder says it finished the claim this robot holds for it: accept, as a confirmation
            # call would have (one that never reached this robot must not leave the finish short)
            self._accepted[k] = (cur.epoch, cur.holders)
            out.append(Publish(replace(cur, state=ClaimState.DONE)))
        out += self._believe(claim, writer, now)
        if claim.counted and k[1] not in self.claims.done(k[0]):
            self._lagging(k[0])  # another says it counted a majority this robot has not: re-read the claims
        if out or mine:
            return out
        return [Refused(Refusal.LAGGING, f"done of {k[0]}/{k[1]} at epoch {claim.epoch} by {','.join(claim.holders)} "
                        f"does not finish the claim known here "
                        f"({cur.state.value + ' at epoch ' + str(cur.epoch) if cur else 'none'}); "
                        f"{len(self._acked(k, claim.epoch, claim.holders))} of {self.p.done_quorum} acceptances")]

    def _believe(self, claim: Claim, writer: str, now: float, *, adopted: bool = False) -> list[Effect]:
        """Done here if a majority's acceptances of ``claim``'s finish are known (or a crash auction
        ``adopted`` it); this robot then publishes its ``counted`` DONE (it checked them), so that
        robots that missed some reach it too."""
        k = (claim.mission, claim.subtask)
        cur = self.claims.get(*k)
        if cur is not None and cur.state == ClaimState.DONE:
            return []
        who = self._acked(k, claim.epoch, claim.holders)
        counted = {w for w, c in self._acks.get(k, {}).get((claim.epoch, claim.holders), {}).items() if c}
        # a majority's acceptances, or liars + 1 robots that each say they counted one (one is honest)
        if not adopted and len(who) < self.p.done_quorum and len(counted - {self.rid}) <= self.p.liars:
            return []
        same = cur is not None and cur.epoch == claim.epoch and cur.holders == claim.holders
        done = replace(cur if same else claim, state=ClaimState.DONE, counted=True)  # type: ignore[arg-type]
        if self.refusal(done) is not None:
            return []
        # the event log's "done" and the subtask_done event are its finisher's own (the first holder's,
        # whose finish the acceptances counted here); the others only learn it
        out: list[Effect] = []
        if done.holders[:1] == (self.rid,):
            out += [Journal("done", *k, done.epoch, done.holders), Publish(Event(self.rid, EventType.SUBTASK_DONE, *k))]
        run = self.runs.get(k[0])
        was_active = run is not None and run.active
        out += self._apply(done, writer, now)
        out.append(Publish(done))  # "counted": with liars + 1 of these, a robot that missed acceptances believes
        rec = self.records.get(k[0])
        if was_active and run is not None and not run.active and rec is not None and writer != self.rid:
            out.append(Publish(rec))  # its end, for the tools, and a hint to robots that missed a finish
        return out + self._start_ready(now)

    @_changes
    def on_done_proposed(self, mid: str, sid: str, call: Call, now: float) -> list[Effect]:
        """This robot accepted another's confirmation of a finish (with ``liars`` > 0, only one its
        holder published).  It keeps the acceptance, so that a crash auction that reaches it learns
        of the finish and a finish a majority accepted is never redone, even if the finisher is cut
        off right after; with ``liars`` > 0 it also publishes it (a DONE claim on its own key), and
        every robot counts it."""
        if not call.holders or call.caller != call.holders[0] or not (1 <= call.epoch <= MAX_EPOCH):
            return []
        if any(h not in self.p.fleet for h in call.holders):
            return []
        cur = self.claims.get(mid, sid)
        if cur is None or cur.epoch != call.epoch or cur.state != ClaimState.HELD or cur.holders != call.holders:
            return []  # only the finish of the claim known here is remembered (bounded by the claim table)
        if self.p.liars and call.holders[0] not in self._acks.get((mid, sid), {}).get((call.epoch, call.holders), ()):
            return []  # its holder did not publish that finish (a caller in its name): nothing to accept
        self._accepted[(mid, sid)] = (call.epoch, call.holders)
        # the acceptance, on this robot's own key: a receiver counts it, no holder can forge it
        if not self.p.liars:
            return []  # an honest fleet (liars = 0): the finisher's confirmation round decides, as its answer says
        return [Publish(replace(cur, state=ClaimState.DONE)), *self._believe(cur, self.rid, now)]

    @_changes
    def majority_accepts(self, bids: Iterable[Bid]) -> bool:
        """The finish rule: a majority of the fleet (this robot included) accepted it."""
        return len({b.robot for b in bids if b.available and not b.veto} | {self.rid}) >= self.p.done_quorum

    def on_confirmed(self, token: int, bids: Iterable[Bid], now: float) -> list[Effect]:
        """The answers to a confirmation: a majority's acceptances declare the finish done, whatever
        any minority vetoes (one liar's veto must not block every finish)."""
        k = self._confirming.pop(token, None)
        if k is None or k not in self._finished:
            return []
        mid, sid = k
        epoch = self._finished[k]
        c = self.claims.get(mid, sid)
        if c is None or c.epoch != epoch or c.state != ClaimState.HELD or self.rid not in c.holders:
            del self._finished[k]  # it moved on meanwhile (the claim handler stopped us)
            return []
        bids = [b for b in bids if b.mission == mid and b.subtask == sid and b.robot in self.p.fleet]
        if not self.majority_accepts(bids):
            # a veto is no verdict: it names the newer claim its bidder knows, and this robot re-reads
            # the claims to check it (a newer claim stops the job and forgets the finish); a veto
            # naming nothing newer is an abstention.  The finish is retried from tick meanwhile.
            newer = sorted({b.robot for b in bids if b.veto and b.held_epoch >= epoch})
            if newer:
                self._note_asked(mid, now)
                return [self._say(LogLevel.INFO, "%s/%s finished but %s say(s) it moved on; re-reading its claims",
                                  mid, sid, ",".join(newer)), *self._catch_up(mid, now=now)]
            return []
        del self._finished[k]
        done = replace(c, state=ClaimState.DONE, counted=True)
        out: list[Effect] = [Journal("done", mid, sid, c.epoch, c.holders)]
        out += self._apply(done, self.rid, now)
        out += [Publish(done), Publish(Event(self.rid, EventType.SUBTASK_DONE, mid, sid))]
        return out

    @_changes
    def on_job_failed(self, mid: str, sid: str, device: str, now: float) -> list[Effect]:
        self.jobs.pop((mid, sid), None)
        self._helping = {h for h in self._helping if h[0] != (mid, sid)}
        out: list[Effect] = [Publish(Event(self.rid, EventType.SENSOR_FAILED, mid, sid, device))]
        return out + self._hand_over(mid, sid, CallReason.SENSOR_FAILED, now)

    @_changes
    def on_behaviour_missing(self, mid: str, sid: str, detail: str, now: float) -> list[Effect]:
        """The job could not start: this machine cannot load the sub-task's behaviour (its package is
        not installed here).  Say so, bid for none of that behaviour's sub-tasks again, hand this one over."""
        self.jobs.pop((mid, sid), None)
        self._helping.discard((mid, sid))
        out: list[Effect] = [Publish(Event(self.rid, EventType.ERROR, mid, sid, detail[:500]))]
        run = self.runs.get(mid)
        if run is not None:
            self.unrunnable.add(name_for(run.spec.mission, run.spec.mission.subtask(sid)))
            out += self.on_view(self.view, now)  # its fitness for them is 0 now: the others hear it
        return out + self._hand_over(mid, sid, CallReason.BEHAVIOUR_MISSING, now)

