"""``ubswarm bench plan``: Algorithm 1 beside the optimum and an upper bound, in one run.

Two seeded cases (robots with wheel servos, half with an arm, half with a
camera, random battery, slip and pose; sub-tasks of mixed work at random
places, sensing ones needing a camera; K = the number of robots):

1. **single** (10 x 4, 100 x 20, 1000 x 200): t'_m fits one sub-task per robot
   (durations 31-40 s, at most 14 s of travel on a 10 m square, t'_m = 60 s),
   so Algorithm 1 faces the constraint of the optimum it is compared with:
   the maximum-utility assignment of :func:`scipy.optimize.linear_sum_assignment`
   on the same utility matrix, each robot taking at most one sub-task.  The
   optimum's time is what it takes from fleet and mission to that answer:
   the utility matrix plus the assignment.  Targets at 1000 x 200: the plan
   within 2x the optimum's time and at least 0.999 of its utility.
2. **multi** (40 x 80, 200 x 400, 1000 x 2000): twice as many sub-tasks as
   robots; the square grows with the team (10 m at 40 robots, same density
   throughout), durations 20-40 s and t'_m = 150 s fit 3 to 7 sub-tasks per
   robot before travel, robots drive at 1 m/s and the legs between sub-tasks
   count against t'_m and the battery; one robot in ten is nearly flat
   (2-8 mAh: battery, not time, is what limits it).  Figures: complete or
   not, the team, the most sub-tasks one robot does, stages, and the team
   utility against two upper bounds: each sub-task done by its best robot
   (*best-robot* relaxation: capacity ignored) and the *transportation*
   relaxation (each robot does at most as many sub-tasks as its shortest
   eligible durations fit in t'_m and its cheapest charges in its battery;
   travel and order ignored; solved exactly by linear_sum_assignment on
   copies of the robots).  Target: 1000 x 2000 planned in under 1 s.  Beside
   it, for scale, one linear_sum_assignment on the same matrix (one
   sub-task per robot, so it cannot complete these missions).

Every plan is also made with ``--grow sum``; the column "sum same" says
whether its assignments equal those of ``--grow best`` (with K at least the
team, the grow key only orders the ordering).

Timings are the best and the median of ``repeat`` runs in this process,
interleaved (matrix, assignment, plan, in turn) so that load from elsewhere
hits them alike, pinned to one CPU where the OS allows it.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..kb.model import Device, DeviceClass, Fleet, Gains, Mission, Pose, Robot, SubTask, WorkType

if TYPE_CHECKING:
    from ..planner import Plan

__all__ = ["SIZES", "MULTI_SIZES", "make_fleet", "make_mission", "make_multi_mission",
           "SingleRow", "MultiRow", "PlanBenchReport", "bench_plan", "transport_bound",
           "add_arguments", "run"]

SIZES: tuple[tuple[int, int], ...] = ((10, 4), (100, 20), (1000, 200))
MULTI_SIZES: tuple[tuple[int, int], ...] = ((40, 80), (200, 400), (1000, 2000))
ARENA_M = 10.0
SPEED_MPS = 1.0
BUDGET_S = 60.0
MULTI_BUDGET_S = 150.0
MULTI_DENSITY = 40 / ARENA_M**2  # robots per square metre in the multi case
TARGET_SINGLE = (1000, 200)
TARGET_MULTI = (1000, 2000)
TRANSPORT_MAX_CELLS = 40_000_000  # larger transportation bounds are left out (memory)

_KINDS = ({WorkType.NAVIGATION}, {WorkType.NAVIGATION, WorkType.SENSING},
          {WorkType.MANIPULATION}, {WorkType.SENSING},
          {WorkType.NAVIGATION, WorkType.MANIPULATION})


def make_fleet(n: int, seed: int, *, arena_m: float = ARENA_M, flat: float = 0.0) -> Fleet:
    """``n`` robots on an ``arena_m`` square; a share ``flat`` of them nearly flat (2-8 mAh)."""
    rnd = random.Random(seed)
    robots = []
    for i in range(n):
        devs = [Device("wheels", DeviceClass.SERVO, "FS90R", (5, 6), rnd.uniform(100, 300))]
        if rnd.random() < 0.5:
            devs.append(Device("arm", DeviceClass.ARM, "3dof", (7, 8, 9), rnd.uniform(200, 500), 3))
        if rnd.random() < 0.5:
            devs.append(Device("cam", DeviceClass.CAMERA, "ov7670", (), rnd.uniform(100, 300)))
        slip = rnd.uniform(1.0, 1.5)
        battery = rnd.uniform(500, 2500)
        if flat and rnd.random() < flat:
            battery = rnd.uniform(2, 8)
        robots.append(Robot(
            f"R{i:04d}", "uno", "virtual", slip=slip, battery_mah=battery, capacity_mah=2500.0,
            devices=tuple(devs), pose=Pose(rnd.uniform(0, arena_m), rnd.uniform(0, arena_m)),
            speed_mps=SPEED_MPS))
    return Fleet(f"bench{n}", tuple(robots))


def _subtasks(m: int, rnd: random.Random, lo: float, hi: float, arena_m: float) -> list[SubTask]:
    subs = []
    width = max(3, len(str(m - 1)))
    for j in range(m):
        work = frozenset(rnd.choice(_KINDS))
        needs = frozenset({DeviceClass.CAMERA}) if WorkType.SENSING in work else frozenset()
        subs.append(SubTask(
            f"s{j:0{width}d}", work, rnd.uniform(lo, hi),
            location=(rnd.uniform(0, arena_m), rnd.uniform(0, arena_m)), requires=needs))
    return subs


def make_mission(m: int, seed: int, n_robots: int) -> Mission:
    """The single case: t'_m fits one sub-task per robot."""
    subs = _subtasks(m, random.Random(seed), 31, 40, ARENA_M)
    return Mission(f"bench{m}", "bench", tuple(subs), Gains(K=max(1, n_robots)), budget_s=BUDGET_S)


def multi_arena(n_robots: int) -> float:
    return math.sqrt(max(1, n_robots) / MULTI_DENSITY)


def make_multi_mission(m: int, seed: int, n_robots: int) -> Mission:
    """The multi case: t'_m fits several sub-tasks per robot, travel between them counts."""
    subs = _subtasks(m, random.Random(seed), 20, 40, multi_arena(n_robots))
    return Mission(f"multi{m}", "bench", tuple(subs), Gains(K=max(1, n_robots)),
                   budget_s=MULTI_BUDGET_S)


def transport_bound(utility: np.ndarray, energy: np.ndarray, durations: np.ndarray,
                    battery: np.ndarray, budget_s: float,
                    max_cells: int = TRANSPORT_MAX_CELLS) -> float | None:
    """Transportation relaxation: the most utility if each robot may do as many sub-tasks as
    its shortest eligible durations fit in ``budget_s`` and cheapest charges in its battery
    (travel and order ignored; each sub-task once).  Exact (an assignment on robot copies);
    None when the copies would exceed ``max_cells`` matrix cells."""
    from scipy.optimize import linear_sum_assignment

    el = utility > 0
    by_time = np.sort(np.where(el, durations[None, :], np.inf), axis=1).cumsum(axis=1)
    by_charge = np.sort(np.where(el, energy, np.inf), axis=1).cumsum(axis=1)
    cap = np.minimum((by_time <= budget_s).sum(axis=1), (by_charge <= battery[:, None]).sum(axis=1))
    if int(cap.sum()) * utility.shape[1] > max_cells:
        return None
    big = np.repeat(utility, cap, axis=0)
    if big.size == 0:
        return 0.0
    r, c = linear_sum_assignment(big, maximize=True)
    return float(big[r, c].sum())


@dataclass(frozen=True, slots=True)
class SingleRow:
    robots: int
    subtasks: int
    matrix_ms_best: float
    matrix_ms_median: float
    lsa_ms_best: float
    lsa_ms_median: float
    optimum_ms: float  # matrix + assignment, best runs
    plan_ms_best: float  # Algorithm 1, its own utility matrix included
    plan_ms_median: float
    time_ratio: float  # plan_ms_best / optimum_ms
    team_utility: float
    optimum: float
    ratio: float  # team_utility / optimum
    complete: bool
    team_size: int
    stages: int
    sum_same: bool


@dataclass(frozen=True, slots=True)
class MultiRow:
    robots: int
    subtasks: int
    plan_ms_best: float
    plan_ms_median: float
    lsa_ms: float  # one assignment on the same matrix (one sub-task per robot), for scale
    complete: bool
    assigned: int
    team_size: int
    most_per_robot: int
    stages: int
    team_utility: float
    bound_best: float  # each sub-task by its best robot
    bound_transport: float | None  # None: left out (too large)
    ratio_best: float
    ratio_transport: float | None
    sum_same: bool


@dataclass(frozen=True, slots=True)
class PlanBenchReport:
    single: tuple[SingleRow, ...]
    multi: tuple[MultiRow, ...]
    repeat: int
    seed: int
    pinned: bool
    targets: dict[str, dict[str, object]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, object]:
        return {"repeat": self.repeat, "seed": self.seed, "one_cpu": self.pinned,
                "single": [asdict(r) for r in self.single],
                "multi": [asdict(r) for r in self.multi], "targets": self.targets}

    def table(self) -> str:
        lines = [f"ubswarm bench plan (ms: best / median of {self.repeat}; seed {self.seed}; "
                 f"{'one CPU' if self.pinned else 'not pinned'})"]
        if self.single:
            lines += ["", "single: t'_m fits one sub-task per robot; optimum = "
                      "linear_sum_assignment on the same utility matrix"]
            head = ("robots", "subtasks", "matrix ms", "LSA ms", "optimum ms", "plan ms",
                    "time x", "utility", "optimum", "ratio", "complete", "team", "sum same")
            rows = [head] + [
                (str(r.robots), str(r.subtasks), f"{r.matrix_ms_best:.2f} / {r.matrix_ms_median:.2f}",
                 f"{r.lsa_ms_best:.2f} / {r.lsa_ms_median:.2f}", f"{r.optimum_ms:.2f}",
                 f"{r.plan_ms_best:.2f} / {r.plan_ms_median:.2f}", f"{r.time_ratio:.2f}",
                 f"{r.team_utility:.1f}", f"{r.optimum:.1f}", f"{r.ratio:.4f}",
                 "yes" if r.complete else "no", str(r.team_size), "yes" if r.sum_same else "no")
                for r in self.single]
            lines += _grid(rows)
            lines.append("(optimum ms = utility matrix + assignment; time x = plan / optimum; "
                         "ratio = plan utility / optimum)")
        if self.multi:
            lines += ["", "multi: m = 2n, t'_m fits several sub-tasks per robot, travel between "
                      "them counts; bounds: best-robot and transportation relaxations"]
            head = ("robots", "subtasks", "plan ms", "LSA ms", "complete", "team", "most",
                    "stages", "utility", "best-robot", "ratio", "transport", "ratio", "sum same")
            rows = [head] + [
                (str(r.robots), str(r.subtasks), f"{r.plan_ms_best:.1f} / {r.plan_ms_median:.1f}",
                 f"{r.lsa_ms:.1f}",
                 "yes" if r.complete else f"no ({r.assigned}/{r.subtasks})", str(r.team_size),
                 str(r.most_per_robot), str(r.stages), f"{r.team_utility:.1f}",
                 f"{r.bound_best:.1f}", f"{r.ratio_best:.3f}",
                 "-" if r.bound_transport is None else f"{r.bound_transport:.1f}",
                 "-" if r.ratio_transport is None else f"{r.ratio_transport:.3f}",
                 "yes" if r.sum_same else "no")
                for r in self.multi]
            lines += _grid(rows)
            lines.append("(most = most sub-tasks on one robot; LSA ms = one assignment on the "
                         "same matrix, one sub-task per robot, for scale)")
        if self.targets:
            lines.append("")
        for name, t in self.targets.items():
            lines.append(f"target {name}: {t['text']} vs {t['op']} {t['target']:g}: "
                         f"{'met' if t['met'] else 'MISSED'}")
        return "\n".join(lines)


def _grid(rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(x[k]) for x in rows) for k in range(len(rows[0]))]
    return ["  ".join(c.rjust(w) for c, w in zip(x, widths, strict=True)) for x in rows]


@contextmanager
def _one_cpu() -> Iterator[bool]:
    get = getattr(os, "sched_getaffinity", None)
    put = getattr(os, "sched_setaffinity", None)
    if get is None or put is None:
        yield False
        return
    before = get(0)
    try:
        put(0, {min(before)})
    except OSError:
        yield False
        return
    try:
        yield True
    finally:
        put(0, before)


def _interleaved(fns: Sequence[Callable[[], object]], repeat: int) -> list[list[float]]:
    """ms samples of each of ``fns``, run in turn ``repeat`` times."""
    samples: list[list[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            samples[k].append((time.perf_counter() - t0) * 1e3)
    return samples


def _pairs(p: Plan) -> list[tuple[str, str, float]]:
    return sorted((a.robot, a.subtask, a.start) for a in p.assignments)


def _check_sizes(sizes: Sequence[tuple[int, int]]) -> None:
    for n, m in sizes:
        if n < 1 or m < 1:
            raise ValueError(f"sizes must be >= 1 robot and >= 1 sub-task, got {n}x{m}")


def bench_plan(
    sizes: Sequence[tuple[int, int]] = SIZES,
    multi_sizes: Sequence[tuple[int, int]] = MULTI_SIZES,
    *,
    repeat: int = 5,
    seed: int = 1,
    progress: Callable[[str], None] = lambda _msg: None,
) -> PlanBenchReport:
    from scipy.optimize import linear_sum_assignment

    from ..planner import plan
    from ..ruta import utility_matrix

    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    _check_sizes(sizes)
    _check_sizes(multi_sizes)
    single: list[SingleRow] = []
    multi: list[MultiRow] = []
    with _one_cpu() as pinned:
        for n, m in sizes:
            progress(f"bench plan: single, {n} robots x {m} sub-tasks ...")
            fleet, mission = make_fleet(n, seed), make_mission(m, seed + 1, n)
            um = utility_matrix(fleet, mission)
            u = np.asarray(um.utility)
            r, c = linear_sum_assignment(u, maximize=True)  # warm-up, and the optimum
            optimum = float(u[r, c].sum())
            result = plan(fleet, mission)
            sum_same = _pairs(plan(fleet, mission, grow="sum")) == _pairs(result)
            mat, lsa, pl = _interleaved(
                [lambda: utility_matrix(fleet, mission),  # noqa: B023
                 lambda: linear_sum_assignment(u, maximize=True),  # noqa: B023
                 lambda: plan(fleet, mission)], repeat)  # noqa: B023
            opt_ms = min(mat) + min(lsa)
            single.append(SingleRow(
                robots=n, subtasks=m, matrix_ms_best=min(mat), matrix_ms_median=statistics.median(mat),
                lsa_ms_best=min(lsa), lsa_ms_median=statistics.median(lsa), optimum_ms=opt_ms,
                plan_ms_best=min(pl), plan_ms_median=statistics.median(pl),
                time_ratio=min(pl) / opt_ms, team_utility=result.team_utility, optimum=optimum,
                ratio=result.team_utility / optimum if optimum > 0 else 1.0,
                complete=result.complete, team_size=result.team_size, stages=result.stages,
                sum_same=sum_same))
            progress(f"  plan {min(pl):.2f} ms vs optimum {opt_ms:.2f} ms; "
                     f"utility ratio {single[-1].ratio:.4f}")
        for n, m in multi_sizes:
            progress(f"bench plan: multi, {n} robots x {m} sub-tasks ...")
            fleet = make_fleet(n, seed, arena_m=multi_arena(n), flat=0.1)
            mission = make_multi_mission(m, seed + 1, n)
            um = utility_matrix(fleet, mission)
            u = np.asarray(um.utility)
            result = plan(fleet, mission)
            sum_same = _pairs(plan(fleet, mission, grow="sum")) == _pairs(result)
            lsa, pl = _interleaved([lambda: linear_sum_assignment(u, maximize=True),  # noqa: B023
                                    lambda: plan(fleet, mission)], repeat)  # noqa: B023
            bound_best = float(u.max(axis=0).sum()) if n else 0.0
            durations = np.array([s.duration_s for s in mission.subtasks])
            battery = np.array([rb.battery_mah for rb in fleet.robots])
            progress("  transportation bound ...")
            bound_t = transport_bound(u, np.asarray(um.energy), durations, battery,
                                      mission.budget_s)
            per = [len(result.for_robot(rid)) for rid in result.robots_used]
            multi.append(MultiRow(
                robots=n, subtasks=m, plan_ms_best=min(pl), plan_ms_median=statistics.median(pl),
                lsa_ms=min(lsa), complete=result.complete,
                assigned=len({a.subtask for a in result.assignments}), team_size=result.team_size,
                most_per_robot=max(per, default=0), stages=result.stages,
                team_utility=result.team_utility, bound_best=bound_best, bound_transport=bound_t,
                ratio_best=result.team_utility / bound_best if bound_best > 0 else 1.0,
                ratio_transport=(None if bound_t is None
                                 else result.team_utility / bound_t if bound_t > 0 else 1.0),
                sum_same=sum_same))
            progress(f"  plan {min(pl):.1f} ms; complete {result.complete}; "
                     f"utility / best-robot bound {multi[-1].ratio_best:.3f}")
    return PlanBenchReport(tuple(single), tuple(multi), repeat, seed, pinned,
                           _targets(single, multi))


def _targets(single: Sequence[SingleRow], multi: Sequence[MultiRow]) -> dict[str, dict[str, object]]:
    out: dict[str, dict[str, object]] = {}
    for r in single:
        if (r.robots, r.subtasks) == TARGET_SINGLE:
            out["single 1000x200 time / optimum's"] = {
                "value": r.time_ratio, "text": f"{r.time_ratio:.2f}x", "op": "<=", "target": 2.0,
                "met": r.time_ratio <= 2.0}
            out["single 1000x200 utility / optimum"] = {
                "value": r.ratio, "text": f"{r.ratio:.4f}", "op": ">=", "target": 0.999,
                "met": r.ratio >= 0.999}
    for r in multi:
        if (r.robots, r.subtasks) == TARGET_MULTI:
            out["multi 1000x2000 plan time"] = {
                "value": r.plan_ms_best, "text": f"{r.plan_ms_best:.1f} ms", "op": "<",
                "target": 1000.0, "met": r.plan_ms_best < 1000.0}
    if multi:
        done = sum(r.complete for r in multi)
        out["multi plans complete"] = {"value": float(done), "text": f"{done} of {len(multi)}",
                                       "op": "=", "target": float(len(multi)),
                                       "met": done == len(multi)}
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", choices=("single", "multi", "all"), default="all",
                   help="which case to run (all)")
    p.add_argument("--robots", type=int, metavar="N",
                   help="robots: one size instead of each case's ladder")
    p.add_argument("--subtasks", type=int, metavar="M", help="sub-tasks (with --robots)")
    p.add_argument("--repeat", type=int, default=5, metavar="R", help="timed runs per size (5)")
    p.add_argument("--seed", type=int, default=1, help="random seed (1)")


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> PlanBenchReport:
    if (args.robots is None) != (args.subtasks is None):
        raise ValueError("give --robots and --subtasks together (or neither for the ladders)")
    one = () if args.robots is None else ((args.robots, args.subtasks),)
    sizes: Sequence[tuple[int, int]] = ()
    multi: Sequence[tuple[int, int]] = ()
    if args.case in ("single", "all"):
        sizes = one or SIZES
    if args.case in ("multi", "all"):
        multi = one or MULTI_SIZES
    return bench_plan(sizes, multi, repeat=args.repeat, seed=args.seed, progress=progress)
