"""Deterministic simulation testing of the coordinator: thousands of seeded fault schedules,
the paper's partition and cut-off cases, replays, and proof that the checker bites."""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import pytest

from ubswarm_mesh.chaos import (
    Fault,
    Schedule,
    World,
    random_schedule,
    run_schedule,
    run_seed,
    shrink,
)
from ubswarm_mesh.chaos.checker import Checker
from ubswarm_mesh.chaos.sim import FENCE_S, LEASE_S
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.mesh.coordinator import Params

from .meshproc import PAPER, RESCUE, ROOT

BATCH = 250
PAPER_FLEET = load_fleet(PAPER)
RESCUE_MISSION = load_mission(RESCUE)


def paper(*faults: Fault, seed: int = 1, loss: float = 0.0) -> Schedule:
    """The paper's five robots on the rescue mission (60-120 s sub-tasks)."""
    s = Schedule(seed, PAPER_FLEET.robots, RESCUE_MISSION, tuple(sorted(faults, key=lambda f: f.t)), horizon=900.0)
    return replace(s, net=replace(s.net, loss=loss))


def violations_of(seed: int) -> tuple[int, list[str]]:
    """One seed's violations, as text (what a worker process sends back)."""
    return seed, [str(v) for v in run_seed(seed).violations]


@pytest.fixture(scope="module")
def workers() -> Iterator[ProcessPoolExecutor]:
    """The machine's cores for the seed batches (a seed is pure computation, one process each);
    spawned, not forked: the test process holds Zenoh's threads."""
    with ProcessPoolExecutor(max(1, os.cpu_count() or 1), mp_context=multiprocessing.get_context("spawn")) as pool:
        yield pool


@pytest.mark.parametrize("first", [i * BATCH for i in range(8)], ids=lambda f: f"seeds{f}-{f + BATCH - 1}")
def test_seeded_schedules_keep_every_invariant(first: int, workers: ProcessPoolExecutor) -> None:
    bad = dict(b for b in workers.map(violations_of, range(first, first + BATCH), chunksize=25) if b[1])
    assert not bad, f"replay with `ubswarm chaos SEED`: {bad}"


def test_partition_mid_mission_neither_side_works_twice_and_views_agree_after_the_heal() -> None:
    # issue item 7: {R1,R2,R3} | {R4,R5} from t=30 s to t=120 s
    sched = paper(Fault(30.0, "partition", groups=(("R1", "R2", "R3"), ("R4", "R5")), d=90.0))
    world = World(sched, trace=True, observer=(checker := Checker()))
    world.run()
    checker.finish(world)
    assert checker.violations == []
    # the minority side (R4, R5) stood still: it started nothing while cut off
    cut = [line for line in world.trace if 30.0 + LEASE_S * 1.3 < float(line.split()[0]) < 120.0]
    assert not [line for line in cut if " starts " in line and line.split()[1] in ("R4", "R5")]
    tables = {r: tuple(n.coord.claims.all()) for r, n in world.nodes.items()}
    assert len(set(tables.values())) == 1  # one view after the heal
    assert all("rescue" in n.coord.records for n in world.nodes.values())


def test_a_holder_cut_off_link_by_link_takes_nobody_s_work() -> None:
    # issue item 8: R3 (navigate, detect) loses its links one after another
    sched = paper(Fault(20.0, "cut", robots=("R3", "R1", "R2", "R4", "R5"), d=60.0))
    world = World(sched, trace=True, observer=(checker := Checker()))
    world.run()
    checker.finish(world)
    assert checker.violations == []

    def published(rid: str, t0: float, t1: float) -> set[tuple[str, int, str]]:
        """(sub-task, epoch, holders) of the claims ``rid`` published in [t0, t1): "t RID publishes SUB STATE eN H"."""
        out = set()
        for line in world.trace:
            f = line.split()
            if len(f) == 7 and f[1] == rid and f[2] == "publishes" and t0 <= float(f[0]) < t1:
                out.add((f[3], int(f[5].removeprefix("e")), f[6]))
        return out

    before, cut = published("R3", 0.0, 20.0), published("R3", 20.0, 80.0)
    assert cut, "R3 published nothing while cut off: nothing to check"
    # R3 created no epoch and took no sub-task while being cut off: it only repeated what it held
    assert cut <= before, cut - before
    assert {(sub, ep) for sub, ep, _ in cut} == {("detect", 1), ("navigate", 1)}
    # while the connected side did move its work on (a new epoch is seen in the same trace)
    assert {("detect", 2, "R5"), ("navigate", 2, "R5")} <= published("R5", 20.0, 80.0)


def test_the_auctioneer_killed_while_planning_is_replaced() -> None:
    # issue item 3: R1 (the smallest id, the planner) dies before its plan is out
    sched = paper(Fault(0.05, "kill", robots=("R1",)))
    out = run_schedule(sched, trace=True)
    assert out.ok, out.violations
    assert any("R2 publishes" in line and " e1 " in line for line in out.trace)


class _NoQuorum(Params):
    """The protocol without its quorum: any robot alone may decide (unsafe on purpose)."""

    @property
    def quorum(self) -> int:
        return 1


UNSAFE = _NoQuorum(frozenset(PAPER_FLEET.ids), fence_s=FENCE_S, orphan_wait_s=LEASE_S + FENCE_S,
                   republish_s=2.0, resync_s=0.5)


def test_the_checker_catches_a_protocol_without_quorum() -> None:
    # both sides of a partition take the other's work: two holder sets, work done twice
    sched = paper(Fault(30.0, "partition", groups=(("R1", "R2", "R5"), ("R3", "R4")), d=60.0))
    assert run_schedule(sched).ok
    bad = run_schedule(sched, params=UNSAFE)
    assert {v.kind for v in bad.violations} >= {"overlap"}, bad.violations


def test_a_failing_schedule_shrinks_to_the_faults_that_break_it() -> None:
    sched = paper(
        Fault(5.0, "slow", d=2.0),
        Fault(30.0, "partition", groups=(("R1", "R2", "R5"), ("R3", "R4")), d=60.0),
        Fault(200.0, "sensor", robots=("R4",), device="arm"),
    )
    assert not run_schedule(sched, params=UNSAFE).ok
    small = shrink(sched, params=UNSAFE)
    assert [f.kind for f in small.faults] == ["partition"]


def test_a_seed_replays_the_same_history_in_another_process() -> None:
    def replay(hashseed: str) -> dict:
        env = dict(os.environ, PYTHONHASHSEED=hashseed)
        r = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "chaos", "42", "--no-shrink", "--all", "--json"],
                           capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
        assert r.returncode in (0, 1), r.stderr
        return json.loads(r.stdout)

    a, b = replay("1"), replay("2")
    assert a["trace"] and a == b
    assert a == replay("3")


def test_random_schedules_span_team_sizes_and_fault_kinds() -> None:
    scheds = [random_schedule(s) for s in range(300)]
    sizes = {len(s.robots) for s in scheds}
    kinds = {f.kind for s in scheds for f in s.faults}
    assert min(sizes) == 5 and max(sizes) == 50
    assert kinds == {"kill", "restart", "freeze", "partition", "cut", "close", "sensor", "slow"}
    assert random_schedule(7) == random_schedule(7)


@pytest.mark.parametrize("seed", [104, 706, 1678, 2947, 7658, 8354, 9425, 646, 2270, 2456, 6580, 540, 5673, 7940, 3715])
def test_seeds_that_once_broke_an_invariant_hold(seed: int) -> None:
    # 706: a finish accepted by a minority; 2947: two initial plans across a partition, a stale
    # acceptance vetoing the winner's finish; 7658, 8354, 9425: a restarted robot learning every
    # claim done before the spec; 646: a crash auction whose bidders reported a finish they had
    # accepted was taken for one whose bidders lag (no redo, for ever); 2270, 2456, 6580: a
    # finish counted by a finisher cut off right after, redone by the majority's crash auction
    # (done twice); 540: a decision taken back on answers sent before their robots took it; 5673:
    # a robot restarted cut off while the mission ended, never asking for its record; 7940: a
    # restarted holder re-reading its old claim from robots that had vouched it dead in the crash
    # auction that took it over (and refused its outcome once they saw it back); 3715: a thawed
    # holder's release lost on the way and never sent again (the others kept it as the holder)
    out = run_seed(seed)
    assert out.ok, [str(v) for v in out.violations]
