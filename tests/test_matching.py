"""The slot matching under the planner's stages: best weight with multi-robot sub-tasks
whole or empty, checked by brute force on small random matrices."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ubswarm_mesh.matching import EXACT_MULTI, slot_match


def brute(big: np.ndarray, slot: np.ndarray, need: np.ndarray) -> float:
    """Best total weight: each row to one slot or none, each slot one row at most, every
    sub-task's slots all filled or none, only pairs of positive weight."""
    rows, cols = big.shape
    best = 0.0
    for choice in itertools.product(range(-1, cols), repeat=rows):
        used = [c for c in choice if c >= 0]
        if len(used) != len(set(used)) or any(big[r, c] <= 0 for r, c in enumerate(choice) if c >= 0):
            continue
        got = np.bincount(slot[used], minlength=need.size) if used else np.zeros(need.size)
        if np.any((got > 0) & (got < need)):
            continue
        best = max(best, float(sum(big[r, c] for r, c in enumerate(choice) if c >= 0)))
    return best


@settings(max_examples=150, deadline=None)
@given(need=st.lists(st.integers(1, 3), min_size=1, max_size=3), rows=st.integers(1, 5),
       seed=st.integers(0, 2**16), density=st.floats(0.3, 1.0))
def test_slot_match_is_the_best_whole_team_matching(need: list[int], rows: int, seed: int,
                                                    density: float) -> None:
    rng = np.random.default_rng(seed)
    need_a = np.array(need)
    slot = np.repeat(np.arange(need_a.size), need_a)
    base = rng.random((rows, need_a.size)) * (rng.random((rows, need_a.size)) < density)
    big = base[:, slot]  # a sub-task's slots are alike
    k, s = slot_match(big, slot, need_a)
    assert len(set(k.tolist())) == k.size and len(set(s.tolist())) == s.size  # one each
    assert np.all(big[k, s] > 0)
    got = np.bincount(slot[s], minlength=need_a.size)
    assert not np.any((got > 0) & (got < need_a))  # whole or empty
    assert float(big[k, s].sum()) == pytest.approx(brute(big, slot, need_a))


def test_past_the_exact_limit_teams_are_still_whole() -> None:
    rng = np.random.default_rng(1)
    need = np.full(EXACT_MULTI + 2, 2)
    slot = np.repeat(np.arange(need.size), need)
    for _ in range(20):
        big = rng.random((7, need.size))[:, slot]
        k, s = slot_match(big, slot, need)
        got = np.bincount(slot[s], minlength=need.size)
        assert set(got.tolist()) <= {0, 2} and got.sum() == 6  # three whole teams of two
