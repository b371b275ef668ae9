"""RUTA: Robot Utility-based Task Assignment (equations 1-6 of the UBSwarm paper, Robotics 2016, 5, 22).

Pure functions, no I/O.  Scalar functions work on one robot and one sub-task;
:func:`utility_matrix` computes the same numbers for robots x sub-tasks at
once with numpy (same operations in the same order, so the results agree to
the last bit in practice and to ``rel 1e-12`` by contract).

Quality (each term only when the sub-task involves that kind of work)::

    phi_manip = 0.7 * (ts / t'_m) * (Prem / rate_act)          (1)
    phi_nav   = 0.7 * (Prem / rate_servo) * (1 / w)             (2)
    phi_sens  = 0.9 * (ts / t'_m) * (Prem / rate_sens)          (3)
    phi_given = phi_manip + phi_nav + phi_sens                  (4)
    pri       = 1                               initial plan (announced_at None)
              = 0.5 * clamp(u1 * (t - t_j), 0, 1)   announced at t_j       (5)
    utility   = max(0, u2 * d^-1/2 * phi_given * pri)           (6)
    fitness   = utility with pri = 1  (tie-break when every bidder has the
                same priority, e.g. at the instant of announcement where eq. 5
                gives 0)

Rates: a sub-task's ``rate_*_ma`` when set, else the robot's own draw for that
kind of work, :meth:`Robot.draw_ma`.

Edges, chosen so nothing divides by zero or returns inf/NaN:

* ``Prem <= 0`` (flat battery): every quality term is 0, so utility and
  fitness are 0 and the robot is never assigned.
* a rate below :data:`RATE_FLOOR_MA` (1 mA) counts as the floor.
* a slip factor ``w`` below :data:`SLIP_FLOOR` counts as the floor.
* a distance below :data:`DISTANCE_FLOOR_M` (0.1 m) counts as the floor; a
  sub-task without a location has ``d = 1``.
* ``t < t_j`` (not announced yet): priority 0.
* non-finite inputs (NaN, inf), a negative duration, or a budget ``t'_m <= 0``:
  :class:`ValueError` naming the field.

Eligibility: a robot has utility 0 and fitness 0 for a sub-task, and is never
assigned it, when it lacks a device class in ``SubTask.requires``, is not in
``SubTask.allowed`` (when non-empty), is not in ``Mission.robots`` (when
non-empty), or when the sub-task leaves a rate to the robot (``rate_*_ma`` is
None) for a kind of work the robot has no device for (its draw is 0: it cannot
do that work, and the rate floor would otherwise rank it highest).

Cost of a sub-task for a robot is the charge it uses, in mAh: the sum of its
rates times ``ts`` plus the robot's wheel-servo draw times the travel time.
A plan's cost is the sum of its sub-tasks' costs (the lower, the better).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .kb.model import WORK_DEVICES, DeviceClass, Fleet, Mission, Robot, SubTask, WorkType

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

__all__ = [
    "MANIP_GAIN",
    "NAV_GAIN",
    "SENS_GAIN",
    "RATE_FLOOR_MA",
    "SLIP_FLOOR",
    "DISTANCE_FLOOR_M",
    "phi_manip",
    "phi_nav",
    "phi_sens",
    "priority",
    "utility_value",
    "distance",
    "rates",
    "eligible",
    "quality",
    "utility",
    "fitness",
    "energy_mah",
    "travel_energy_mah",
    "robot_utility",
    "team_utility",
    "plan_cost",
    "UtilityMatrix",
    "utility_matrix",
]

MANIP_GAIN = 0.7
NAV_GAIN = 0.7
SENS_GAIN = 0.9
RATE_FLOOR_MA = 1.0
SLIP_FLOOR = 0.01
DISTANCE_FLOOR_M = 0.1

# Order of the work kinds in arrays (manip, nav, sens: the order of eq. 4).
_WORKS: tuple[WorkType, ...] = (WorkType.MANIPULATION, WorkType.NAVIGATION, WorkType.SENSING)
_RATE_FIELD = {
    WorkType.MANIPULATION: "rate_act_ma",
    WorkType.NAVIGATION: "rate_servo_ma",
    WorkType.SENSING: "rate_sens_ma",
}
_CLASS_BIT = {kind: 1 << i for i, kind in enumerate(DeviceClass)}
_DRAW_BIT0 = 32  # bits 32..34: the robot draws current for manip / nav / sens work


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return v


def _check_ts_budget(ts_s: float, budget_s: float) -> tuple[float, float]:
    ts = _finite("duration_s (ts_j)", ts_s)
    budget = _finite("budget_s (t'_m)", budget_s)
    if ts < 0:
        raise ValueError(f"duration_s (ts_j) must be >= 0, got {ts!r}")
    if budget <= 0:
        raise ValueError(f"budget_s (t'_m) must be > 0, got {budget!r}")
    return ts, budget


# ---------------------------------------------------------------- equations


def phi_manip(ts_s: float, budget_s: float, prem_mah: float, rate_act_ma: float) -> float:
    """Eq. 1: quality of manipulation work."""
    ts, budget = _check_ts_budget(ts_s, budget_s)
    prem = max(0.0, _finite("battery_mah (Prem)", prem_mah))
    rate = max(RATE_FLOOR_MA, _finite("rate_act_ma", rate_act_ma))
    return MANIP_GAIN * (ts / budget) * (prem / rate)


def phi_nav(prem_mah: float, rate_servo_ma: float, slip: float) -> float:
    """Eq. 2: quality of navigation work."""
    prem = max(0.0, _finite("battery_mah (Prem)", prem_mah))
    rate = max(RATE_FLOOR_MA, _finite("rate_servo_ma", rate_servo_ma))
    w = max(SLIP_FLOOR, _finite("slip (w)", slip))
    return NAV_GAIN * (prem / rate) * (1.0 / w)


def phi_sens(ts_s: float, budget_s: float, prem_mah: float, rate_sens_ma: float) -> float:
    """Eq. 3: quality of sensing work."""
    ts, budget = _check_ts_budget(ts_s, budget_s)
    prem = max(0.0, _finite("battery_mah (Prem)", prem_mah))
    rate = max(RATE_FLOOR_MA, _finite("rate_sens_ma", rate_sens_ma))
    return SENS_GAIN * (ts / budget) * (prem / rate)


def priority(t: float, announced_at: float | None, u1: float) -> float:
    """Eq. 5: 1 for the initial plan; ``0.5 * clamp(u1 * (t - t_j), 0, 1)`` once announced."""
    t = _finite("t", t)
    u1 = _finite("u1", u1)
    if announced_at is None:
        return 1.0
    tj = _finite("announced_at (t_j)", announced_at)
    return 0.5 * min(1.0, max(0.0, u1 * (t - tj)))


def utility_value(phi: float, distance_m: float, pri: float, u2: float = 1.0) -> float:
    """Eq. 6 from its parts: ``max(0, u2 * d^-1/2 * phi * pri)``."""
    phi = _finite("phi", phi)
    d = max(DISTANCE_FLOOR_M, _finite("distance", distance_m))
    pri = _finite("priority", pri)
    u2 = _finite("u2", u2)
    return max(0.0, u2 / math.sqrt(d) * phi) * max(0.0, pri)


# ---------------------------------------------------------- robot x sub-task


def distance(robot: Robot, subtask: SubTask) -> float:
    """d_ij: metres from the robot's pose to the sub-task's location (floored); 1 without one."""
    if subtask.location is None:
        return 1.0
    dx = _finite("location x", subtask.location[0]) - _finite("pose.x", robot.pose.x)
    dy = _finite("location y", subtask.location[1]) - _finite("pose.y", robot.pose.y)
    return max(DISTANCE_FLOOR_M, math.sqrt(dx * dx + dy * dy))


def rates(robot: Robot, subtask: SubTask) -> dict[WorkType, float] | None:
    """Current (mA, before the floor) per kind of work the sub-task involves.

    None when the sub-task leaves a rate to the robot and the robot has no
    device for that work (the robot cannot do it).
    """
    out: dict[WorkType, float] = {}
    for work in _WORKS:
        if work not in subtask.work:
            continue
        given = getattr(subtask, _RATE_FIELD[work])
        if given is not None:
            out[work] = _finite(_RATE_FIELD[work], given)
        else:
            draw = robot.draw_ma(work)
            if not draw > 0:
                return None
            out[work] = _finite(f"{robot.id} device current", draw)
    return out


def eligible(robot: Robot, subtask: SubTask, mission: Mission) -> bool:
    """May ``robot`` do ``subtask`` at all (devices, allowed lists, rates)?"""
    if mission.robots and robot.id not in mission.robots:
        return False
    if subtask.allowed and robot.id not in subtask.allowed:
        return False
    if not subtask.requires <= robot.device_kinds():
        return False
    return rates(robot, subtask) is not None


def quality(robot: Robot, subtask: SubTask, budget_s: float) -> float:
    """Eq. 4: phi_given (0 when the robot cannot do the work, see :func:`rates`)."""
    ts = subtask.duration_s
    _check_ts_budget(ts, budget_s)
    r = rates(robot, subtask)
    if r is None:
        return 0.0
    prem = robot.battery_mah
    phi = 0.0
    if WorkType.MANIPULATION in r:
        phi += phi_manip(ts, budget_s, prem, r[WorkType.MANIPULATION])
    if WorkType.NAVIGATION in r:
        phi += phi_nav(prem, r[WorkType.NAVIGATION], robot.slip)
    if WorkType.SENSING in r:
        phi += phi_sens(ts, budget_s, prem, r[WorkType.SENSING])
    return phi


def fitness(robot: Robot, subtask: SubTask, mission: Mission) -> float:
    """Eq. 6 with priority 1; 0 when not :func:`eligible`."""
    if not eligible(robot, subtask, mission):
        return 0.0
    phi = quality(robot, subtask, mission.budget_s)
    return utility_value(phi, distance(robot, subtask), 1.0, mission.gains.u2)


def utility(robot: Robot, subtask: SubTask, mission: Mission, t: float = 0.0) -> float:
    """Eq. 6 at mission time ``t`` (seconds since the task began); 0 when not eligible."""
    pri = priority(t, subtask.announced_at, mission.gains.u1)
    return fitness(robot, subtask, mission) * pri


def energy_mah(robot: Robot, subtask: SubTask) -> float:
    """Charge (mAh) the sub-task's work draws from the robot; inf if it cannot do it."""
    r = rates(robot, subtask)
    if r is None:
        return math.inf
    total = 0.0
    for work in _WORKS:
        if work in r:
            total += max(RATE_FLOOR_MA, r[work])
    return total * subtask.duration_s / 3600.0


def travel_energy_mah(robot: Robot, travel_s: float) -> float:
    """Charge (mAh) the wheel servos draw while travelling ``travel_s`` seconds."""
    return robot.draw_ma(WorkType.NAVIGATION) * _finite("travel_s", travel_s) / 3600.0


def robot_utility(
    robot: Robot, mission: Mission, subtasks: Iterable[str] | None = None, t: float = 0.0
) -> float:
    """Sum of the robot's utilities for ``subtasks`` (ids; default: all of the mission's)."""
    ids = mission.ids if subtasks is None else tuple(subtasks)
    return math.fsum(utility(robot, mission.subtask(s), mission, t) for s in ids)


def team_utility(robot_utilities: Iterable[float]) -> float:
    """A team's utility: the sum of its robots' utilities."""
    return math.fsum(_finite("robot utility", u) for u in robot_utilities)


def plan_cost(pairs: Iterable[tuple[Robot, SubTask]]) -> float:
    """Cost (mAh) of a plan given as (robot, sub-task) pairs, travel excluded."""
    return math.fsum(energy_mah(r, s) for r, s in pairs)


# ---------------------------------------------------------------- vectorized


@dataclass(frozen=True, slots=True)
class UtilityMatrix:
    """Eq. 6 for robots x sub-tasks; rows follow ``robots``, columns ``subtasks``.

    Arrays are read-only.  ``energy`` is the sub-task's charge in mAh, travel
    excluded (inf where the robot is not eligible); ``priority`` is per sub-task (eq. 5 does
    not depend on the robot).
    """

    robots: tuple[str, ...]
    subtasks: tuple[str, ...]
    utility: np.ndarray  # (n, m)
    fitness: np.ndarray  # (n, m)
    eligible: np.ndarray  # (n, m) bool
    priority: np.ndarray  # (m,)
    energy: np.ndarray  # (n, m)
    t: float

    def at(self, robot: str, subtask: str) -> float:
        return float(self.utility[self.robots.index(robot), self.subtasks.index(subtask)])


def _all_finite(name: str, arr: np.ndarray) -> None:
    import numpy as np

    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite numbers (found NaN or inf)")


def utility_matrix(
    robots: Fleet | Sequence[Robot],
    mission: Mission,
    *,
    t: float = 0.0,
    subtasks: Sequence[SubTask] | None = None,
) -> UtilityMatrix:
    """Vectorized :func:`utility` / :func:`fitness` / :func:`energy_mah` for every pair.

    The quality terms are separable (a robot factor times a sub-task factor,
    the choice of rate source depending on the sub-task), so eq. 4 is one
    rank-6 product; distances and eligibility are elementwise.
    """
    import numpy as np

    rs = tuple(robots.robots if isinstance(robots, Fleet) else robots)
    ss = tuple(mission.subtasks if subtasks is None else subtasks)
    t = _finite("t", t)
    u1, u2 = _finite("u1", mission.gains.u1), _finite("u2", mission.gains.u2)
    budget = _finite("budget_s (t'_m)", mission.budget_s)
    if budget <= 0:
        raise ValueError(f"budget_s (t'_m) must be > 0, got {budget!r}")
    n, m = len(rs), len(ss)

    # Robot side: one pass over each robot's devices.
    rob = np.empty((n, 4))  # battery, slip, x, y
    draw = np.zeros((n, 3))
    kinds = np.zeros(n, dtype=np.int64)
    work_of = {kind: k for k, w in enumerate(_WORKS) for kind in WORK_DEVICES[w]}
    for i, r in enumerate(rs):
        rob[i, 0], rob[i, 1], rob[i, 2], rob[i, 3] = r.battery_mah, r.slip, r.pose.x, r.pose.y
        bits = 0
        for dev in r.devices:
            bits |= _CLASS_BIT[dev.kind]
            k = work_of.get(dev.kind)
            if k is not None:
                draw[i, k] += dev.current_ma
        kinds[i] = bits
    _all_finite("robot battery_mah, slip and pose", rob)
    _all_finite("device current_ma", draw)
    kinds |= ((draw > 0) << np.arange(_DRAW_BIT0, _DRAW_BIT0 + 3)).sum(axis=1)
    prem0 = np.maximum(rob[:, 0], 0.0)
    winv = 1.0 / np.maximum(SLIP_FLOOR, rob[:, 1])

    # Sub-task side.
    ts = np.empty(m)
    given = np.full((m, 3), np.nan)
    has = np.zeros((m, 3), dtype=bool)
    loc = np.zeros((m, 2))
    has_loc = np.zeros(m, dtype=bool)
    req = np.zeros(m, dtype=np.int64)
    tj = np.full(m, np.nan)
    for j, s in enumerate(ss):
        ts[j] = s.duration_s
        bits = 0
        for k in s.requires:
            bits |= _CLASS_BIT[k]
        for k, w in enumerate(_WORKS):
            if w in s.work:
                has[j, k] = True
                g = getattr(s, _RATE_FIELD[w])
                if g is None:
                    bits |= 1 << (_DRAW_BIT0 + k)  # needs the robot's own draw
                else:
                    given[j, k] = g
        req[j] = bits
        if s.location is not None:
            has_loc[j] = True
            loc[j] = s.location
        if s.announced_at is not None:
            tj[j] = s.announced_at
    _all_finite("duration_s", ts)
    if np.any(ts < 0):
        raise ValueError("duration_s (ts_j) must be >= 0")
    _all_finite("rate_*_ma", given[~np.isnan(given)])
    _all_finite("location", loc)
    _all_finite("announced_at (t_j)", tj[~np.isnan(tj)])

    # Eligibility: device classes, own-draw needs, allowed lists, mission robots.
    elig = (kinds[:, None] & req[None, :]) == req[None, :]
    ids = [r.id for r in rs]
    if mission.robots:
        member = set(mission.robots)
        elig &= np.array([rid in member for rid in ids], dtype=bool)[:, None]
    for j, s in enumerate(ss):
        if s.allowed:
            allowed = set(s.allowed)
            elig[:, j] &= np.array([rid in allowed for rid in ids], dtype=bool)

    # Eq. 4 as X (n x 6) . Y (6 x m): per kind of work, a robot-rate and a given-rate term.
    own = has & np.isnan(given)
    fixed = has & ~np.isnan(given)
    ratio = ts / budget
    gain = (MANIP_GAIN, NAV_GAIN, SENS_GAIN)
    X = np.empty((n, 6))
    Y = np.zeros((6, m))
    Xe = np.ones((n, 4))
    Ye = np.zeros((4, m))
    for k in range(3):
        xk = winv if k == 1 else np.ones(n)
        ck = np.ones(m) if k == 1 else ratio
        dk = np.maximum(RATE_FLOOR_MA, draw[:, k])
        gk = np.maximum(RATE_FLOOR_MA, np.nan_to_num(given[:, k], nan=RATE_FLOOR_MA))
        X[:, 2 * k] = xk / dk
        X[:, 2 * k + 1] = xk
        Y[2 * k] = np.where(own[:, k], gain[k] * ck, 0.0)
        Y[2 * k + 1] = np.where(fixed[:, k], gain[k] * ck / gk, 0.0)
        Xe[:, k] = dk
        Ye[k] = np.where(own[:, k], ts / 3600.0, 0.0)
        Ye[3] += np.where(fixed[:, k], gk * ts / 3600.0, 0.0)
    phi = prem0[:, None] * np.einsum("ik,kj->ij", X, Y)

    dx = loc[None, :, 0] - rob[:, 2, None]
    dy = loc[None, :, 1] - rob[:, 3, None]
    d = np.maximum(DISTANCE_FLOOR_M, np.sqrt(dx * dx + dy * dy))
    scale = np.where(has_loc[None, :], u2 / np.sqrt(d), u2)
    fit = np.where(elig, np.maximum(0.0, scale * phi), 0.0)
    pri = np.where(np.isnan(tj), 1.0, 0.5 * np.clip(u1 * (t - np.nan_to_num(tj)), 0.0, 1.0))
    util = fit * pri[None, :]
    energy = np.where(elig, np.einsum("ik,kj->ij", Xe, Ye), np.inf)
    for arr in (util, fit, elig, pri, energy):
        arr.flags.writeable = False
    return UtilityMatrix(
        robots=tuple(ids), subtasks=tuple(s.id for s in ss), utility=util, fitness=fit,
        eligible=elig, priority=pri, energy=energy, t=t,
    )
