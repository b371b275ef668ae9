"""Runs: missions announced, planned, ended, recorded; the operator's and supervisor's commands."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from ...keys import OPERATOR_IDS, SUPERVISOR_ID
from ...limits import (
    MAX_ACTIVE_MISSIONS,
    MAX_ACTIVE_SUBTASKS,
    MAX_RECORDS,
    MAX_SUBTASKS,
)
from ...wire.messages import (
    Action,
    Bid,
    Claim,
    Command,
    Event,
    EventType,
    MissionSpec,
    Mode,
    Outcome,
    Record,
    Round,
)
from .. import allocation
from ..effects import (
    CallReason,
    Effect,
    HostCommand,
    LogLevel,
    Publish,
    Refusal,
    Refused,
    StopJob,
)
from ..records import RunRecord
from .state import ADDED, REMOVED, Phase, State, _changes, _Run

MAX_PAST_RUNS = 4 * MAX_RECORDS  # runs replaced by newer ones remembered (their specs are replays)
COMMANDERS = frozenset({SUPERVISOR_ID, *OPERATOR_IDS})  # origins whose commands and specs are taken
HOST_ACTIONS = frozenset({Action.FAIL_DEVICE, Action.COVER_DEVICE, Action.RESTORE_DEVICE, Action.DRAIN_BATTERY, Action.KILL})


class Runs(State):
    def run_nonce(self, mid: str) -> str | None:
        """The run of ``mid`` this robot knows (its spec's nonce), None before its spec: what every
        message about the mission must carry to count (:mod:`..freshness`)."""
        run = self.runs.get(mid)
        return None if run is None else run.spec.run

    @_changes
    def on_spec(self, spec: MissionSpec, now: float, *, late: bool = False, origin: str | None = None,
                speed: float | None = None) -> list[Effect]:
        """A mission spec: only the supervisor or an operator issues one; anyone may relay it.

        With ``Params.issuers`` (``--secure``) every spec, put or relayed (``late``), must carry a
        valid seal of theirs, whoever the envelope names; else it is refused (``SIGNATURE``).
        Without (plain mode) ``origin`` (the envelope's; None: not checked) must be the supervisor
        or an operator, and for a catch-up answer a fleet robot (only robots answer them), and then
        ``liars + 1`` fleet robots must relay the same spec before it counts, and a relayed stop
        counts for nothing (a robot never relays one).  A stop ends only the run it names (same
        ``started_at``).  ``speed``: the host clock's (None: not checked); a spec at another speed
        is refused, and reported unless late."""
        mid = spec.mission.id
        known = self.runs.get(mid)
        if known is not None and known.active and known.spec == spec:
            return []  # the copy this robot took (and checked) already: every re-read relays it again
        if self.p.issuers is not None:
            why = self.p.issuers.check(spec)
            if why is not None:
                return [Refused(Refusal.SIGNATURE, f"mission spec {mid} from {origin or 'a relay'} refused: {why}")]
        elif origin is not None and late and origin not in self.p.fleet:
            # only robots answer catch-ups (with their own origin): a relay in a tool's name is made up
            return [Refused(Refusal.ORIGIN, f"mission spec {mid} relayed in the name of {origin}, not a fleet robot")]
        elif origin is not None and not late and origin not in COMMANDERS:
            return [Refused(Refusal.ORIGIN, f"mission spec from {origin}, not the supervisor or an operator")]
        elif late and origin is not None:
            if spec.stopped:
                return []  # robots relay running missions only: a relayed stop is a robot's word alone
            if mid not in self.runs and not self._witness(("spec", spec), origin):
                return []  # a robot's relay of a spec: taken once liars + 1 fleet robots relayed the same one
        if speed is not None and not spec.stopped and abs(spec.speed - speed) > 1e-9:
            if late:
                return []
            return [Refused(Refusal.SPEED, f"mission {mid} runs at speed {spec.speed:g} but this proxy's clock runs at "
                            f"{speed:g}; restart the peer with --speed {spec.speed:g}", report=True)]
        run = self.runs.get(mid)
        if spec.stopped:  # only the run it names stops (a replayed stop of an earlier run stops nothing)
            same = run is not None and (spec.run == run.spec.run if spec.run or run.spec.run
                                        else abs(run.spec.started_at - spec.started_at) <= 1e-9)
            return self._end(mid, Outcome.STOPPED, now) if same and run.active else []
        if spec.run and (mid, spec.run) in self._past_runs:
            return []  # a run that a newer one replaced here: a replay
        if run is not None:
            if run.active or late or spec.run == run.spec.run:
                return []  # known; an old copy from a peer that has not heard of the end, or a replay
            if run.spec.run:
                self._past_runs[(mid, run.spec.run)] = None
                while len(self._past_runs) > MAX_PAST_RUNS:
                    self._past_runs.popitem(last=False)
            # announced again after it ended: a new run of that mission (nothing of the last one counts,
            # its finishes' acceptances included)
            self.records.pop(mid, None)
            self._drop_mission(mid)
        if len(spec.mission.subtasks) > MAX_SUBTASKS:
            return [Refused(Refusal.FULL, f"mission {mid} has {len(spec.mission.subtasks)} sub-tasks, more than {MAX_SUBTASKS}")]
        if sum(1 for r in self.runs.values() if r.active) >= MAX_ACTIVE_MISSIONS:
            self.evicted["missions"] += 1
            return [Refused(Refusal.FULL, f"{MAX_ACTIVE_MISSIONS} missions already run here; mission {mid} refused")]
        busy = sum(len(r.spec.mission.subtasks) for r in self.runs.values() if r.active)
        if busy + len(spec.mission.subtasks) > MAX_ACTIVE_SUBTASKS:
            self.evicted["missions"] += 1
            return [Refused(Refusal.FULL, f"missions running here have {busy} sub-tasks; mission {mid} would take "
                            f"them past {MAX_ACTIVE_SUBTASKS}: refused")]
        self._unknown.pop(mid, None)
        participating = not spec.mission.robots or self.rid in spec.mission.robots
        phase = Phase.PLANNING if participating else Phase.OBSERVING
        run = _Run(spec, phase, record=RunRecord(spec), planning_since=now)
        if spec.mode == Mode.CENTRALIZED and participating:
            run.phase = Phase.RUNNING
        self.runs[mid] = run
        out: list[Effect] = []
        self._keep_run(mid, spec.run)
        if self.claims.mission(mid):  # claims arrived before the spec (a late joiner, a restart)
            if run.phase == Phase.PLANNING:
                run.phase = Phase.RUNNING
            done = self.claims.done(mid)
            if all(s in done for s in spec.mission.ids):
                return self._end(mid, Outcome.COMPLETE, now)
        if participating:
            run.utilities = self._utilities(spec, now)
            out.append(Publish(self.utility_message()))
        return out

    def _keep_run(self, mid: str, nonce: str) -> None:
        """Claims that came before the spec kept their run: those of another run go, the rest are
        kept run-free like every claim taken once the run is known."""
        claims = self.claims.mission(mid)
        if not any(c.run for c in claims.values()):
            return
        keep = [c for c in claims.values() if c.run == nonce]
        self.claims.forget(mid)
        for c in keep:
            self.claims.apply(dataclasses.replace(c, run=""))
        if len(keep) < len(claims):  # some were of another run: so may be the acceptances heard with them
            self.evicted["other_run"] += len(claims) - len(keep)
            for k in [k for k in self.writers if k[0] == mid and self.claims.get(*k) is None]:
                del self.writers[k]
            for table in (self._acks, self._accepted, self._vouched):
                for k in [k for k in table if k[0] == mid]:
                    del table[k]

    @_changes
    def on_gathered(self, token: int, table: Mapping[str, Mapping[str, tuple[float, float]]], now: float) -> list[Effect]:
        """The utilities every robot shared, for the initial plan (auctioneer only)."""
        run = next((r for r in self.runs.values() if r.gathering == token), None)
        if run is None:
            return []
        run.gathering = 0
        mid = run.spec.mission.id
        if run.phase != Phase.PLANNING or self.claims.mission(mid) or not self.is_auctioneer() or not self.can_decide(now):
            return []
        m = run.spec.mission
        expected = {r for r in self.live & self.p.fleet if not m.robots or r in m.robots}
        got = {r: {s: (min(u, b), min(f, b)) for s, (u, f) in t.items() if s in m.ids
                   for b in (self.p.bound(r, m, s),)}
               for r, t in table.items() if r in expected}  # no more than its fleet entry makes possible
        if not expected <= set(got) and now - run.planning_since < m.gains.t_out:
            return []  # not everyone has the spec yet: the next tick gathers again
        if len(set(table) & self.p.fleet) < self.p.quorum:
            # too few answered to be sure this is the majority side, or the others hold its claims
            # already (they leave a planned mission out): re-read them
            self._note_asked(mid, now)
            return self._catch_up(mid, now=now)
        plan = allocation.allocate(m, got)
        for st in m.subtasks:  # what nobody could take is retried after t_out, not at once
            run.last_retry[st.id] = now
        out: list[Effect] = []
        for sid, holders in sorted(plan.items()):
            shared = tuple(Bid(r, mid, sid, *got[r][sid]) for r in sorted(got) if sid in got[r])
            claim = Claim(mid, sid, holders, max(got[h][sid][0] for h in holders), 1, by=self.rid, bids=shared)
            out += self._apply(claim, self.rid, now)
            out.append(Publish(claim))
        run.phase = Phase.RUNNING
        out.append(self._say(LogLevel.INFO, "initial plan of %s from %d robots' utilities: %s", mid, len(got),
                             {s: ",".join(h) for s, h in sorted(plan.items())}))
        return out + self._start_ready(now)

    def _end(self, mid: str, outcome: Outcome, now: float) -> list[Effect]:
        run = self.runs[mid]
        out: list[Effect] = [StopJob(m, s, outcome.value) for (m, s) in list(self.jobs) if m == mid]
        for key in [k for k in self.jobs if k[0] == mid]:
            del self.jobs[key]
        self._handing_over = {k for k in self._handing_over if k[0] != mid}
        run.phase = Phase.COMPLETE if outcome == Outcome.COMPLETE else Phase.STOPPED
        self._ended[mid] = now
        assert run.record is not None
        rec = run.record.finish(outcome, now, self.rid)
        self.records[mid] = rec
        while len(self.records) > MAX_RECORDS:
            oldest = min(self.records, key=lambda k: self.records[k].ended_at)
            del self.records[oldest]
            self._drop_mission(oldest)
            self.evicted["records"] += 1
        out.append(self._say(LogLevel.INFO, "mission %s %s", mid, outcome.value))
        return out

    @_changes
    def on_record(self, rec: Record, now: float | None = None) -> list[Effect]:
        """A record another robot kept.  For a run still active here (this robot may have missed its
        last DONE) it is only a hint: the claims are re-read, and the run ends here when this robot
        counts a majority's acceptances of every finish.  Otherwise the record is kept as it is
        (for the tools: it ends nothing here)."""
        run = self.runs.get(rec.mission)
        if run is not None and run.active:
            if now is None or rec.run != run.spec.run or abs(rec.started_at - run.spec.started_at) > 1e-9:
                return []  # another run of that mission id
            # one writer's record is a hint, never an end: re-read the claims and count the acceptances
            self._note_asked(rec.mission, now)
            return self._catch_up(rec.mission, now=now)
        self.records.setdefault(rec.mission, rec)
        return []

    @_changes
    def forget(self, mid: str) -> list[Effect]:
        run = self.runs.get(mid)
        if run is not None and run.active:
            return []
        self.records.pop(mid, None)
        self._drop_mission(mid)
        return []

    @_changes
    def on_round(self, r: Round, now: float = 0.0) -> list[Effect]:
        """A round summary (for the record); refused when no fleet robot ran it."""
        if r.caller not in self.p.fleet:
            return [Refused(Refusal.STRANGER, f"round called by {r.caller}, not a robot of the fleet")]
        run = self.runs.get(r.mission)
        if run is not None and run.record is not None and r.subtask in run.spec.mission.ids:
            run.record.on_round(r)
        return []

    @_changes
    def on_command(self, cmd: Command, now: float, origin: str = "") -> list[Effect]:
        """assign / release / stop / forget / remove / add; device faults, a battery drain and a kill
        are carried out by the host (:class:`HostCommand`); a ping is only heard.

        ``origin`` is the envelope's: commands come only from the supervisor or an operator
        (``keys.OPERATOR_IDS``), an assign only from the supervisor, for a centralized mission,
        at the next epoch.  Anything else is refused (changing nothing)."""
        if cmd.target != self.rid:
            return [Refused(Refusal.TARGET, f"command for {cmd.target}")]
        if cmd.action == Action.PING:
            return []
        if origin not in COMMANDERS:
            return [Refused(Refusal.ORIGIN, f"{cmd.action.value} command from {origin or 'nobody'}: commands come only "
                            f"from the supervisor or an operator ({', '.join(sorted(OPERATOR_IDS))})")]
        args = dict(cmd.args)
        if cmd.action in HOST_ACTIONS:
            return [HostCommand(cmd.action, tuple(sorted(args.items())), origin)]
        if cmd.action == Action.REMOVE:
            return self._remove(args.get("reassign", "1") != "0", now)
        if cmd.action == Action.ADD:
            return self._add(now)
        if cmd.action == Action.RESTORE:
            rid = args.get("robot", "")
            was_overrun = rid == self.rid and bool(self._overran)
            if was_overrun:
                self._overran.clear()  # restored itself: it counts itself a suspect no more
            self._suspect_of.pop(rid, None)
            if self._suspected_at.pop(rid, None) is None and not was_overrun:
                return []
            self.version += 1
            return [self._say(LogLevel.INFO, "%s restored by %s: it takes part in auctions again", rid, origin)]
        if cmd.action == Action.ASSIGN:
            if self.removed:
                return [Refused(Refusal.OUT_OF_SERVICE,
                                f"{self.rid} is out of service (removed by the operator); not taking {cmd.subtask}")]
            if origin != SUPERVISOR_ID:
                return [Refused(Refusal.SUPERVISOR, f"assign from {origin}: only the supervisor assigns")]
            holders = tuple(h for h in args.get("holders", self.rid).split(",") if h)
            try:
                utility = float(args.get("utility", "0") or 0)
            except ValueError:
                return [Refused(Refusal.MALFORMED, f"assign: utility {args.get('utility')!r} is not a number")]
            claim = Claim(cmd.mission, cmd.subtask, holders, utility if 0 <= utility <= 1e9 else 0.0, cmd.epoch)
            if self.rid not in holders:
                return [Refused(Refusal.MALFORMED, f"assign to {self.rid} names other holders ({', '.join(holders)})")]
            cur = self.claims.get(cmd.mission, cmd.subtask)
            if cur is not None and cur.epoch == cmd.epoch and cur.holders == holders and self.writers.get(
                    (cmd.mission, cmd.subtask)) == SUPERVISOR_ID:
                return []  # the supervisor's own claim of it came first
            why = self.refusal(claim) or self.authority(claim, SUPERVISOR_ID)
            if why is not None:
                return [why]
            # taken here only: the supervisor publishes the claim itself, a robot does not repeat it
            return self._apply(claim, SUPERVISOR_ID, now) + self._start_ready(now)
        if cmd.action == Action.RELEASE:
            k = (cmd.mission, cmd.subtask)
            out: list[Effect] = []
            if self.jobs.pop(k, None) is not None:
                out.append(StopJob(*k, "released"))
            # hand it over (once: a repeated release of what it no longer holds does nothing)
            if k not in self._handing_over:
                out += self._hand_over(*k, CallReason.RELEASED, now)
            return out
        if cmd.action == Action.STOP:
            run = self.runs.get(cmd.mission)
            return self._end(cmd.mission, Outcome.STOPPED, now) if run is not None and run.active else []
        if cmd.action == Action.FORGET:
            return self.forget(cmd.mission)
        return []

    def _remove(self, reassign: bool, now: float) -> list[Effect]:
        """Out of service: zero utilities, no bids; with ``reassign`` its held sub-tasks are auctioned
        to the others now (released to the supervisor in centralized mode), else it finishes them."""
        self.removed, self._reassign = True, reassign
        out: list[Effect] = [self._say(LogLevel.WARNING, "%s%s", REMOVED, "; reassigning its sub-tasks" if reassign else ""),
                             Publish(Event(self.rid, EventType.LEFT, detail=REMOVED + (
            "; its sub-tasks reassigned" if reassign else "; finishing what it holds")))]
        out += self._refresh_utilities(now)
        if reassign:
            out += self._give_up_all(now)
        return out

    def _add(self, now: float) -> list[Effect]:
        if not self.removed:
            return []
        self.removed = self._reassign = False
        return [self._say(LogLevel.INFO, "%s", ADDED), Publish(Event(self.rid, EventType.JOINED, detail=ADDED)), *self._refresh_utilities(now)]

    def _give_up_all(self, now: float) -> list[Effect]:
        out: list[Effect] = []
        for c in self.held():
            k = (c.mission, c.subtask)
            if k in self._handing_over or any((a.mission, a.subtask) == k for a in self._inflight.values()):
                continue
            if self.jobs.pop(k, None) is not None:
                out.append(StopJob(*k, "removed"))
            self._finished.pop(k, None)
            out += self._hand_over(c.mission, c.subtask, CallReason.REMOVED, now)
        return out

