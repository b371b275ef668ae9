"""Each invariant of the chaos checker bites: a coordinator with one rule deleted (monkeypatched)
breaks it on a seed where the real coordinator keeps every invariant, on the simulator's own host
and on the production proxy (chaos/hosted.py)."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from ubswarm_mesh.chaos import run_seed
from ubswarm_mesh.mesh.coordinator.auctions import Auctions
from ubswarm_mesh.mesh.coordinator.finishes import Finishes
from ubswarm_mesh.mesh.coordinator.membership import Membership
from ubswarm_mesh.mesh.coordinator.timers import Timers
from ubswarm_mesh.mesh.effects import CatchUp


def no_quorum(mp: pytest.MonkeyPatch) -> None:
    """Any robot alone may decide and work."""
    mp.setattr(Membership, "has_quorum", lambda self: True)


def finish_without_majority(mp: pytest.MonkeyPatch) -> None:
    """A finish is declared done whoever (if anyone) accepted it."""
    mp.setattr(Finishes, "majority_accepts", lambda self, bids: True)


def no_catch_up(mp: pytest.MonkeyPatch) -> None:
    """Nothing is ever re-read (a re-sync is taken as done at once)."""
    tick, start = Timers.tick, Membership.start

    def tick_without(self, now):  # type: ignore[no-untyped-def]
        out = tick(self, now)
        if any(isinstance(e, CatchUp) for e in out):
            self._resyncing = False
        return [e for e in out if not isinstance(e, CatchUp)]

    mp.setattr(Membership, "_catch_up", lambda self, mission="", records=None, *, now: [])
    mp.setattr(Timers, "tick", tick_without)
    mp.setattr(Membership, "start", lambda self, now: [e for e in start(self, now) if not isinstance(e, CatchUp)])


def orphans_kept(mp: pytest.MonkeyPatch) -> None:
    """A dead holder's work is never re-auctioned."""
    call = Auctions._call
    mp.setattr(Auctions, "_call", lambda self, mid, sid, reason, exclude, now, **kw:
               [] if reason == "crash" else call(self, mid, sid, reason, exclude, now, **kw))


@pytest.mark.parametrize("mutant, seed, kind", [
    (no_quorum, 2, "overlap"),  # seeds re-pinned when the schedules gained closed links and liars' rules
    (finish_without_majority, 96, "done_twice"),
    (no_catch_up, 0, "disagree"),
    (orphans_kept, 2, "incomplete"),
], ids=lambda x: getattr(x, "__name__", str(x)))
@pytest.mark.parametrize("host", ["core", "proxy"])
def test_the_checker_catches_a_coordinator_without_the_rule(
        mutant: Callable[[pytest.MonkeyPatch], None], seed: int, kind: str, host: str,
        monkeypatch: pytest.MonkeyPatch) -> None:
    assert run_seed(seed, host=host).ok  # the real protocol keeps every invariant on this seed
    mutant(monkeypatch)
    kinds = {v.kind for v in run_seed(seed, host=host).violations}
    assert kind in kinds, kinds
