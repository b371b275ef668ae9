"""The coordinator: who holds what, decided without I/O (a sans-I/O protocol core).

One :class:`Coordinator` per robot.  It keeps the runs (missions it knows),
the claim table, the live set, pending work and its own jobs.  Its handlers
(``on_spec``, ``on_claim``, ``on_join``, ``on_leave``, ``on_heard``,
``on_command``, ``on_gathered``, ``on_bids``, ``on_job_*``, ``tick(now)``)
take the time as an argument and return :mod:`.effects`; nothing here reads a
clock, opens a socket or starts a thread, so the proxy wires it to Zenoh and
the HAL, and :mod:`ubswarm_mesh.chaos` drives many of them on a simulated
network from one seed.

Rules (docs/design.md "Coordinator" gives the reasons):

* **Quorum.**  Only robot ids of the fleet count: as live robots, as bidders,
  as holders and as the auctioneer.  A robot has quorum while a majority of
  the fleet (itself included) is live in its view.  Without it the robot
  starts no auction, pauses its jobs at once and, after ``fence_s`` more,
  abandons them.  A new epoch (the initial plan, an auction's outcome) also
  needs answers from a majority: the replies to the call are the proof that
  the caller is on the majority side *now*, not as its liveliness view was a
  lease ago.
* **Orphans.**  A held claim whose holder has left is re-auctioned by the
  auctioneer (the live fleet robot with the smallest id) only after
  ``orphan_wait_s`` (the host sets lease + ``fence_s``): a holder that was
  merely cut off sees its quorum go within a lease and pauses, so two holder
  sets never work at once.  A bidder that still sees a "dead" holder alive
  vetoes the crash auction (a caller cut off link by link must not take the
  work of robots the others still see).
* **Initial plan.**  Every robot publishes its utilities; the auctioneer
  gathers them and publishes the epoch-1 claims of the whole plan.  Any robot
  that becomes auctioneer while a mission has no claims gathers again, so a
  planner that dies mid-plan is replaced.
* **Writers.**  A claim from the wire is taken only from its current holder or
  the auctioneer, one epoch at a time, "done" only from a holder of the claim it
  finishes (:meth:`Coordinator.authority`); commands only from the supervisor
  or an operator, an assign only from the supervisor of a centralized mission.
  Tables fed from the network are bounded (``limits``) and count what they evict.
* **Convergence.**  Claims merge by :func:`.claims.supersedes` (a total
  order), so any two robots that saw the same claims agree.  After a heal and
  on joins, robots re-read the claims (``CatchUp``) and republish those they
  hold or finished.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any

from .. import auction as rules
from .. import ruta
from ..kb.model import Robot
from ..keys import OPERATOR_IDS, SUPERVISOR_ID
from ..limits import (
    MAX_ACTIVE_MISSIONS,
    MAX_EPOCH,
    MAX_RECORDS,
    MAX_SUBTASKS,
    MAX_UNKNOWN_MISSIONS,
    UNKNOWN_CATCHUP_S,
)
from ..wire.messages import (
    Action,
    Bid,
    Claim,
    ClaimState,
    Command,
    Event,
    EventType,
    MissionSpec,
    Mode,
    Outcome,
    Progress,
    Record,
    RobotState,
    Round,
    SubtaskProgress,
    Utility,
    UtilityValue,
)
from . import allocation
from .behaviours import name_for
from .bids import AUCTIONEER_REASONS, Snapshot, bid_from
from .claims import ClaimTable, auctioneer, supersedes
from .effects import (
    Call,
    CallForBids,
    CatchUp,
    Confirm,
    Effect,
    Gather,
    Journal,
    Publish,
    StartJob,
    StopJob,
)
from .records import RunRecord

__all__ = ["Coordinator", "Params", "Phase", "Snapshot", "Call", "bid_from", "AUCTIONEER_REASONS", "REMOVED", "ADDED",
           "MAX_EPOCH", "SUPERVISOR_ID"]

log = logging.getLogger(__name__)

def _changes(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Marks a call that may change what the snapshot and the answers show: it bumps ``version``."""

    @functools.wraps(fn)
    def call(self: Coordinator, *args: Any, **kw: Any) -> Any:
        self.version += 1
        return fn(self, *args, **kw)

    return call


# the detail of the LEFT / JOINED event a robot publishes when the operator removes or adds it
REMOVED = "removed by the operator"
ADDED = "added by the operator"


@dataclass(frozen=True, slots=True)
class Params:
    """Timing (in the coordinator's clock seconds) and membership."""

    fleet: frozenset[str]  # robot ids that count (the fleet file's)
    fence_s: float = 1.0  # after this long without quorum, abandon own jobs
    orphan_wait_s: float = 11.0  # a left holder's work is re-auctioned after this (lease + fence)
    republish_s: float = 4.0  # own held claims are republished this often
    resync_s: float = 1.0  # joins within this window share one re-read of the claims
    request_expiry_s: float = 60.0  # a request whose answer never came back is forgotten after this

    def __post_init__(self) -> None:
        if not self.fleet:
            raise ValueError("a coordinator needs the fleet's robot ids (Params.fleet is empty)")
        for name in ("fence_s", "orphan_wait_s", "republish_s", "resync_s", "request_expiry_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"Params.{name} must be a positive number of seconds, got {v!r}")
        if self.orphan_wait_s <= self.fence_s:
            raise ValueError(
                f"Params.orphan_wait_s ({self.orphan_wait_s}) must exceed fence_s ({self.fence_s}): "
                "give it the lease plus the fencing delay"
            )

    @property
    def quorum(self) -> int:
        return len(self.fleet) // 2 + 1


class Phase(StrEnum):
    PLANNING = "planning"  # waiting for the initial plan
    RUNNING = "running"
    OBSERVING = "observing"  # this robot takes no part (not in the mission's robots)
    COMPLETE = "complete"
    STOPPED = "stopped"


@dataclass(slots=True)
class _Run:
    spec: MissionSpec
    phase: Phase
    utilities: dict[str, tuple[float, float]] = field(default_factory=dict)  # own: sid -> (u, f)
    record: RunRecord | None = None
    gathering: int = 0  # token of the gather in flight
    last_gather: float = -math.inf
    planning_since: float = 0.0
    last_retry: dict[str, float] = field(default_factory=dict)
    orphan_since: dict[str, float] = field(default_factory=dict)

    @property
    def centralized(self) -> bool:
        return self.spec.mode == Mode.CENTRALIZED

    @property
    def active(self) -> bool:
        return self.phase in (Phase.PLANNING, Phase.RUNNING, Phase.OBSERVING)


@dataclass(frozen=True, slots=True)
class _Auction:
    mission: str
    subtask: str
    reason: str
    exclude: frozenset[str]
    add: bool
    old: Claim | None
    own: bool  # a hand-over of this robot's own sub-task


def _moved(new: float, old: float) -> bool:
    """Has a fitness changed enough to tell the others (2 %, or eligibility)?"""
    if (new > 0) != (old > 0):
        return True
    return abs(new - old) > 0.02 * max(abs(old), 1e-12)


class Coordinator:
    """One robot's protocol state.  Not thread-safe: the host serialises calls."""

    def __init__(self, robot: Robot, params: Params) -> None:
        if robot.id not in params.fleet:
            raise ValueError(f"robot {robot.id} is not in the fleet ({', '.join(sorted(params.fleet))})")
        self.rid = robot.id
        self.robot = robot
        self.view = robot
        self.p = params
        self.claims = ClaimTable()
        self.writers: dict[tuple[str, str], str] = {}  # who wrote the current claim
        self.runs: dict[str, _Run] = {}
        self.records: dict[str, Record] = {}
        self.live: set[str] = {robot.id}
        self.jobs: dict[tuple[str, str], int] = {}  # running: key -> epoch
        self.cut_off = False
        self._inflight: dict[int, _Auction] = {}
        self._handing_over: set[tuple[str, str]] = set()
        self._handover_why: dict[tuple[str, str], str] = {}  # the reason a hand-over's retries give
        self.removed = False  # out of service (the operator's remove): bids for nothing, is given nothing
        self.unrunnable: set[str] = set()  # behaviours this machine cannot load: it bids for none of their sub-tasks
        self._reassign = False  # and hands over what it holds
        self._helping: set[tuple[tuple[str, str], tuple[str, ...]]] = set()  # (key, holders) helped
        self._accepted: dict[tuple[str, str], tuple[int, tuple[str, ...]]] = {}  # finishes this robot accepted
        self._finished: dict[tuple[str, str], int] = {}  # finished jobs awaiting confirmation: key -> epoch
        self._confirming: dict[int, tuple[str, str]] = {}
        self._asked_at: dict[int, float] = {}  # token -> when asked (a host that never answers is forgotten)
        self._token = 0
        self._unfresh_since: float | None = None
        self._resyncing = False
        self._last_republish = -math.inf
        self._resync_at: float | None = None
        self._asked_spec: dict[str, float] = {}
        self._ended: dict[str, float] = {}
        self._now = 0.0
        self._unknown: OrderedDict[str, None] = OrderedDict()  # missions with claims, no spec yet
        self._last_unknown_catchup = -math.inf
        self._lag_unknown = ""  # the latest unknown mission a fleet robot's refused claim named
        self._unverified: set[str] = set()  # missions a refused-but-plausible claim said we lag behind on
        self.evicted: Counter[str] = Counter()  # what bounded tables dropped, by table
        # bumped by every call that may change snapshot(), known_specs(), answerable_claims() or
        # records: a host rebuilds what its queryables answer with only when it moved
        self.version = 0

    # ---------------------------------------------------------------- queries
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
    def on_caught_up(self, now: float) -> list[Effect]:
        """The host handed over everything a CatchUp fetched: work may go on."""
        if self._resyncing:
            self._resyncing = False
            log.info("%s: claims re-read; resuming", self.rid)
        return []

    def auctioneer(self) -> str | None:
        return auctioneer(self.live & self.p.fleet)

    def is_auctioneer(self) -> bool:
        return self.auctioneer() == self.rid

    def snapshot(self) -> Snapshot:
        specs = {mid: r.spec for mid, r in self.runs.items() if r.active and r.phase != Phase.OBSERVING}
        holding = frozenset((c.mission, c.subtask) for c in self.held())
        current = {(c.mission, c.subtask): (c.epoch, c.holders[0] if c.holders else "", c.state == ClaimState.DONE)
                   for c in self.claims.all()}
        return Snapshot(self.rid, self.view, self.robot_state(), specs, holding, bool(self.jobs), self.paused,
                        frozenset(self.live), current, self.auctioneer(), dict(self._accepted), self.removed,
                        frozenset(self.unrunnable))

    def robot_state(self) -> RobotState:
        """What the protocol has this robot doing (the host adds its jobs' own states)."""
        if any(a.own for a in self._inflight.values()):
            return RobotState.AUCTIONING
        if any(r.phase == Phase.PLANNING for r in self.runs.values()):
            return RobotState.REASONING
        return RobotState.IDLE

    def mode(self) -> Mode:
        return Mode.CENTRALIZED if any(r.centralized and r.active for r in self.runs.values()) else Mode.DECENTRALIZED

    def utility_message(self) -> Utility:
        return Utility(self.rid, tuple(
            UtilityValue(mid, sid, u, f)
            for mid, run in sorted(self.runs.items()) if run.active
            for sid, (u, f) in sorted(run.utilities.items())
        ))

    def progress(self, mid: str, fractions: Mapping[str, float] | None = None) -> Progress | None:
        run = self.runs.get(mid)
        if run is None:
            return None
        done = self.claims.done(mid)
        parts = tuple(
            SubtaskProgress(s, 1.0 if s in done else float((fractions or {}).get(s, 0.0)), s in done)
            for s in run.spec.mission.ids
        )
        return Progress(mid, parts, all(p.done for p in parts))

    def known_specs(self) -> list[MissionSpec]:
        return [r.spec for _, r in sorted(self.runs.items()) if r.active]

    # ------------------------------------------------------------- membership
    @_changes
    def start(self, now: float) -> list[Effect]:
        self._now = now
        return [Publish(Event(self.rid, EventType.JOINED)), CatchUp()]

    @_changes
    def on_join(self, rid: str, now: float) -> list[Effect]:
        if rid not in self.p.fleet or rid == self.rid:
            return []
        out: list[Effect] = []
        if rid not in self.live:
            self.live.add(rid)
            out.append(Journal("alive", holders=(rid,)))
        if self.cut_off:
            self.cut_off = False
            log.warning("%s: reconnected after being cut off; re-reading the claims", self.rid)
        if self._resync_at is None:
            self._resync_at = now + self.p.resync_s
        return out

    @_changes
    def on_leave(self, rid: str, now: float) -> list[Effect]:
        if rid not in self.live or rid == self.rid:
            return []
        self.live.discard(rid)
        out: list[Effect] = [Journal("declared_dead", holders=(rid,))]
        if len(self.live) == 1 and len(self.p.fleet) > 1:
            # every peer vanished at once: far likelier that we were cut off
            self.cut_off = True
            log.warning("%s: every peer vanished; assuming this robot was cut off", self.rid)
        return out

    @_changes
    def on_transport(self, isolated: bool, now: float, local: frozenset[str] = frozenset()) -> list[Effect]:
        """This robot's session lost (or regained) every link to other processes.  ``local``:
        the robots sharing the session (a gateway); when they are a majority themselves,
        losing the others cuts off the others, not them."""
        mine = (local | {self.rid}) & self.p.fleet
        if isolated and not self.cut_off and len(mine) < self.p.quorum:
            self.cut_off = True
            log.warning("%s: lost every connection; taking no one's work until reconnected", self.rid)
        elif not isolated and self.cut_off:
            self.cut_off = False
            if self._resync_at is None:
                self._resync_at = now + self.p.resync_s
        return []

    # --------------------------------------------------------------- missions
    @_changes
    def on_spec(self, spec: MissionSpec, now: float, *, late: bool = False) -> list[Effect]:
        mid = spec.mission.id
        run = self.runs.get(mid)
        if spec.stopped:
            return self._end(mid, Outcome.STOPPED, now) if run is not None and run.active else []
        if run is not None:
            if run.active or late:
                return []  # known; an old copy from a peer that has not heard of the end
            del self.runs[mid]  # announced again after it ended: a new run of that mission
            self.records.pop(mid, None)
            self.claims.forget(mid)
        if len(spec.mission.subtasks) > MAX_SUBTASKS:
            raise ValueError(f"mission {mid} has {len(spec.mission.subtasks)} sub-tasks, more than {MAX_SUBTASKS}")
        if sum(1 for r in self.runs.values() if r.active) >= MAX_ACTIVE_MISSIONS:
            self.evicted["missions"] += 1
            raise ValueError(f"{MAX_ACTIVE_MISSIONS} missions already run here; mission {mid} refused")
        self._unknown.pop(mid, None)
        participating = not spec.mission.robots or self.rid in spec.mission.robots
        phase = Phase.PLANNING if participating else Phase.OBSERVING
        run = _Run(spec, phase, record=RunRecord(spec), planning_since=now)
        if spec.mode == Mode.CENTRALIZED and participating:
            run.phase = Phase.RUNNING
        self.runs[mid] = run
        out: list[Effect] = []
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

    def _utilities(self, spec: MissionSpec, now: float) -> dict[str, tuple[float, float]]:
        m = spec.mission
        out = {}
        for st in m.subtasks:
            f = 0.0 if self.removed or name_for(m, st) in self.unrunnable else ruta.fitness(self.view, st, m)
            out[st.id] = (f * ruta.priority(now - spec.started_at, st.announced_at, m.gains.u1), f)
        return out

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
        got = {r: t for r, t in table.items() if r in expected}
        if not expected <= set(got) and now - run.planning_since < m.gains.t_out:
            return []  # not everyone has the spec yet: the next tick gathers again
        if len(set(table) & self.p.fleet) < self.p.quorum:
            return []  # too few answered to be sure this is the majority side
        plan = allocation.allocate(m, got)
        for st in m.subtasks:  # what nobody could take is retried after t_out, not at once
            run.last_retry[st.id] = now
        out: list[Effect] = []
        for sid, holders in sorted(plan.items()):
            claim = Claim(mid, sid, holders, max(got[h][sid][0] for h in holders), 1)
            out += self._apply(claim, self.rid, now)
            out.append(Publish(claim))
        run.phase = Phase.RUNNING
        log.info("%s: initial plan of %s from %d robots' utilities: %s", self.rid, mid, len(got),
                 {s: ",".join(h) for s, h in sorted(plan.items())})
        return out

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
        log.info("%s: mission %s %s", self.rid, mid, outcome.value)
        return out

    @_changes
    def on_record(self, rec: Record, now: float | None = None) -> list[Effect]:
        """A record another robot kept.  A run still active here that the others saw end
        (this robot missed its last DONE) ends too; otherwise the record is kept as it is."""
        run = self.runs.get(rec.mission)
        if run is not None and run.active:
            if now is None or abs(rec.started_at - run.spec.started_at) > 1e-9:
                return []  # another run of that mission id
            out = self._end(rec.mission, rec.outcome, now)
            self.records[rec.mission] = rec
            return out
        self.records.setdefault(rec.mission, rec)
        return []

    def held(self) -> list[Claim]:
        """This robot's held claims of missions still running."""
        return [c for c in self.claims.held_by(self.rid) if (r := self.runs.get(c.mission)) is not None and r.active]

    def answerable_claims(self) -> list[Claim]:
        """The claims a catch-up is answered with: those of missions still running, or not
        known here (an ended mission's outcome is its record)."""
        return [c for c in self.claims.all() if (r := self.runs.get(c.mission)) is None or r.active]

    @_changes
    def forget(self, mid: str) -> None:
        run = self.runs.get(mid)
        if run is not None and run.active:
            return
        self.records.pop(mid, None)
        self._drop_mission(mid)

    def _drop_mission(self, mid: str) -> None:
        """Everything kept about a mission, but its record."""
        self.runs.pop(mid, None)
        self.claims.forget(mid)
        for table in (self.writers, self._accepted):
            for k in [k for k in table if k[0] == mid]:
                del table[k]
        self._ended.pop(mid, None)
        self._asked_spec.pop(mid, None)
        self._unknown.pop(mid, None)

    @_changes
    def on_round(self, r: Round) -> None:
        """A round summary (for the record).  Raises ValueError for one no fleet robot ran."""
        if r.caller not in self.p.fleet:
            raise ValueError(f"round called by {r.caller}, not a robot of the fleet")
        run = self.runs.get(r.mission)
        if run is not None and run.record is not None and r.subtask in run.spec.mission.ids:
            run.record.on_round(r)

    # ----------------------------------------------------------------- claims
    def on_claim(self, claim: Claim, writer: str, now: float, *, late: bool = False) -> list[Effect]:
        """A claim seen on the wire, written by ``writer`` (the key's writer segment).
        ``late``: a catch-up answer, relayed by ``writer`` from what it accepted.  Raises
        ValueError (and changes nothing) if it is refused (:meth:`refusal`,
        :meth:`authority` say why)."""
        if supersedes(claim, self.claims.get(claim.mission, claim.subtask)):
            self.version += 1  # a claim that changes nothing here (a re-publication) leaves the answers be
        why = self.refusal(claim) or self.authority(claim, writer, late=late)
        if why:
            raise ValueError(why)
        out: list[Effect] = []
        mid = claim.mission
        if mid not in self.runs and supersedes(claim, self.claims.get(mid, claim.subtask)):
            # claims before their spec (a late joiner, a restart): kept for a few missions only
            if self.claims.get(mid, claim.subtask) is None and self.claims.count(mid) >= MAX_SUBTASKS:
                raise ValueError(f"{MAX_SUBTASKS} claims of unknown mission {mid} kept already")
            if mid not in self._unknown and len(self._unknown) >= MAX_UNKNOWN_MISSIONS:
                oldest, _ = self._unknown.popitem(last=False)
                self._drop_mission(oldest)
                self.evicted["unknown_missions"] += 1
            self._unknown[mid] = None
            self._unknown.move_to_end(mid)
            if now - self._last_unknown_catchup >= UNKNOWN_CATCHUP_S:
                self._last_unknown_catchup = now
                self._note_asked(mid, now)
                out.append(CatchUp(mid))
        return out + self._apply(claim, writer, now)

    def _note_asked(self, mid: str, now: float) -> None:
        self._asked_spec[mid] = now
        while len(self._asked_spec) > MAX_ACTIVE_MISSIONS + MAX_UNKNOWN_MISSIONS:
            del self._asked_spec[next(iter(self._asked_spec))]

    def refusal(self, claim: Claim) -> str:
        """Why a claim is refused whoever wrote it ('' when its shape is fine)."""
        strangers = [h for h in claim.holders if h not in self.p.fleet]
        if strangers:
            return f"claim names robot(s) not in the fleet: {', '.join(strangers)}"
        if claim.epoch < 1 or claim.epoch > MAX_EPOCH:
            return f"claim epoch {claim.epoch} is outside 1..2^53"
        if claim.state != ClaimState.RELEASED and not claim.holders:
            return f"a {claim.state.value} claim names no holder"
        if len(set(claim.holders)) != len(claim.holders):
            return "a claim names a holder twice"
        run = self.runs.get(claim.mission)
        if run is not None:
            m = run.spec.mission
            try:
                st = m.subtask(claim.subtask)
            except KeyError:
                return f"mission {claim.mission} has no sub-task {claim.subtask}"
            pool = set(st.allowed or m.robots or self.p.fleet)
            outside = [h for h in claim.holders if h not in pool]
            if outside:
                return f"{', '.join(outside)} may not take {claim.mission}/{claim.subtask}"
            if not run.active and claim.state != ClaimState.DONE:
                return f"mission {claim.mission} has ended"
        return ""

    def may_auction(self, rid: str) -> bool:
        """Could ``rid`` be the auctioneer as this robot sees the fleet (no smaller fleet robot live)?"""
        return rid in self.p.fleet and auctioneer((self.live & self.p.fleet) | {rid}) == rid

    def _lagging(self, mid: str) -> None:
        """A fleet robot's claim could not be checked against the history known here: this robot
        may have missed claims; re-read that mission's (known missions only: a stranger's
        flood must not turn into catch-ups)."""
        if mid in self.runs:
            self._unverified.add(mid)
        else:  # a mission unknown here (a restart that missed its spec and record): one slot, rate-limited
            self._lag_unknown = mid

    def authority(self, claim: Claim, writer: str, *, late: bool = False) -> str:
        """Why ``writer`` may not make this claim now ('' when it may).

        A claim is taken from its current holder or the auctioneer, the epoch advancing by
        exactly one; "done" only from a holder of the claim it finishes (or the auctioneer
        adopting that finish); in a centralized mission also from the supervisor.  A claim
        that changes nothing (a republication, an older one) is always taken.  A catch-up
        answer (``late``) is relayed by a fleet robot and cannot be checked against a
        history this robot missed; it is taken from any fleet robot.
        """
        mid, sid = claim.mission, claim.subtask
        cur = self.claims.get(mid, sid)
        run = self.runs.get(mid)
        e = cur.epoch if cur is not None else 0
        if writer == SUPERVISOR_ID:
            if run is None or not run.centralized or not run.active:
                return "claims come from the supervisor only in a centralized mission"
            if claim.state == ClaimState.DONE:
                return "the supervisor does not declare work done"
            if claim != cur and claim.epoch != e + 1:
                return f"the supervisor's claim has epoch {claim.epoch}; {e + 1} was due"
            return ""
        if writer not in self.p.fleet:
            return f"claim written by {writer}, not a robot of the fleet"
        if not supersedes(claim, cur):
            return ""  # changes nothing here
        if writer == self.rid:
            return f"a claim in this robot's own name ({self.rid}) that it did not make"
        if late:
            return ""
        held_by_writer = cur is not None and cur.state == ClaimState.HELD and writer in cur.holders
        if claim.state == ClaimState.DONE:
            if cur is None or cur.state != ClaimState.HELD or claim.epoch != e or claim.holders != cur.holders:
                self._lagging(mid)
                return (f"done of {mid}/{sid} at epoch {claim.epoch} by {','.join(claim.holders)} does not finish "
                        f"the claim known here ({cur.state.value + ' at epoch ' + str(e) if cur else 'none'})")
            if not (writer in claim.holders or self.may_auction(writer)):
                return f"done of {mid}/{sid} written by {writer}, neither a holder nor the auctioneer"
            return ""
        if claim.epoch > e + 1:
            self._lagging(mid)
            return f"claim of {mid}/{sid} jumps from epoch {e} to {claim.epoch}; epochs advance by one"
        if claim.epoch == e + 1:
            if held_by_writer or self.may_auction(writer):
                return ""
            return f"claim of {mid}/{sid} written by {writer}, neither its holder nor the auctioneer"
        # the same epoch, decided differently (two auctioneers raced): the total order settles it
        if writer in claim.holders or self.may_auction(writer):
            return ""
        return f"claim of {mid}/{sid} at epoch {e} written by {writer}, neither a holder nor the auctioneer"

    def _apply(self, claim: Claim, writer: str, now: float) -> list[Effect]:
        old = self.claims.get(claim.mission, claim.subtask)
        if not self.claims.apply(claim):
            return []
        k = (claim.mission, claim.subtask)
        self.writers[k] = writer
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
            out.append(StopJob(*k, "done" if claim.state == ClaimState.DONE else "lost"))
        if k in self.jobs and mine_now:
            self.jobs[k] = claim.epoch  # same job, more co-holders (help)
        if mine_before and not mine_now and claim.state != ClaimState.DONE and old is not None:
            if self.rid not in claim.holders and claim.epoch > old.epoch:
                out.append(Journal("lost", claim.mission, claim.subtask, old.epoch, old.holders))
                if writer != self.rid:
                    log.warning("%s: lost its claim on %s/%s (epoch %d -> %d, now %s)", self.rid, *k,
                                old.epoch, claim.epoch, ",".join(claim.holders) or "nobody")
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

    # --------------------------------------------------------------- commands
    @_changes
    def on_command(self, cmd: Command, now: float, origin: str = "") -> list[Effect]:
        """assign / release / stop / forget (device faults are the host's: they change the view).

        ``origin`` is the envelope's: commands come only from the supervisor or an operator
        (``keys.OPERATOR_IDS``), an assign only from the supervisor, for a centralized mission,
        at the next epoch.  Raises ValueError (changing nothing) otherwise."""
        if origin != SUPERVISOR_ID and origin not in OPERATOR_IDS:
            raise ValueError(f"{cmd.action.value} command from {origin or 'nobody'}: commands come only from "
                             f"the supervisor or an operator ({', '.join(sorted(OPERATOR_IDS))})")
        args = dict(cmd.args)
        if cmd.action == Action.REMOVE:
            return self._remove(args.get("reassign", "1") != "0", now)
        if cmd.action == Action.ADD:
            return self._add(now)
        if cmd.action == Action.ASSIGN:
            if self.removed:
                raise ValueError(f"{self.rid} is out of service (removed by the operator); not taking {cmd.subtask}")
            if origin != SUPERVISOR_ID:
                raise ValueError(f"assign from {origin}: only the supervisor assigns")
            holders = tuple(h for h in args.get("holders", self.rid).split(",") if h)
            try:
                utility = float(args.get("utility", "0") or 0)
            except ValueError:
                raise ValueError(f"assign: utility {args.get('utility')!r} is not a number") from None
            claim = Claim(cmd.mission, cmd.subtask, holders, utility if 0 <= utility <= 1e9 else 0.0, cmd.epoch)
            if self.rid not in holders:
                raise ValueError(f"assign to {self.rid} names other holders ({', '.join(holders)})")
            cur = self.claims.get(cmd.mission, cmd.subtask)
            if cur is not None and cur.epoch == cmd.epoch and cur.holders == holders and self.writers.get(
                    (cmd.mission, cmd.subtask)) == SUPERVISOR_ID:
                return []  # the supervisor's own claim of it came first
            why = self.refusal(claim) or self.authority(claim, SUPERVISOR_ID)
            if why:
                raise ValueError(why)
            # taken here only: the supervisor publishes the claim itself, a robot does not repeat it
            return self._apply(claim, SUPERVISOR_ID, now)
        if cmd.action == Action.RELEASE:
            k = (cmd.mission, cmd.subtask)
            out: list[Effect] = []
            if self.jobs.pop(k, None) is not None:
                out.append(StopJob(*k, "released"))
            # hand it over (once: a repeated release of what it no longer holds does nothing)
            if k not in self._handing_over:
                out += self._hand_over(*k, "released", now)
            return out
        if cmd.action == Action.STOP:
            run = self.runs.get(cmd.mission)
            return self._end(cmd.mission, Outcome.STOPPED, now) if run is not None and run.active else []
        if cmd.action == Action.FORGET:
            self.forget(cmd.mission)
        return []

    def _remove(self, reassign: bool, now: float) -> list[Effect]:
        """Out of service: zero utilities, no bids; with ``reassign`` its held sub-tasks are auctioned
        to the others now (released to the supervisor in centralized mode), else it finishes them."""
        self.removed, self._reassign = True, reassign
        log.warning("%s: %s%s", self.rid, REMOVED, "; reassigning its sub-tasks" if reassign else "")
        out: list[Effect] = [Publish(Event(self.rid, EventType.LEFT, detail=REMOVED + (
            "; its sub-tasks reassigned" if reassign else "; finishing what it holds")))]
        out += self._refresh_utilities(now)
        if reassign:
            out += self._give_up_all(now)
        return out

    def _add(self, now: float) -> list[Effect]:
        if not self.removed:
            return []
        self.removed = self._reassign = False
        log.info("%s: %s", self.rid, ADDED)
        return [Publish(Event(self.rid, EventType.JOINED, detail=ADDED)), *self._refresh_utilities(now)]

    def _refresh_utilities(self, now: float) -> list[Effect]:
        for run in self.runs.values():
            if run.active and run.phase != Phase.OBSERVING:
                run.utilities = self._utilities(run.spec, now)
        return [Publish(self.utility_message())]

    def _give_up_all(self, now: float) -> list[Effect]:
        out: list[Effect] = []
        for c in self.held():
            k = (c.mission, c.subtask)
            if k in self._handing_over or any((a.mission, a.subtask) == k for a in self._inflight.values()):
                continue
            if self.jobs.pop(k, None) is not None:
                out.append(StopJob(*k, "removed"))
            self._finished.pop(k, None)
            out += self._hand_over(c.mission, c.subtask, "removed", now)
        return out

    @_changes
    def supervisor_left(self, now: float) -> None:
        for run in self.runs.values():
            if run.centralized and run.active:
                log.warning("%s: supervisor gone; mission %s goes on decentralized", self.rid, run.spec.mission.id)
                run.spec = replace(run.spec, mode=Mode.DECENTRALIZED)

    # ---------------------------------------------------------------- the robot
    @_changes
    def on_view(self, view: Robot, now: float) -> list[Effect]:
        """The robot as it is now (battery, pose, healthy devices): utilities follow it."""
        self.view = view
        out: list[Effect] = []
        changed = False
        for run in self.runs.values():
            if run.active and run.phase != Phase.OBSERVING:
                u = self._utilities(run.spec, now)
                if any(_moved(f, run.utilities.get(s, (0.0, 0.0))[1]) for s, (_, f) in u.items()):
                    changed = True
                run.utilities = u
        if changed:
            out.append(Publish(self.utility_message()))
        return out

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
        call = Call("done", self.rid, self._finished[k], c.holders if c else (self.rid,))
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
            log.warning("%s: %s/%s finished but the others say it moved on; not declaring it done", self.rid, mid, sid)
            return []
        if len({b.robot for b in bids if b.available} | {self.rid}) < self.p.quorum:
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
        return out + self._hand_over(mid, sid, "sensor_failed", now)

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
        return out + self._hand_over(mid, sid, "behaviour_missing", now)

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
        return self._call(mid, sid, "help", frozenset({self.rid}), now, add=True)

    def _hand_over(self, mid: str, sid: str, reason: str, now: float) -> list[Effect]:
        """Give up a held sub-task: release it to the supervisor, or auction it to the team."""
        run = self.runs.get(mid)
        c = self.claims.get(mid, sid)
        if run is None or not run.active or c is None or c.state != ClaimState.HELD or self.rid not in c.holders:
            return []
        if run.centralized:
            rel = Claim(mid, sid, tuple(h for h in c.holders if h != self.rid), 0.0, c.epoch + 1, ClaimState.RELEASED)
            return [Journal("release", mid, sid, c.epoch, c.holders), *self._apply(rel, self.rid, now), Publish(rel)]
        self._handing_over.add((mid, sid))
        self._handover_why[(mid, sid)] = reason
        return self._call(mid, sid, reason, frozenset({self.rid}), now)

    # --------------------------------------------------------------- auctions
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
        call = Call(reason, self.rid, dead=exclude if reason == "crash" else frozenset())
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
        if not self.can_decide(now):
            if a.own:
                self._handing_over.add(k)  # retried once quorum is back
            return []
        st = run.spec.mission.subtask(sid)
        valid_bidders = (self.live | {self.rid}) & self.p.fleet
        bids = [b for b in bids if b.mission == mid and b.subtask == sid and b.robot in valid_bidders]
        answered = {b.robot for b in bids} | {self.rid}
        finished = max((b for b in bids if b.done_epoch > 0 and b.done_holders), key=lambda b: b.done_epoch, default=None)
        if finished is not None and a.reason in ("crash", "unassigned") and (cur is None or cur.epoch <= finished.done_epoch):
            # someone accepted a finish of it: the work was done; adopt the finish, redo nothing
            done = Claim(mid, sid, finished.done_holders, 0.0, finished.done_epoch, ClaimState.DONE)
            if not self.refusal(done):
                log.info("%s: %s/%s was finished by %s (accepted by %s); adopting it", self.rid, mid, sid,
                         finished.done_holders[0], finished.robot)
                return self._apply(done, self.rid, now) + [Publish(done)]
        vetoed = any(b.veto for b in bids)
        if len(answered) < self.p.quorum or vetoed:
            # not provably on the majority side, or the "dead" holder is alive to others: no new epoch
            if a.own:
                self._handing_over.add(k)
            if vetoed:
                run.orphan_since[sid] = now
                self._note_asked(mid, now)
                log.info("%s: crash auction %s/%s vetoed; re-reading its claims", self.rid, mid, sid)
                return [CatchUp(mid)]
            log.info("%s: auction %s/%s (%s) decided nothing: %s", self.rid, mid, sid, a.reason,
                     "a bidder still sees the holder" if vetoed else f"{len(answered)} of {self.p.quorum} needed answered")
            return []
        gone = frozenset() if a.add else a.exclude
        old = a.old
        keep = tuple(h for h in (old.holders if old and old.state == ClaimState.HELD else ()) if h in self.live and h not in gone)
        need = 1 if a.add else st.robots - len(keep)
        if need <= 0:
            return []
        eligible = [b for b in bids if b.robot not in a.exclude and b.robot not in keep]
        winners = rules.decide_many(eligible, need)
        epoch = (cur.epoch if cur else 0) + 1
        expected = {r for r in (self.live & self.p.fleet) if r not in a.exclude}
        summary = Round(mid, sid, self.rid, a.reason, tuple(bids), ",".join(b.robot for b in winners), epoch,
                        tuple(sorted(expected - answered)), latency_ms)
        run.last_retry[sid] = now
        if winners or (keep and a.add):
            claim = Claim(mid, sid, keep + tuple(b.robot for b in winners), max((b.utility for b in winners), default=0.0), epoch)
        else:
            if (cur is None or cur.state == ClaimState.RELEASED) and not keep:
                return [Publish(summary)]  # still nobody fit: no new epoch, the retry goes on
            claim = Claim(mid, sid, keep, 0.0, epoch, ClaimState.RELEASED if not keep else ClaimState.HELD)
        out: list[Effect] = []
        if old is not None and self.rid in old.holders and self.rid not in claim.holders:
            out.append(Journal("release", mid, sid, old.epoch, old.holders))
        self.on_round(summary)
        out += self._apply(claim, self.rid, now)
        out += [Publish(claim), Publish(summary)]  # the hand-over first; the summary for the tools after it
        log.info("%s: auction %s/%s (%s): %s in %.1f ms", self.rid, mid, sid, a.reason, summary.winner or "no winner", latency_ms)
        return out

    # ------------------------------------------------------------------- tick
    def tick(self, now: float) -> list[Effect]:
        """Timers: quorum and fencing, the initial plan, orphans, retries, jobs, republishing."""
        self._now = now
        out: list[Effect] = []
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
        fresh = self.has_quorum()
        if fresh and self._unfresh_since is not None:
            # quorum is back: what happened meanwhile is unknown here until the claims are re-read
            self._unfresh_since = None
            self._resyncing = True
            self.version += 1
            out.append(CatchUp(records=self._running()))
        if fresh:
            fresh = not self._resyncing
        elif self._unfresh_since is None:
            self._unfresh_since = now
            self.version += 1
            if self.jobs:
                log.warning("%s: no quorum (%d of %d needed); pausing its work", self.rid, self.p.quorum, len(self.p.fleet))
        elif self.jobs and now - self._unfresh_since >= self.p.fence_s:
            for k in list(self.jobs):
                out.append(StopJob(*k, "fenced"))
            self.jobs.clear()
        for mid in sorted(self._unverified):
            if now - self._asked_spec.get(mid, -math.inf) >= self.p.resync_s:
                self._note_asked(mid, now)
                out.append(CatchUp(mid))
        self._unverified.clear()
        if self._lag_unknown and now - self._last_unknown_catchup >= UNKNOWN_CATCHUP_S:
            # e.g. a done claim of a mission that ended while this robot was down: fetch its record
            self._last_unknown_catchup = now
            self._note_asked(self._lag_unknown, now)
            out.append(CatchUp(self._lag_unknown, records=(self._lag_unknown,)))
            self._lag_unknown = ""
        if self._resync_at is not None and now >= self._resync_at:
            self._resync_at = None
            out.append(CatchUp(records=self._running()))
            out += self._republish(done_too=True)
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
                    out.append(Gather(self._token, mid, Call("plan", self.rid), expected, m.gains.t_out))
                continue
            for st in m.subtasks:
                c = self.claims.get(mid, st.id)
                if c is not None and c.state == ClaimState.DONE:
                    continue
                if c is None or c.state == ClaimState.RELEASED:
                    if decide and now - run.last_retry.get(st.id, -math.inf) >= m.gains.t_out:
                        run.last_retry[st.id] = now
                        out += self._call(mid, st.id, "unassigned", frozenset(), now)
                    continue
                dead = frozenset(h for h in c.holders if h not in self.live)
                if not dead:
                    run.orphan_since.pop(st.id, None)
                    continue
                since = run.orphan_since.setdefault(st.id, now)
                if decide and now - since >= self.p.orphan_wait_s:
                    out += self._call(mid, st.id, "crash", dead, now)
                elif (now - since >= self.p.orphan_wait_s + m.gains.t_out
                      and now - self._asked_spec.get(mid, -math.inf) >= 2 * self.p.orphan_wait_s):
                    # an orphan the auctioneer did not resolve within its wait and one call for bids:
                    # perhaps its DONE never reached this robot (at the wait's end itself, every robot
                    # asked at once while the auctioneer's call went out)
                    self._note_asked(mid, now)
                    out.append(CatchUp(mid))
        for k in sorted(self._finished):
            c = self.claims.get(*k)
            if fresh and c is not None and c.holders and c.holders[0] == self.rid:
                out += self._confirm(k, now)
        for k in sorted(self._handing_over):
            if fresh and not any((a.mission, a.subtask) == k for a in self._inflight.values()):
                out += self._call(*k, self._handover_why.get(k, "sensor_failed"), frozenset({self.rid}), now)
        if len(self._handover_why) > len(self._handing_over):
            self._handover_why = {k: v for k, v in self._handover_why.items() if k in self._handing_over}
        if fresh:
            out += self._start_jobs(now)
        if out:  # what tick changes without effects is bumped where it changes
            self.version += 1
        if now - self._last_republish >= self.p.republish_s:
            out += self._republish(done_too=False)  # re-publishing changes nothing here
        return out

    def next_deadline(self, now: float) -> float | None:
        """The earliest time after ``now`` at which :meth:`tick` has a timer to act on (an
        orphan's wait, the fencing delay, a re-sync), so a host can tick then rather than at
        its next period; None when no such timer runs.  Periodic timers are left to the period."""
        at = []
        if self.jobs and self._unfresh_since is not None:
            at.append(self._unfresh_since + self.p.fence_s)
        if self._resync_at is not None:
            at.append(self._resync_at)
        for run in self.runs.values():
            if run.active and not run.centralized:
                for since in run.orphan_since.values():
                    at += (since + self.p.orphan_wait_s, since + self.p.orphan_wait_s + run.spec.mission.gains.t_out)
        return min((t for t in at if t > now), default=None)

    def _running(self) -> tuple[str, ...]:
        return tuple(sorted(mid for mid, r in self.runs.items() if r.active))

    def _republish(self, *, done_too: bool) -> list[Effect]:
        self._last_republish = self._now
        out: list[Effect] = []
        for c in self.claims.all():
            run = self.runs.get(c.mission)
            mine = bool(c.holders) and c.holders[0] == self.rid
            wrote = self.writers.get((c.mission, c.subtask)) == self.rid and run is not None and run.active
            if run is None or not (mine or wrote):
                continue  # the first holder, and whoever wrote the current claim, keep it alive
            lingering = run.phase == Phase.COMPLETE and self._now - self._ended.get(c.mission, -math.inf) <= 5 * self.p.republish_s
            if (c.state == ClaimState.HELD and run.active) or (c.state == ClaimState.DONE and (done_too or run.active or lingering)):
                out.append(Publish(c))
        return out

    def _start_jobs(self, now: float) -> list[Effect]:
        """Start the first ready held sub-task when nothing runs (one job at a time)."""
        if self.removed and self._reassign:
            return self._give_up_all(now)  # given something meanwhile (an old plan, a supervisor)
        if self.jobs:
            return []
        held = [c for c in self.claims.held_by(self.rid) if c.mission in self.runs and self.runs[c.mission].active]
        held.sort(key=lambda c: (c.mission, self.runs[c.mission].spec.mission.ids.index(c.subtask)))
        out: list[Effect] = []
        for c in held:
            k = (c.mission, c.subtask)
            if k in self._handing_over or k in self._finished or any((a.mission, a.subtask) == k for a in self._inflight.values()):
                continue
            m = self.runs[c.mission].spec.mission
            st = m.subtask(c.subtask)
            if not ruta.eligible(self.view, st, m):
                # a device it needs failed since it was given to us: hand it on now
                out += self._hand_over(c.mission, c.subtask, "sensor_failed", now)
                continue
            if name_for(m, st) in self.unrunnable:  # given to us anyway (a supervisor, an old plan)
                out += self._hand_over(c.mission, c.subtask, "behaviour_missing", now)
                continue
            if all(d in self.claims.done(c.mission) for d in st.after):
                self.jobs[k] = c.epoch
                out.append(StartJob(c.mission, c.subtask, c.epoch, c.holders))
                break
        return out
