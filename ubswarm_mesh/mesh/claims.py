"""Who holds what: the claim table every proxy keeps, and the rules that make views converge.

Pure logic (no I/O).  Each proxy applies every claim it sees; the same rules
on the same claims give the same table everywhere:

* DONE is final: a DONE claim beats every claim that is not DONE, whatever
  its epoch (a hand-over decided while the finish was in flight must not
  undo it);
* otherwise a higher epoch wins (epochs strictly increase at each hand-over);
* at the same epoch, DONE beats HELD beats RELEASED, then the claim of the
  smaller decider id (``Claim.by``), then the smaller holder tuple (needed only
  when two auctioneers raced with different live views, or one equivocated).

Who runs an auction is also decided here, so that exactly one survivor runs
each: the holder itself for its own failure or call for help, otherwise the
live robot with the smallest id.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass

from ..auction import rank_key, valid
from ..wire.messages import Bid, Claim, ClaimState

__all__ = ["ClaimTable", "supersedes", "auctioneer", "Orphan", "decision_refusal"]

_STATE_RANK = {ClaimState.DONE: 2, ClaimState.HELD: 1, ClaimState.RELEASED: 0}
_DONE = ClaimState.DONE  # read once: an enum member's lookup costs more than the comparison


def supersedes(new: Claim, old: Claim | None) -> bool:
    """True if ``new`` should replace ``old`` for the same (mission, sub-task)."""
    if old is None:
        return True
    if new is old:  # the very claim heard again (the table keeps what it was given)
        return False
    new_done, old_done = new.state == _DONE, old.state == _DONE
    if new_done != old_done:
        return new_done
    if new.epoch != old.epoch:
        return new.epoch > old.epoch
    if new == old:
        return False
    if new.state != old.state:
        return _STATE_RANK[new.state] > _STATE_RANK[old.state]
    # two decisions at one epoch (two auctioneers raced): the smaller decider id wins, a rule no
    # writer controls (a writer is its decider, and ids are the fleet file's); then the smaller
    # holder tuple (one decider equivocating).  Not the utility: its writer picks it.
    return (new.by == "", new.by, new.holders) < (old.by == "", old.by, old.holders)


def auctioneer(live: Iterable[str]) -> str | None:
    """The one live robot that runs auctions nobody else owns (orphans, joins)."""
    return min(live, default=None)  # the smallest id (asked at every tick and claim: no sort)


@dataclass(frozen=True, slots=True)
class Orphan:
    claim: Claim
    dead: tuple[str, ...]  # holders no longer alive


class ClaimTable:
    """Latest claim per (mission, sub-task), grouped by mission (a mission's claims are one lookup)."""

    def __init__(self) -> None:
        self._claims: dict[str, dict[str, Claim]] = {}

    def apply(self, claim: Claim) -> bool:
        """Apply a claim seen on the wire (or made here); True if it changed the table."""
        m = self._claims.setdefault(claim.mission, {})
        if supersedes(claim, m.get(claim.subtask)):
            m[claim.subtask] = claim
            return True
        if not m:
            del self._claims[claim.mission]
        return False

    def discard(self, mission: str, subtask: str) -> None:
        """Forget the claim of one key, so that an older one may be applied in its place: the one
        exception to :func:`supersedes`, for a decision a quorum never took, taken back
        (``Coordinator.on_caught_up``)."""
        m = self._claims.get(mission)
        if m is not None:
            m.pop(subtask, None)
            if not m:
                del self._claims[mission]

    def get(self, mission: str, subtask: str) -> Claim | None:
        m = self._claims.get(mission)
        return None if m is None else m.get(subtask)

    def epoch(self, mission: str, subtask: str) -> int:
        c = self.get(mission, subtask)
        return c.epoch if c else 0

    def mission(self, mission: str) -> dict[str, Claim]:
        return dict(self._claims.get(mission, {}))

    def count(self, mission: str) -> int:
        return len(self._claims.get(mission, ()))

    def missions(self) -> list[str]:
        return list(self._claims)

    def held_by(self, rid: str) -> list[Claim]:
        return [c for m in self._claims.values() for c in m.values() if c.state == ClaimState.HELD and rid in c.holders]

    def done(self, mission: str) -> set[str]:
        return {s for s, c in self._claims.get(mission, {}).items() if c.state == ClaimState.DONE}

    def orphans(self, live: set[str]) -> list[Orphan]:
        """HELD claims some of whose holders are not alive, in a stable order."""
        out = []
        for c in self.all():
            if c.state != ClaimState.HELD:
                continue
            dead = tuple(h for h in c.holders if h not in live)
            if dead:
                out.append(Orphan(c, dead))
        return out

    def forget(self, mission: str) -> None:
        self._claims.pop(mission, None)

    def all(self) -> list[Claim]:
        return [m[s] for mid in sorted(self._claims) for m in (self._claims[mid],) for s in sorted(m)]

    def __len__(self) -> int:
        return sum(len(m) for m in self._claims.values())


def decision_refusal(claim: Claim, cur: Claim | None, writer: str, *, auctioneer: bool,
                     departed: Collection[str] | None = None,
                     bound: Callable[[str], float] | None = None) -> str | None:
    """Why ``writer`` may not publish ``claim`` (HELD or RELEASED, at ``cur``'s epoch or the next)
    as a new holder set over ``cur``: None when the change follows from what any receiver can check.

    * A holder of ``cur`` may release: drop holders (itself included) at the next epoch, never
      adding one nor raising the utility.
    * Anything else is a decision: written by its decider (``claim.by == writer``), a holder of
      ``cur`` (its own hand-over, a call for help) or the auctioneer (``auctioneer``: the
      receiver's own view).  Every added holder has a valid bid among ``claim.bids``, no valid
      bid of a robot left out ranks above an added one (:func:`~ubswarm_mesh.auction.rank_key`),
      the utility is no more than the added holders' bids, and only the auctioneer may add itself.
    * A holder is dropped only by itself, or when it is among ``departed`` (the receiver's own
      view: robots it sees gone or suspects; None: not checked): no decider takes live work away.
    * No added holder's bid exceeds ``bound(holder)``, what its fleet entry makes possible (an
      honest decider caps every bid at it; None: not checked).

    The bids are relayed by the decider: their authorship is not proven here (a lying decider
    can misreport other robots' bids; see docs/threat-model.md).  Pure."""
    prev = cur.holders if cur is not None and cur.state == ClaimState.HELD else ()
    e = cur.epoch if cur is not None else 0
    added = [h for h in claim.holders if h not in prev]
    base = cur.utility if cur is not None and cur.state == ClaimState.HELD else 0.0
    if writer in prev and not added and claim.epoch == e + 1:
        if claim.utility > base * (1 + 1e-9):
            return f"holder {writer} raised the utility of {claim.subtask} from {base:g} to {claim.utility:g}"
        return None  # a release (or a co-holder dropped) by a holder
    if claim.by != writer:
        return (f"a new holder set of {claim.subtask} decided by {claim.by or 'nobody'} and written by {writer}: "
                "only its decider publishes it")
    if not (auctioneer or writer in prev):
        return f"{writer} decided a holder set of {claim.subtask}, neither its holder nor the auctioneer"
    if writer in added and not auctioneer:
        return f"{writer} added itself to the holders of {claim.subtask}"
    # (also at one epoch: a decider that wins the tie-break by its id must not take live work either)
    if departed is not None:
        taken = sorted(h for h in prev if h not in claim.holders and h != writer and h not in departed)
        if taken:
            return f"{writer} dropped {', '.join(taken)} from {claim.subtask}, live and not suspect here"
    ours = [b for b in claim.bids if b.mission == claim.mission and b.subtask == claim.subtask and valid(b)]
    best: dict[str, Bid] = {}
    for b in ours:
        if b.robot not in best or rank_key(b) < rank_key(best[b.robot]):
            best[b.robot] = b
    won = []
    for h in added:
        if h not in best:
            return f"{h} was added to the holders of {claim.subtask} without a valid bid in the round"
        if bound is not None and max(best[h].utility, best[h].fitness) > bound(h) * (1 + 1e-9):
            return (f"{h}'s bid for {claim.subtask} ({best[h].utility:g}) exceeds what its fleet entry makes "
                    f"possible ({bound(h):g})")
        won.append(best[h])
    if not won:
        if claim.utility > base * (1 + 1e-9):
            return f"the utility of {claim.subtask} rose from {base:g} to {claim.utility:g} with nobody added"
        return None
    top = max(b.utility for b in won)
    if claim.utility > top * (1 + 1e-9):
        return f"claim utility {claim.utility:g} of {claim.subtask} exceeds its winners' bids ({top:g})"
    if claim.epoch > 1:  # the initial plan (epoch 1) is an allocation of the whole mission, not per sub-task
        worst = max(rank_key(b) for b in won)
        better = sorted(r for r, b in best.items() if r not in claim.holders and rank_key(b) < worst)
        if better:
            return f"bid(s) of {', '.join(better)} rank above a winner of {claim.subtask}"
    return None
