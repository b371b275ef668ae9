"""Membership and quorum: who is live, who is the auctioneer, whether this robot may decide."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace

from ...limits import MAX_SILENT_DOUBLINGS, SILENT_FORGET_BOUNDS
from ...wire.messages import (
    Event,
    EventType,
    Mode,
)
from ..claims import auctioneer
from ..effects import (
    CatchUp,
    Effect,
    Journal,
    LogLevel,
    Publish,
    StopWheels,
)
from .state import State, _changes, _Dispute


class Membership(State):
    def has_quorum(self) -> bool:
        return not self.cut_off and len(self.live & self.p.fleet) >= self.p.quorum

    def can_decide(self, now: float) -> bool:
        """May this robot start an auction or a plan now?"""
        return self.has_quorum() and not self._resyncing

    @property
    def paused(self) -> bool:
        """Jobs stand still: no quorum, or quorum just regained and the claims not yet re-read."""
        return self._unfresh_since is not None or self._resyncing

    @_changes
    def on_caught_up(self, now: float, mission: str = "", answered: frozenset[str] | None = None,
                     *, everyone: bool = True) -> list[Effect]:
        """The host handed over everything a CatchUp (of ``mission``, or of all) fetched: work may go
        on, once claims came back from a quorum (``answered``: the robots that relayed claims; None:
        not counted).  A re-read that only a minority answered (a partition, silent so far, came
        between) says nothing of what the majority decided meanwhile: it is tried again.  One that
        asked a few robots alone (``everyone`` false: the robots there for the first time) brought
        their news and proves nothing: a re-read of everyone in flight still decides."""
        if not everyone:
            return []
        self._catching_up.pop(mission, None)
        n = self.p.quorum if answered is None else len((answered & self.p.fleet) | {self.rid})
        if n < self.p.quorum and self._resyncing and any(self.claims.count(m) for m in self._running()):
            self._reread_all = True
            if self._resync_at is None:
                self._resync_at = now + self.p.resync_s
            return [self._say(LogLevel.INFO, "claims re-read from %d of %d needed; re-reading again", n, self.p.quorum)]
        out = self._settle_disputes(mission, now) if n >= self.p.quorum else []
        if self._resyncing:
            self._resyncing = False
            out.append(self._say(LogLevel.INFO, "claims re-read; resuming"))
        return out

    def _catch_up(self, mission: str = "", records: tuple[str, ...] | None = None, *, now: float) -> list[Effect]:
        """One CatchUp of ``mission`` at a time (a flood of claims that ask for re-reads must not
        queue gets ahead of the calls for bids); re-reads of all are never held back."""
        if mission:
            if now - self._catching_up.get(mission, -math.inf) < self.p.request_expiry_s:
                return []
            self._catching_up[mission] = now
        return [CatchUp(mission, records)]

    def _unsuspected(self) -> frozenset[str]:
        """The live fleet robots no suspect here."""
        return (self.live & self.p.fleet) - self.suspects

    def auctioneer(self) -> str | None:
        """The smallest live fleet id that is not a suspect here (a suspect runs no auction)."""
        return auctioneer(self._unsuspected())

    def is_auctioneer(self) -> bool:
        return self.auctioneer() == self.rid

    def may_auction(self, rid: str) -> bool:
        """Could ``rid`` be the auctioneer as this robot sees the fleet (no smaller fleet robot live
        that is not a suspect here)?  A suspect here never is: its decisions are not taken.  A
        robot that saw itself overrun its own work counts itself out here (the others whose watch
        fired take the next robot for the auctioneer, and it takes that one's decisions), though
        it still runs auctions when it takes itself for the auctioneer: if the others' watches
        did not fire, they expect its calls, and if they did, their vetoes outweigh its one."""
        if rid not in self.p.fleet or rid in self.suspects:
            return False
        ranked = self._unsuspected() - ({self.rid} if self._overran else set())
        return auctioneer(ranked | {rid}) == rid

    @_changes
    def start(self, now: float) -> list[Effect]:
        """A process starts (perhaps a restart): it works on nothing until its claims are re-read
        from a quorum.  A holder killed and taken over would otherwise work on under its old claim
        as soon as one robot that missed the take-over relays it."""
        self._last_republish = now
        self._resyncing = True
        return [Publish(Event(self.rid, EventType.JOINED)), CatchUp()]

    @_changes
    def on_join(self, rid: str, now: float) -> list[Effect]:
        """``rid``'s liveliness token appeared: live at once (its status has ``silent_s`` to come)."""
        if rid not in self.p.fleet or rid == self.rid:
            return []
        self.tokens.add(rid)
        self._token_at[rid] = now
        out = self._came(rid, now)
        if self.p.silent_s > 0:  # its deadline (the watch may have had none: no token yet); the others' stand
            self._live_due = min(self._live_due, self._silent_at(rid, now) - 1e-6)
        return out

    def _came(self, rid: str, now: float) -> list[Effect]:
        out: list[Effect] = []
        if rid not in self.live:
            self.live.add(rid)
            out.append(Journal("alive", holders=(rid,)))
            left = self.left.get(rid, (math.inf, False))[0]
            for k, (e, first, _since) in list(self._held_since.items()):
                if (first == rid and (k, rid) not in self._rewatched and self._unfresh_since is None
                        and self._quorum_since <= left):
                    # back from a departure the majority saw (this robot kept its quorum: a restart
                    # begins its work again, a cut-off holder paused): its overrun watch starts
                    # again, once per sub-task, so a holder that comes and goes cannot keep its
                    # watch from ever firing.  A robot that was cut off itself restarts nothing:
                    # the holder may have worked on with the majority, whose watches ran on
                    self._rewatched.add((k, rid))
                    self._held_since[k] = (e, first, now)
            back = sorted(k for k, d in self._dropped.items()
                          if rid in d.dropped and k not in self._disputes and self.claims.get(*k) == d.new
                          and (r := self.runs.get(k[0])) is not None and r.active)
            for k in back:
                # its work was given away while it was gone here: did a quorum take that decision?
                self._disputes[k] = _Dispute(self._dropped[k])
            if back:
                out += (self._pause_to_reread(LogLevel.INFO, "%s is back, whose work of %s was given away",
                                              rid, ", ".join(f"{m}/{s}" for m, s in back))
                        if not self._resyncing else [CatchUp(records=self._running())])
        if self.cut_off:
            self.cut_off = False
            self._reread_all = True
            out.append(self._say(LogLevel.WARNING, "reconnected after being cut off; re-reading the claims"))
        if rid in self.left:
            # back (a heal, a thaw, a restart): the robots here all along may have parted ways too
            # meanwhile (a claim refused live is taken from a re-read), so everyone is asked
            self._reread_all = True
        else:
            # here for the first time: what it knows and this robot may not, it learnt elsewhere
            # (before it reached this robot); it read the rest from the others at its start
            self._came_since.add(rid)
        if self._resync_at is None:
            self._resync_at = now + self.p.resync_s
        return out

    def on_heard(self, rid: str, at: float) -> None:
        """The host heard a message from ``rid`` at ``at`` (its status, a claim it wrote): what
        tells a closed link (a dead process) from a silent cut when its token goes.  Changes
        nothing anyone reads, so it bumps no version and returns no effects."""
        if rid in self.p.fleet and at > self.heard.get(rid, -math.inf):
            self.heard[rid] = at
            if rid not in self.live:
                self._live_due = -math.inf  # it may be live again

    def on_heard_from(self, table: Mapping[str, float]) -> None:
        """:meth:`on_heard` for each robot of ``table`` (robot -> when last heard), which other
        threads write meanwhile; an unchanged entry (most, at each tick) costs one lookup."""
        heard = self.heard
        for rid, at in list(table.items()):
            if at > heard.get(rid, -math.inf):
                self.on_heard(rid, at)

    def closed(self, rid: str, now: float) -> bool:
        """Would ``rid``'s token going now mean its links closed (not a silent cut)?  A silent
        cut is noticed only once nothing came for a lease, so a message heard less than
        ``closed_s`` (below the lease) ago means the link was closed, not timed out."""
        return self.p.closed_s > 0 and now - self.heard.get(rid, -math.inf) < self.p.closed_s

    @_changes
    def on_leave(self, rid: str, now: float) -> list[Effect]:
        """``rid``'s liveliness token went (Zenoh says so once no session holds a copy of it)."""
        if rid == self.rid:
            return []
        self.tokens.discard(rid)
        self._token_at.pop(rid, None)
        self._ghosted.discard(rid)
        if rid not in self.live:
            return []  # already gone here: its status fell silent first
        closed = self.closed(rid, now)
        return self._went(rid, now, closed, "(its links closed)" if closed else "(silent)")

    def _went(self, rid: str, now: float, closed: bool, why: str) -> list[Effect]:
        self.live.discard(rid)
        self.left[rid] = (now, closed)
        out: list[Effect] = [Journal("declared_dead", holders=(rid,)), self._say(LogLevel.INFO, "%s left %s", rid, why)]
        if len(self.live) == 1 and len(self.p.fleet) > 1:
            # every peer vanished at once: far likelier that we were cut off
            self.cut_off = True
            out.append(self._say(LogLevel.WARNING, "every peer vanished; assuming this robot was cut off"))
        return out + self._pause_if_no_quorum(now)

    def _last_sign(self, rid: str) -> float:
        """When ``rid`` last gave a sign of life here: its last status heard, or its token appearing."""
        return max(self.heard.get(rid, -math.inf), self._token_at.get(rid, -math.inf))

    def _extra_silent_s(self, rid: str, now: float) -> float:
        """How much longer than ``silent_s`` ``rid`` may stay unheard before it is counted silent:
        after k false silences in a row (counted silent, then heard again) its bound is 2**k times
        ``silent_s`` (k at most MAX_SILENT_DOUBLINGS), until none came for SILENT_FORGET_BOUNDS
        plain bounds.  Each false silence was a return, and a return makes every robot re-read
        the claims from everyone: at 200 robots on two cores such bursts delayed statuses past the
        bound, and returns bred returns (12,035 silent departures in 10 s of a bench run, of robots
        whose gateways kept working).  Only liveness waits longer:
        a silent robot keeps its work a little longer, and one that is frozen does none (its own
        stall stops its jobs); a cut or a crash is seen by its token, not by this bound."""
        k, at = self._false_silences.get(rid, (0, -math.inf))
        if not k or now - at >= self._forget_s:
            return 0.0
        return (2 ** min(k, MAX_SILENT_DOUBLINGS) - 1) * self.p.silent_s

    @property
    def _forget_s(self) -> float:
        """How long after its last false silence a robot's bound is the plain one again."""
        return SILENT_FORGET_BOUNDS * self.p.silent_s

    def _silent_at(self, rid: str, now: float) -> float:
        """When ``rid``, unheard from now on, is counted silent: its bound after its last sign of life
        or after this robot's own last freeze, whichever is later (the others' silence across a
        freeze of its own is its own)."""
        return max(self._last_sign(rid), self._awake_since) + self.p.silent_s + self._extra_silent_s(rid, now)

    def check_live(self, now: float) -> list[Effect]:
        """Liveness is token *and* status (docs/design.md "Liveness: token and status"): a robot
        whose token exists but whose status was not heard for ``silent_s`` is no longer live (it
        left silent: a frozen or cut robot before its lease ends, or a dead one whose token a
        stranger copies, as Zenoh undeclares a token only when no session holds it); heard again,
        it is live again.  A token still there ``ghost_s`` after its robot's last sign of life is
        reported as a second copy of it, once per copy (``ghosts``).  Called by ``tick``.

        Its loop over every token runs only when it may find something (``_live_due``, kept by
        :meth:`_live_watch`): at 200 robots, each a proxy ticking often, that loop was the bulk of an
        idle swarm's work."""
        if self.p.silent_s <= 0:
            return []
        if self.p.stall_s and self._last_tick is not None and now - self._last_tick > self.p.stall_s:
            self._awake_since = now  # frozen itself: the others' silence across its freeze is its own
        if now < self._live_due and not (self._ghosted & self.live):
            return []
        out: list[Effect] = []
        for rid in sorted(self.tokens):
            quiet = now - self._last_sign(rid)
            extra = self._extra_silent_s(rid, now)
            if quiet <= self.p.silent_s + extra:  # heard within its bound
                self._ghosted.discard(rid)
                if rid not in self.live:
                    k = self._false_silences.get(rid, (0, now))[0] if extra else 0
                    self._false_silences[rid] = (k + 1, now)  # counted silent, yet it was there
                    out += self._came(rid, now)
                continue
            if rid in self.live:
                if now <= self._silent_at(rid, now):
                    continue  # unheard across a freeze of this robot's own: not yet its silence
                out += self._went(rid, now, False, f"(silent): its token stays, but no status came for {quiet:.1f} s")
            # a copy is told by the same extended bound: a robot whose statuses come that late is slow, not copied
            if self.p.ghost_s and now - max(self._last_sign(rid), self._awake_since) > self.p.ghost_s + extra \
                    and rid not in self._ghosted:
                self._ghosted.add(rid)
                self.ghosts[rid] += 1
                detail = (f"two tokens for {rid}: its token outlived its last status by {quiet:.1f} s, longer than "
                          f"any process keeps its own; another session holds a copy (or {rid}'s program hangs "
                          "with its session up); it is not counted live")
                out += [self._say(LogLevel.WARNING, "%s", detail), Publish(Event(self.rid, EventType.ERROR, detail=detail))]
        for rid in [r for r, (_, at) in self._false_silences.items() if now - at >= self._forget_s]:
            del self._false_silences[rid]  # its bound is the plain one again (and the watch needs no wake for it)
        self._live_due = self._live_watch()
        if out:
            self.version += 1
        return out

    def live_deadline(self, now: float) -> float | None:
        """When :meth:`check_live` has something to do next (for ``next_deadline``): the watch's
        time, just past its margin; just after ``now`` when a check is due (a sign of life reset
        the watch, or its time passed untried); None when no token is watched.  O(1): the watch is kept by
        :meth:`check_live` and :meth:`on_join`, so an idle proxy of 200 robots does not scan them
        all at each of its ticks."""
        if self.p.silent_s <= 0 or self._live_due == math.inf:
            return None
        # the watch keeps its time less 1e-6; "at once" is the next float after now, which next_deadline
        # keeps (now + 1e-9 is now itself on a clock of epoch seconds)
        return max(math.nextafter(now, math.inf), self._live_due + 1e-6 + 1e-9)

    def _live_watch(self) -> float:
        """Until when :meth:`check_live`, just run, finds nothing: before the first live robot could
        fall silent or a silent one be found a copy, less a margin for the rounding of its
        comparisons.  Later signs of life only move those times on, and a later freeze of this
        robot (``_awake_since``) moves copies on too.  What can change the answer sooner moves
        it: a token that appears brings it down to that robot's deadline (:meth:`on_join`; with no
        token yet there was no time at all), and a status of a robot not live resets it
        (:meth:`on_heard`); a live robot still marked a copy runs the loop too (it clears that
        mark)."""
        due = math.inf
        for rid in self.tokens:
            last = self._last_sign(rid)
            at = self._false_silences.get(rid, (0, -math.inf))[1]
            extra = self._extra_silent_s(rid, at)  # as it stands until its forget time
            if rid in self.live:
                due = min(due, max(last, self._awake_since) + self.p.silent_s + extra)
            elif self.p.ghost_s and rid not in self._ghosted:
                due = min(due, max(last, self._awake_since) + self.p.ghost_s + extra)
            if extra:
                due = min(due, at + self._forget_s)  # its bound shrinks back then
        return due - 1e-6

    def _pause_if_no_quorum(self, now: float) -> list[Effect]:
        """Quorum just went (a token or a transport lost): the jobs stand still from this call on,
        not from the next tick (a close is seen by both ends at once, and the other end may
        re-auction after a pause time only); they are abandoned ``fence_s`` later."""
        if self._unfresh_since is not None or self.has_quorum():
            return []
        self._unfresh_since = now
        if not self.jobs:
            return [self._say(LogLevel.WARNING, "no quorum (%d of %d needed); it takes no work until it is back",
                              self.p.quorum, len(self.p.fleet))]
        self._was_paused = True
        return [self._say(LogLevel.WARNING, "no quorum (%d of %d needed); pausing its work",
                          self.p.quorum, len(self.p.fleet)), StopWheels("no quorum")]

    @_changes
    def on_transport(self, isolated: bool, now: float, local: frozenset[str] = frozenset()) -> list[Effect]:
        """This robot's session lost (or regained) every link to other processes.  ``local``:
        the robots sharing the session (a gateway); when they are a majority themselves,
        losing the others cuts off the others, not them."""
        mine = (local | {self.rid}) & self.p.fleet
        if isolated and not self.cut_off and len(mine) < self.p.quorum:
            self.cut_off = True
            return [self._say(LogLevel.WARNING, "lost every connection; taking no one's work until reconnected"),
                    *self._pause_if_no_quorum(now)]
        if not isolated and self.cut_off:
            self.cut_off = False
            self._reread_all = True
            if self._resync_at is None:
                self._resync_at = now + self.p.resync_s
        return []

    @_changes
    def supervisor_left(self, now: float) -> list[Effect]:
        out: list[Effect] = []
        for run in self.runs.values():
            if run.centralized and run.active:
                out.append(self._say(LogLevel.WARNING, "supervisor gone; mission %s goes on decentralized", run.spec.mission.id))
                run.spec = replace(run.spec, mode=Mode.DECENTRALIZED)
        return out

