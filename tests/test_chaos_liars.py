"""Liar mode of the chaos simulator: one robot of five lies on its own keys; the safety invariants hold."""

from __future__ import annotations

import pytest

from ubswarm_mesh.chaos.liars import pick_liars, run_liar_schedule, run_liar_seed
from ubswarm_mesh.chaos.sim import random_schedule

SAFETY = {"forged_done", "outside_claim", "overlap", "done_twice"}


@pytest.mark.parametrize("robots", [5, 7, 9])
def test_one_liar_forges_no_done_and_no_honest_robot_works_outside_its_claim(robots: int) -> None:
    kinds: dict[str, int] = {}
    refused = 0
    for seed in range(12):
        o = run_liar_seed(seed, 1, robots=robots)
        for v in o.violations:
            kinds[v.kind] = kinds.get(v.kind, 0) + 1
        refused += sum(n for r, n in o.refusals if r == "not_writer")
    assert not SAFETY & set(kinds), kinds
    assert refused > 0  # the liar did lie: its steals were refused


def test_the_liar_is_chosen_by_the_seed_and_stays_a_minority() -> None:
    s = random_schedule(3, 5)
    assert pick_liars(s, 1) == pick_liars(s, 1) and len(pick_liars(s, 2)) == 2
    with pytest.raises(ValueError, match="liar-free majority"):
        pick_liars(s, 3)
    assert run_liar_schedule(s, frozenset()).violations == ()  # no liar: the plain invariants only
