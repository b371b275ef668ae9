"""Algorithm 1 (of the UBSwarm paper): centralized planning with a growing robot ordering.

Pure, no I/O.  :func:`plan` works in *stages*.  A stage takes the *ready*
sub-tasks (every ``after`` sub-task already assigned) and the *free* robots
(the ordering's robots, plus the remaining ones while trials are left, each
with time budget and battery for some ready sub-task) and solves their
assignment exactly: a maximum-weight bipartite matching
(:func:`.assignment.linear_sum_assignment`: SciPy's answer, up to 10,000 cells without SciPy) between the ready sub-tasks'
*slots* (a sub-task needing ``robots = q`` robots has q slots) and the
robots' *capacity* (one entry per robot, plus look-ahead copies, below).
The weight of a pair is its utility (eq. 6 at the planning instant); a pair
that does not fit is not a pair.  The matching first fills as many slots as
it can, then maximises the summed utility.  Each robot then does what it
holds (below); that makes the next sub-tasks ready, and stages repeat until
every sub-task is assigned or a stage assigns nothing.

Rules of a stage:

* A robot *fits* a sub-task when the sum of its sub-tasks' durations plus its
  travel time (straight legs between locations at ``Robot.speed_mps``, from
  wherever its last sub-task left it; 0 for sub-tasks without a location)
  stays within ``Mission.budget_s`` (t'_m), and the charge of its sub-tasks
  plus travel (see :mod:`ruta`) stays within its ``battery_mah``.  Waiting
  for other robots does not count against t'_m.  Robots whose fitness is 0
  (not eligible, flat battery) are never assigned.
* A multi-robot sub-task is all or nothing: its q slots are filled in the same
  stage by q distinct robots with one common start, or it waits.  When the
  matching fills one only partly, every set of the stage's multi-robot
  sub-tasks to keep is tried, so the stage stays exact, up to 4 of them;
  beyond that (a heuristic) those the matching filled are kept and the others
  added one at a time, most valuable first, while that raises the score.
* Capacity: a robot with budget for several of the ready single-robot
  sub-tasks enters the matching with extra copies, as many as its remaining
  budget and battery fit at the mean duration and charge of those that fit
  it now (an optimistic estimate: travel between them is not known yet).
  It then does the sub-tasks it holds nearest first, each leg from where the
  last one left it, while they still fit; what no longer fits goes back to
  the next stage.  This keeps a sub-task for its best robot instead of
  handing it to a weaker robot that happens to be idle, so one versatile
  robot that fits everything is the whole team.  When every robot has
  budget for one sub-task at most, there are no copies, and a mission
  without ``after`` constraints is planned exactly as the optimal
  assignment.  A robot filling a multi-robot slot holds nothing else in
  that stage.
* Sub-tasks whose utility is 0 for every robot (re-announced at this
  instant, eq. 5) are matched by fitness instead.  On exact ties the earlier
  sub-task in the mission, then the smaller robot id, wins.
* A sub-task starts when its robot has finished its previous sub-task and
  travelled there, and after every ``after`` sub-task has ended; unordered
  sub-tasks run concurrently on different robots.

The robot ordering grows with the robots a stage calls in (robots that
receive their first sub-task), each one a trial.  Newcomers join in the
order of the grow key: with ``grow="best"`` (the default) a robot's single
best (utility, fitness) over the unassigned sub-tasks, Algorithm 1's "take the
remaining robot with the highest utility" read as the highest single
utility_ij; with ``grow="sum"`` its utility for the task as the paper defines
it, the sum of eq. 6 over the unassigned sub-tasks (ties: summed fitness).
Ties go to the smaller robot id.  After ``Mission.gains.K`` trials no robot
joins any more: when a stage would call in more newcomers than trials are
left, only the first ones by the grow key may join and the stage is solved
again without the others.  The ordering's robots are the team.

What changed against the paper's literal reading, and why: the paper adds
one robot per trial and then assigns each sub-task to the best robot of the
ordering, one sub-task at a time.  Read literally that is greedy twice over
(who joins, who gets what): on one-sub-task-per-robot missions it came to
about 0.988 of the optimum and was slower than the optimal assignment
itself, one pass per robot added.  Here the ordering grows by every robot
the exact stage assignment calls in at once (a trial still adds one robot,
and K still bounds the ordering), and within a stage the assignment is
optimal.  The grow key decides who joins first when K runs out; with K at
least the team size, ``best`` and ``sum`` give the same assignments and
differ only in the ordering's order.  A sub-task's utility stays eq. 6 from
the robot's pose and charge at the planning instant; where the robot will
be and what it will have spent enter through the fit (travel legs, budget,
battery).

:func:`replan` handles a faulty robot: sub-tasks finished before ``at`` are
kept, as are the other robots' assignments; the failed robot's unfinished
sub-tasks are re-announced at ``t_j = at`` (priority per eq. 5, so at the
instant of announcement candidates rank by fitness) and, with any unfinished
sub-task depending on them, re-assigned to the rest by the same stages,
starting with the current ordering (no trial) and growing it if needed.

Everything is deterministic for the same input (robots are taken in id
order, whatever the fleet's order).  The utility matrix is computed once,
vectorized; a stage costs one matching of its slots against its free robots.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from .errors import PlanningError
from .kb.model import WORK_DEVICES, Fleet, Mission, Robot, SubTask, WorkType
from .matching import slot_match
from .ruta import UtilityMatrix, utility_matrix

__all__ = ["Assignment", "Unassigned", "Plan", "Grow", "plan", "replan"]

Grow = Literal["sum", "best"]


@dataclass(frozen=True, slots=True)
class Assignment:
    """One (robot, sub-task) of a plan; ``order`` is its place in the robot's schedule."""

    robot: str
    subtask: str
    utility: float  # eq. 6 at the planning instant
    fitness: float  # eq. 6 with priority 1
    start: float  # mission seconds
    end: float
    order: int
    travel_s: float = 0.0  # travel before the start
    energy_mah: float = 0.0  # work plus travel


@dataclass(frozen=True, slots=True)
class Unassigned:
    subtask: str
    reason: str


@dataclass(frozen=True, slots=True)
class Plan:
    mission: str
    at: float  # planning instant (mission seconds)
    assignments: tuple[Assignment, ...]  # sorted by (start, robot, subtask)
    team_utility: float
    team_size: int  # robots actually used: the optimal number of robots
    ordering: tuple[str, ...]  # robot ordering, in the order robots were added
    trials: int
    complete: bool
    unassigned: tuple[Unassigned, ...] = ()
    failed: frozenset[str] = frozenset()
    done: tuple[str, ...] = ()  # sub-tasks finished before ``at`` (kept by replan)
    reassigned: tuple[str, ...] = ()  # sub-tasks replan put up again
    stages: int = 0  # stages (matchings) that assigned something

    @property
    def robots_used(self) -> tuple[str, ...]:
        return tuple(sorted({a.robot for a in self.assignments}))

    @property
    def cost_mah(self) -> float:
        return math.fsum(a.energy_mah for a in self.assignments)

    def for_robot(self, rid: str) -> tuple[Assignment, ...]:
        return tuple(sorted((a for a in self.assignments if a.robot == rid), key=lambda a: a.order))

    def holders(self, sid: str) -> tuple[str, ...]:
        return tuple(sorted(a.robot for a in self.assignments if a.subtask == sid))

    def to_dict(self) -> dict[str, object]:
        """Plain data (JSON-ready)."""
        return {
            "mission": self.mission,
            "at": self.at,
            "complete": self.complete,
            "team_utility": self.team_utility,
            "team_size": self.team_size,
            "ordering": list(self.ordering),
            "trials": self.trials,
            "cost_mah": self.cost_mah,
            "assignments": [
                {"robot": a.robot, "subtask": a.subtask, "utility": a.utility, "fitness": a.fitness,
                 "start": a.start, "end": a.end, "order": a.order, "travel_s": a.travel_s,
                 "energy_mah": a.energy_mah}
                for a in self.assignments
            ],
            "unassigned": [{"subtask": u.subtask, "reason": u.reason} for u in self.unassigned],
            "failed": sorted(self.failed),
            "done": list(self.done),
            "reassigned": list(self.reassigned),
            "stages": self.stages,
        }


# ------------------------------------------------------------------ checks


def _check_time(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0:
        raise PlanningError(f"{name} must be a finite number of seconds >= 0, got {value!r}")
    return v


def _check_inputs(fleet: Fleet, mission: Mission) -> None:
    rids = [r.id for r in fleet.robots]
    if len(set(rids)) != len(rids):
        dup = sorted({x for x in rids if rids.count(x) > 1})
        raise PlanningError(f"fleet {fleet.name!r}: robot ids must be unique, repeated: {dup}")
    sids = [s.id for s in mission.subtasks]
    if len(set(sids)) != len(sids):
        dup = sorted({x for x in sids if sids.count(x) > 1})
        raise PlanningError(f"mission {mission.id!r}: sub-task ids must be unique, repeated: {dup}")
    known = set(sids)
    for s in mission.subtasks:
        missing = [a for a in s.after if a not in known]
        if missing:
            raise PlanningError(
                f"mission {mission.id!r}: sub-task {s.id!r} comes after unknown sub-task(s) "
                f"{missing}; fix its 'after' list")
        if s.robots < 1:
            raise PlanningError(f"mission {mission.id!r}: sub-task {s.id!r} needs robots >= 1")
    for r in fleet.robots:
        if not math.isfinite(r.speed_mps):
            raise PlanningError(f"robot {r.id!r}: speed_mps must be finite")
    # Cycle check (Kahn).
    indeg = {s.id: len(set(s.after)) for s in mission.subtasks}
    succ: dict[str, list[str]] = {s.id: [] for s in mission.subtasks}
    for s in mission.subtasks:
        for a in set(s.after):
            succ[a].append(s.id)
    queue = [sid for sid, k in indeg.items() if k == 0]
    seen = 0
    while queue:
        sid = queue.pop()
        seen += 1
        for nxt in succ[sid]:
            indeg[nxt] -= 1
            if indeg[nxt] == 0:
                queue.append(nxt)
    if seen != len(sids):
        cyc = sorted(sid for sid, k in indeg.items() if k > 0)
        raise PlanningError(f"mission {mission.id!r}: 'after' constraints form a cycle among {cyc}")


def _check_failed(fleet: Fleet, failed: Iterable[str]) -> frozenset[str]:
    failed = frozenset(failed)
    unknown = sorted(failed - set(fleet.ids))
    if unknown:
        raise PlanningError(
            f"unknown robot(s) {unknown} marked as failed; fleet {fleet.name!r} has {list(fleet.ids)}")
    return failed


# -------------------------------------------------------------------- core

_TIE = 1e-13  # per rank: on an exact tie, the earlier sub-task, then the smaller robot id
_LATER = 1e-11  # per extra copy of a robot: between equals, work spreads over robots
_ZERO_PRI = 1e-6  # scale of fitness on sub-tasks whose utility is 0 for all (eq. 5 at t_j)


class _Core:
    """Mutable working state of one planning run (never escapes this module)."""

    def __init__(self, robots: list[Robot], mission: Mission, um: UtilityMatrix, at: float,
                 to_plan: np.ndarray, excluded: np.ndarray, grow: Grow, max_trials: int) -> None:
        self.robots = robots
        self.mission = mission
        self.subs: tuple[SubTask, ...] = mission.subtasks
        self.at = at
        n, m = um.utility.shape
        self.n, self.m = n, m
        self.U, self.F, self.E, self.pri = um.utility, um.fitness, um.energy, um.priority
        self.budget = float(mission.budget_s)
        self.ts = np.array([s.duration_s for s in self.subs], dtype=float)
        self.has_loc = np.array([s.location is not None for s in self.subs], dtype=bool)
        self.sx = np.array([s.location[0] if s.location else 0.0 for s in self.subs], dtype=float)
        self.sy = np.array([s.location[1] if s.location else 0.0 for s in self.subs], dtype=float)
        self.need = np.array([s.robots for s in self.subs], dtype=np.int64)
        self.index = {s.id: j for j, s in enumerate(self.subs)}
        self.succ: list[list[int]] = [[] for _ in range(m)]
        self.preds: list[list[int]] = [sorted({self.index[a] for a in s.after}) for s in self.subs]
        for j, ps in enumerate(self.preds):
            for p in ps:
                self.succ[p].append(j)

        self.battery = np.array([r.battery_mah for r in robots], dtype=float)
        self.speed = np.array([r.speed_mps for r in robots], dtype=float)
        self.servo = np.array(_servo_draws(robots), dtype=float)

        self.used_time = np.zeros(n)
        self.used_energy = np.zeros(n)
        self.free_at = np.full(n, at)
        self.locx = np.array([r.pose.x for r in robots], dtype=float)
        self.locy = np.array([r.pose.y for r in robots], dtype=float)
        self.count = np.zeros(n, dtype=np.int64)
        self.in_order = np.zeros(n, dtype=bool)
        self.excluded = excluded
        self.ordering: list[int] = []

        self.to_plan = to_plan
        self.assigned = ~to_plan  # kept / done sub-tasks count as assigned
        self.end_time = np.full(m, at)
        self.pending = np.array([sum(1 for p in ps if to_plan[p]) for ps in self.preds],
                                dtype=np.int64)
        self.Fpos = self.F > 0
        self.Emax = np.max(self.E, axis=1, where=self.Fpos, initial=0.0) if m else np.zeros(n)
        usable = self.Fpos if not excluded.any() else self.Fpos & ~excluded[:, None]
        self.able = usable.sum(axis=0) if n else np.zeros(m, dtype=np.int64)
        self.grow = grow
        self.max_trials = max_trials
        self.trials = 0
        self.stages = 0
        self.new: list[Assignment] = []

    # --- robot state ---------------------------------------------------------

    def load(self, i: int, kept: list[Assignment], end_of: dict[str, float]) -> list[Assignment]:
        """Start robot ``i`` from the assignments an earlier plan keeps for it.

        Returns them renumbered ``0..k-1`` in schedule order: sub-tasks put up
        again leave gaps in the old numbering, and new assignments continue at
        ``k``.  Times, travel legs and charges stay as planned; a leg that went
        by a dropped sub-task's place is at least the direct one (triangle
        inequality), so they remain feasible and, for t'_m and the battery,
        conservative.
        """
        out = [replace(a, order=k) for k, a in enumerate(sorted(kept, key=lambda a: a.order))]
        for a in out:
            j = self.index[a.subtask]
            self.used_time[i] += a.travel_s + (a.end - a.start)
            self.used_energy[i] += a.energy_mah
            self.free_at[i] = max(self.free_at[i], a.end)
            if self.has_loc[j]:
                self.locx[i], self.locy[i] = self.sx[j], self.sy[j]
            end_of[a.subtask] = max(end_of.get(a.subtask, self.at), a.end)
        self.count[i] = len(out)
        return out

    def add(self, i: int) -> None:
        self.in_order[i] = True
        self.ordering.append(i)

    def _travel(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Seconds from each robot's current place to each sub-task's (0 without a location)."""
        dx = self.sx[cols] - self.locx[rows][:, None]
        dy = self.sy[cols] - self.locy[rows][:, None]
        dx *= dx
        dy *= dy
        dx += dy
        dist = np.sqrt(dx, out=dx)
        if not self.has_loc[cols].all():
            dist *= self.has_loc[cols]
        speed = self.speed[rows]
        if (speed > 0).all():
            dist *= (1.0 / speed)[:, None]
            return dist
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(dist > 0, dist / speed[:, None], 0.0)

    def _rank(self, idx: np.ndarray) -> np.ndarray:
        """``idx`` by the grow key over the open sub-tasks, highest first (ties: robot id)."""
        if idx.size <= 1:
            return idx
        cols = np.flatnonzero(~self.assigned)
        u = self.U[np.ix_(idx, cols)]
        f = self.F[np.ix_(idx, cols)]
        if cols.size == 0:
            k1 = k2 = np.zeros(idx.size)
        elif self.grow == "sum":
            k1, k2 = u.sum(axis=1), f.sum(axis=1)
        else:
            k1 = u.max(axis=1)
            k2 = np.where(u == k1[:, None], f, -1.0).max(axis=1)
        return idx[np.lexsort((idx, -k2, -k1))]

    # --- one stage -----------------------------------------------------------

    def stage(self) -> bool:
        """Match the ready slots to the free robots exactly and assign; False if nothing moved."""
        ready = ~self.assigned & (self.pending == 0) & (self.able >= self.need)
        cols = np.flatnonzero(ready)
        if cols.size == 0:
            return False
        room = self.budget - self.used_time >= self.ts[cols].min()
        pool = ~self.excluded & room & (self.in_order | (self.trials < self.max_trials))
        rows = np.flatnonzero(pool)
        if rows.size == 0:
            return False
        fits = self._fits(rows, cols)
        teams, held = self._solve(rows, cols, fits)
        new = self._newcomers(teams, held)
        left = self.max_trials - self.trials
        if new.size > left:  # K: let in only ``left`` newcomers, the first by the grow key that assign something
            ranked = self._rank(new)
            all_rows, all_fits = rows, fits
            for i in range(ranked.size - left + 1 if left else 1):  # none may join: one solve, without them
                # the first ``left`` alone may do nothing (half of a two-robot team) while a later
                # one alone could take a sub-task: the plan must not stop while a newcomer fits
                sel = self.in_order[all_rows] | np.isin(all_rows, ranked[i:i + left])
                rows, fits = all_rows[sel], all_fits[sel]
                teams, held = self._solve(rows, cols, fits)
                if teams or held:
                    break
            new = self._newcomers(teams, held)
        if not teams and not held:
            return False
        self.stages += 1
        for i in self._rank(new):
            self.add(int(i))
        self.trials += int(new.size)
        for j, team in teams:
            self.assign(j, team)
        self._work_through(held)
        return True

    def _fits(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(rows, cols) bool: the robot is eligible and has time budget and battery for it.

        Travel and charge are computed only for robots that a bound says could run short:
        a robot whose remaining budget covers the longest sub-task plus a leg to the far
        corner of the sub-tasks' bounding box fits every one time-wise, and likewise for
        charge with its most expensive sub-task.
        """
        fits = _take(self.Fpos, rows, cols)
        rem_t = self.budget - self.used_time[rows]
        rem_e = self.battery[rows] - self.used_energy[rows]
        loc = cols[self.has_loc[cols]]
        if loc.size:
            fx = np.maximum(np.abs(self.sx[loc].min() - self.locx[rows]),
                            np.abs(self.sx[loc].max() - self.locx[rows]))
            fy = np.maximum(np.abs(self.sy[loc].min() - self.locy[rows]),
                            np.abs(self.sy[loc].max() - self.locy[rows]))
            with np.errstate(divide="ignore", invalid="ignore"):
                reach = np.where(fx + fy > 0, np.sqrt(fx * fx + fy * fy) / self.speed[rows], 0.0)
        else:
            reach = np.zeros(rows.size)
        tight = ((rem_t < float(self.ts[cols].max()) + reach)
                 | (rem_e < self.Emax[rows] + reach * (self.servo[rows] / 3600.0)))
        if not tight.any():
            return fits
        t = np.flatnonzero(tight)
        rt = rows[t]
        travel = self._travel(rt, cols)
        with np.errstate(invalid="ignore"):
            charge = travel * (self.servo[rt] / 3600.0)[:, None]
            charge += _take(self.E, rt, cols)
            ok = travel + self.ts[cols] <= rem_t[t, None]
            ok &= charge <= rem_e[t, None]
        fits = fits.copy()
        fits[t] &= ok
        return fits

    def _newcomers(self, teams: list[tuple[int, list[int]]], held: dict[int, list[int]]
                   ) -> np.ndarray:
        ids = {i for _, team in teams for i in team} | set(held)
        return np.array(sorted(i for i in ids if not self.in_order[i]), dtype=np.int64)

    def _work_through(self, held: dict[int, list[int]]) -> None:
        """Each robot does the single-robot sub-tasks it holds, nearest first, while they fit.

        What no longer fits goes back to the pool: the next stage matches it again.
        """
        if not held:
            return
        ids = np.array(sorted(held), dtype=np.int64)
        width = max(len(v) for v in held.values())
        if width == 1:
            items = np.array([held[i] for i in ids.tolist()], dtype=np.int64)
        else:
            items = np.full((ids.size, width), -1, dtype=np.int64)
            for k, i in enumerate(ids.tolist()):
                items[k, : len(held[i])] = sorted(held[i])
        while ids.size:
            live = items >= 0
            jj = np.where(live, items, 0)
            dx = self.sx[jj] - self.locx[ids][:, None]
            dy = self.sy[jj] - self.locy[ids][:, None]
            dist = np.where(self.has_loc[jj], np.sqrt(dx * dx + dy * dy), 0.0)
            with np.errstate(divide="ignore", invalid="ignore"):
                tr = np.where(dist > 0, dist / self.speed[ids][:, None], 0.0)
                ch = self.E[ids[:, None], jj] + tr * (self.servo[ids] / 3600.0)[:, None]
            ok = live & (tr + self.ts[jj] <= (self.budget - self.used_time[ids])[:, None])
            ok &= ch <= (self.battery[ids] - self.used_energy[ids])[:, None]
            go = np.flatnonzero(ok.any(axis=1))
            if go.size == 0:
                return
            k = np.where(ok, tr, np.inf).argmin(axis=1)[go]  # nearest; ties: mission order
            self.assign_one(items[go, k], ids[go], tr[go, k], ch[go, k])
            items[go, k] = -1
            items[~ok] = -1
            keep = (items >= 0).any(axis=1)
            ids, items = ids[keep], items[keep]

    def _solve(self, rows: np.ndarray, cols: np.ndarray, fits: np.ndarray
               ) -> tuple[list[tuple[int, list[int]]], dict[int, list[int]]]:
        """The stage's matching, in global indices: the multi-robot sub-tasks filled, as
        (sub-task, team) by sub-task, and the single-robot sub-tasks each robot holds."""
        ok_c = np.count_nonzero(fits, axis=0) >= self.need[cols]
        if not ok_c.all():
            fits, cols = fits[:, ok_c], cols[ok_c]
        ok_r = fits.any(axis=1)
        if not ok_r.all():
            fits, rows = fits[ok_r], rows[ok_r]
        R, C, f = rows, cols, fits
        nr, nc = f.shape
        if nr == 0 or nc == 0:
            return [], {}
        need = self.need[C]
        single = need == 1

        # Weight of each pair: ``tier`` (one more slot filled outweighs any utilities) plus
        # its eq. 6 utility; where the utility is 0 for every robot (a sub-task re-announced
        # this instant, eq. 5) the fitness, scaled far below; minus rank terms for exact
        # ties.  0: the pair does not fit.  All relative to the stage's highest utility.
        u = _take(self.U, R, C)
        top = float(u.max())
        scale = top if top > 0 else 1.0
        tier = float(need.sum() + 1) * scale
        w = u + (tier - _TIE * scale * np.arange(nc))
        zero = self.pri[C] <= 0
        if zero.any():
            fz = _take(self.F, R, C[zero])
            w[:, zero] = (tier - _TIE * scale * np.flatnonzero(zero)) + fz * (
                _ZERO_PRI * scale / float(fz.max()))
        w -= (_TIE * scale * np.arange(nr))[:, None]
        w *= f

        # Capacity: a robot with room for more than one sub-task enters with as many copies
        # as its remaining budget and battery fit at the mean duration and charge of the
        # single-robot sub-tasks that fit it now (travel between them is not known yet, so
        # it is left out: the estimate is optimistic, and what does not fit comes back).
        fs = f & single
        copies = np.ones(nr, dtype=np.int64)
        rem_t = self.budget - self.used_time[R]
        if single.any() and (rem_t >= 2.0 * float(self.ts[C[single]].min())).any():
            nfs = np.count_nonzero(fs, axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                cost_t = (fs * self.ts[C]).sum(axis=1) / nfs
                cost_e = np.where(fs, _take(self.E, R, C), 0.0).sum(axis=1) / nfs
                est = np.minimum(rem_t / cost_t, (self.battery[R] - self.used_energy[R]) / cost_e)
            est = np.floor(np.nan_to_num(est, nan=1.0, posinf=float(nc)))
            copies = np.clip(est, 1, np.maximum(nfs, 1)).astype(np.int64)

        slot = np.repeat(np.arange(nc), need)  # slot -> column of C
        big = w if slot.size == nc else w[:, slot]  # (robot copies, slots)
        owner = np.arange(nr)  # row of ``big`` -> robot (row of R)
        extra = copies - 1
        if extra.any():
            lr = np.repeat(np.arange(nr), extra)
            rank = np.arange(lr.size) - np.repeat(np.cumsum(extra) - extra, extra) + 1
            later = (w[lr] - (_LATER * scale * rank)[:, None]) * fs[lr]  # single slots only
            big = np.vstack([big, later if slot.size == nc else later[:, slot]])
            owner = np.concatenate([owner, lr])

        match = slot_match(big, slot, need)

        by_team: dict[int, list[int]] = {}
        held: dict[int, list[int]] = {}
        for k, s in zip(*match, strict=True):
            j, i = int(slot[s]), int(owner[k])
            if single[j]:
                held.setdefault(i, []).append(j)
            else:
                by_team.setdefault(j, []).append(i)
        teams: list[tuple[int, list[int]]] = []
        for j, team in sorted(by_team.items()):
            if len(team) == need[j]:
                teams.append((int(C[j]), sorted(int(R[i]) for i in team)))
                for i in team:  # a robot of a team holds nothing else this stage
                    held.pop(i, None)
        return teams, {int(R[i]): [int(C[j]) for j in js] for i, js in held.items()}

    # --- assignment ----------------------------------------------------------

    def assign(self, j: int, team: list[int]) -> None:
        """Append sub-task ``j`` to each of ``team``'s schedules (a common start)."""
        tr_all = self._travel(np.array(team, dtype=np.int64), np.array([j]))[:, 0].tolist()
        legs = [(tr, float(self.E[i, j]) + float(self.servo[i]) * tr / 3600.0)
                for i, tr in zip(team, tr_all, strict=True)]
        ready_at = max([self.at, *(float(self.end_time[p]) for p in self.preds[j])])
        start = max([ready_at, *(float(self.free_at[i]) + tr for i, (tr, _) in zip(team, legs,
                                                                                   strict=True))])
        end = start + float(self.ts[j])
        sid = self.subs[j].id
        for i, (tr, e) in zip(team, legs, strict=True):
            self.new.append(Assignment(
                robot=self.robots[i].id, subtask=sid, utility=float(self.U[i, j]),
                fitness=float(self.F[i, j]), start=start, end=end, order=int(self.count[i]),
                travel_s=tr, energy_mah=e))
            self.used_time[i] += tr + float(self.ts[j])
            self.used_energy[i] += e
            self.free_at[i] = end
            self.count[i] += 1
            if self.has_loc[j]:
                self.locx[i], self.locy[i] = self.sx[j], self.sy[j]
        self.assigned[j] = True
        self.end_time[j] = end
        for k in self.succ[j]:
            self.pending[k] -= 1

    def assign_one(self, js: np.ndarray, ids: np.ndarray, tr: np.ndarray, e: np.ndarray) -> None:
        """:meth:`assign` for single-robot sub-tasks ``js``, one per robot ``ids``, at once."""
        ready_at = np.array([max([self.at, *(float(self.end_time[p]) for p in self.preds[j])])
                             for j in js.tolist()])
        start = np.maximum(ready_at, self.free_at[ids] + tr)
        end = start + self.ts[js]
        rid = [self.robots[i].id for i in ids.tolist()]
        self.new += [
            Assignment(robot=r, subtask=self.subs[j].id, utility=u, fitness=f, start=s0, end=s1,
                       order=o, travel_s=t, energy_mah=q)
            for r, j, u, f, s0, s1, o, t, q in zip(
                rid, js.tolist(), self.U[ids, js].tolist(), self.F[ids, js].tolist(),
                start.tolist(), end.tolist(), self.count[ids].tolist(), tr.tolist(), e.tolist(),
                strict=True)]
        self.used_time[ids] += tr + self.ts[js]
        self.used_energy[ids] += e
        self.free_at[ids] = end
        self.count[ids] += 1
        loc = self.has_loc[js]
        self.locx[ids[loc]] = self.sx[js[loc]]
        self.locy[ids[loc]] = self.sy[js[loc]]
        self.assigned[js] = True
        self.end_time[js] = end
        for j in js.tolist():
            for k in self.succ[j]:
                self.pending[k] -= 1

    def run(self) -> None:
        while not self.complete() and self.stage():
            pass

    def complete(self) -> bool:
        return bool(np.all(self.assigned))

    def reasons(self) -> list[Unassigned]:
        out: list[Unassigned] = []
        for j in np.flatnonzero(~self.assigned):
            s = self.subs[int(j)]
            able = int(self.able[j])
            waits = [self.subs[p].id for p in self.preds[int(j)] if not self.assigned[p]]
            if able == 0:
                why = ("no eligible robot: none has the devices it requires "
                       f"{sorted(str(k) for k in s.requires)}, a device for its work, charge, "
                       "and is allowed on it")
            elif able < s.robots:
                why = f"needs {s.robots} robots at once, only {able} eligible"
            elif waits:
                why = f"waits for unassigned sub-task(s) {waits}"
            elif self.trials >= self.max_trials:
                why = (f"trial limit K={self.max_trials} reached before a robot with time budget "
                       "and battery left for it joined the ordering")
            else:
                why = (f"no eligible robot has the time budget (t'_m={self.budget:g} s) "
                       "or the battery left for it")
            out.append(Unassigned(s.id, why))
        return out


def _servo_draws(robots: list[Robot]) -> list[float]:
    """``Robot.draw_ma(NAVIGATION)`` of each robot (inlined: planning 1000 robots calls it)."""
    nav = WORK_DEVICES[WorkType.NAVIGATION]
    out = []
    for r in robots:
        total = 0.0
        for d in r.devices:
            if d.kind in nav:
                total += d.current_ma
        out.append(total)
    return out


def _take(a: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``a[rows][:, cols]`` for sorted unique indices, without copying what is whole."""
    whole_r, whole_c = rows.size == a.shape[0], cols.size == a.shape[1]
    if whole_r and whole_c:
        return a
    if whole_r:
        return a[:, cols]
    if whole_c:
        return a[rows]
    return a[np.ix_(rows, cols)]


def _finish(mission: Mission, at: float, assignments: list[Assignment], core: _Core,
            failed: frozenset[str], done: tuple[str, ...], reassigned: tuple[str, ...]) -> Plan:
    ordered = tuple(sorted(assignments, key=lambda a: (a.start, a.robot, a.subtask)))
    return Plan(
        mission=mission.id,
        at=at,
        assignments=ordered,
        team_utility=math.fsum(a.utility for a in ordered),
        team_size=len({a.robot for a in ordered}),
        ordering=tuple(core.robots[i].id for i in core.ordering),
        trials=core.trials,
        complete=core.complete(),
        unassigned=tuple(core.reasons()),
        failed=failed,
        done=done,
        reassigned=reassigned,
        stages=core.stages,
    )


def _trials(mission: Mission, max_trials: int | None) -> int:
    k = mission.gains.K if max_trials is None else max_trials
    if int(k) != k or k < 1:
        raise PlanningError(f"K (planner trials) must be an integer >= 1, got {k!r}")
    return int(k)


def _check_grow(grow: str) -> Grow:
    if grow not in ("sum", "best"):
        raise PlanningError(f"grow must be 'sum' or 'best', got {grow!r}")
    return grow  # type: ignore[return-value]


# --------------------------------------------------------------------- API


def plan(
    fleet: Fleet,
    mission: Mission,
    *,
    at: float = 0.0,
    failed: Iterable[str] = frozenset(),
    max_trials: int | None = None,
    grow: Grow = "best",
) -> Plan:
    """Algorithm 1 at mission time ``at``; ``failed`` robots take no part.

    ``max_trials`` overrides ``mission.gains.K``.  Raises :class:`PlanningError`
    for an unknown failed robot, a bad ``at``, or inconsistent ``after`` lists.
    """
    at = _check_time("at", at)
    failed = _check_failed(fleet, failed)
    _check_inputs(fleet, mission)
    k = _trials(mission, max_trials)
    robots = sorted(fleet.robots, key=lambda r: r.id)
    um = utility_matrix(robots, mission, t=at)
    excluded = np.array([r.id in failed for r in robots], dtype=bool)
    core = _Core(robots, mission, um, at, np.ones(len(mission.subtasks), dtype=bool), excluded,
                 _check_grow(grow), k)
    core.run()
    return _finish(mission, at, core.new, core, failed, (), ())


def replan(
    previous: Plan,
    fleet: Fleet,
    mission: Mission,
    failed_robot: str,
    at: float,
    *,
    max_trials: int | None = None,
    grow: Grow = "best",
) -> Plan:
    """Re-plan after ``failed_robot`` fails at mission time ``at`` (see module docstring)."""
    at = _check_time("at", at)
    if at < previous.at:
        raise PlanningError(f"replan at {at:g} s is before the plan's own time {previous.at:g} s")
    failed = _check_failed(fleet, previous.failed | {failed_robot})
    _check_inputs(fleet, mission)
    if previous.mission != mission.id:
        raise PlanningError(f"plan is for mission {previous.mission!r}, not {mission.id!r}")
    k = _trials(mission, max_trials)
    ids = mission.ids

    finished = {a.subtask for a in previous.assignments if a.end <= at}
    lost = {a.subtask for a in previous.assignments if a.robot in failed and a.end > at}
    # Unfinished sub-tasks depending on lost ones wait for new end times: plan them again too.
    released = set(lost)
    frontier = list(lost)
    succ: dict[str, list[str]] = {s: [] for s in ids}
    for s in mission.subtasks:
        for p in s.after:
            succ[p].append(s.id)
    while frontier:
        for nxt in succ[frontier.pop()]:
            if nxt not in released and nxt not in finished:
                released.add(nxt)
                frontier.append(nxt)
    known = {a.subtask for a in previous.assignments}
    to_plan_ids = released | {s for s in ids if s not in known}

    new_subs = tuple(replace(s, announced_at=at) if s.id in lost else s for s in mission.subtasks)
    eff = replace(mission, subtasks=new_subs)
    robots = sorted(fleet.robots, key=lambda r: r.id)
    um = utility_matrix(robots, eff, t=at)
    excluded = np.array([r.id in failed for r in robots], dtype=bool)
    to_plan = np.array([s in to_plan_ids for s in ids], dtype=bool)
    core = _Core(robots, eff, um, at, to_plan, excluded, _check_grow(grow), k)

    by_robot: dict[str, list[Assignment]] = {}
    for a in previous.assignments:
        if a.subtask not in released:
            by_robot.setdefault(a.robot, []).append(a)
    end_of: dict[str, float] = {}
    rindex = {r.id: i for i, r in enumerate(robots)}
    kept: list[Assignment] = []
    for rid, lst in by_robot.items():
        kept += core.load(rindex[rid], lst, end_of) if rid in rindex else lst
    for sid, end in end_of.items():
        core.end_time[core.index[sid]] = end
    for rid in previous.ordering:
        if rid in rindex and rid not in failed and not core.in_order[rindex[rid]]:
            core.add(rindex[rid])
    core.run()
    done = tuple(sorted(set(previous.done) | finished))
    reassigned = tuple(s for s in ids if s in released)
    return _finish(eff, at, kept + core.new, core, failed, done, reassigned)
