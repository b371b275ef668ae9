"""Behaviour factories: how a name is found, and what a factory's context gives it on a live run.

The run is a real lockstep swarm (loopback Zenoh mesh, pymunk robots, driven
proxies); the factory under test is registered in this process.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from ubswarm_mesh.errors import BehaviourError
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.kb.model import Mission
from ubswarm_mesh.mesh.behaviours import (
    BehaviourContext,
    Step,
    StepFn,
    TeamLog,
    factory_for,
    factory_named,
    generic,
    register,
)
from ubswarm_mesh.wire.messages import Claim, RobotState, Sync, SyncKind
from ubswarm_sim.experiments.mapping import explore
from ubswarm_sim.experiments.rescue import behaviours as rescue
from ubswarm_sim.run.driver import SimRun

FLEET = "deploy/fleets/paper.toml"
MISSION = "sim/scenarios/rescue.toml"


def test_names_resolve_to_the_table_the_entry_points_and_module_paths() -> None:
    assert factory_named("generic") is generic
    assert factory_named("rescue.search") is rescue.search  # entry point of ubswarm.behaviours
    assert factory_named("rescue.pull") is rescue.pull
    assert factory_named("explore") is explore.explore
    assert factory_named("ubswarm_mesh.mesh.behaviours:generic") is generic
    # (examples/patrol adds "patrol" to the list once tests/test_user_behaviours.py installed it)
    with pytest.raises(BehaviourError, match=r"unknown behaviour 'patorl'; known: explore, generic, (patrol, )?rescue\.detect"):
        factory_named("patorl")
    with pytest.raises(BehaviourError, match="cannot be loaded"):
        factory_named("ubswarm_mesh.mesh.behaviours:no_such_factory")
    with pytest.raises(BehaviourError, match="not a factory"):
        factory_named("ubswarm_mesh.mesh.behaviours:ENTRY_POINT_GROUP")
    m = load_mission(MISSION)
    named = replace(m, params=tuple(sorted((*m.params, ("behaviours", (("detect", "nope"),))))))
    with pytest.raises(BehaviourError, match="mission rescue: sub-task detect: unknown behaviour 'nope'"):
        factory_for(named, m.subtask("detect"))
    assert factory_for(named, m.subtask("navigate")) is generic


def test_the_team_log_hands_out_what_arrived_since_and_skips_what_it_dropped() -> None:
    log = TeamLog(cap=3)
    for i in range(5):
        log.append(i)
    assert len(log) == 5
    assert log.since(0) == ([2, 3, 4], 5)  # the two oldest are gone
    assert log.since(4) == ([4], 5)
    assert log.since(5) == ([], 5)


def test_the_team_log_keeps_claims_without_bids_and_no_republication_twice_in_a_row() -> None:
    from ubswarm_mesh.wire.messages import Bid

    log = TeamLog()
    bids = tuple(Bid(f"R{i}", "m", "s0", 1.0, 1.0) for i in range(50))
    c1 = Claim("m", "s0", ("R1",), 1.0, 1, by="R1", bids=bids)
    c2 = Claim("m", "s0", ("R2",), 1.0, 2, by="R1", bids=bids)
    other = Claim("m", "s1", ("R3",), 1.0, 1, by="R1", bids=bids)
    for body in (c1, c1, other, c1, c2, c2, c1):  # republications, another sub-task's claim between
        log.append(body)
    items, _ = log.since(0)
    assert [(c.subtask, c.epoch) for c in items] == [("s0", 1), ("s1", 1), ("s0", 2), ("s0", 1)]
    assert all(c.bids == () for c in items) and items[0] == replace(c1, bids=())


def test_claims_of_invented_sub_tasks_keep_the_team_log_within_its_cap() -> None:
    """Claims reach the log before the coordinator checks them, so a writer may invent sub-task
    ids: what the log remembers for its de-duplication stays within its cap like its entries."""
    log = TeamLog(cap=10)
    for k in range(1000):
        log.append(Claim("m", f"x{k}", ("R1",), 1.0, 1, by="R1"))
    assert len(log._last) <= 10
    items, _ = log.since(0)
    assert len(items) <= 10
    last = Claim("m", "x999", ("R1",), 1.0, 1, by="R1")
    log.append(last)  # the latest is still known: its republication is not kept again
    assert log.since(0)[0][-1] == last and len(log.since(0)[0]) == len(items)


def _all_on(m: Mission, name: str) -> Mission:
    params = tuple(p for p in m.params if p[0] != "behaviours")
    return replace(m, params=tuple(sorted((*params, ("behaviours", tuple((s, name) for s in m.ids))))))


def test_a_registered_factory_gets_its_robots_context_memory_and_team_news_on_a_live_run() -> None:
    seen: list[BehaviourContext] = []
    stops: list[tuple[str, str]] = []

    def note(ctx: BehaviourContext) -> StepFn:
        seen.append(ctx)
        ctx.store.setdefault("jobs", []).append(ctx.subtask.id)
        ctx.on_stop(lambda: stops.append((ctx.rid, ctx.subtask.id)))
        t0: list[float] = []

        def step(now: float) -> Step:
            if not t0:
                t0.append(now)
                ctx.outbox.send(Sync(ctx.rid, ctx.mission.id, ctx.subtask.id, SyncKind.MOVING))
            if now - t0[0] >= 2.0:
                return Step(1.0, RobotState.IDLE, done=True)
            return Step(0.5, RobotState.WORKING)

        return step

    register("test.note", note)
    m = load_mission(MISSION)
    small = replace(m, id="notes", subtasks=tuple(replace(m.subtask(s), duration_s=2.0, after=())
                                                  for s in ("navigate", "detect")), budget_s=60.0)
    with SimRun(load_fleet(FLEET), _all_on(small, "test.note"), seed=3) as run:
        res = run.run(max_time=30.0)
        memories = {rid: p.behaviour_memory("notes") for rid, p in run.proxies.items()}
    assert res.complete
    assert sorted(c.subtask.id for c in seen) == ["detect", "navigate"]
    assert sorted(s for _, s in stops) == ["detect", "navigate"]  # every job's stop hook ran, once
    for ctx in seen:
        mem = memories[ctx.rid]
        assert ctx.store is mem.store and ctx.rng is mem.rng and ctx.clock is run.clock
        assert ctx.hal is run.hals[ctx.rid] and ctx.robot.id == ctx.rid and ctx.mission.id == "notes"
        assert ctx.subtask.id in ctx.store["jobs"]
    # every robot heard the claims and every worker's typed news, its own included
    for rid, mem in memories.items():
        heard, _ = mem.team.since(0)
        assert any(isinstance(b, Claim) and b.mission == "notes" for b in heard), rid
        assert {b.robot for b in heard if isinstance(b, Sync)} == {c.rid for c in seen}, rid
    assert {e["robot"] for e in res.team if e["kind"] == "moving"} == {c.rid for c in seen}

