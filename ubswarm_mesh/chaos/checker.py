"""The invariants a simulated swarm must keep, checked after every step of :class:`.sim.World`.

1. **one holder set at a time**: at any instant, the robots actually working
   on a sub-task (a job running, not paused) all belong to the newest claim
   any of them works under (a co-holder the new epoch kept is the same team);
   anything else may last only while a claim is in flight (``overlap_s``, a
   few message delays), never across a partition.  An overlap that flickers
   (gone for less than ``overlap_s``, then back) is one overlap, timed from when it began;
2. **nothing done twice**: a sub-task is declared done (its first holder's
   DONE, after a majority accepted it) at one epoch only.  A robot cut off
   from the majority may finish its job, but it cannot declare it done, and
   the robots of its minority that accepted it learn otherwise on the heal;
3. **the majority completes**: when a majority of robots is alive and
   connected at the end, and the mission was feasible for them, every one of
   them has the mission's record (it completed);
4. **views agree**: at the end, every robot of the majority side has the
   same record outcome and no sub-task done at two epochs (once the mission
   is over, its record is its outcome), or, while it runs, the same claim table.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .. import ruta
from .sim import World

__all__ = ["Violation", "Checker", "OVERLAP_S"]

OVERLAP_S = 0.6  # a claim in flight: delays x a few, plus a tick


@dataclass(frozen=True, slots=True)
class Violation:
    t: float
    kind: str  # "overlap", "done_twice", "incomplete", "disagree"
    detail: str

    def __str__(self) -> str:
        return f"t={self.t:.2f} {self.kind}: {self.detail}"


@dataclass(slots=True)
class Checker:
    overlap_s: float = OVERLAP_S
    violations: list[Violation] = field(default_factory=list)
    _since: dict[tuple[str, str], float] = field(default_factory=dict)  # when the (flickering) clash began
    _last: dict[tuple[str, str], float] = field(default_factory=dict)  # when it was last seen
    _reported: set[tuple[str, str]] = field(default_factory=set)

    def ignored(self) -> frozenset[str]:
        """Robots whose work the invariants do not judge (none here; a liar checker's liars)."""
        return frozenset()

    def __call__(self, w: World) -> None:
        """After every step: the working sets."""
        working: dict[tuple[str, str], list[tuple[str, int, tuple[str, ...]]]] = {}
        ignored = self.ignored()
        for rid, node in w.nodes.items():
            if not node.alive or node.frozen or node.coord.paused or rid in ignored:
                continue
            for k in node.jobs:
                c = node.coord.claims.get(*k)
                working.setdefault(k, []).append((rid, c.epoch if c else 0, c.holders if c else ()))
        for k, ws in working.items():
            # one holder set: every worker belongs to the newest claim any of them works under
            # (a worker under an older epoch that the newer one kept, as after a crash or a call
            # for help, is the same team), and no two claims of that epoch differ
            top = max(e for _, e, _ in ws)
            newest = {h for _, e, h in ws if e == top}
            clash = len(newest) > 1 or any(r not in next(iter(newest)) for r, _, _ in ws)
            if not clash:
                continue
            since = self._since.setdefault(k, w.t)
            self._last[k] = w.t
            if w.t - since > self.overlap_s and k not in self._reported:
                self._reported.add(k)
                who = "; ".join(f"{r} under epoch {e} ({','.join(h)})" for r, e, h in ws)
                self.violations.append(Violation(w.t, "overlap", f"{k[1]} worked by {who} for {w.t - since:.2f} s"))
        for k in [k for k, t in self._last.items() if w.t - t > self.overlap_s]:
            del self._since[k], self._last[k]  # clash-free for longer than a claim takes to travel
        for k, epochs in w.done_commits.items():
            if len(epochs) > 1 and (k, "done") not in self._reported:
                self._reported.add((k, "done"))  # type: ignore[arg-type]
                self.violations.append(Violation(w.t, "done_twice", f"{k[1]} done at epochs {sorted(epochs)}"))

    def judged(self, w: World) -> tuple[set[str], bool]:
        """The robots whose end is checked (the majority side), and whether they are enough to
        complete the mission."""
        return w.majority_side(), True

    def finish(self, w: World) -> None:
        """At the end: completion and agreement on the majority side."""
        side, enough = self.judged(w)
        if not side:
            return
        m = w.s.mission
        feasible = enough and all(
            sum(1 for r in side if ruta.eligible(w.nodes[r].coord.view, st, m)) >= st.robots
            or any(st.id in w.nodes[r].coord.claims.done(m.id) for r in side)
            for st in m.subtasks
        )
        if feasible:
            missing = sorted(r for r in side if m.id not in w.nodes[r].coord.records)
            if missing:
                self.violations.append(Violation(w.t, "incomplete", f"mission not complete on {', '.join(missing)}"))
        if all(m.id in w.nodes[r].coord.records for r in side):
            # complete everywhere: the outcome is the record; the DONEs anyone holds must agree
            outcomes = {w.nodes[r].coord.records[m.id].outcome for r in side}
            dones: dict[str, set[int]] = {}
            for r in side:
                for c in w.nodes[r].coord.claims.all():
                    if c.state.value == "done":
                        dones.setdefault(c.subtask, set()).add(c.epoch)
            split = {s: e for s, e in dones.items() if len(e) > 1}
            if len(outcomes) > 1 or split:
                self.violations.append(Violation(w.t, "disagree", f"outcomes {sorted(outcomes)}, done at several epochs: {split}"))
            return
        tables = {r: tuple((c.subtask, c.epoch, c.holders, c.state.value) for c in w.nodes[r].coord.claims.all())
                  for r in side}
        if len(set(tables.values())) > 1 and feasible:
            by: dict[tuple, list[str]] = {}  # type: ignore[type-arg]
            for r, t in tables.items():
                by.setdefault(t, []).append(r)
            self.violations.append(Violation(w.t, "disagree", f"{len(by)} different claim tables on the majority side"))
