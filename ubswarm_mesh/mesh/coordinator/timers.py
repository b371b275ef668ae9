"""Timers: quorum and fencing, the initial plan, orphans, retries, jobs, republishing."""

from __future__ import annotations

import math

from ... import ruta
from ...kb.model import SubTask
from ...limits import (
    MAX_ASKED_ALONE,
    OVERRUN_FACTOR,
    UNKNOWN_CATCHUP_S,
)
from ...wire.messages import (
    Claim,
    ClaimState,
    Event,
    EventType,
)
from ..behaviours import name_for
from ..effects import (
    Call,
    CallReason,
    CatchUp,
    Effect,
    Gather,
    LogLevel,
    Publish,
    StartJob,
    StopJob,
    StopWheels,
)
from .state import Phase, State, _Run


class Timers(State):
    def tick(self, now: float) -> list[Effect]:
        """Timers: liveness, quorum and fencing, the initial plan, orphans, retries, jobs, republishing."""
        out: list[Effect] = self.check_live(now)
        for token, at in list(self._asked_at.items()):
            if token not in self._inflight and token not in self._confirming:
                del self._asked_at[token]
            elif now - at > self.p.request_expiry_s + 4 * max((r.spec.mission.gains.t_out for r in self.runs.values()), default=0.0):
                # its answer never came back (a host that lost it): forget it so it can be asked again
                del self._asked_at[token]
                self.version += 1
                a = self._inflight.pop(token, None)
                if a is not None and a.own:
                    self._handing_over.add((a.mission, a.subtask))
                self._confirming.pop(token, None)
        if (self.p.stall_s and self._last_tick is not None
                and now - self._last_tick >= self.p.orphan_wait_s - self.p.stall_s):
            out += self._forfeit_after_freeze(now, now - self._last_tick)
        if (self.p.stall_s and self.jobs and self._last_tick is not None and not self.paused
                and now - self._last_tick > self.p.stall_s):
            # not ticked for longer than stall_s with jobs running (a frozen process): the others
            # may have declared this robot dead and re-auctioned its work; re-read before moving
            self._resyncing = True
            self.version += 1
            out += [self._say(LogLevel.WARNING, "not ticked for %.2f s; re-reading the claims before working",
                              now - self._last_tick), CatchUp(records=self._running())]
        for k in [k for k, v in self._vouched.items() if now >= v[3]]:
            del self._vouched[k]  # an outcome it vouched for did not come in time: answer again
            self.version += 1
        # every tick counts, jobs or not: a claim queued while the process was frozen starts its job
        # in the drain just before this tick, and that job must not move before the re-read either
        self._last_tick = now
        fresh = self.has_quorum()
        if fresh and self._unfresh_since is not None:
            # quorum is back: what happened meanwhile is unknown here until the claims are re-read
            # the overrun watches of holders cut off with it restart (they were paused as it was);
            # those of holders it lost meanwhile run on (they may have worked with the majority,
            # whose watches ran on)
            lost = self._unfresh_since
            self._held_since = {k: (e, first, now if first in self.live and self.left.get(first, (-math.inf, False))[0] < lost else since)
                                for k, (e, first, since) in self._held_since.items()}
            self._unfresh_since = None
            self._quorum_since = now
            self._resyncing = True
            self.version += 1
            out.append(CatchUp(records=self._running()))
        if fresh:
            fresh = not self._resyncing
        elif self._unfresh_since is None:
            self._unfresh_since = now
            self.version += 1
            out.append(self._say(LogLevel.WARNING, "no quorum (%d of %d needed); %s", self.p.quorum,
                                 len(self.p.fleet), "pausing its work" if self.jobs else "it takes no work until it is back"))
        elif self.jobs and now - self._unfresh_since >= self.p.fence_s:
            for k in list(self.jobs):
                out.append(StopJob(*k, "fenced"))
            self.jobs.clear()
        paused = self.paused
        if paused and not self._was_paused and self.jobs:
            out.append(StopWheels("no quorum"))  # stand still until it is back
        self._was_paused = paused
        for mid in sorted(self._unverified):
            if now - self._asked_spec.get(mid, -math.inf) >= self.p.resync_s:
                self._note_asked(mid, now)
                out += self._catch_up(mid, now=now)
        self._unverified.clear()
        if self._lag_unknown and now - self._last_unknown_catchup >= UNKNOWN_CATCHUP_S:
            # e.g. a done claim of a mission that ended while this robot was down: fetch its record
            self._last_unknown_catchup = now
            self._note_asked(self._lag_unknown, now)
            out += self._catch_up(self._lag_unknown, (self._lag_unknown,), now=now)
            self._lag_unknown = ""
        if self._resync_at is not None and now >= self._resync_at:
            self._resync_at = None
            # of the robots there for the first time alone (each asked by its relay: asking all N
            # robots at each of N joins made a start-up of N robots cost N^3 answers; such a re-read
            # ends no resync, see on_caught_up); of everyone after a return or a reconnection, or
            # when too many came to ask one by one
            came, self._came_since = self._came_since, set()
            everyone = self._reread_all or len(came) > MAX_ASKED_ALONE
            self._reread_all = False
            # and the records of missions known here by their claims only (a restart cut off while
            # they ended): nothing else asks for them once their claims stop coming
            out.append(CatchUp(records=self._running() + tuple(sorted(self._unknown)),
                               only=None if everyone else frozenset(came)))
            out += self._republish(now, done_too=True)
        decide = fresh and self.is_auctioneer()
        for mid, run in sorted(self.runs.items()):
            if not run.active or run.centralized:
                continue
            m = run.spec.mission
            if run.phase == Phase.PLANNING:
                if decide and not run.gathering:  # a gathering waits for everyone itself (up to t_out)
                    self._token += 1
                    run.gathering = self._token
                    run.last_gather = now
                    expected = frozenset(r for r in self.live & self.p.fleet if not m.robots or r in m.robots)
                    out.append(Gather(self._token, mid, Call(CallReason.PLAN, self.rid), expected, m.gains.t_out))
                continue
            for st in m.subtasks:
                c = self.claims.get(mid, st.id)
                if c is not None and c.state == ClaimState.DONE:
                    continue
                if c is None or c.state == ClaimState.RELEASED:
                    if decide and now - run.last_retry.get(st.id, -math.inf) >= m.gains.t_out:
                        run.last_retry[st.id] = now
                        out += self._call(mid, st.id, CallReason.UNASSIGNED, frozenset(), now)
                    continue
                dead = frozenset(h for h in c.holders if h not in self.live)
                if not dead:
                    run.orphan_since.pop(st.id, None)
                    out += self._watch_overrun(mid, st, c, decide, now)
                    continue
                since = run.orphan_since.setdefault(st.id, now)
                due = self.orphan_due(dead, since)
                if decide and now >= due:
                    if self._may_call(run, c, now):
                        out += self._called(run, c, self._call(mid, st.id, CallReason.CRASH, dead, now), now)
                elif (now >= due + m.gains.t_out
                      and now - self._asked_spec.get(mid, -math.inf) >= 2 * self.p.orphan_wait_s):
                    # an orphan the auctioneer did not resolve within its wait and one call for bids:
                    # perhaps its DONE never reached this robot (at the wait's end itself, every robot
                    # asked at once while the auctioneer's call went out)
                    self._note_asked(mid, now)
                    out += self._catch_up(mid, now=now)
        for k in sorted(self._finished):
            c = self.claims.get(*k)
            if fresh and c is not None and c.holders and c.holders[0] == self.rid:
                out += self._confirm(k, now)
        for k in sorted(self._handing_over):
            if fresh and not any((a.mission, a.subtask) == k for a in self._inflight.values()):
                out += self._call(*k, self._handover_why.get(k, CallReason.SENSOR_FAILED), frozenset({self.rid}), now)
        if len(self._handover_why) > len(self._handing_over):
            self._handover_why = {k: v for k, v in self._handover_why.items() if k in self._handing_over}
        if fresh:
            out += self._start_jobs(now)
        if out:  # what tick changes without effects is bumped where it changes
            self.version += 1
        if now - self._last_republish >= self.p.republish_s:
            out += self._republish(now, done_too=False)  # re-publishing changes nothing here
        return out

    def overrun_due(self, mid: str, sid: str) -> float | None:
        """When the first holder of ``mid/sid``'s held claim overruns it: ``OVERRUN_FACTOR`` times its
        duration after this robot applied that claim (its own clock; None: not held).  Pure."""
        since = self._held_since.get((mid, sid))
        run = self.runs.get(mid)
        if since is None or run is None:
            return None
        return since[2] + OVERRUN_FACTOR * max(run.spec.mission.subtask(sid).duration_s, 1.0)

    def _turn(self, mid: str, first: str) -> str | None:
        """The sub-task ``first`` works on now, as every robot can tell from the claims: the first
        of its held sub-tasks of ``mid`` whose predecessors are done, in the mission's order (a
        robot runs one job at a time, in that order).  Pure."""
        run = self.runs[mid]
        done = self.claims.done(mid)
        for st in run.spec.mission.subtasks:
            c = self.claims.get(mid, st.id)
            if c is not None and c.state == ClaimState.HELD and c.holders[:1] == (first,) and all(d in done for d in st.after):
                return st.id
        return None

    def _watch_overrun(self, mid: str, st: SubTask, c: Claim, decide: bool, now: float) -> list[Effect]:
        """A live first holder that keeps the sub-task it works on (:meth:`_turn`) far past its
        duration without finishing it (a hog, or a robot stuck for good) becomes a suspect here,
        and the auctioneer re-auctions all it holds without it.  The watch of a sub-task starts
        when it becomes its holder's turn.  The bidders check the overrun on their own clocks
        (``bids.bid_from``)."""
        first = c.holders[0]
        k = (mid, st.id)
        if not self.p.liars or not self.has_quorum():
            return []  # (an honest fleet's file, liars = 0, watches nobody; cut off, nobody either)
        if first == self.rid:  # its own overrun: it takes the others' re-auction of it (claims.decision_refusal)
            if k in self._finished:
                return []  # finished, its confirmation under way
            due = self.overrun_due(mid, st.id)
            if due is not None and now >= due and self._turn(mid, first) == st.id:
                self._overran.add(k)
                if k in self.jobs:
                    # the others re-auction it without this robot by their own watches: it stands
                    # still now rather than work on until their claim reaches it (it may be lost)
                    del self.jobs[k]
                    self.version += 1
                    return [self._say(LogLevel.WARNING, "overran %s/%s (%.0f s expected); stopping it for its "
                                      "re-auction", mid, st.id, st.duration_s), StopJob(mid, st.id, "overran")]
            return []
        out: list[Effect] = []
        if first not in self._suspected_at:
            if self._turn(mid, first) != st.id:
                if k in self._held_since:
                    self._held_since[k] = (c.epoch, first, now)  # not its turn yet: the watch starts later
                return []
            due = self.overrun_due(mid, st.id)
            if due is None or now < due:
                return []
            self._suspected_at[first] = now
            self._suspect_of[first] = k
            self.version += 1
            out.append(self._say(LogLevel.WARNING, "%s overran %s/%s (held %.0f s, %.0f expected): a suspect, left out "
                                 "of auctions until an operator restores it", first, mid, st.id,
                                 now - self._held_since[(mid, st.id)][2], st.duration_s))
            if decide:
                out.append(Publish(Event(self.rid, EventType.SUSPECT, mid, st.id, first)))
        # the auctioneer calls a margin after it suspects (``bids.bid_from``, ``claims.decision_refusal``),
        # and again at most once a ``t_out`` (robots whose own watch has not fired yet veto the call,
        # which comes back at once: called again on every tick, it would flood the mesh meanwhile)
        run = self.runs[mid]
        if decide and now >= self._suspected_at[first] + self.overrun_margin(mid) and self._may_call(run, c, now):
            out += self._called(run, c, self._call(mid, st.id, CallReason.OVERRUN, frozenset({first}), now), now)
        return out

    @staticmethod
    def _may_call(run: _Run, c: Claim, now: float) -> bool:
        """May the auctioneer call for bids to take ``c`` from its holders now?  Not within a
        ``t_out`` of its last call about the same claim: the bidders that veto it (they still see
        the holder live, or their own overrun watch has not fired) answer at once, and a call on
        every tick would flood the mesh while the veto holds.  Pure."""
        return now >= Timers._retry_at(run, c)

    @staticmethod
    def _retry_at(run: _Run, c: Claim) -> float:
        """When :meth:`_may_call` allows the next call about ``c`` (-inf: at once).  Pure."""
        last = run.called.get(c.subtask)
        return -math.inf if last is None or last[0] != c.epoch else last[1] + run.spec.mission.gains.t_out

    @staticmethod
    def _called(run: _Run, c: Claim, effects: list[Effect], now: float) -> list[Effect]:
        if effects:  # it went out (none is sent while one for the sub-task is in flight)
            run.called[c.subtask] = (c.epoch, now)
        return effects

    def _forfeit_after_freeze(self, now: float, gap: float) -> list[Effect]:
        """Not ticked for ``gap``, about as long as the others wait before they re-auction a silent
        holder's work (``orphan_wait_s`` after its last sign of life, which came up to ``stall_s``
        before its last tick): a frozen process, or one starved that long.  The others may have
        taken every claim it holds, and those that saw it come back before the take-over reached
        them refuse the take-over (a live holder), so a re-read may not show a quorum for it; work
        resumed on the old epoch would then run beside the new holder's (seen at N = 100 under
        load).  So it gives each one up at once: a holder's release at the next epoch, which a
        take-over decided meanwhile at that epoch outranks (held over released), and which leaves
        the sub-task to an unassigned auction otherwise.  Pure."""
        out: list[Effect] = []
        for c in self.held():
            k = (c.mission, c.subtask)
            if k in self.jobs:
                del self.jobs[k]
                out.append(StopJob(*k, "frozen"))
            out += self._release(c, now)
        if out:
            self.version += 1
            out.insert(0, self._say(LogLevel.WARNING, "not ticked for %.2f s, as long as the others wait for a silent "
                                    "holder: giving up what it held", gap))
        return out

    def stalled(self, began: float, now: float) -> bool:
        """Was a host's step that began at ``began`` (its tick's time) frozen for longer than
        ``stall_s`` before ``now`` (a SIGSTOP between the tick and the jobs' step)?  Then it must
        neither step the jobs nor publish a status built from before: the others may have given
        the work away meanwhile, and the next tick re-reads the claims.  Pure."""
        return bool(self.p.stall_s) and now - began > self.p.stall_s

    def orphan_due(self, dead: frozenset[str], since: float) -> float:
        """When the work of the departed holders ``dead`` (orphaned since ``since``) may be
        re-auctioned.  When every one of them left by a close (its links closed: a dead process,
        or a live one that saw the same close at the same moment and paused at once), a pause
        time plus a margin after the last of them left.  When each left silently here (a silent
        cut or a freeze, noticed a lease after it), ``orphan_wait_s`` (lease + fence) after its
        last sign of life, and at least a lease after its departure was noticed: the cut came
        before the notice, and the holder, cut then at the latest, noticed it within a lease
        and paused.  Otherwise (a departure this robot did not see: a restart, a late claim; or
        ``closed_s`` 0) ``orphan_wait_s`` after the orphan was seen.  Pure."""
        slow = since + self.p.orphan_wait_s
        if not dead or self.p.closed_s <= 0 or any(h not in self.left for h in dead):
            return slow  # (closed_s 0: the host tells no close from a silence, nor heard times it can vouch for)
        gone = {h: self.left[h] for h in dead}  # when it left here, and whether by a close
        if all(closed for _, closed in gone.values()):
            return min(slow, max(at for at, _ in gone.values()) + self.p.closed_wait_s)
        lease = self.p.orphan_wait_s - self.p.fence_s
        return min(slow, max(max(self._last_sign(h) + self.p.orphan_wait_s, at + lease) for h, (at, _) in gone.items()))

    def next_deadline(self, now: float) -> float | None:
        """The earliest time after ``now`` at which :meth:`tick` has a timer to act on (an
        orphan's wait, the fencing delay, a re-sync, a retry, the republication), so a host
        ticks then or on an event, never on a period that finds nothing to do; None when no
        timer runs.  Pure."""
        at = [self._last_republish + self.p.republish_s] if len(self.claims) else []
        if (live := self.live_deadline(now)) is not None:
            at.append(live)
        if self.jobs and self._unfresh_since is not None:
            at.append(self._unfresh_since + self.p.fence_s)
        if self.p.stall_s and self._last_tick is not None:
            # ticked well before a stall would be seen, jobs or not (a job may start from a claim
            # before the next tick, which must not take the quiet since the last one for a freeze)
            at.append(self._last_tick + self.p.stall_s / 2)
        if self._resync_at is not None:
            at.append(self._resync_at)
        at += [v[3] for v in self._vouched.values()]
        if self._unverified or self._lag_unknown:
            at.append(now + 1e-9)  # a re-read is due (rate-limited in tick)
        if self._asked_at:
            t_out = max((r.spec.mission.gains.t_out for r in self.runs.values()), default=0.0)
            at.append(min(self._asked_at.values()) + self.p.request_expiry_s + 4 * t_out + 1e-9)
        if self._finished or self._handing_over:
            at.append(now + self.p.resync_s)  # retried while the quorum allows
        for run in self.runs.values():
            if not run.active or run.centralized:
                continue
            t_out = run.spec.mission.gains.t_out
            for sid, since in run.orphan_since.items():
                c = self.claims.get(run.spec.mission.id, sid)
                due = self.orphan_due(frozenset(h for h in c.holders if h not in self.live) if c else frozenset(), since)
                # the crash auction's, and the re-read of an orphan left unresolved (rate-limited)
                at += (due, max(due + t_out, self._asked_spec.get(run.spec.mission.id, -math.inf) + 2 * self.p.orphan_wait_s))
                if c is not None:
                    at.append(self._retry_at(run, c))  # a vetoed call's retry
            if run.phase == Phase.PLANNING and not run.gathering:
                at.append(now + 1e-9)
            elif run.phase == Phase.RUNNING:
                for st in run.spec.mission.subtasks:
                    c = self.claims.get(run.spec.mission.id, st.id)
                    if c is None or c.state == ClaimState.RELEASED:
                        at.append(run.last_retry.get(st.id, -math.inf) + t_out)
                    elif c.state == ClaimState.HELD and st.id not in run.orphan_since and any(h not in self.live for h in c.holders):
                        at.append(now + 1e-9)  # an orphan's wait starts at the next tick
                    elif c.state == ClaimState.HELD and c.holders[0] in self._suspected_at:
                        # a suspect's holdings are re-auctioned a margin after it became one (retried)
                        at += (self._suspected_at[c.holders[0]] + self.overrun_margin(run.spec.mission.id),
                               self._retry_at(run, c), now + self.p.resync_s)
                    elif (c.state == ClaimState.HELD and self._turn(run.spec.mission.id, c.holders[0]) == st.id
                          and (due := self.overrun_due(run.spec.mission.id, st.id)) is not None):
                        at += (due, due + 2 * t_out + self.p.resync_s)
        return min((t for t in at if t > now), default=now + 1e-9 if at else None)

    def _start_ready(self, now: float) -> list[Effect]:
        """A job starts as soon as its claim is applied, when this robot may work."""
        return self._start_jobs(now) if self.has_quorum() and not self.paused else []

    def _republish(self, now: float, *, done_too: bool) -> list[Effect]:
        self._last_republish = now
        out: list[Effect] = []
        for c in self.claims.all():
            run = self.runs.get(c.mission)
            mine = bool(c.holders) and c.holders[0] == self.rid
            wrote = self.writers.get((c.mission, c.subtask)) == self.rid and run is not None and run.active
            if run is None or not (mine or wrote):
                continue  # the first holder, and whoever wrote the current claim, keep it alive
            lingering = run.phase == Phase.COMPLETE and now - self._ended.get(c.mission, -math.inf) <= 5 * self.p.republish_s
            # a release too, while it is the current claim: lost once, it would leave the others
            # with the old holders for good (a thawed holder's release, seed 3715)
            if ((c.state in (ClaimState.HELD, ClaimState.RELEASED) and run.active)
                    or (c.state == ClaimState.DONE and (done_too or run.active or lingering))):
                out.append(Publish(c))
        return out

    def _start_jobs(self, now: float) -> list[Effect]:
        """Start the first ready held sub-task when nothing runs (one job at a time, in the
        mission's order: a ready sub-task given while a later one of its mission runs preempts
        it, as the others' overrun watches time the first, :meth:`_turn`)."""
        if self.removed and self._reassign:
            return self._give_up_all(now)  # given something meanwhile (an old plan, a supervisor)
        out: list[Effect] = []
        if self.jobs:
            running = next(iter(self.jobs))
            run = self.runs.get(running[0])
            ids = run.spec.mission.ids if run is not None else ()
            first = next((c for sid in ids[:ids.index(running[1])] for c in (self.claims.get(running[0], sid),)
                          if c is not None and c.state == ClaimState.HELD and self.rid in c.holders and self._ready(c)),
                         None) if running[1] in ids else None
            if first is None:
                return []
            del self.jobs[running]  # it keeps the claim, and starts again when its turn comes
            out += [self._say(LogLevel.INFO, "%s/%s waits: %s comes first", *running, first.subtask),
                    StopJob(*running, "preempted")]
        held = [c for c in self.claims.held_by(self.rid) if c.mission in self.runs and self.runs[c.mission].active]
        held.sort(key=lambda c: (c.mission, self.runs[c.mission].spec.mission.ids.index(c.subtask)))
        for c in held:
            k = (c.mission, c.subtask)
            if k in self._handing_over or k in self._finished or k in self._overran or any((a.mission, a.subtask) == k for a in self._inflight.values()):
                continue
            m = self.runs[c.mission].spec.mission
            st = m.subtask(c.subtask)
            if not ruta.eligible(self.view, st, m):
                # a device it needs failed since it was given to us: hand it on now
                out += self._hand_over(c.mission, c.subtask, CallReason.SENSOR_FAILED, now)
                continue
            if name_for(m, st) in self.unrunnable:  # given to us anyway (a supervisor, an old plan)
                out += self._hand_over(c.mission, c.subtask, CallReason.BEHAVIOUR_MISSING, now)
                continue
            if all(d in self.claims.done(c.mission) for d in st.after):
                self.jobs[k] = c.epoch
                out.append(StartJob(c.mission, c.subtask, c.epoch, c.holders))
                break
        return out

    def _ready(self, c: Claim) -> bool:
        """Could this robot start held claim ``c`` now (nothing in its way, its predecessors done)?  Pure."""
        k = (c.mission, c.subtask)
        if k in self._handing_over or k in self._finished or k in self._overran or any(
                (a.mission, a.subtask) == k for a in self._inflight.values()):
            return False
        m = self.runs[c.mission].spec.mission
        st = m.subtask(c.subtask)
        return (ruta.eligible(self.view, st, m) and name_for(m, st) not in self.unrunnable
                and all(d in self.claims.done(c.mission) for d in st.after))

