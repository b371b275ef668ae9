"""Liar mode of the chaos simulator: one robot of five lies on its own keys; the safety invariants hold."""

from __future__ import annotations

import pytest

from ubswarm_mesh.chaos.liars import liar_schedule, pick_liars, run_liar_schedule, run_liar_seed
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


@pytest.mark.parametrize(("seed", "robots"), [(29, 5), (209, 9), (7553, 9), (7974, 5), (6487, 7), (1017, 5),
                                                (3597, 5), (4569, 5), (3892, 7), (2276, 9), (5109, 5)],
                         ids=["seed29-5-cut-not-a-clean-split", "seed209-9-a-jump-over-its-own-job",
                              "seed7553-9-an-auctioneer-replaced-while-its-call-is-out-decides-nothing",
                              "seed7974-5-a-holder-back-from-a-restart-is-vetoed-live-over-an-accepted-finish",
                              "seed6487-7-a-holder-that-overran-stops-before-its-re-auction-reaches-it",
                              "seed1017-5-a-tie-break-takes-no-work-from-a-live-suspect",
                              "seed3597-5-a-re-read-a-minority-answered-is-read-again",
                              "seed4569-5-a-restarted-auctioneer-does-not-plan-a-planned-mission-again",
                              "seed3892-7-a-holder-pauses-on-a-claim-over-its-job-it-cannot-check",
                              "seed2276-9-a-decision-a-quorum-refused-is-taken-back",
                              "seed5109-5-a-decision-a-quorum-refused-is-taken-back"])
def test_liar_seeds_that_once_broke_safety_keep_it(seed: int, robots: int) -> None:
    """Seed 29 of five: a third robot linked to both sides of a close; an honest robot's lone veto
    was outvoted by two, and a robot just back from a cut took a liar's steal of a holder it had not
    yet seen return: two robots worked s0 and s2 at once.  Seed 209 of nine: the liar, auctioneer,
    gave s2 away at an epoch its holder R07 had refused; R07 refused the next one too (a jump) and
    worked on while R05 started under it, until its re-read came back.  Seed 7553 of nine: R02,
    auctioneer while R01 was closed off, decided its crash auction of s1 after R01 was back; R01 and
    R08 refused that claim (R02 no longer the auctioneer) and R01 gave s1 to R08 at the same epoch.
    Seed 7974 of five: R03 restarted and took up s0 again; R04 and R05 had accepted its earlier
    finish, so they answered R01's crash auction with that finish rather than "R03 lives", and R01
    redid s0 beside R03.  Seed 6487 of seven: R05 overran s1 (partitions held it back) and worked
    on; the overrun auction's claim to it was lost, so R01 and R05 both worked s1 until the next
    republication.  Seed 1017 of five: two initial plans (both sides of a partition); R03 took the
    tie-break winner, which dropped R05, a suspect to R03 only, while R05 refused it and worked on.
    Seed 3597 of five: R01, back from a close, re-read the claims as a silent partition began; only
    R04 answered, R01 could not check R04's relay of its job's re-auction alone, and resumed beside
    R04.  Seed 4569 of five: R01, the auctioneer, restarted, could not check the claims R02 relayed
    (its own plan, one relayer) and planned the mission again at epoch 1, R02 gathering for it.
    Seed 3892 of seven: R03 decided a crash auction as R01 came back from a partition; the others
    refused R03's claim, and R01 refused R03's and worked on its own of the same epoch.  Seeds 2276
    of nine and 5109 of five: the majority's auctioneer decided a crash auction just before it saw
    the holder return; the others had seen the return first and refused the claim, and the decider
    worked under a claim only it held, beside the holder under the old one."""
    o = run_liar_seed(seed, 1, robots=robots)
    assert not SAFETY & {v.kind for v in o.violations}, o.violations


@pytest.mark.parametrize(("seed", "robots"), [(380, 9), (565, 7), (7402, 7), (672, 5), (2719, 7), (3816, 5), (1643, 9),
                                                (3773, 9), (8146, 7)],
                         ids=["seed380-9-a-co-holder-that-finished-watches", "seed565-7-a-re-award-keeps-the-watch",
                              "seed7402-7-a-robot-that-overran-counts-itself-no-auctioneer",
                              "seed672-5-an-earlier-sub-task-given-preempts-a-later-job",
                              "seed2719-7-a-suspect-whose-finish-a-majority-accepts-is-cleared",
                              "seed3816-5-a-decision-over-a-fleet-entry-s-bound-is-refused",
                              "seed1643-9-an-auction-drops-only-the-holders-its-call-named",
                              "seed3773-9-a-robot-that-overran-still-calls-when-the-others-expect-it",
                              "seed8146-7-a-robot-cut-off-itself-restarts-no-overrun-watch"])
def test_liar_seeds_that_once_stalled_a_mission_complete(seed: int, robots: int) -> None:
    """Seed 380 of nine, no fault: the hog R04 held s0 first with R01, the auctioneer; R01 finished its
    share and stopped watching s0, so nobody re-auctioned it.  Seed 565 of seven: the liar R01, the
    auctioneer, re-awarded itself s1 at a new epoch again and again, and each new epoch restarted
    every robot's overrun watch of it.  Seed 7402 of seven: R02 overran s2 (a freeze and two
    partitions), the others took R03 for the auctioneer, and R02, still the auctioneer in its own eyes,
    refused R03's overrun auction.  Seed 672 of five: R04, working s2, won s0 (earlier in the
    mission) and kept on with s2 while the others timed its overrun of s0.  Seed 2719 of seven: R01
    finished s4 cut off from the majority; suspected for it, it stayed a suspect after its finish was
    accepted, to all but R07 (restarted), so two auctioneers vetoed each other's calls.  Seed 3816 of
    five: the liar, auctioneer, gave itself s2 at a new epoch with a bid of 1e9; R02 believed it and
    suspected the liar, the others did not, and the two auctioneers vetoed each other.  Seed 1643 of
    nine: R01's crash auction of R07's share also dropped R03, which R01 had lost since its call; the
    others refused the claim (R03 live to them) and R01 watched the wrong holder.  Seed 3773 of nine:
    the liar saw itself overrun and stopped calling auctions, while the others, whose watch had
    not fired, vetoed everyone else's.  Seed 8146 of seven: R07, cut off from the liar's side,
    restarted its watch of the liar when it came back; the others suspected the liar, R07 did not,
    and R07, the only robot left with a camera, would not bid for the others' auctioneer.  These
    missions never completed in the 90 s horizon."""
    o = run_liar_seed(seed, 1, robots=robots)
    assert o.violations == (), o.violations


def test_liar_mode_draws_the_paper_s_five_and_seven_and_nine_by_seed() -> None:
    assert [len(liar_schedule(s).robots) for s in range(6)] == [5, 7, 9, 5, 7, 9]
    assert len(liar_schedule(4, 12).robots) == 12


def test_ubswarm_chaos_replays_a_liar_seed_naming_its_liar() -> None:
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "chaos", "29", "--liars", "1", "--robots", "5"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "seed 29: 5 robots" in p.stdout and "liars: R01" in p.stdout and "every invariant held" in p.stdout
    bad = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "chaos", "1", "--liars", "3", "--robots", "5"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "liar-free majority" in bad.stderr


def test_with_closes_told_from_silent_cuts_one_liar_still_breaks_no_invariant() -> None:
    """The liar mode with the proxy's close detection and stall check (``closes``): the silent-cut
    wait counted from the holder's last status once let seed 2546 of nine declare s2 done twice
    (a liar's finish four robots accepted, redone by a majority that knew those four), until a
    crash auction adopted a finish more than ``liars`` of its answers accepted.  Seeds 0-199 too."""
    bad = {s: [str(v) for v in o.violations] for s in [2546, *range(200)]
           if not (o := run_liar_seed(s, 1, closes=True)).ok}
    assert not bad, bad
