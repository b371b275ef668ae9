"""Algorithm 1: schedules respect budget, battery, ordering, team needs; replan on a fault;
a stage's assignment is the optimum (checked by brute force, and by scipy's MILP solver where
brute force cannot go); plans stop only when nothing ready fits anyone; K and the grow key."""

from __future__ import annotations

import itertools
import math
import random
import subprocess
import sys
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ubswarm_mesh import ruta
from ubswarm_mesh.errors import PlanningError
from ubswarm_mesh.kb.model import (
    Device,
    DeviceClass,
    Fleet,
    Gains,
    Mission,
    Pose,
    Robot,
    SubTask,
    WorkType,
)
from ubswarm_mesh.planner import Plan, plan, replan

NAV, MAN, SEN = WorkType.NAVIGATION, WorkType.MANIPULATION, WorkType.SENSING


def robot(rid: str, *, battery: float = 2000.0, x: float = 0.0, y: float = 0.0,
          arm: bool = True, camera: bool = True, slip: float = 1.0, speed: float = 0.5) -> Robot:
    devs = [Device("wheels", DeviceClass.SERVO, "FS90R", (5, 6), 200.0)]
    if arm:
        devs.append(Device("arm", DeviceClass.ARM, "4dof", (7, 8, 9, 10), 400.0, dof=4))
    if camera:
        devs.append(Device("cam", DeviceClass.CAMERA, "ov7670", (), 150.0))
    return Robot(rid, "uno", "virtual", slip, battery, 2500.0, tuple(devs), Pose(x, y),
                 speed_mps=speed)


def rescue() -> tuple[Fleet, Mission]:
    fleet = Fleet("paper", (
        robot("R1", camera=False, x=0, y=0),
        robot("R2", camera=False, x=4, y=0, battery=1500),
        robot("R3", arm=False, x=0, y=4),
        robot("R4", arm=False, camera=False, x=4, y=4),
        robot("R5", x=2, y=2, battery=1200),
    ))
    subs = (
        SubTask("navigate", frozenset({NAV}), 60, location=(5, 5)),
        SubTask("detect", frozenset({SEN}), 40, location=(5, 5), after=("navigate",),
                requires=frozenset({DeviceClass.CAMERA})),
        SubTask("grip", frozenset({MAN}), 20, location=(5, 5), after=("detect",),
                requires=frozenset({DeviceClass.ARM}), robots=2),
        SubTask("pull", frozenset({NAV, MAN}), 90, location=(7, 5), after=("grip",),
                requires=frozenset({DeviceClass.ARM}), robots=2),
        SubTask("scan", frozenset({SEN}), 50, location=(1, 1)),
    )
    return fleet, Mission("rescue", "human rescue", subs, Gains(K=10), budget_s=400.0)


def check_invariants(p: Plan, fleet: Fleet, mission: Mission, before: Plan | None = None) -> None:
    """``before``: the plan ``p`` was re-planned from (its kept assignments may predate p.at)."""
    by_sub: dict[str, list] = {}
    for a in p.assignments:
        by_sub.setdefault(a.subtask, []).append(a)
        assert a.robot not in p.failed or (a.end <= p.at and a.subtask in p.done)
    for sid, lst in by_sub.items():
        s = mission.subtask(sid)
        assert len({a.robot for a in lst}) == len(lst) == s.robots
        assert len({a.start for a in lst}) == 1  # a team starts together
        for a in lst:
            assert a.end == pytest.approx(a.start + s.duration_s)
            if before is None or a not in before.assignments:
                assert a.start >= p.at - 1e-9
            assert ruta.fitness(fleet.robot(a.robot), s, mission) > 0
            for pred in s.after:
                assert pred in by_sub, f"{sid} assigned before its predecessor {pred}"
                assert a.start >= max(b.end for b in by_sub[pred]) - 1e-9
    for rid in p.robots_used:
        r = fleet.robot(rid)
        sched = p.for_robot(rid)
        assert [a.order for a in sched] == list(range(len(sched)))
        used = sum(a.travel_s + (a.end - a.start) for a in sched)
        assert used <= mission.budget_s + 1e-9
        assert sum(a.energy_mah for a in sched) <= r.battery_mah + 1e-9
        for prev, nxt in zip(sched, sched[1:], strict=False):
            assert nxt.start >= prev.end + nxt.travel_s - 1e-9
    assert p.complete == (not p.unassigned)
    assert set(by_sub) | {u.subtask for u in p.unassigned} == set(mission.ids)
    assert p.team_size == len(p.robots_used)
    if not p.done:
        assert p.team_size <= len(p.ordering)
    assert p.team_utility == pytest.approx(sum(a.utility for a in p.assignments))


def test_rescue_plan_is_complete_and_consistent() -> None:
    fleet, m = rescue()
    p = plan(fleet, m)
    check_invariants(p, fleet, m)
    assert p.complete and p.trials == len(p.ordering) <= m.gains.K
    assert p.holders("detect")[0] in {"R3", "R5"}  # only they have cameras
    assert len(p.holders("pull")) == 2
    assert plan(fleet, m) == p  # deterministic
    shuffled = replace(fleet, robots=tuple(reversed(fleet.robots)))
    assert plan(shuffled, m) == p  # fleet order does not matter


def test_one_versatile_robot_is_the_optimal_team_when_it_fits_everything() -> None:
    fleet = Fleet("f", (robot("A", battery=2400), robot("B", battery=300, x=20), robot("C", arm=False)))
    subs = tuple(SubTask(f"s{k}", frozenset({MAN}), 10) for k in range(3))
    p = plan(fleet, Mission("m", "t", subs, budget_s=100))
    assert p.complete and p.team_size == 1 and p.ordering == ("A",)
    assert [a.subtask for a in p.for_robot("A")] == ["s0", "s1", "s2"]  # equal utility: mission order
    assert [a.start for a in p.for_robot("A")] == [0, 10, 20]


def test_budget_spreads_work_and_unordered_subtasks_run_concurrently() -> None:
    fleet = Fleet("f", tuple(robot(f"R{k}") for k in range(4)))
    subs = tuple(SubTask(f"s{k}", frozenset({MAN}), 50) for k in range(4))
    p = plan(fleet, Mission("m", "t", subs, budget_s=60))
    check_invariants(p, fleet, Mission("m", "t", subs, budget_s=60))
    assert p.complete and p.team_size == 4 and {a.start for a in p.assignments} == {0.0}


def test_battery_limits_assignments() -> None:
    weak = robot("W", battery=0.5)  # 400 mA * 10 s = 1.1 mAh: too little
    fleet = Fleet("f", (weak, robot("S", battery=100)))
    m = Mission("m", "t", (SubTask("g", frozenset({MAN}), 10),))
    p = plan(fleet, m)
    assert p.holders("g") == ("S",)


def test_trial_limit_and_reasons() -> None:
    fleet = Fleet("f", (robot("A"), robot("B"), robot("C", arm=False, camera=False)))
    subs = (
        SubTask("a", frozenset({MAN}), 50),
        SubTask("b", frozenset({MAN}), 50),
        SubTask("look", frozenset({SEN}), 5, allowed=("C",), requires=frozenset({DeviceClass.CAMERA})),
        SubTask("after_look", frozenset({MAN}), 5, after=("look",)),
        SubTask("heavy", frozenset({MAN}), 5, robots=4),
    )
    m = Mission("m", "t", subs, Gains(K=1), budget_s=60)
    p = plan(fleet, m)
    assert not p.complete and p.trials == 1
    why = {u.subtask: u.reason for u in p.unassigned}
    assert "no eligible robot" in why["look"]
    assert "waits for" in why["after_look"] and "look" in why["after_look"]
    assert "needs 4 robots" in why["heavy"]
    assert "trial limit K=1" in why["b"]
    p2 = plan(fleet, m, max_trials=5)
    assert {"a", "b"} <= {a.subtask for a in p2.assignments}


def test_failed_robots_are_excluded_and_unknown_ones_refused() -> None:
    fleet, m = rescue()
    p = plan(fleet, m, failed={"R5"})
    assert "R5" not in p.robots_used and "R5" not in p.ordering
    check_invariants(p, fleet, m)
    with pytest.raises(PlanningError, match="R9"):
        plan(fleet, m, failed={"R9"})
    with pytest.raises(PlanningError, match="at"):
        plan(fleet, m, at=-1.0)


def test_bad_missions_refused() -> None:
    fleet, _ = rescue()
    cyc = Mission("m", "t", (SubTask("a", frozenset({NAV}), 1, after=("b",)),
                             SubTask("b", frozenset({NAV}), 1, after=("a",))))
    with pytest.raises(PlanningError, match="cycle"):
        plan(fleet, cyc)
    with pytest.raises(PlanningError, match="unknown"):
        plan(fleet, Mission("m", "t", (SubTask("a", frozenset({NAV}), 1, after=("zz",)),)))


def test_replan_after_a_fault() -> None:
    fleet, m = rescue()
    p = plan(fleet, m)
    victim = p.holders("detect")[0]
    t_fail = next(a.start for a in p.assignments if a.subtask == "detect") + 1.0  # mid-detect
    q = replan(p, fleet, m, victim, t_fail)
    assert victim in q.failed and victim not in q.ordering
    assert "detect" in q.reassigned
    assert {"grip", "pull"} <= set(q.reassigned)  # they wait on the re-done detect
    new_detect = [a for a in q.assignments if a.subtask == "detect"]
    assert new_detect and new_detect[0].robot != victim and new_detect[0].start >= t_fail
    assert new_detect[0].utility == 0.0 and new_detect[0].fitness > 0  # eq. 5 at announcement
    finished = {a.subtask for a in p.assignments if a.end <= t_fail}
    assert finished <= set(q.done)
    for a in p.assignments:  # work finished before the fault stays as it was
        if a.end <= t_fail:
            assert a in q.assignments
    eff = replace(m, subtasks=tuple(replace(s, announced_at=t_fail) if s.id == "detect" else s
                                    for s in m.subtasks))
    check_invariants(q, fleet, eff, before=p)
    assert replan(p, fleet, m, victim, t_fail) == q
    with pytest.raises(PlanningError, match="R42"):
        replan(p, fleet, m, "R42", t_fail)
    with pytest.raises(PlanningError, match="before"):
        replan(q, fleet, m, "R1", t_fail - 5)


def test_replan_renumbers_a_schedule_whose_first_subtask_is_put_up_again() -> None:
    # A and B carry together first; A's next two jobs are its own.  B fails mid-carry.
    fleet = Fleet("f", (robot("A", camera=False), robot("B", camera=False, x=9, y=9)))
    subs = (
        SubTask("carry", frozenset({MAN}), 40, robots=2),
        SubTask("a1", frozenset({MAN}), 10, allowed=("A",)),
        SubTask("a2", frozenset({MAN}), 10, allowed=("A",)),
    )
    m = Mission("m", "t", subs, budget_s=200)
    p = plan(fleet, m)
    assert [a.subtask for a in p.for_robot("A")] == ["carry", "a1", "a2"]  # the set-up
    q = replan(p, fleet, m, "B", 5.0)  # mid-carry: the carry goes up again
    assert q.reassigned == ("carry",) and not q.complete  # no other partner
    sched = q.for_robot("A")
    assert [(a.subtask, a.order) for a in sched] == [("a1", 0), ("a2", 1)]
    assert [a.start for a in sched] == [a.start for a in p.for_robot("A")[1:]]  # times kept
    check_invariants(q, fleet, replace(m, subtasks=(replace(subs[0], announced_at=5.0), *subs[1:])),
                     before=p)
    # With a second partner the carry comes back after A's kept schedule.
    fleet2 = replace(fleet, robots=(*fleet.robots, robot("C", camera=False, x=9, y=0)))
    q2 = replan(plan(fleet2, m), fleet2, m, "B", 5.0)
    assert q2.complete and q2.holders("carry") == ("A", "C")
    assert [(a.subtask, a.order) for a in q2.for_robot("A")] == [("a1", 0), ("a2", 1), ("carry", 2)]


def test_grow_defaults_to_best_and_sum_stays_available() -> None:
    fleet, m = rescue()
    assert plan(fleet, m) == plan(fleet, m, grow="best")
    p = plan(fleet, m, grow="sum")
    check_invariants(p, fleet, m)
    assert p.complete
    victim = p.holders("detect")[0]
    assert replan(p, fleet, m, victim, 50.0) == replan(p, fleet, m, victim, 50.0, grow="best")
    with pytest.raises(PlanningError, match="grow"):
        plan(fleet, m, grow="most")  # type: ignore[arg-type]


@st.composite
def scenario(draw: st.DrawFn) -> tuple[Fleet, Mission]:
    n = draw(st.integers(1, 7))
    rs = tuple(robot(f"R{i}", battery=draw(st.floats(1, 3000)), x=draw(st.floats(0, 20)),
                     y=draw(st.floats(0, 20)), arm=draw(st.booleans()), camera=draw(st.booleans()),
                     slip=draw(st.floats(0.8, 2.0)), speed=draw(st.floats(0.1, 2.0)))
               for i in range(n))
    m = draw(st.integers(1, 8))
    subs = []
    for j in range(m):
        after = tuple(sorted(draw(st.sets(st.sampled_from([f"s{k}" for k in range(j)]), max_size=2))
                             )) if j else ()
        subs.append(SubTask(
            f"s{j}", draw(st.sets(st.sampled_from(list(WorkType)), min_size=1).map(frozenset)),
            draw(st.floats(1, 120)),
            location=draw(st.one_of(st.none(), st.tuples(st.floats(0, 20), st.floats(0, 20)))),
            after=after, robots=draw(st.sampled_from([1, 1, 1, 2]))))
    return Fleet("f", rs), Mission("m", "t", tuple(subs), Gains(K=draw(st.integers(1, 8))),
                                   budget_s=draw(st.floats(30, 400)))


@settings(max_examples=60, deadline=None)
@given(sc=scenario(), data=st.data(), grow=st.sampled_from(["sum", "best"]))
def test_replan_invariants(sc: tuple[Fleet, Mission], data: st.DataObject, grow: str) -> None:
    fleet, m = sc
    p = plan(fleet, m, grow=grow)  # type: ignore[arg-type]
    victim = data.draw(st.sampled_from(fleet.ids))
    at = data.draw(st.floats(0, 300))
    q = replan(p, fleet, m, victim, at, grow=grow)  # type: ignore[arg-type]
    lost = {a.subtask for a in p.assignments if a.robot == victim and a.end > at}
    eff = replace(m, subtasks=tuple(replace(s, announced_at=at) if s.id in lost else s
                                    for s in m.subtasks))
    check_invariants(q, fleet, eff, before=p)
    assert victim not in {a.robot for a in q.assignments if a.end > at}
    assert lost <= set(q.reassigned)


@settings(max_examples=80, deadline=None)
@given(sc=scenario(), grow=st.sampled_from(["sum", "best"]), seed=st.integers(0, 2**16))
def test_plans_respect_rules_and_do_not_depend_on_fleet_order(
        sc: tuple[Fleet, Mission], grow: str, seed: int) -> None:
    fleet, m = sc
    p = plan(fleet, m, grow=grow)  # type: ignore[arg-type]
    check_invariants(p, fleet, m)
    assert p.trials == len(p.ordering) <= m.gains.K
    assert set(p.robots_used) <= set(p.ordering)
    shuffled = list(fleet.robots)
    random.Random(seed).shuffle(shuffled)
    assert plan(replace(fleet, robots=tuple(shuffled)), m, grow=grow) == p  # type: ignore[arg-type]


def _final_state(p: Plan, r: Robot) -> tuple[float, float, tuple[float, float]]:
    """Time used, charge used and place of robot ``r`` at the end of its schedule in ``p``."""
    sched = p.for_robot(r.id)
    loc = (r.pose.x, r.pose.y)
    for a in sched:
        here = next(s for s in MISSION_OF[p.mission].subtasks if s.id == a.subtask).location
        loc = here if here is not None else loc
    return (sum(a.travel_s + (a.end - a.start) for a in sched),
            sum(a.energy_mah for a in sched), loc)


MISSION_OF: dict[str, Mission] = {}


def _fits_at_end(p: Plan, r: Robot, s: SubTask, m: Mission) -> bool:
    if ruta.fitness(r, s, m) <= 0:
        return False
    used_t, used_e, loc = _final_state(p, r)
    dist = 0.0 if s.location is None else math.dist(loc, s.location)
    travel = dist / r.speed_mps if dist > 0 else 0.0
    return (used_t + travel + s.duration_s <= m.budget_s - 1e-6
            and used_e + ruta.energy_mah(r, s) + ruta.travel_energy_mah(r, travel)
            <= r.battery_mah - 1e-6)


@settings(max_examples=80, deadline=None)
@given(sc=scenario(), grow=st.sampled_from(["sum", "best"]))
def test_a_plan_stops_only_when_no_usable_robot_fits_a_ready_subtask(
        sc: tuple[Fleet, Mission], grow: str) -> None:
    fleet, m = sc
    p = plan(fleet, m, grow=grow)  # type: ignore[arg-type]
    MISSION_OF[m.id] = m
    done = {a.subtask for a in p.assignments}
    left = m.gains.K - p.trials  # newcomers that may still join the ordering
    few_teams = sum(s.robots > 1 for s in m.subtasks) <= 4  # beyond, a stage is not exact
    for s in m.subtasks:
        if s.id in done or not set(s.after) <= done or (s.robots > 1 and not few_teams):
            continue
        able = [r.id for r in fleet.robots if _fits_at_end(p, r, s, m)]
        inside = [rid for rid in able if rid in p.ordering]
        assert len(inside) + min(left, len(able) - len(inside)) < s.robots, (
            f"{s.id} left unassigned though {able} fit it")


def test_a_trial_limit_lets_in_a_newcomer_that_can_work_when_the_first_ranked_cannot_alone() -> None:
    """Found by the property above (hypothesis): with K = 1, the best-ranked newcomer (R6, the
    fittest navigator) could only be half of s0's two-robot team, and the planner stopped with
    nothing assigned although R5 alone could take s1."""
    fleet = Fleet("f", tuple(robot(f"R{i}", battery=1.0, arm=False, camera=False, speed=1.0) for i in range(5))
                  + (robot("R5", battery=1.0, camera=False, speed=1.0),
                     robot("R6", battery=3.0, arm=False, camera=False, speed=1.0)))
    m = Mission("m", "t", (SubTask("s0", frozenset({NAV}), 1.0, robots=2), SubTask("s1", frozenset({NAV, MAN}), 1.0)),
                Gains(u1=0.05, u2=1.0, K=1, t_out=2.0), budget_s=30.0)
    for grow in ("sum", "best"):
        p = plan(fleet, m, grow=grow)  # type: ignore[arg-type]
        assert [(a.robot, a.subtask) for a in p.assignments] == [("R5", "s1")], (grow, p)


# ----------------------------------------------------------------- exactness


def _fits_alone(r: Robot, s: SubTask, m: Mission) -> bool:
    dist = 0.0 if s.location is None else math.dist((r.pose.x, r.pose.y), s.location)
    travel = dist / r.speed_mps if dist > 0 else 0.0
    return (ruta.fitness(r, s, m) > 0 and travel + s.duration_s <= m.budget_s
            and ruta.energy_mah(r, s) + ruta.travel_energy_mah(r, travel) <= r.battery_mah)


def brute_force(fleet: Fleet, m: Mission) -> tuple[int, float]:
    """The best (slots filled, utility) of any plan giving each robot one sub-task at most,
    every sub-task done by exactly as many robots as it needs or by none."""
    robots = list(fleet.robots)
    options = [[None, *(j for j, s in enumerate(m.subtasks) if _fits_alone(r, s, m))]
               for r in robots]
    best = (0, 0.0)
    for choice in itertools.product(*options):
        counts = Counter(j for j in choice if j is not None)
        if any(k != m.subtasks[j].robots for j, k in counts.items()):
            continue
        value = (sum(counts.values()),
                 math.fsum(ruta.utility(r, m.subtasks[j], m) for r, j in zip(robots, choice,
                                                                            strict=True)
                           if j is not None))
        best = max(best, value)
    return best


@st.composite
def one_stage(draw: st.DrawFn) -> tuple[Fleet, Mission]:
    """t'_m = 60 s, durations 31-40 s: a robot fits one sub-task at most (one stage)."""
    n = draw(st.integers(1, 5))
    rs = tuple(robot(f"R{i}", battery=draw(st.one_of(st.floats(0.5, 12), st.floats(12, 3000))),
                     x=draw(st.floats(0, 10)), y=draw(st.floats(0, 10)), arm=draw(st.booleans()),
                     camera=draw(st.booleans()), slip=draw(st.floats(0.8, 2.0)),
                     speed=draw(st.floats(0.3, 2.0)))
               for i in range(n))
    subs = tuple(SubTask(
        f"s{j}", draw(st.sets(st.sampled_from(list(WorkType)), min_size=1).map(frozenset)),
        draw(st.floats(31, 40)),
        location=draw(st.one_of(st.none(), st.tuples(st.floats(0, 10), st.floats(0, 10)))),
        robots=draw(st.sampled_from([1, 1, 2, 3])))
        for j in range(draw(st.integers(1, 4))))
    return Fleet("f", rs), Mission("m", "t", subs, budget_s=60.0)


@settings(max_examples=150, deadline=None)
@given(sc=one_stage())
def test_one_stage_plan_is_the_optimum_found_by_brute_force(sc: tuple[Fleet, Mission]) -> None:
    fleet, m = sc
    p = plan(fleet, m)
    check_invariants(p, fleet, m)
    filled, utility = brute_force(fleet, m)
    assert len(p.assignments) == filled
    assert p.team_utility == pytest.approx(utility, rel=1e-9, abs=1e-12)


def milp_optimum(fleet: Fleet, m: Mission) -> tuple[int, float]:
    """The best (slots filled, utility) of the same one-stage problem as :func:`brute_force`, by
    scipy's MILP solver (HiGHS), not by the planner's matching: binary x per robot and sub-task that
    fits (scalar ruta), binary y per sub-task (done by exactly its ``robots``, or by none).  Two
    solves: the most slots, then the most utility among those."""
    import numpy as np
    from scipy.optimize import Bounds, LinearConstraint, milp

    robots, subs = fleet.robots, m.subtasks
    pairs = [(i, j) for i, r in enumerate(robots) for j, s in enumerate(subs) if _fits_alone(r, s, m)]
    if not pairs:
        return 0, 0.0
    n_x, n_y = len(pairs), len(subs)
    u = np.array([ruta.utility(robots[i], subs[j], m) for i, j in pairs])
    per_robot = np.zeros((len(robots), n_x + n_y))
    per_subtask = np.zeros((n_y, n_x + n_y))
    for e, (i, j) in enumerate(pairs):
        per_robot[i, e] = 1.0
        per_subtask[j, e] = 1.0
    for j, sub in enumerate(subs):
        per_subtask[j, n_x + j] = -float(sub.robots)
    slots = np.concatenate([np.ones(n_x), np.zeros(n_y)])
    rules = [LinearConstraint(per_robot, -np.inf, 1.0), LinearConstraint(per_subtask, 0.0, 0.0)]
    exact = {"mip_rel_gap": 0.0}

    def solve(objective: np.ndarray, extra: list[LinearConstraint]) -> np.ndarray:
        res = milp(-objective, constraints=rules + extra, integrality=np.ones(n_x + n_y),
                   bounds=Bounds(0.0, 1.0), options=exact)
        assert res.success, res.message
        return res.x[:n_x] > 0.5

    filled = int(solve(slots, []).sum())
    best = solve(np.concatenate([u, np.zeros(n_y)]), [LinearConstraint(slots, filled, np.inf)])
    assert int(best.sum()) == filled
    return filled, math.fsum(u[best])


@settings(max_examples=60, deadline=None)
@given(sc=one_stage())
def test_the_milp_optimum_is_the_brute_force_one(sc: tuple[Fleet, Mission]) -> None:
    # the MILP below checks the planner at sizes brute force cannot reach; here it earns that trust
    fleet, m = sc
    filled, utility = brute_force(fleet, m)
    got = milp_optimum(fleet, m)
    assert got[0] == filled and got[1] == pytest.approx(utility, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_one_subtask_per_robot_plan_at_100_robots_and_20_subtasks_is_the_milp_optimum(seed: int) -> None:
    from ubswarm_mesh.bench.plan import make_fleet, make_mission

    fleet, m = make_fleet(100, seed), make_mission(20, seed + 1, 100)
    p = plan(fleet, m)
    check_invariants(p, fleet, m)
    filled, utility = milp_optimum(fleet, m)
    assert p.stages == 1 and len(p.assignments) == filled == 20
    # HiGHS stops within its own tolerances (1e-6 or so): closer than that is the same optimum
    assert p.team_utility == pytest.approx(utility, rel=1e-6)


def test_a_subtask_waits_for_its_best_robot_rather_than_go_to_an_idle_weaker_one() -> None:
    # A is far better at both jobs and has time for both: B, idle, is not called in.
    fleet = Fleet("f", (robot("A", battery=2400), robot("B", battery=600)))
    subs = (SubTask("j1", frozenset({MAN}), 30), SubTask("j2", frozenset({MAN}), 30))
    p = plan(fleet, Mission("m", "t", subs, budget_s=100))
    assert p.complete and p.ordering == ("A",) and p.stages == 1
    assert [a.start for a in p.for_robot("A")] == [0.0, 30.0]
    # Without the time for both, B takes one, and both start at once.
    q = plan(fleet, Mission("m", "t", subs, budget_s=50))
    assert q.complete and set(q.robots_used) == {"A", "B"} and {a.start for a in q.assignments} == {0.0}


def test_a_multi_robot_subtask_is_all_or_nothing_and_the_stage_stays_exact() -> None:
    # Two robots with time for one sub-task each; 'lift' needs both at once.  The plain slot
    # matching would give 'look' to A and half of 'lift' to B; all or nothing, the stage
    # fills both of lift's slots (more slots filled) and look waits.
    fleet = Fleet("f", (robot("A", battery=3000), robot("B", battery=2900)))
    subs = (SubTask("look", frozenset({SEN}), 35, requires=frozenset({DeviceClass.CAMERA})),
            SubTask("lift", frozenset({MAN}), 35, robots=2))
    m = Mission("m", "t", subs, budget_s=60)
    p = plan(fleet, m)
    check_invariants(p, fleet, m)
    assert p.holders("lift") == ("A", "B") and p.holders("look") == ()
    assert (len(p.assignments), p.team_utility) == pytest.approx(brute_force(fleet, m))
    # With a third robot both are done: look by the best camera robot, lift by the other two.
    fleet3 = replace(fleet, robots=(*fleet.robots, robot("C", battery=200, camera=False)))
    p3 = plan(fleet3, m)
    assert p3.complete and p3.holders("look") == ("A",) and p3.holders("lift") == ("B", "C")
    assert (len(p3.assignments), p3.team_utility) == pytest.approx(brute_force(fleet3, m))


def _specialist_and_all_rounder() -> tuple[Fleet, Mission]:
    """S is by far the best at 'look' (the best single utility); V, with no camera, is good at
    the fifteen lifts (the best summed utility)."""
    def bot(rid: str, devices: tuple[Device, ...]) -> Robot:
        return Robot(rid, "uno", "virtual", 1.0, 2000.0, 2500.0,
                     (Device("wheels", DeviceClass.SERVO, "FS90R", (5, 6), 200.0), *devices))

    s = bot("S", (Device("cam", DeviceClass.CAMERA, "ov7670", (), 10.0),
                  Device("arm", DeviceClass.ARM, "4dof", (7, 8), 2000.0, dof=4)))
    v = bot("V", (Device("arm", DeviceClass.ARM, "4dof", (7, 8), 100.0, dof=4),))
    subs = (SubTask("look", frozenset({SEN}), 10, requires=frozenset({DeviceClass.CAMERA})),
            *(SubTask(f"lift{k}", frozenset({MAN}), 10) for k in range(15)))
    return Fleet("f", (s, v)), Mission("m", "t", subs, Gains(K=1), budget_s=200)


def test_when_k_runs_out_the_grow_key_decides_who_joins() -> None:
    fleet, m = _specialist_and_all_rounder()
    best = plan(fleet, m, grow="best")
    assert best.ordering == ("S",) and best.trials == 1 and best.complete  # S fits it all
    by_sum = plan(fleet, m, grow="sum")
    assert by_sum.ordering == ("V",) and by_sum.trials == 1
    assert not by_sum.complete and by_sum.holders("look") == ()  # V has no camera
    assert "trial limit K=1" in {u.subtask: u.reason for u in by_sum.unassigned}["look"]
    # With room for both, the keys give the same assignments and differ only in the ordering.
    two = replace(m, gains=Gains(K=2))
    p, q = plan(fleet, two, grow="best"), plan(fleet, two, grow="sum")
    assert p.assignments == q.assignments
    assert p.ordering == ("S", "V") and q.ordering == ("V", "S")


def test_beyond_four_multi_robot_subtasks_in_a_stage_teams_stay_whole_and_distinct() -> None:
    # Five two-robot sub-tasks, six robots with time for one each: past the exact limit the
    # stage keeps what the plain matching filled and adds the others while that helps.
    for seed in range(5):
        rnd = random.Random(seed)
        fleet = Fleet("f", tuple(robot(f"R{i}", battery=rnd.uniform(500, 3000),
                                       x=rnd.uniform(0, 5), y=rnd.uniform(0, 5))
                                 for i in range(6)))
        subs = tuple(SubTask(f"t{k}", frozenset({MAN, NAV}), 35, robots=2,
                             location=(rnd.uniform(0, 5), rnd.uniform(0, 5))) for k in range(5))
        m = Mission("m", "t", subs, budget_s=60)
        p = plan(fleet, m)
        check_invariants(p, fleet, m)  # whole teams of distinct robots, one common start
        assert len(p.assignments) == brute_force(fleet, m)[0] == 6


def test_a_robot_does_what_it_holds_nearest_first_each_leg_from_the_last_place() -> None:
    fleet = Fleet("f", (robot("A", speed=1.0),))
    places = {"far": (9.0, 0.0), "near": (1.0, 0.0), "mid": (4.0, 0.0)}
    subs = tuple(SubTask(k, frozenset({NAV}), 10, location=xy) for k, xy in places.items())
    m = Mission("m", "t", subs, budget_s=100)
    p = plan(fleet, m)
    check_invariants(p, fleet, m)
    sched = p.for_robot("A")
    assert [a.subtask for a in sched] == ["near", "mid", "far"] and p.stages == 1
    assert [a.travel_s for a in sched] == pytest.approx([1.0, 3.0, 5.0])
    assert [a.start for a in sched] == pytest.approx([1.0, 14.0, 29.0])
    # With budget for two (1 + 10 + 3 + 10 s), 'far' no longer fits after them.
    q = plan(fleet, replace(m, budget_s=30))
    assert [a.subtask for a in q.for_robot("A")] == ["near", "mid"] and not q.complete


def test_small_missions_are_planned_without_importing_scipy_optimize() -> None:
    # Proxies plan the shipped rescue at every announcement; scipy.optimize costs half a
    # second to import, and these stages are solved exactly without it.
    code = (
        "import sys\n"
        "from ubswarm_mesh.kb.loader import load_fleet_for, load_mission\n"
        "from ubswarm_mesh.planner import plan, replan\n"
        "m = load_mission('sim/scenarios/rescue.toml')\n"
        "f = load_fleet_for(m)\n"
        "p = replan(plan(f, m), f, m, 'R3', 100.0)\n"
        "assert p.complete\n"
        "print('scipy.optimize' in sys.modules)\n")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
