"""Maximum-weight matching of robot capacity to sub-task slots, teams all or nothing.

Pure, no I/O; the planner's stages (:mod:`.planner`) call :func:`slot_match`.
The matrix ``big`` has one row per entry of robot capacity (a robot, or one
of its copies) and one column per *slot*; ``slot[s]`` is the sub-task of
slot ``s`` and ``need[j]`` how many robots sub-task ``j`` needs (its
slots); the slots of one sub-task are alike (equal columns).  A weight
``<= 0`` means the pair does not fit.  A sub-task needing several robots is
filled completely or not at all.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from .assignment import linear_sum_assignment

__all__ = ["EXACT_MULTI", "SHORTCUT_CELLS", "slot_match", "best_match", "partly_filled", "keeping",
           "all_or_nothing"]

EXACT_MULTI = 4  # multi-robot sub-tasks in one matching: every keep set tried up to this many
SHORTCUT_CELLS = 20_000  # matrices up to this size try the conflict-free maxima first


def slot_match(big: np.ndarray, slot: np.ndarray, need: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """(rows, slots) of the best matching with every multi-robot sub-task whole or empty."""
    if slot.size and slot.min() == slot.max():  # one sub-task: its slots are alike
        q = slot.size
        col = big[:, 0]
        top = np.lexsort((np.arange(col.size), -col))[:q]
        top = top[col[top] > 0]
        if top.size < q:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        return np.sort(top), np.arange(q)
    match = best_match(big)
    if partly_filled(match, slot, need).size:
        match = all_or_nothing(big, slot, need, match)
    return match


def best_match(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-weight assignment of ``w``'s rows to its columns; only pairs of positive weight.

    On a small matrix where every column's best row is a different row (or every row's
    best column a different column) that is the answer: it reaches the bound of the
    column (row) maxima.  Otherwise :func:`.assignment.linear_sum_assignment` (SciPy's
    answer; up to 10,000 cells without importing SciPy).
    """
    if w.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    for axis in (0, 1) if w.size <= SHORTCUT_CELLS else ():
        arg = w.argmax(axis=axis)
        best = w.max(axis=axis)
        used = best > 0
        if np.unique(arg[used]).size == int(used.sum()):
            other = np.flatnonzero(used)
            return (arg[used], other) if axis == 0 else (other, arg[used])
    r, c = linear_sum_assignment(w, maximize=True)
    ok = w[r, c] > 0
    return r[ok], c[ok]


def partly_filled(match: tuple[np.ndarray, np.ndarray], slot: np.ndarray, need: np.ndarray) -> np.ndarray:
    """Multi-robot sub-tasks with some but not all of their slots filled."""
    got = np.bincount(slot[match[1]], minlength=need.size)
    return np.flatnonzero((need > 1) & (got > 0) & (got < need))


def keeping(big: np.ndarray, slot: np.ndarray, need: np.ndarray, keep: Sequence[int]
            ) -> tuple[float, tuple[np.ndarray, np.ndarray]] | None:
    """The best matching that fills every multi-robot sub-task of ``keep`` completely and
    leaves the other multi-robot ones out: (score, match), or None if it cannot."""
    kept = np.isin(slot, keep)
    cols = np.flatnonzero((need[slot] == 1) | kept)
    sub = big[:, cols]
    bonus = float(slot.size + 1) * float(big.max(initial=0.0))  # outweighs any matching
    k, s = best_match(sub + np.where((sub > 0) & kept[cols], bonus, 0.0))
    got = np.bincount(slot[cols[s]], minlength=need.size)
    if np.any(got[list(keep)] < need[list(keep)]):
        return None
    return float(sub[k, s].sum()), (k, cols[s])


def all_or_nothing(big: np.ndarray, slot: np.ndarray, need: np.ndarray,
                   match: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A matching in which every multi-robot sub-task is filled completely or not at all.

    Up to :data:`EXACT_MULTI` of them, every set to keep is tried (exact); beyond, those
    the plain matching filled are kept and the others are added one at a time, most
    valuable first, while that improves the score.
    """
    multi = np.flatnonzero(need > 1)
    if multi.size <= EXACT_MULTI:
        best: tuple[float, tuple[np.ndarray, np.ndarray]] | None = None
        for size in range(multi.size, -1, -1):
            for keep in itertools.combinations(multi.tolist(), size):
                got = keeping(big, slot, need, keep)
                if got is not None and (best is None or got[0] > best[0]):
                    best = got
        assert best is not None  # keeping none is always possible
        return best[1]
    got = np.bincount(slot[match[1]], minlength=need.size)
    keep = [int(j) for j in multi if got[j] == need[j]]
    value = np.bincount(slot[match[1]], weights=big[match], minlength=need.size)
    current = keeping(big, slot, need, keep)
    assert current is not None  # the plain matching fills them
    for j in sorted((int(j) for j in multi if got[j] < need[j]), key=lambda j: (-value[j], j)):
        trial = keeping(big, slot, need, [*keep, j])
        if trial is not None and trial[0] > current[0]:
            keep.append(j)
            current = trial
    return current[1]
