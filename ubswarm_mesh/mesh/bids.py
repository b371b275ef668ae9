"""Bids: what a robot answers to a call, computed from an immutable snapshot of its coordinator.

Pure.  The proxy's bid queryable calls :func:`bid_from` on the coordinator's
last :class:`Snapshot` without taking any lock, so a call for bids never
waits for the robot's step or its HAL.  The vetoes are the coordinator's
safety rules seen from the answering side (docs/design.md "Rules").
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from .. import ruta
from ..kb.model import Robot
from ..wire.messages import Bid, MissionSpec, RobotState, Utility
from .behaviours import name_for
from .effects import Call, CallReason

__all__ = ["Snapshot", "bid_from", "AUCTIONEER_REASONS", "Answer", "answer_call", "gather_reply", "gathered_table"]


@dataclass(frozen=True, slots=True)
class Snapshot:
    """What a bid is computed from: immutable, so a call for bids never waits for the robot."""

    rid: str
    view: Robot
    state: RobotState
    specs: Mapping[str, MissionSpec]  # active missions this robot takes part in
    holding: frozenset[tuple[str, str]]
    busy: bool  # a job runs
    paused: bool
    live: frozenset[str] = frozenset()
    current: Mapping[tuple[str, str], tuple[int, str, bool]] = field(default_factory=dict)  # key -> (epoch, first holder, done)
    auctioneer: str | None = None  # whom this robot takes for the auctioneer
    accepted: Mapping[tuple[str, str], tuple[int, tuple[str, ...]]] = field(default_factory=dict)  # finishes accepted
    removed: bool = False  # out of service (the operator's remove)
    unrunnable: frozenset[str] = frozenset()  # behaviours this machine cannot load
    utility: Utility | None = None  # the utilities it shares (a gathering's answer)
    # finishes whose first holder published its DONE on its own key: key -> {(epoch, holders)}
    proposed: Mapping[tuple[str, str], frozenset[tuple[int, tuple[str, ...]]]] = field(default_factory=dict)
    suspects: frozenset[str] = frozenset()  # holders this robot saw overrun a sub-task
    proposals: bool = True  # a finish is accepted only once its holder published it (False: an honest fleet)


AUCTIONEER_REASONS = frozenset({CallReason.CRASH, CallReason.UNASSIGNED, CallReason.PLAN, CallReason.OVERRUN})  # calls only the auctioneer may make


def bid_from(snap: Snapshot, mid: str, sid: str, call: Call, t_now: float) -> Bid:
    """This robot's bid.  A busy robot bids too (the sub-task joins its schedule), except
    on a call for help, which needs a robot that can come now.

    Vetoes (``veto=True``): a call only the auctioneer may make, from a robot this
    one does not take for the auctioneer (it sees a live robot with a smaller id);
    a crash auction for holders this robot still sees alive, or for a sub-task it
    knows done; a confirmation of a finish when the sub-task moved on.  A finish is accepted
    only when its first holder published it (``Snapshot.proposed``).
    """
    cur = snap.current.get((mid, sid))
    known = cur[0] if cur is not None else 0  # the epoch it holds, for the caller's check (Auctions.on_bids)
    no = Bid(snap.rid, mid, sid, 0.0, 0.0, available=False, veto=True)
    if call.reason in AUCTIONEER_REASONS and call.caller and call.caller != snap.auctioneer:
        return no
    acc = snap.accepted.get((mid, sid))
    if call.reason == CallReason.CRASH and call.dead & snap.live:
        # the "dead" holder is live here (back from a restart, say): a veto, even when a finish of
        # it was accepted here, as a done report is no veto and the caller would redo the work
        # beside a holder that works it again
        return no
    if call.reason in (CallReason.CRASH, CallReason.UNASSIGNED) and acc is not None:
        # a finish was accepted here: if a majority accepted it, it is done; say so
        return Bid(snap.rid, mid, sid, 0.0, 0.0, available=False, veto=True, done_epoch=acc[0], done_holders=acc[1],
                   held_epoch=known)
    if call.reason == CallReason.CRASH and cur is not None and cur[2]:
        return no
    if call.reason == CallReason.OVERRUN and (not call.dead or not call.dead <= snap.suspects or (cur is not None and cur[2])):
        return no  # this robot's own clock does not say that holder overran: no auction on the caller's word
    if snap.rid in snap.suspects:
        return Bid(snap.rid, mid, sid, 0.0, 0.0, available=False)
    if call.reason == CallReason.DONE:
        # available = "I accept it is done"; a robot whose view may be stale (no quorum, or
        # claims not yet re-read) abstains rather than vote
        e = call.epoch
        first = call.holders[0] if call.holders else ""
        moved = cur is not None and (cur[0] > e or (cur[0] == e and cur[1] != first) or (cur[2] and cur[0] != e))
        moved = moved or (acc is not None and (acc[0] > e or (acc[0] == e and acc[1][:1] != (first,))))
        unproposed = snap.proposals and (e, call.holders) not in snap.proposed.get((mid, sid), frozenset())
        if snap.paused or (not moved and (cur is None or cur[0] != e or unproposed)):
            # stale here, a claim this robot never saw, or a finish its holder did not publish
            # (a caller in the holder's name): abstain rather than vouch for it
            return Bid(snap.rid, mid, sid, 0.0, 0.0, available=False)
        if not moved:
            return Bid(snap.rid, mid, sid, 0.0, 0.0)
        # the veto names the newer claim it knows: the caller can re-read it, not take its word
        newer = max(known, acc[0] if acc is not None else 0)
        return Bid(snap.rid, mid, sid, 0.0, 0.0, available=False, veto=True, held_epoch=newer)
    spec = snap.specs.get(mid)
    if spec is None:
        return Bid(snap.rid, mid, sid, 0.0, 0.0, available=False, held_epoch=known)
    m = spec.mission
    try:
        st = m.subtask(sid)
    except KeyError:
        return Bid(snap.rid, mid, sid, 0.0, 0.0, available=False, held_epoch=known)
    f = 0.0 if snap.unrunnable and name_for(m, st) in snap.unrunnable else ruta.fitness(snap.view, st, m)
    u = f * ruta.priority(t_now - spec.started_at, st.announced_at, m.gains.u1)
    ok = (
        f > 0
        and (mid, sid) not in snap.holding
        and not (snap.busy and call.reason == CallReason.HELP)
        and snap.state != RobotState.FAILED
        and not snap.paused
        and not snap.removed
    )
    return Bid(snap.rid, mid, sid, u, f, available=ok, held_epoch=known)


@dataclass(frozen=True, slots=True)
class Answer:
    """A robot's answer to a call: its bid, and whether the answer committed this robot to
    something it must remember (the host then hands the call to :meth:`Coordinator.on_answered`):
    it accepted another's finish, or it answered a crash auction without a veto (it vouched
    that the holders named dead are gone)."""

    bid: Bid
    remember: bool = False


def answer_call(snap: Snapshot, mid: str, sid: str, call: Call, t_now: float) -> Answer:
    """The one rule for answering a call for bids or a confirmation (pure, from the snapshot)."""
    bid = bid_from(snap, mid, sid, call, t_now)
    if call.caller == snap.rid:
        return Answer(bid)
    accepts = call.reason == CallReason.DONE and bid.available
    vouches = call.reason == CallReason.CRASH and not bid.veto
    return Answer(bid, accepts or vouches)


def gather_reply(snap: Snapshot, call: Call) -> Utility | None:
    """What a robot answers a gathering with: its shared utilities, except to a call for an
    initial plan by a robot it does not take for the auctioneer (None: no answer), and but for
    the missions it knows claims of: a mission planned already is not planned again (an
    auctioneer back from a restart that could not yet check the claims relayed to it)."""
    if call.reason == CallReason.PLAN and call.caller != snap.auctioneer:
        return None
    u = snap.utility
    if u is None or call.reason != CallReason.PLAN or not snap.current:
        return u
    planned = {m for m, _ in snap.current}
    return Utility(u.robot, tuple(v for v in u.values if v.mission not in planned))


def gathered_table(mission: str, replies: Iterable[Utility]) -> dict[str, dict[str, tuple[float, float]]]:
    """The gatherer's table of one mission's utilities (robot -> sub-task -> (utility, fitness))."""
    table: dict[str, dict[str, tuple[float, float]]] = {}
    for u in replies:
        vals = {v.subtask: (v.utility, v.fitness) for v in u.values if v.mission == mission}
        if vals:
            table[u.robot] = vals
    return table
