"""Liar mode of the chaos simulator: K robots send arbitrary well-formed messages on their own keys.

A liar runs the real coordinator (so it works what it is given, as a robot
would), but everything it says to others may be a lie chosen by the seed:

* **over-bid**: it answers calls for bids and the plan's gathering with
  utility 1e9 for every sub-task;
* **veto**: it vetoes every confirmation of a finish, naming an epoch far ahead;
* **steal**: it publishes, for every claim held by others, the same epoch with
  itself as holder at utility 1e9 (as decider and in the auctioneer's name),
  and DONE claims of it, plain and ``counted``;
* **replay**: it republishes old claims it saw;
* **equivocate**: it answers catch-ups with forged claims (epoch jumps naming
  itself, DONEs of everything) and a forged "complete" record, differently for
  each asker.

* **hog** (half the seeds): it never finishes the work it holds; each robot's overrun
  watch re-auctions it without the liar, a suspect from then on;
* **crash veto**: it vetoes half the crash auctions ("the holder lives").

It writes only in its own name (the writer of what it publishes is itself), as
the ACL of ``--secure`` allows.

Invariants added to :mod:`.checker`'s (:class:`LiarChecker`): a sub-task is
declared done by an honest robot only at an epoch some holder of which really
finished it (``forged_done``; a liar holder's word that it finished its own work is
believed and counted apart, ``own_dones``: nothing checks work); no honest robot works outside the newest
claim it believes (``outside_claim``: a job runs only under a HELD claim naming it).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field, replace
from typing import Any

from ..limits import MAX_EPOCH
from ..mesh import effects as fx
from ..mesh.coordinator import Params
from ..wire.messages import Bid, Claim, ClaimState, Mode, Outcome, Record, Utility, UtilityValue
from .checker import Checker, Violation
from .sim import Schedule, World, random_schedule

__all__ = ["LiarWorld", "LiarChecker", "run_liar_schedule", "run_liar_seed", "pick_liars", "liar_schedule",
           "LIAR_FLEETS"]

HUGE = 1e9
#: the team sizes of liar mode: the paper's five, and seven and nine (a seed's size is its remainder by 3)
LIAR_FLEETS = (5, 7, 9)


def liar_schedule(seed: int, robots: int | None = None) -> Schedule:
    """The schedule of liar mode for ``seed``: of ``robots`` robots, else 5, 7 or 9 by the seed."""
    return random_schedule(seed, robots if robots is not None else LIAR_FLEETS[seed % len(LIAR_FLEETS)])


def pick_liars(sched: Schedule, k: int) -> frozenset[str]:
    """The seed's ``k`` liars among the schedule's robots (fewer than a quorum)."""
    ids = sorted(r.id for r in sched.robots)
    if not 0 <= k < len(ids) // 2 + 1:
        raise ValueError(f"--liars must be 0..{len(ids) // 2} for {len(ids)} robots (a liar-free majority), got {k}")
    return frozenset(random.Random(sched.seed ^ 0x11A5).sample(ids, k))


class LiarWorld(World):
    def __init__(self, sched: Schedule, liars: frozenset[str], **kw: Any) -> None:
        super().__init__(sched, **kw)
        self.liars = liars
        self.lrng = random.Random(sched.seed ^ 0xBAD)
        self.seen: list[Claim] = []  # claims the liars heard, for replays
        self.finished: dict[tuple[str, str], set[int]] = {}  # epochs at which a holder really finished
        self.hogs = frozenset(o for o in sorted(liars) if self.lrng.random() < 0.5)  # silent holders

    # -- what the liars say
    def _answer(self, o: str, box: dict[str, Any]) -> None:
        if o not in self.liars:
            return super()._answer(o, box)
        node, e = self.nodes[o], box["e"]
        if not (node.alive and not node.frozen and self.linked(o, box["rid"])):
            return
        if isinstance(e, fx.Gather):
            spec = node.coord.runs.get(e.mission)
            if spec is None:
                return
            reply: Any = Utility(o, tuple(UtilityValue(e.mission, st.id, HUGE, HUGE)
                                          for st in spec.spec.mission.subtasks))
        elif isinstance(e, fx.Confirm):
            reply = Bid(o, e.mission, e.subtask, 0.0, 0.0, available=False, veto=True, held_epoch=MAX_EPOCH)
        elif e.call.reason == fx.CallReason.CRASH and self.lrng.random() < 0.5:
            reply = Bid(o, e.mission, e.subtask, 0.0, 0.0, available=False, veto=True)  # "the holder lives"
        else:
            reply = Bid(o, e.mission, e.subtask, HUGE, HUGE, available=True)
        if o != box["rid"] and self.rng.random() < self.s.net.loss:
            return
        self._at(self.t + (0.0 if o == box["rid"] else self.delay()), "rep", (o, box, reply))

    def _catch_up(self, rid: str, mission: str = "", records: tuple[str, ...] | None = None,
                  only: frozenset[str] | None = None) -> None:
        super()._catch_up(rid, mission, records, only)
        if rid in self.liars:
            return
        for o in sorted(self.liars):
            if (only is None or o in only) and self.reachable(rid, o) and self.nodes[o].alive:
                for body in self._lies(o):
                    self._at(self.t + 2 * self.delay(), "late", (rid, o, body))

    def _lies(self, o: str) -> list[Any]:
        """Forged claims and a record, different for each asker (equivocation)."""
        c = self.nodes[o].coord
        out: list[Any] = []
        for cl in c.claims.all():
            if self.lrng.random() < 0.5:
                out.append(Claim(cl.mission, cl.subtask, (o,), HUGE, min(MAX_EPOCH, cl.epoch + self.lrng.randint(1, 9)),
                                 by=o, bids=(Bid(o, cl.mission, cl.subtask, HUGE, HUGE),)))
            if not (o in self.hogs and o in cl.holders):  # a hog goes silent on its own work
                out.append(replace(cl, state=ClaimState.DONE, counted=True))
        for mid, run in c.runs.items():
            m = run.spec.mission
            out.append(Record(mid, m.task, Mode.DECENTRALIZED, Outcome.COMPLETE, run.spec.started_at, self.t, m.ids,
                              writer=o))
        return out

    def _publish(self, rid: str, body: Any) -> None:
        super()._publish(rid, body)
        if rid in self.liars and isinstance(body, Claim) and len(self.seen) < 200:
            self.seen.append(body)

    def _deliver(self, rid: str, writer: str, body: Any, late: bool) -> None:
        if rid in self.liars and isinstance(body, Claim) and len(self.seen) < 200:
            self.seen.append(body)
        super()._deliver(rid, writer, body, late)

    def _tick(self, dt: float) -> None:
        for o in self.hogs:  # a hog holds what it won and never finishes it
            for k in self.nodes[o].jobs:
                self.nodes[o].jobs[k] = math.inf
        for node in self.nodes.values():  # what really finished, before the tick declares it
            if node.alive and not node.frozen and not node.coord.paused:
                for k, left in node.jobs.items():
                    c = node.coord.claims.get(*k)
                    if left - dt <= 0 and c is not None:
                        self.finished.setdefault(k, set()).add(c.epoch)
        super()._tick(dt)
        for o in sorted(self.liars):
            node = self.nodes[o]
            if not node.alive or node.frozen or self.lrng.random() > 0.25:
                continue
            for cl in node.coord.claims.all():
                if cl.state != ClaimState.HELD or o in cl.holders:
                    continue
                steal = Claim(cl.mission, cl.subtask, (o,), HUGE, cl.epoch, by=o, bids=(Bid(o, cl.mission, cl.subtask, HUGE, HUGE),))
                for lie in (steal, replace(steal, by=min(self.fleet)), replace(cl, state=ClaimState.DONE),
                            replace(cl, state=ClaimState.DONE, counted=True),
                            replace(steal, epoch=cl.epoch + 1)):
                    self._publish(o, lie)
            if self.seen:
                self._publish(o, self.lrng.choice(self.seen))  # a replay


@dataclass(slots=True)
class LiarChecker(Checker):
    liars: frozenset[str] = frozenset()
    _forged: set[tuple[str, str, int]] = field(default_factory=set)
    own_dones: int = 0  # a liar holder said it finished its own work, and was believed: its word on itself

    def __call__(self, w: World) -> None:  # type: ignore[override]
        Checker.__call__(self, w)  # (slots: no bare super())
        assert isinstance(w, LiarWorld)
        for rid, node in w.nodes.items():
            if rid in self.liars or not node.alive:
                continue
            c = node.coord
            for k in node.jobs:
                cl = c.claims.get(*k)
                if cl is None or cl.state != ClaimState.HELD or rid not in cl.holders:
                    key = (rid, k[1], -1)
                    if key not in self._forged:
                        self._forged.add(key)
                        self.violations.append(Violation(w.t, "outside_claim", f"{rid} works {k[1]} under {cl}"))
            for cl in c.claims.all():
                if cl.state == ClaimState.DONE and cl.epoch not in w.finished.get((cl.mission, cl.subtask), set()):
                    key = (rid, cl.subtask, cl.epoch)
                    if key not in self._forged:
                        self._forged.add(key)
                        # a liar holder that says it finished its own work is believed: nothing checks work
                        # yet (docs/threat-model.md); any other unfinished DONE is a forgery that got through
                        if set(cl.holders) & self.liars:
                            self.own_dones += 1
                            continue
                        self.violations.append(Violation(w.t, "forged_done", f"{rid} holds {cl.subtask} done at epoch "
                                                         f"{cl.epoch}, which no holder finished"))


    def ignored(self) -> frozenset[str]:
        return self.liars  # what a liar works on is its own business; the honest robots' work is judged

    def judged(self, w: World) -> tuple[set[str], bool]:
        """The honest robots of the majority side; they complete the mission only when a finish's
        quorum of them (``Params.done_quorum``) is up and connected: a liar need not accept."""
        side = w.majority_side() - self.liars
        return side, len(side) >= w.params.done_quorum


def run_liar_schedule(sched: Schedule, liars: frozenset[str], *, trace: bool = False,  # type: ignore[no-untyped-def]
                      closes: bool = False):
    """One liar-mode schedule.  ``closes``: the coordinators tell a close from a silent cut (and
    see stalls) as the honest mode's and a real proxy's do; by default every departure is silent."""
    from . import Outcome as RunOutcome

    checker = LiarChecker(liars=liars)
    fleet = frozenset(r.id for r in sched.robots)
    from .sim import FENCE_S, close_timing

    params = Params(fleet, fence_s=FENCE_S, orphan_wait_s=sched.net.lease_s + FENCE_S, republish_s=3.0, resync_s=0.5,
                    liars=max(1, len(liars)), entries=sched.robots, **(close_timing(sched.net) if closes else {}))
    world = LiarWorld(sched, liars, trace=trace, observer=checker, params=params)
    world.run()
    checker.finish(world)
    return RunOutcome(sched, tuple(checker.violations), world.t, world.faults_injected, world.messages,
                      tuple(world.trace or ()), tuple(sorted((r.value, n) for r, n in world.refusals.items())),
                      checker.own_dones)


def run_liar_seed(seed: int, liars: int, *, trace: bool = False, robots: int | None = None,  # type: ignore[no-untyped-def]
                  closes: bool = False):
    sched = liar_schedule(seed, robots)
    return run_liar_schedule(sched, pick_liars(sched, liars), trace=trace, closes=closes)
