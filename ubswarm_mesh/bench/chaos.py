"""``ubswarm bench chaos``: seeded schedules of the coordinator on a simulated network.

Each schedule (5-50 robots, one mission, 1-6 faults: kills and restarts,
freezes, partitions and heals, links cut one by one, sensor failures, delay
spikes, message loss) runs the real coordinators in a deterministic
simulation (:mod:`ubswarm_mesh.chaos`), checking the invariants after every
step.  Reported: schedules per second and per minute on one core (target
1000 per minute), faults injected, messages, and violations (target 0).
A violating seed replays with ``ubswarm chaos SEED``.  With ``--liars K``, K
robots of each schedule lie (:mod:`ubswarm_mesh.chaos.liars`), and two more
invariants are checked (no forged DONE, no work outside the newest claim).
With ``--host proxy`` every robot is the production proxy on a simulated Zenoh
session (:mod:`ubswarm_mesh.chaos.hosted`): the very code a robot process runs,
slower (its target is the core host's, reported with the ratio between them).
"""

from __future__ import annotations

import argparse
import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..chaos import run_seed

__all__ = ["ChaosReport", "bench_chaos", "add_arguments", "run", "TARGET_PER_MIN"]

TARGET_PER_MIN = 1000.0


@dataclass(frozen=True, slots=True)
class ChaosReport:
    schedules: int
    first_seed: int
    wall_s: float
    sim_s: float
    faults: int
    messages: int
    robots: dict[int, int]
    violations: dict[str, int]
    failing_seeds: tuple[int, ...] = field(default_factory=tuple)
    refusals: dict[str, int] = field(default_factory=dict)  # inputs the coordinators refused, by reason
    liars: int = 0  # lying robots per schedule
    host: str = "core"  # the simulator's own host, or the production proxy
    own_dones: int = 0  # a liar's finishes of its own work believed (its word on itself: not a violation)

    @property
    def per_minute(self) -> float:
        return 60.0 * self.schedules / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "schedules": self.schedules, "first_seed": self.first_seed, "wall_s": round(self.wall_s, 2),
            "schedules_per_s": round(self.schedules / self.wall_s, 2) if self.wall_s else 0.0,
            "schedules_per_min": round(self.per_minute, 1), "target_per_min": TARGET_PER_MIN,
            "simulated_s": round(self.sim_s, 1), "faults": self.faults, "messages": self.messages,
            "robots": {str(k): v for k, v in sorted(self.robots.items())},
            "violations": dict(self.violations), "violation_total": sum(self.violations.values()),
            "failing_seeds": list(self.failing_seeds), "refusals": dict(sorted(self.refusals.items())),
            "liars": self.liars, "host": self.host, "liar_own_dones_believed": self.own_dones,
        }

    def table(self) -> str:
        v = sum(self.violations.values())
        lines = [
            f"schedules           {self.schedules} (seeds {self.first_seed}..{self.first_seed + self.schedules - 1})"
            + (f", {self.liars} liar(s) each" if self.liars else "") + f", on the {self.host} host",
            f"robots per schedule {', '.join(f'{k}: {n}' for k, n in sorted(self.robots.items()))}",
            f"wall time           {self.wall_s:.1f} s on one core; {self.schedules / self.wall_s:.1f} schedules/s",
            f"rate                {self.per_minute:.0f} schedules/min (target >= {TARGET_PER_MIN:.0f}: "
            f"{'met' if self.per_minute >= TARGET_PER_MIN else 'MISSED'})" if self.host == "core" else
            f"rate                {self.per_minute:.0f} schedules/min (the production host; the target is the "
            f"core host's, {TARGET_PER_MIN:.0f})",
            f"simulated           {self.sim_s:.0f} s of mission time, {self.faults} faults, {self.messages} messages",
            f"refused inputs      {sum(self.refusals.values())}"
            + (f" ({', '.join(f'{k}: {v}' for k, v in sorted(self.refusals.items()))})" if self.refusals else ""),
            f"violations          {v} (target 0: {'met' if v == 0 else 'MISSED'})"
            + (f": {dict(self.violations)}" if v else ""),
        ]
        if self.liars:
            lines.append(f"liars' own finishes {self.own_dones} believed (a liar's word on its own work: not checked)")
        if self.failing_seeds:
            lines.append(f"failing seeds       {', '.join(map(str, self.failing_seeds[:20]))} "
                         f"(replay: ubswarm chaos {self.failing_seeds[0]})")
        return "\n".join(lines)


def bench_chaos(n: int, *, first_seed: int = 0, robots: int | None = None,
                progress: Callable[[str], None] | None = None, liars: int = 0, host: str = "core") -> ChaosReport:
    if n < 1:
        raise ValueError(f"--schedules must be >= 1, got {n}")
    if liars and host != "core":
        raise ValueError("liar mode runs on the core host only (--host core)")
    # the simulated faults make the coordinators warn (cut off, no quorum, ...): expected here
    # (and the hosted proxies, and their decoders, drop what the faults make stale)
    quiet = [logging.getLogger(f"ubswarm_mesh.{name}") for name in ("mesh.coordinator", "mesh.proxy", "wire.guard")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.ERROR)
    try:
        return _bench(n, first_seed, robots, progress, liars, host)
    finally:
        for q, level in zip(quiet, levels, strict=True):
            q.setLevel(level)


def _bench(n: int, first_seed: int, robots: int | None, progress: Callable[[str], None] | None,
           liars: int = 0, host: str = "core") -> ChaosReport:
    from ..chaos.liars import run_liar_seed

    t0 = time.perf_counter()
    sim = 0.0
    faults = messages = 0
    sizes: Counter[int] = Counter()
    bad: Counter[str] = Counter()
    refused: Counter[str] = Counter()
    failing: list[int] = []
    own = 0
    last = t0
    for i in range(n):
        seed = first_seed + i
        o = run_liar_seed(seed, liars, robots=robots) if liars else run_seed(seed, robots=robots, host=host)
        sim += o.sim_time
        faults += o.faults
        messages += o.messages
        sizes[len(o.schedule.robots)] += 1
        for v in o.violations:
            bad[v.kind] += 1
        refused.update(dict(o.refusals))
        own += o.own_dones
        if o.violations:
            failing.append(seed)
        if progress and time.perf_counter() - last > 5.0:
            last = time.perf_counter()
            progress(f"{i + 1}/{n} schedules, {len(failing)} failing")
    return ChaosReport(n, first_seed, time.perf_counter() - t0, sim, faults, messages, dict(sizes), dict(bad),
                       tuple(failing), dict(refused), liars, host, own)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--schedules", type=int, default=1000, metavar="N", help="seeded schedules to run (1000)")
    p.add_argument("--first-seed", type=int, default=0, metavar="S", help="seed of the first schedule (0)")
    p.add_argument("--robots", type=int, default=None, metavar="N", help="fix the team size (default: 5-50 by seed; with --liars, 5, 7 or 9)")
    p.add_argument("--liars", type=int, default=0, metavar="K",
                   help="robots per schedule that lie (over-bid, veto, steal, replay, equivocate); fewer than a quorum (0)")
    p.add_argument("--host", choices=("core", "proxy"), default="core",
                   help="core: the simulator's own host (fast); proxy: the production proxy on a simulated session")


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> ChaosReport:
    if args.robots is not None and not 3 <= args.robots <= 200:
        raise ValueError(f"--robots must be 3..200, got {args.robots}")
    if args.liars < 0:
        raise ValueError(f"--liars must be >= 0, got {args.liars}")
    return bench_chaos(args.schedules, first_seed=args.first_seed, robots=args.robots, progress=progress,
                       liars=args.liars, host=args.host)
