"""Auction rules (Algorithm 2): who wins a call for bids.

Pure, no I/O, no clock: the caller collects :class:`Bid` replies within t_out
and calls :func:`decide` (the supervisor) or :func:`decide_many` (the
coordinator, for a team).

Ranking: a valid bid is available, has finite non-negative utility and
fitness, and fitness above ``min_fitness``.  Valid bids rank by
``(utility, fitness)`` descending, then robot id ascending, so there is
exactly one winner whatever order the bids arrived in.  Fitness (eq. 6 with
priority 1) breaks ties when every bidder has the same priority, e.g. at the
instant a sub-task is announced, where eq. 5 gives priority 0.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from .wire.messages import Bid

__all__ = ["valid", "rank_key", "decide", "decide_many"]


def valid(bid: Bid, *, min_fitness: float = 0.0) -> bool:
    """Does ``bid`` take part in the auction at all?"""
    return (
        bid.available
        and math.isfinite(bid.utility)
        and math.isfinite(bid.fitness)
        and bid.utility >= 0
        and bid.fitness > min_fitness
    )


def rank_key(bid: Bid) -> tuple[float, float, str]:
    """Sort key: ascending order puts the winner first."""
    return (-bid.utility, -bid.fitness, bid.robot)


def _ranked(bids: Iterable[Bid], min_fitness: float) -> list[Bid]:
    bids = list(bids)
    targets = {(b.mission, b.subtask) for b in bids}
    if len(targets) > 1:
        raise ValueError(f"bids for more than one sub-task in one auction: {sorted(targets)}")
    best: dict[str, Bid] = {}
    for b in bids:
        if valid(b, min_fitness=min_fitness):
            cur = best.get(b.robot)
            if cur is None or rank_key(b) < rank_key(cur):
                best[b.robot] = b
    return sorted(best.values(), key=rank_key)


def decide(bids: Iterable[Bid], *, min_fitness: float = 0.0) -> Bid | None:
    """The winning bid, or None when no bid is valid.

    Raises ValueError if the bids are not all for one (mission, sub-task).
    """
    ranked = _ranked(bids, min_fitness)
    return ranked[0] if ranked else None


def decide_many(bids: Iterable[Bid], n: int, *, min_fitness: float = 0.0) -> tuple[Bid, ...]:
    """The ``n`` best bids of distinct robots, best first.

    Fewer than ``n`` come back when fewer robots bid validly: a sub-task
    needing ``n`` robots at once cannot start with them (call for help).
    A robot bidding twice counts once, with its better bid.
    """
    if n < 1:
        raise ValueError(f"n (robots needed) must be >= 1, got {n!r}")
    return tuple(_ranked(bids, min_fitness)[:n])
