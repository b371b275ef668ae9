"""A whole mapping run: robots exploring over a real loopback mesh, the base station, the metrics.

:func:`run_mapping` runs one mission of the experiment (one driven proxy per
robot plus the base station, see :mod:`ubswarm_sim.run.driver`) and measures
the map against the true walls: ground truth is read here only, for metrics.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ubswarm_mesh.hal.base import Hal
from ubswarm_mesh.kb.model import Fleet, Mission, Robot

from ...estimation.mapper import Mapper, point_segment_distance
from .explore import BEHAVIOUR, MappingConfig, RobotMapping, mapping_of

__all__ = [
    "EXPERIMENTS",
    "load_experiment",
    "run_mapping",
    "truth_free_mask",
    "wall_point_errors",
    "with_explore",
]


# --- metrics (ground truth: here only) ---------------------------------------------

def truth_free_mask(mapper: Mapper, world: Any, building: tuple[float, float]) -> np.ndarray:
    """Cells of ``mapper`` whose centre lies in the building's true free space."""
    rows, cols = np.indices(mapper.shape)
    pts = mapper.cell_centers(rows.ravel(), cols.ravel())
    inside = (pts[:, 0] > 0) & (pts[:, 0] < building[0]) & (pts[:, 1] > 0) & (pts[:, 1] < building[1])
    walls = world.true_walls()
    d = point_segment_distance(pts, [(w.a, w.b) for w in walls])
    half = max(w.thickness for w in walls) / 2.0
    free = inside & (d > half)
    for box in world.true_obstacles():
        free &= ~_box_mask(box, pts)
    return free.reshape(mapper.shape)


def _box_mask(box: Any, pts: np.ndarray) -> np.ndarray:
    c, s = math.cos(box.angle), math.sin(box.angle)
    dx, dy = pts[:, 0] - box.center[0], pts[:, 1] - box.center[1]
    lx, ly = dx * c + dy * s, -dx * s + dy * c
    return (np.abs(lx) <= 0.5 * box.size[0]) & (np.abs(ly) <= 0.5 * box.size[1])


def wall_point_errors(points: np.ndarray, world: Any) -> np.ndarray:
    """Distance of each map wall point to the nearest true wall or obstacle *surface*."""
    if len(points) == 0:
        return np.zeros(0)
    return np.array([max(0.0, world.truth_wall_distance(float(x), float(y))) for x, y in points])


# --- a whole run ---------------------------------------------------------------------

@dataclass(slots=True)
class _Series:
    t: list[float] = field(default_factory=list)
    coverage: list[float] = field(default_factory=list)
    truth: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)
    est: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)
    odo: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)


def with_explore(mission: Mission) -> Mission:
    """``mission`` with every sub-task on the ``explore`` behaviour unless it names its own."""
    chosen = dict(dict(mission.params).get("behaviours", ()) or ())  # type: ignore[arg-type]
    table = tuple(sorted({st.id: chosen.get(st.id, BEHAVIOUR) for st in mission.subtasks}.items()))
    params = dict(mission.params)
    params["behaviours"] = table
    return replace(mission, params=tuple(sorted(params.items())))


class _Sampler:
    """A lockstep participant after the base station: coverage and poses every ``sample_s``.

    It reads ground truth, for the metrics only; no robot and no base station sees it.
    """

    def __init__(self, run: Any, base: Any, truth_mask: np.ndarray, sample_s: float,
                 progress: Callable[[float, float], None] | None) -> None:
        self.run, self.base, self.mask, self.sample_s, self.progress = run, base, truth_mask, sample_s, progress
        self.series = _Series()
        self._next = 0.0

    def step(self) -> None:
        t = self.run.now
        if t < self._next - 1e-9:
            return
        self._next = t + self.sample_s
        self.sample()

    def sample(self) -> None:
        t = self.run.now
        c = self.base.mapper.record(t, self.mask)
        _sample(self.series, t, c, self.run)
        if self.progress is not None:
            self.progress(t, c)


def run_mapping(
    fleet: Fleet,
    mission: Mission,
    seed: int = 0,
    out_dir: str | Path | None = None,
    *,
    mode: str = "decentralized",
    tick: float = 0.1,
    max_time: float | None = None,
    faults: Sequence[Any] = (),
    swarm: str | None = None,
    sample_s: float = 1.0,
    progress: Callable[[float, float], None] | None = None,
    tweak: Callable[[Mapping[str, Hal]], None] | None = None,
    record: str | None = None,
) -> dict[str, Any]:
    """Run a mapping mission over a real loopback mesh (:class:`ubswarm_sim.run.driver.SimRun`)
    with a base station on its own session; write ``map.png`` and ``run.json`` to
    ``out_dir`` (if given) and return the summary (what ``--json`` prints).

    The run ends when every sub-task is done or at ``max_time`` mission seconds
    (default: the mission's ``budget_s``).  ``progress(t, coverage)`` is called
    every ``sample_s``; ``tweak(hals)`` may change the virtual robots (e.g. raise a
    sensor's zero rate) before the run starts; ``faults`` are
    :class:`ubswarm_sim.run.driver.Fault` records.
    """
    from ...run.driver import SimRun
    from .basestation import BASE_ID, BaseStation

    mission = with_explore(mission)
    cfg = MappingConfig.from_mission(mission)
    with SimRun(fleet, mission, mode=mode, seed=seed, tick=tick, faults=faults, swarm=swarm) as run:
        if tweak is not None:
            tweak(run.hals)
        if record:
            from ...run.recording import record_run

            record_run(run, record)
        base = BaseStation(run.open_session(BASE_ID), run.swarm, cfg.bounds, run.clock, resolution=cfg.resolution)
        run.add_participant(base, BASE_ID)
        sampler = _Sampler(run, base, truth_free_mask(base.mapper, run.world, cfg.building_m), sample_s, progress)
        run.add_participant(sampler, "metrics")
        result = run.run(max_time=max_time)
        sampler.sample()
        robots = [fleet.robot(rid) for rid in run.hals]
        states = {rid: _mapping_state(run, rid) for rid in run.hals}
        summary = _summary(mission, seed, robots, run.world, base, states, sampler.series, run.now,
                           result.wall_s, result.complete)
        summary["mode"] = mode
        summary["completed_at_s"] = result.completed_at
        summary["held"] = _holders(result.claims)
        summary["barrier"] = result.barrier
        if out_dir is not None:
            _write(Path(out_dir), summary, sampler.series, base, run.world)
        return summary


def _holders(claims: Sequence[Mapping[str, Any]]) -> dict[str, list[str]]:
    """Who held each sub-task, in order of the claims timeline."""
    out: dict[str, list[str]] = {}
    for c in claims:
        for h in c["holders"]:
            seen = out.setdefault(c["subtask"], [])
            if h not in seen:
                seen.append(h)
    return out


def _mapping_state(run: Any, rid: str) -> RobotMapping | None:
    return mapping_of(run.proxies[rid].behaviour_memory(run.mission.id).store)


def _sample(series: _Series, t: float, cov: float, run: Any) -> None:
    series.t.append(t)
    series.coverage.append(cov)
    for rid in run.hals:
        tp = run.world.truth_pose(rid)
        series.truth.setdefault(rid, []).append((tp.x, tp.y, tp.theta))
        st = _mapping_state(run, rid)
        if st is not None:
            e, o = st.ekf.pose, st.dead.pose
            series.est.setdefault(rid, []).append((e.x, e.y, e.theta))
            series.odo.setdefault(rid, []).append((o.x, o.y, o.theta))
        else:
            p = (tp.x, tp.y, tp.theta)  # not moved yet: both estimates are the start pose
            series.est.setdefault(rid, []).append(p)
            series.odo.setdefault(rid, []).append(p)


def _pos_err(a: Sequence[tuple[float, float, float]], b: Sequence[tuple[float, float, float]]) -> np.ndarray:
    x, y = np.asarray(a)[:, :2], np.asarray(b)[:, :2]
    return np.hypot(*(x - y).T)


def _summary(
    mission: Mission, seed: int, robots: Sequence[Robot], world: Any, base: Any,
    states: Mapping[str, RobotMapping | None], series: _Series, t: float, wall: float, complete: bool,
) -> dict[str, Any]:
    pts = base.mapper.wall_points()
    err = wall_point_errors(pts, world)
    poses: dict[str, dict[str, float]] = {}
    zeros: dict[str, int] = {}
    for r in robots:
        e = _pos_err(series.est[r.id], series.truth[r.id])
        o = _pos_err(series.odo[r.id], series.truth[r.id])
        poses[r.id] = {
            "ekf_mean_m": float(e.mean()), "ekf_max_m": float(e.max()), "ekf_final_m": float(e[-1]),
            "odometry_mean_m": float(o.mean()), "odometry_max_m": float(o.max()), "odometry_final_m": float(o[-1]),
        }
        st = states[r.id]
        zeros[r.id] = 0 if st is None else st.zeros
        if st is not None:
            poses[r.id]["range_updates_accepted"] = st.ekf.accepted
            poses[r.id]["range_updates_rejected"] = st.ekf.rejected
    t90 = base.mapper.time_to(0.9)
    return {
        "mission": mission.id,
        "seed": seed,
        "robots": [r.id for r in robots],
        "complete": complete,
        "sim_time_s": round(t, 3),
        "wall_time_s": round(wall, 3),
        "real_time_factor": round(t / wall, 2) if wall > 0 else None,
        "coverage": round(series.coverage[-1], 4),
        "time_to_90_s": None if t90 is None else round(t90, 2),
        "wall_points": int(len(pts)),
        "wall_error_mean_m": float(err.mean()) if len(err) else None,
        "wall_error_max_m": float(err.max()) if len(err) else None,
        "wall_error_p95_m": float(np.percentile(err, 95)) if len(err) else None,
        "pose_error": poses,
        "zero_readings": zeros,
        "scans_sent": int(sum(st.sent for st in states.values() if st is not None)),
        "scans_received": int(base.received),
        "beams_mapped": int(base.inserted),
        "readings_refused_at_base": int(base.refused),
        "shortest_mapped_range_m": float(base.shortest) if math.isfinite(base.shortest) else None,
    }


def _write(out: Path, summary: dict[str, Any], series: _Series, base: Any, world: Any) -> None:
    out.mkdir(parents=True, exist_ok=True)
    trajectories = {}
    for rid in series.truth:
        trajectories[f"{rid} true"] = series.truth[rid]
        trajectories[f"{rid} EKF"] = series.est[rid]
    walls = [(w.a, w.b) for w in world.true_walls()]
    for box in world.true_obstacles():
        cs = box.corners()
        walls.extend((cs[i], cs[(i + 1) % 4]) for i in range(4))
    title = (f"{summary['mission']}: coverage {summary['coverage']:.0%}, wall error mean "
             f"{(summary['wall_error_mean_m'] or 0) * 100:.1f} cm / max {(summary['wall_error_max_m'] or 0) * 100:.1f} cm")
    base.mapper.render_png(out / "map.png", walls, trajectories=trajectories, title=title)
    data = dict(summary)
    data["series"] = {
        "t": series.t, "coverage": series.coverage,
        "truth": series.truth, "ekf": series.est, "odometry": series.odo,
    }
    (out / "run.json").write_text(json.dumps(data, indent=1), encoding="utf-8")
    summary["out_dir"] = str(out)


EXPERIMENTS = ("mapping-exp1", "mapping-exp2")


def load_experiment(name_or_path: str, fleet_file: str | None) -> tuple[Fleet, Mission]:
    """A shipped experiment (``mapping-exp1``, ``mapping-exp2``) or a mission file, with its fleet
    (``fleet_file``, else the one the mission names)."""
    from ubswarm_mesh.kb.loader import resolve

    from ...scenarios import FOLDER

    r = resolve(name_or_path if name_or_path in EXPERIMENTS else Path(name_or_path), fleet_file or None,
                scenarios=FOLDER)
    return r.fleet, r.mission
