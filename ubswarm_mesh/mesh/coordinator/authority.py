"""Authority: which claim is taken from whom, and applying it to the table."""

from __future__ import annotations

from collections.abc import Callable

from ...keys import SUPERVISOR_ID
from ...limits import (
    MAX_EPOCH,
    MAX_SUBTASKS,
    MAX_UNKNOWN_MISSIONS,
    UNKNOWN_CATCHUP_S,
)
from ...wire.messages import (
    Claim,
    ClaimState,
    Event,
    EventType,
    Outcome,
)
from ..claims import decision_refusal, supersedes
from ..effects import (
    CatchUp,
    Effect,
    Journal,
    LogLevel,
    Publish,
    Refusal,
    Refused,
    StopJob,
    StopWheels,
)
from .state import Phase, State, _Drop


class Authority(State):
    def on_claim(self, claim: Claim, writer: str, now: float, *, late: bool = False) -> list[Effect]:
        """A claim seen on the wire, written by ``writer`` (the key's writer segment).
        ``late``: a catch-up answer, relayed by ``writer`` from what it accepted.  A refused
        claim changes nothing and returns one :class:`Refused` (:meth:`refusal`,
        :meth:`authority` say why)."""
        cur = self.claims.get(claim.mission, claim.subtask)
        if cur is not None and writer in self.p.fleet and (claim is cur or claim == cur):
            run = self.runs.get(claim.mission)
            if run is not None and (run.active or claim.state == ClaimState.DONE):
                # a fleet robot's republication, or catch-up answer, of the claim held here (most
                # claims heard): it passed every check when it was applied, and the path below
                # would change nothing (a DONE held here takes no more acceptances); an answer
                # still counts for a dispute
                if late and self._disputes:
                    self._count_dispute(claim, writer)
                return []
        if supersedes(claim, self.claims.get(claim.mission, claim.subtask)):
            self.version += 1  # a claim that changes nothing here (a re-publication) leaves the answers be
        why = self.refusal(claim)
        mid = claim.mission
        if late and self._disputes:
            self._count_dispute(claim, writer)
        if writer == self.rid and why is None and (late or self._own_acceptance(claim)):
            # its own answer to its own catch-up, or its acceptance of a finish heard back: nothing new
            return []
        if why is None and claim.state == ClaimState.DONE and writer in self.p.fleet and writer != self.rid:
            # (Finishes) an acceptance, counted, never a verdict
            if mid in self.runs:
                return self.on_done(claim, writer, now)
            first = self.claims.get(mid, claim.subtask) is None
            if first and self.claims.count(mid) >= MAX_SUBTASKS:
                return [Refused(Refusal.FULL, f"{MAX_SUBTASKS} claims of unknown mission {mid} kept already")]
            return self._unknown_mission(mid, now) + self.on_done(claim, writer, now)
        why = why or self.authority(claim, writer, late=late)
        if (why is None and late and writer in self.p.fleet and writer != self.rid
                and supersedes(claim, self.claims.get(claim.mission, claim.subtask))
                and not self._relayed(claim, self.claims.get(claim.mission, claim.subtask), writer)):
            return []  # not yet relayed by enough robots: not believed, not refused (honest relayers come)
        if why is not None:
            k = (mid, claim.subtask)
            if why.reason == Refusal.LAGGING:
                self._lagging(claim.mission)  # this robot may have missed claims: re-read them
                if k in self.jobs and claim.state == ClaimState.HELD and not self._resyncing:
                    # what it missed may have given its own job away: stand still until re-read
                    return [why, *self._pause_to_reread(LogLevel.WARNING, "a newer claim of %s/%s it cannot check "
                                                        "(epoch %d)", mid, claim.subtask, claim.epoch)]
            elif (why.reason == Refusal.NOT_WRITER and not late and k in self.jobs and claim.state == ClaimState.HELD
                    and self.rid not in claim.holders and writer in self.p.fleet and not self._resyncing
                    and (claim.epoch, writer) not in self._doubted.get(k, ())):
                # a fleet robot's decision taking its own job that it cannot check here (a decider
                # that was the auctioneer on the majority's side a moment ago, say): stand still and
                # re-read; relayed by enough of the others it is taken, else work goes on.  Once per
                # epoch and writer: a liar's stream of such claims pauses it once each
                self._doubted.setdefault(k, set()).add((claim.epoch, writer))
                return [why, *self._pause_to_reread(LogLevel.INFO, "a claim of %s/%s over its own job it cannot "
                                                    "check (epoch %d, by %s)", mid, claim.subtask, claim.epoch, writer)]
            return [why]
        out: list[Effect] = []
        if mid not in self.runs and supersedes(claim, self.claims.get(mid, claim.subtask)):
            # claims before their spec (a late joiner, a restart): kept for a few missions only
            if self.claims.get(mid, claim.subtask) is None and self.claims.count(mid) >= MAX_SUBTASKS:
                return [Refused(Refusal.FULL, f"{MAX_SUBTASKS} claims of unknown mission {mid} kept already")]
            out += self._unknown_mission(mid, now)
        out += self._apply(claim, writer, now)
        return out + self._start_ready(now) if out else out

    def _pause_to_reread(self, level: LogLevel, fmt: str, *args: object) -> list[Effect]:
        """Stand still (wheels and jobs) until every running mission's claims are re-read."""
        self._resyncing = True
        self.version += 1
        return [self._say(level, fmt + "; pausing until the claims are re-read", *args),
                StopWheels("re-reading the claims"), CatchUp(records=self._running())]

    def _count_dispute(self, claim: Claim, writer: str) -> None:
        """A catch-up answer for a claim re-read because a holder it dropped came back: count its
        relayer as holding the claim that was replaced, or the new one."""
        d = self._disputes.get((claim.mission, claim.subtask))
        if d is not None and writer in self.p.fleet and writer != self.rid:
            old = d.drop.old
            d.answered.add(writer)
            # each answerer counts for what it relayed last: an answer sent before it took the new
            # claim, followed by the new claim, is no refusal
            if (claim.epoch, claim.state, claim.holders, claim.by) == (old.epoch, old.state, old.holders, old.by):
                d.held_old.add(writer)
                d.held_new.discard(writer)
            elif claim == d.drop.new:
                d.held_new.add(writer)
                d.held_old.discard(writer)

    def _settle_disputes(self, mission: str, now: float) -> list[Effect]:
        """After a re-read from a quorum: a claim that dropped a holder since come back is taken
        back when a quorum of the others still hold the claim it replaced.  They refused it, as
        they saw the holder back before the claim came (its decider decided just before it saw
        the return): no quorum ever holds it, while the holder works on under the old one.  Every
        robot that took it did so before it saw the holder back, so each re-reads on the return
        and takes it back too.  A quorum relaying the old claim has at most ``liars`` liars in
        it: more than half the honest robots refused the new one."""
        out: list[Effect] = []
        for k, dispute in list(self._disputes.items()):
            d = dispute.drop
            if self.claims.get(*k) != d.new:
                del self._disputes[k]  # it moved on meanwhile
                continue
            if (mission and k[0] != mission) or len(dispute.answered | {self.rid}) < self.p.quorum:
                continue  # a re-read that began before the return, or a quorum still to answer: the next one
            del self._disputes[k]
            if len(dispute.held_old) < self.p.quorum or len(dispute.held_new) > self.p.liars:
                # an answer older than the claim is no refusal of it: once others relay the new
                # claim it is spreading, and taking it back would split the fleet
                continue
            out.append(self._say(LogLevel.WARNING, "takes back epoch %d of %s/%s (%s): %s came back and %d of the "
                                 "others still hold epoch %d", d.new.epoch, *k, ",".join(d.new.holders),
                                 ",".join(sorted(d.dropped & self.live)), len(dispute.held_old), d.old.epoch))
            self.version += 1
            # applied afresh over nothing: the jobs, the watch and the record follow the old claim
            self.claims.discard(*k)
            out += self._apply(d.old, d.writer, now)
        return out + self._start_ready(now) if out else out

    def _own_acceptance(self, claim: Claim) -> bool:
        """Is ``claim`` a DONE this robot published as its acceptance (or its own finish's proposal)?"""
        if claim.state != ClaimState.DONE:
            return False
        k = (claim.mission, claim.subtask)
        f = (claim.epoch, claim.holders)
        return self._accepted.get(k) == f or (self._finished.get(k) == claim.epoch and claim.holders[:1] == (self.rid,))

    def _unknown_mission(self, mid: str, now: float) -> list[Effect]:
        """Keep ``mid`` among the few missions known by their claims only (the oldest leaves), and
        ask for its spec and record now and then."""
        if mid not in self._unknown and len(self._unknown) >= MAX_UNKNOWN_MISSIONS:
            oldest, _ = self._unknown.popitem(last=False)
            self._drop_mission(oldest)
            self.evicted["unknown_missions"] += 1
        self._unknown[mid] = None
        self._unknown.move_to_end(mid)
        if now - self._last_unknown_catchup >= UNKNOWN_CATCHUP_S:
            self._last_unknown_catchup = now
            self._note_asked(mid, now)
            return self._catch_up(mid, now=now)
        return []

    def refusal(self, claim: Claim) -> Refused | None:
        """Why a claim is refused whoever wrote it (None when its shape is fine).  Pure.
        (Asked of every claim heard: the common case, a fine claim, takes set tests only.)"""
        holders, fleet = claim.holders, self.p.fleet
        if not fleet.issuperset(holders):
            strangers = [h for h in holders if h not in fleet]
            return Refused(Refusal.STRANGER, f"claim names robot(s) not in the fleet: {', '.join(strangers)}")
        if claim.epoch < 1 or claim.epoch > MAX_EPOCH:
            return Refused(Refusal.MALFORMED, f"claim epoch {claim.epoch} is outside 1..2^53")
        if not holders and claim.state != ClaimState.RELEASED:
            return Refused(Refusal.MALFORMED, f"a {claim.state.value} claim names no holder")
        if len(holders) > 1 and len(set(holders)) != len(holders):
            return Refused(Refusal.MALFORMED, "a claim names a holder twice")
        run = self.runs.get(claim.mission)
        if run is not None:
            pool = run.pool(claim.subtask, fleet)
            if pool is None:
                return Refused(Refusal.MALFORMED, f"mission {claim.mission} has no sub-task {claim.subtask}")
            if not pool.issuperset(holders):
                outside = [h for h in holders if h not in pool]
                return Refused(Refusal.NOT_ALLOWED, f"{', '.join(outside)} may not take {claim.mission}/{claim.subtask}")
            if not run.active and claim.state != ClaimState.DONE:
                return Refused(Refusal.ENDED, f"mission {claim.mission} has ended")
        return None

    def _lagging(self, mid: str) -> None:
        """A fleet robot's claim could not be checked against the history known here: this robot
        may have missed claims; re-read that mission's (known missions only: a stranger's
        flood must not turn into catch-ups)."""
        if mid in self.runs:
            self._unverified.add(mid)
        else:  # a mission unknown here (a restart that missed its spec and record): one slot, rate-limited
            self._lag_unknown = mid
        self.version += 1  # a re-read is due at the next tick (a host ticks on a change or at a deadline)

    def authority(self, claim: Claim, writer: str, *, late: bool = False) -> Refused | None:
        """Why ``writer`` may not make this claim now (None when it may).  Pure but for counting the
        relayers of catch-up answers (:meth:`_relayed`).  A refusal for
        a history this robot may have missed (:attr:`Refusal.LAGGING`) makes :meth:`on_claim`
        re-read it.

        A claim is taken from its current holder releasing it, or from its decider (a holder or
        the auctioneer) when the holders follow from the round's bids it carries
        (:func:`.claims.decision_refusal`), the epoch advancing by exactly one; in a centralized mission also from the supervisor.  "Done" is never taken
        here: a DONE claim is its writer's acceptance (:meth:`on_done`).  A claim
        that changes nothing (a republication, an older one) is always taken.  A catch-up
        answer (``late``) is relayed by a fleet robot: checked as if its decider wrote it, or
        taken once enough fleet robots relayed it (:meth:`_relayed`).
        """
        mid, sid = claim.mission, claim.subtask
        cur = self.claims.get(mid, sid)
        run = self.runs.get(mid)
        e = cur.epoch if cur is not None else 0
        if writer == SUPERVISOR_ID:
            if run is None:
                # its spec has not come yet (the supervisor planned before it reached this robot):
                # refused for now, and the mission re-read, not dropped for good
                return Refused(Refusal.LAGGING, f"a supervisor's claim of {mid}, a mission not known here yet")
            if not run.centralized or not run.active:
                return Refused(Refusal.SUPERVISOR, "claims come from the supervisor only in a centralized mission")
            if claim.state == ClaimState.DONE:
                return Refused(Refusal.SUPERVISOR, "the supervisor does not declare work done")
            if claim != cur and claim.epoch != e + 1:
                return Refused(Refusal.SUPERVISOR, f"the supervisor's claim has epoch {claim.epoch}; {e + 1} was due")
            return None
        if writer not in self.p.fleet:
            return Refused(Refusal.STRANGER, f"claim written by {writer}, not a robot of the fleet")
        if not supersedes(claim, cur):
            return None  # changes nothing here
        if writer == self.rid:
            return Refused(Refusal.NOT_WRITER, f"a claim in this robot's own name ({self.rid}) that it did not make")
        if late:
            return None  # checked by on_claim (:meth:`_relayed`)
        if claim.state == ClaimState.DONE:
            return Refused(Refusal.NOT_WRITER, f"done of {mid}/{sid} written by {writer}: a DONE counts only as its "
                           "writer's acceptance, with a majority's (on_done)")
        if claim.epoch > e + 1:
            return Refused(Refusal.LAGGING, f"claim of {mid}/{sid} jumps from epoch {e} to {claim.epoch}; epochs advance by one")
        # the next epoch, or the same one decided differently (two auctioneers raced; the total
        # order settles it): a holder's release, or a decision that follows from its round's bids
        vouched = self.vouched_gone(claim)
        why = decision_refusal(claim, cur, writer, auctioneer=self.may_auction(writer) or bool(vouched),
                               departed=self.departed((mid, sid), tie=claim.epoch == e) | vouched,
                               bound=self._bound_of(mid, sid))
        return None if why is None else Refused(Refusal.NOT_WRITER, f"claim of {mid}/{sid} at epoch {claim.epoch}: {why}")

    def departed(self, k: tuple[str, str], *, tie: bool = False) -> frozenset[str]:
        """The fleet robots whose work of ``k`` another may take over, as this robot sees them: gone
        from the mesh, suspects, and itself once it overran ``k`` by its own clock.  Pure.

        ``tie``: for a decision at the epoch of the claim held here (two deciders raced), suspects
        do not count: a suspect's work is taken by an overrun auction at a new epoch, which its
        bidders check on their own clocks; a tie-break would take it on this robot's watch alone
        while the holder, whose watch has not fired, refuses it and works on.

        Gone counts only while this robot has a quorum and has re-read the claims since: cut off,
        or just back, it has seen everyone leave and not yet everyone return, so it cannot vouch
        that a holder is gone (a claim taking over then is taken only as relayed, or later)."""
        me = {self.rid} if k in self._overran else set()
        gone = self.p.fleet - self.live - {self.rid} if self.has_quorum() and not self.paused else set()
        return frozenset(gone | me) if tie else frozenset(gone | self.suspects | me)

    def _bound_of(self, mid: str, sid: str) -> Callable[[str], float] | None:
        """What each robot's fleet entry makes possible for ``mid/sid`` (None: mission unknown here)."""
        run = self.runs.get(mid)
        if run is None:
            return None
        m = run.spec.mission
        return lambda rid: self.p.bound(rid, m, sid)

    def _relayed(self, claim: Claim, cur: Claim | None, writer: str) -> bool:
        """May a catch-up answer relayed by fleet robot ``writer`` be taken?  It is checked like any
        claim, as if its decider (``claim.by``) wrote it; one this robot cannot check (it missed
        epochs) is taken once ``liars + 1`` fleet robots relayed that same claim."""
        if claim.epoch <= (cur.epoch if cur else 0) + 1 and claim.by in self.p.fleet and claim.by != self.rid:
            vouched = self.vouched_gone(claim)
            if decision_refusal(claim, cur, claim.by, auctioneer=self.may_auction(claim.by) or bool(vouched),
                                departed=self.departed((claim.mission, claim.subtask),
                                                       tie=cur is not None and claim.epoch == cur.epoch) | vouched,
                                bound=self._bound_of(claim.mission, claim.subtask)) is None:
                return True
        return self._witness(("claim", claim), writer)

    def _witness(self, what: object, writer: str) -> bool:
        """Count ``writer`` as a relayer of ``what``: True once liars + 1 fleet robots relayed it."""
        seen = self._witnessed.get(what)
        if seen is None:
            while len(self._witnessed) >= MAX_UNKNOWN_MISSIONS * MAX_SUBTASKS:
                self._witnessed.popitem(last=False)
                self.evicted["relayed"] += 1
            seen = self._witnessed[what] = set()
        seen.add(writer)
        if len(seen) > self.p.liars:
            del self._witnessed[what]
            return True
        return False

    def _apply(self, claim: Claim, writer: str, now: float) -> list[Effect]:
        old = self.claims.get(claim.mission, claim.subtask)
        if not self.claims.apply(claim):
            return []
        k = (claim.mission, claim.subtask)
        before = self.writers.get(k, "")
        self.writers[k] = writer
        self._disputes.pop(k, None)  # settled: the claim moved on
        gone = (frozenset(old.holders) - set(claim.holders) - {claim.by}
                if old is not None and old.state == claim.state == ClaimState.HELD else frozenset())
        if gone:
            self._dropped[k] = _Drop(claim, old, before, gone)  # type: ignore[arg-type]
        else:
            self._dropped.pop(k, None)
        if claim.state == ClaimState.HELD and claim.holders:
            since = self._held_since.get(k)
            if since is None or since[1] != claim.holders[0]:
                self._held_since[k] = (claim.epoch, claim.holders[0], now)  # the overrun watch starts
            elif since[0] != claim.epoch:
                # the same first holder at a new epoch keeps its watch: an auctioneer that re-awards
                # a hog its own sub-task again and again must not reset the hog's overrun
                self._held_since[k] = (claim.epoch, since[1], since[2])
        else:
            self._held_since.pop(k, None)
            run = self.runs.get(claim.mission)
            first = claim.holders[0] if claim.holders else ""
            if claim.state == ClaimState.DONE and self._suspect_of.get(first) == k:
                # the suspect's finish of what it overran was accepted by a majority: it was slow
                # (a partition held its finish back), not sitting on work
                del self._suspect_of[first]
                self._suspected_at.pop(first, None)
                self.version += 1
            if claim.state == ClaimState.DONE and first == self.rid:
                self._overran.discard(k)  # as the others forget it (above)
            if claim.state == ClaimState.DONE and run is not None:
                # what waited for this finish, or for its finisher to be free, may be its holder's turn now
                for st in run.spec.mission.subtasks:
                    w = self._held_since.get((claim.mission, st.id))
                    if w is not None and (claim.subtask in st.after or w[1] in claim.holders):
                        self._held_since[(claim.mission, st.id)] = (w[0], w[1], now)
        v = self._vouched.get(k)
        if v is not None and claim.epoch > v[0]:
            del self._vouched[k]  # the claim moved on from the epoch that answer was about
        acc = self._accepted.get(k)
        if acc is not None and (claim.state == ClaimState.DONE or claim.epoch > acc[0]
                                or (claim.epoch == acc[0] and claim.holders[:1] != acc[1][:1])):
            del self._accepted[k]  # the finish accepted here lost to a newer claim (or the tie-break)
        run = self.runs.get(claim.mission)
        out: list[Effect] = []
        mine_before = old is not None and old.state == ClaimState.HELD and self.rid in old.holders
        mine_now = claim.state == ClaimState.HELD and self.rid in claim.holders
        if mine_now and not (mine_before and old is not None and old.epoch == claim.epoch):
            out.append(Journal("claim", claim.mission, claim.subtask, claim.epoch, claim.holders))
        if not mine_now or self._finished.get(k, claim.epoch) != claim.epoch:
            self._finished.pop(k, None)
        if k in self.jobs and not mine_now:
            del self.jobs[k]
            self._doubted.pop(k, None)
            out.append(StopJob(*k, "done" if claim.state == ClaimState.DONE else "lost"))
        if k in self.jobs and mine_now:
            self.jobs[k] = claim.epoch  # same job, more co-holders (help)
        if mine_before and not mine_now and claim.state != ClaimState.DONE and old is not None:
            if self.rid not in claim.holders and claim.epoch > old.epoch:
                out.append(Journal("lost", claim.mission, claim.subtask, old.epoch, old.holders))
                if writer != self.rid:
                    out.append(self._say(LogLevel.WARNING, "lost its claim on %s/%s (epoch %d -> %d, now %s)", *k,
                                         old.epoch, claim.epoch, ",".join(claim.holders) or "nobody"))
                    out.append(Publish(Event(self.rid, EventType.LOST_CLAIM, *k, f"epoch {claim.epoch}")))
        if run is not None:
            if run.phase == Phase.PLANNING:
                run.phase = Phase.RUNNING
            run.orphan_since.pop(claim.subtask, None)
            if run.record is not None:
                run.record.on_claim(now, claim, writer, self.claims.mission(claim.mission))
            if run.active and claim.state == ClaimState.DONE:
                done = self.claims.done(claim.mission)
                if all(s in done for s in run.spec.mission.ids):
                    out += self._end(claim.mission, Outcome.COMPLETE, now)
                    if writer == self.rid:
                        out.append(Publish(self.records[claim.mission]))
        return out

