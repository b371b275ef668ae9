"""Deterministic simulation testing of the coordinator: seeded schedules, invariants, replay.

:func:`run_seed` runs one seeded schedule (:func:`.sim.random_schedule`) and
returns its :class:`Outcome`; :func:`shrink` removes faults from a failing
schedule while it still fails, so a replay prints the shortest history that
breaks.  ``ubswarm chaos SEED`` replays one seed; ``ubswarm bench chaos``
runs many.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ..mesh.coordinator import Params
from .checker import Checker, Violation
from .sim import Fault, Schedule, World, random_schedule

__all__ = ["HOSTS", "Outcome", "run_schedule", "run_seed", "shrink", "Fault", "Schedule", "World", "Violation",
           "random_schedule"]


@dataclass(frozen=True, slots=True)
class Outcome:
    schedule: Schedule
    violations: tuple[Violation, ...]
    sim_time: float
    faults: int
    messages: int
    trace: tuple[str, ...] = ()
    refusals: tuple[tuple[str, int], ...] = ()  # inputs the coordinators refused, by reason (not violations)
    own_dones: int = 0  # liar mode: a liar's finishes of its own work that honest robots believed (not checked)

    @property
    def ok(self) -> bool:
        return not self.violations


HOSTS = ("core", "proxy")  # the simulator's own small host, or the production proxy (.hosted)


def run_schedule(sched: Schedule, *, trace: bool = False, params: Params | None = None, host: str = "core") -> Outcome:
    """Run one schedule on ``host`` (one of HOSTS); ``params`` replaces the coordinators' timing
    (to prove the checker catches an unsafe protocol)."""
    checker = Checker()
    if host == "proxy":
        from .hosted import HostedWorld  # imports the proxy and its HAL: only when asked

        world: World = HostedWorld(sched, trace=trace, observer=checker, params=params)
    elif host == "core":
        world = World(sched, trace=trace, observer=checker, params=params)
    else:
        raise ValueError(f"unknown chaos host {host!r}; choose one of {', '.join(HOSTS)}")
    world.run()
    checker.finish(world)
    return Outcome(sched, tuple(checker.violations), world.t, world.faults_injected, world.messages,
                   tuple(world.trace or ()), tuple(sorted((r.value, n) for r, n in world.refusals.items())))


def run_seed(seed: int, *, trace: bool = False, robots: int | None = None, host: str = "core") -> Outcome:
    return run_schedule(random_schedule(seed, robots), trace=trace, host=host)


def shrink(sched: Schedule, *, params: Params | None = None,
           run: Callable[[Schedule], Outcome] | None = None) -> Schedule:
    """Drop faults one at a time while the schedule still breaks an invariant (as ``run`` runs it:
    by default :func:`run_schedule`)."""
    check = run or (lambda s: run_schedule(s, params=params))
    i = 0
    while i < len(sched.faults):
        smaller = sched.without(i)
        if not check(smaller).ok:
            sched = smaller
        else:
            i += 1
    return sched
