"""Finishes: a job's end, its confirmation by a majority, failures."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace

from ...limits import (
    MAX_EPOCH,
)
from ...wire.messages import (
    Bid,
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
)
from .state import State, _changes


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
        return [Confirm(self._token, k[0], k[1], call, expected, m.gains.t_out)]

    @_changes
    def on_done_proposed(self, mid: str, sid: str, call: Call, now: float) -> list[Effect]:
        """This robot accepted another's confirmation of a finish.  It keeps the acceptance
        (not a claim): a later crash auction that reaches it learns of the finish, so a finish
        that a majority accepted is never redone, even if the finisher is cut off right after."""
        if not call.holders or call.caller != call.holders[0] or not (1 <= call.epoch <= MAX_EPOCH):
            return []
        if any(h not in self.p.fleet for h in call.holders):
            return []
        cur = self.claims.get(mid, sid)
        if cur is None or cur.epoch != call.epoch or cur.state != ClaimState.HELD or cur.holders != call.holders:
            return []  # only the finish of the claim known here is remembered (bounded by the claim table)
        self._accepted[(mid, sid)] = (call.epoch, call.holders)
        return []

    @_changes
    def majority_accepts(self, bids: Iterable[Bid]) -> bool:
        """The finish rule: a majority of the fleet (this robot included) accepted it."""
        return len({b.robot for b in bids if b.available} | {self.rid}) >= self.p.quorum

    def on_confirmed(self, token: int, bids: Iterable[Bid], now: float) -> list[Effect]:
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
        if any(b.veto for b in bids):
            del self._finished[k]
            return [self._say(LogLevel.WARNING, "%s/%s finished but the others say it moved on; not declaring it done", mid, sid)]
        if not self.majority_accepts(bids):
            return []  # too few accepted: retried from tick while quorum allows
        del self._finished[k]
        done = replace(c, state=ClaimState.DONE)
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

