"""The planner's own assignment solver: optimal (brute force), the very answer SciPy gives,
ties included (so a plan is the same with either), clear errors, and no SciPy in a robot's
process for the sizes a mission has."""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment as scipy_lsa

from ubswarm_mesh.assignment import NUMPY_CELLS, linear_sum_assignment


def brute_best(cost: np.ndarray, maximize: bool) -> float:
    """The best total over every way to give each row of the smaller side its own column."""
    c = cost if cost.shape[0] <= cost.shape[1] else cost.T
    totals = [sum(c[i, j] for i, j in enumerate(cols)) for cols in itertools.permutations(range(c.shape[1]), c.shape[0])]
    return max(totals) if maximize else min(totals)


def matrices(max_side: int) -> st.SearchStrategy[np.ndarray]:
    """Random matrices, many with ties (few distinct values), some negative."""
    return st.tuples(st.integers(1, max_side), st.integers(1, max_side), st.integers(0, 2**32 - 1),
                     st.sampled_from(["ties", "reals", "signed"])).map(_matrix)


def _matrix(args: tuple[int, int, int, str]) -> np.ndarray:
    rows, cols, seed, kind = args
    rng = np.random.default_rng(seed)
    if kind == "ties":
        return rng.integers(0, 3, size=(rows, cols)).astype(float)
    if kind == "reals":
        return rng.random((rows, cols))
    return rng.integers(-5, 6, size=(rows, cols)) * 0.5


@settings(max_examples=300, deadline=None)
@given(cost=matrices(6), maximize=st.booleans())
def test_the_assignment_is_optimal_by_brute_force(cost: np.ndarray, maximize: bool) -> None:
    r, c = linear_sum_assignment(cost, maximize=maximize)
    assert r.size == min(cost.shape)
    assert len(set(r.tolist())) == r.size and len(set(c.tolist())) == c.size
    assert list(r) == sorted(r)
    assert float(cost[r, c].sum()) == pytest.approx(brute_best(cost, maximize))


@settings(max_examples=400, deadline=None)
@given(cost=matrices(40), maximize=st.booleans())
def test_the_assignment_is_scipys_own_answer_ties_included(cost: np.ndarray, maximize: bool) -> None:
    assert cost.size <= NUMPY_CELLS  # solved here, not handed to SciPy
    mine = linear_sum_assignment(cost, maximize=maximize)
    theirs = scipy_lsa(cost, maximize=maximize)
    assert np.array_equal(mine[0], theirs[0]) and np.array_equal(mine[1], theirs[1])


def test_an_empty_matrix_assigns_nothing() -> None:
    for shape in ((0, 0), (0, 3), (4, 0)):
        r, c = linear_sum_assignment(np.zeros(shape))
        assert r.size == c.size == 0


@pytest.mark.parametrize(("cost", "says"), [
    (np.array([1.0, 2.0]), "2-D cost matrix"),
    (np.array([[1.0, np.nan]]), "finite"),
    (np.array([[1.0], [-np.inf]]), "finite"),
])
def test_a_matrix_it_cannot_solve_is_refused_with_its_reason(cost: np.ndarray, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        linear_sum_assignment(cost)


def test_a_robot_plans_a_fifty_robot_mission_without_importing_scipy() -> None:
    """The matching of a plan that needs the solver (conflicting maxima), in a fresh process
    with a robot's imports: SciPy's optimiser, 37 MiB a process, is never loaded."""
    probe = """
import sys
import numpy as np
import ubswarm_mesh.mesh.proxy
from ubswarm_mesh import matching
from ubswarm_mesh.kb.model import Device, DeviceClass, Fleet, Mission, Pose, Robot, SubTask, WorkType
from ubswarm_mesh.planner import plan

rng = np.random.default_rng(3)
w = rng.random((60, 60)) + 0.01
w[:, 0] = 5.0  # every row's best column is the same one: no shortcut
rows, cols = matching.best_match(w)
assert rows.size == 60, rows.size
robots = tuple(Robot(f"R{k}", "uno", "virtual", 1.0 + 0.01 * k, 500.0 + 37.0 * k, 2500.0,
                     (Device("wheels", DeviceClass.SERVO, "FS90R", (5, 6), 200.0),), Pose(k % 9, k % 4),
                     speed_mps=0.5)
               for k in range(50))
subs = tuple(SubTask(f"s{k}", frozenset({WorkType.NAVIGATION}), 10.0 + k, location=(k % 7, k % 5))
             for k in range(20))
p = plan(Fleet("f", robots), Mission("m", "t", subs, budget_s=60.0))
assert p.complete, p.unassigned
print(sorted(m for m in sys.modules if m.split(".")[0] == "scipy"))
"""
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
