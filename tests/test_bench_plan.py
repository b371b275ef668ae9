"""``ubswarm bench plan``: its figures are real and consistent (the plan beside the optimum
and the bounds of the same run); timings are printed, never asserted."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from ubswarm_mesh.bench.plan import (
    MultiRow,
    SingleRow,
    _targets,
    make_fleet,
    make_multi_mission,
    multi_arena,
    transport_bound,
)
from ubswarm_mesh.cli.main import main
from ubswarm_mesh.planner import plan


def test_small_run_of_both_cases_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "plan", "--robots", "30", "--subtasks", "60", "--repeat", "1",
                 "--json"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert "single, 30 robots x 60 sub-tasks" in captured.err  # progress goes to stderr
    assert "multi, 30 robots x 60 sub-tasks" in captured.err
    (s,), (mu,) = doc["single"], doc["multi"]
    # single: more sub-tasks than robots, one each: the plan is the optimum's utility
    assert (s["robots"], s["subtasks"]) == (30, 60) and not s["complete"] and s["team_size"] == 30
    assert s["ratio"] == pytest.approx(1.0, abs=1e-9) and s["sum_same"]
    assert s["optimum_ms"] == pytest.approx(s["matrix_ms_best"] + s["lsa_ms_best"])
    assert s["plan_ms_best"] > 0 and s["time_ratio"] == pytest.approx(
        s["plan_ms_best"] / s["optimum_ms"])
    # multi: the bounds bound the plan, the tighter one below the looser one
    assert mu["complete"] and mu["assigned"] == 60 and mu["most_per_robot"] >= 2
    assert mu["team_utility"] <= mu["bound_transport"] + 1e-9 <= mu["bound_best"] + 2e-9
    assert 0 < mu["ratio_best"] <= mu["ratio_transport"] <= 1 + 1e-12
    assert set(doc["targets"]) == {"multi plans complete"}  # the others are at the ladder's top
    assert doc["targets"]["multi plans complete"]["met"]


def test_table_names_both_cases(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "plan", "--case", "multi", "--robots", "10", "--subtasks", "20",
                 "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    assert "multi: m = 2n" in out and "single:" not in out
    assert "target multi plans complete: 1 of 1" in out


def test_multi_case_budgets_fit_several_subtasks_and_travel_counts() -> None:
    fleet = make_fleet(20, 1, arena_m=multi_arena(20), flat=0.1)
    mission = make_multi_mission(40, 2, 20)
    p = plan(fleet, mission)
    assert p.complete
    assert max(len(p.for_robot(r)) for r in p.robots_used) >= 3
    assert any(a.travel_s > 0 and a.order > 0 for a in p.assignments)  # legs between sub-tasks
    flat = [r for r in fleet.robots if r.battery_mah < 10]
    assert flat  # some robots are limited by charge, not time


def test_transport_bound_is_the_best_capacity_respecting_assignment() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        n, m = 3, 4
        u = rng.random((n, m)) * (rng.random((n, m)) < 0.8)
        energy = np.where(u > 0, rng.uniform(1, 3, (n, m)), np.inf)
        durations = rng.uniform(10, 30, m)
        battery = rng.uniform(2, 8, n)
        budget = 45.0
        best = 0.0  # brute force: each sub-task to one robot or none, within each robot's caps
        for choice in itertools.product(range(-1, n), repeat=m):
            total, ok = 0.0, True
            for i in range(n):
                js = [j for j in range(m) if choice[j] == i]
                if any(u[i, j] <= 0 for j in js):
                    ok = False
                    break
                k = len(js)  # caps: k shortest durations / k cheapest charges must fit
                el = np.flatnonzero(u[i] > 0)
                if k and (np.sort(durations[el])[:k].sum() > budget
                          or np.sort(energy[i, el])[:k].sum() > battery[i]):
                    ok = False
                    break
                total += float(u[i, js].sum())
            if ok:
                best = max(best, total)
        got = transport_bound(u, energy, durations, battery, budget)
        assert got == pytest.approx(best)
    assert transport_bound(u, energy, durations, battery, budget, max_cells=1) is None


def _single(n: int, m: int, time_ratio: float, ratio: float) -> SingleRow:
    return SingleRow(n, m, 1, 1, 1, 1, 2, 2 * time_ratio, 2 * time_ratio, time_ratio, 10 * ratio,
                     10, ratio, True, n, 1, True)


def _multi(n: int, m: int, ms: float, complete: bool) -> MultiRow:
    return MultiRow(n, m, ms, ms, 1, complete, m if complete else m - 1, n, 2, 2, 9, 10, 11,
                    0.9, 0.8, True)


def test_targets_are_judged_at_the_ladders_top() -> None:
    t = _targets([_single(1000, 200, 1.9, 0.9995)], [_multi(1000, 2000, 999.0, True)])
    assert all(x["met"] for x in t.values()) and len(t) == 4
    t = _targets([_single(1000, 200, 2.1, 0.998)], [_multi(1000, 2000, 1000.0, False)])
    assert not any(x["met"] for x in t.values())
    assert _targets([_single(100, 20, 5.0, 0.5)], []) == {}


@pytest.mark.parametrize("argv, needle", [
    (["--robots", "30"], "--subtasks"),
    (["--robots", "30", "--subtasks", "8", "--repeat", "0"], "repeat"),
    (["--robots", "0", "--subtasks", "8"], "sizes"),
])
def test_bad_input_is_one_line_and_exit_2(argv: list[str], needle: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "plan", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err
