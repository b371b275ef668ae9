"""Who holds what: the claim table every proxy keeps, and the rules that make views converge.

Pure logic (no I/O).  Each proxy applies every claim it sees; the same rules
on the same claims give the same table everywhere:

* DONE is final: a DONE claim beats every claim that is not DONE, whatever
  its epoch (a hand-over decided while the finish was in flight must not
  undo it);
* otherwise a higher epoch wins (epochs strictly increase at each hand-over);
* at the same epoch, DONE beats HELD beats RELEASED, then the higher utility,
  then the lexicographically smaller holder tuple (a deterministic tie-break,
  needed only when two auctioneers raced with different live views).

Who runs an auction is also decided here, so that exactly one survivor runs
each: the holder itself for its own failure or call for help, otherwise the
live robot with the smallest id.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from ..wire.messages import Claim, ClaimState

__all__ = ["ClaimTable", "supersedes", "auctioneer", "Orphan"]

_STATE_RANK = {ClaimState.DONE: 2, ClaimState.HELD: 1, ClaimState.RELEASED: 0}


def supersedes(new: Claim, old: Claim | None) -> bool:
    """True if ``new`` should replace ``old`` for the same (mission, sub-task)."""
    if old is None:
        return True
    new_done, old_done = new.state == ClaimState.DONE, old.state == ClaimState.DONE
    if new_done != old_done:
        return new_done
    if new.epoch != old.epoch:
        return new.epoch > old.epoch
    if new == old:
        return False
    kn = (_STATE_RANK[new.state], new.utility, tuple(-ord(c) for c in ",".join(new.holders)))
    ko = (_STATE_RANK[old.state], old.utility, tuple(-ord(c) for c in ",".join(old.holders)))
    return kn > ko


def auctioneer(live: Iterable[str]) -> str | None:
    """The one live robot that runs auctions nobody else owns (orphans, joins)."""
    ids = sorted(live)
    return ids[0] if ids else None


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
