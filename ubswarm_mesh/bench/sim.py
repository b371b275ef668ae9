"""``ubswarm bench sim``: how fast the simulator runs whole missions over the mesh.

1. **Real-time factor** of the five-robot rescue of ``sim/scenarios/rescue.toml``
   (decentralized, the camera fault at 100 s), every proxy its own Zenoh peer
   on loopback, in one process pinned to one CPU (pinned before Zenoh starts,
   so its threads share that CPU too).  Target: at least 150x.  Baseline, in
   the same process on the same CPU: the same world (robots and dummy, the
   seed's layout) stepped alone at the same control tick with the wheels
   driven, no proxies, no mesh, no cameras: the ratio of the two rates is the
   cost of the mesh, the proxies and the behaviours.  The run's own time split
   (physics, proxies with their behaviours, barrier wait, delivery) is shown,
   and the factor per CPU second of the process (what the run costs when other
   work shares the core: on a busy machine the wall figure measures the load).
2. **Wall time of a compare grid**: the grid of ``sim/grids/compare-rescue.toml``,
   each run in its own process, one per core.  Target: the shipped 30-run grid
   under 60 s on this 2-core machine.  The grid today:
   {grid}.
3. With ``--sweep N``: **wall time of an N-run seed sweep** (the grid's teams x
   its modes x faults {{none, plus camera when the grid lists it}}, trial k on
   seed k, the first N runs of that grid), processes one per core, with its
   success over the runs: the figure behind docs/benchmarks.md's seed sweep.
   Off by default (``--sweep 200`` is the figure docs/benchmarks.md keeps).  With the
   grid today: {sweep}.

Smaller runs for a smoke test: ``--max-time`` (simulated seconds per run),
``--trials``, ``--teams``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

__all__ = ["RTF_TARGET", "GRID_TARGET_S", "SimBenchReport", "measure_rtf", "bench_sim", "add_arguments", "run"]

RTF_TARGET = 150.0  # the five-robot rescue on one core
GRID_TARGET_S = 60.0  # the shipped 30-run grid, 2 processes at a time


@dataclass(frozen=True, slots=True)
class SimBenchReport:
    rtf: dict[str, Any]
    grid: dict[str, Any]
    targets: dict[str, dict[str, Any]] = field(default_factory=dict)
    sweep: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"rtf": dict(self.rtf), "grid": dict(self.grid), "targets": dict(self.targets),
                "sweep": None if self.sweep is None else dict(self.sweep)}

    def table(self) -> str:
        r, g = self.rtf, self.grid
        split = r["split_s"]
        lines = [
            "ubswarm bench sim",
            f"1. five-robot rescue over the mesh ({r['mode']}, seed {r['seed']}, fault: {r['fault']}), "
            f"one process, pinned to {r['cpus']}:",
            f"   {r['sim_time_s']:.0f} simulated s in {r['wall_s']:.2f} wall s: real-time factor {r['rtf']:.1f}x "
            f"(CPU {r['cpu_s']:.2f} s: {r['cpu_rtf']:.1f}x per CPU second; {r['cores_busy']:.2f} cores busy); "
            f"outcome: {'success' if r['success'] else 'not complete'}",
            f"   baseline, physics only (same world, robots driving, no mesh): {r['physics_only_rtf']:.0f}x; "
            f"mesh + proxies + behaviours cost {r['overhead_x']:.1f}x",
            f"   time split: physics {split['physics_s']:.2f} s, proxies+behaviours {split['robots_s']:.2f} s, "
            f"supervisor {split['supervisor_s']:.2f} s, barrier wait {split['barrier_s']:.2f} s, "
            f"delivery {split['flush_s']:.2f} s",
            f"2. compare grid ({g['teams']} teams x {g['modes']} modes x {g['trials']} trials, fault: {g['faults']}) = "
            f"{g['runs']} runs, {g['jobs']} processes at a time:",
            f"   wall {g['wall_s']:.1f} s ({g['wall_s'] / max(1, g['runs']):.2f} s per run; mean run "
            f"{g['run_wall_mean_s']:.2f} s in its process); {g['successes']}/{g['runs']} successful",
        ]
        w = self.sweep
        if w is not None:
            lines += [
                f"3. seed sweep: {w['runs']} runs (seeds {w['seeds']}, {w['teams']} teams x {w['modes']} modes x "
                f"faults {w['faults']}), {w['jobs']} processes at a time:",
                f"   wall {w['wall_s']:.1f} s ({w['wall_s'] / max(1, w['runs']):.2f} s per run); "
                f"{w['successes']}/{w['runs']} successful, {w['errors']} errors, {w['in_goal']} in the goal zone; "
                f"teams of two or more: {w['able_successes']}/{w['able_runs']} successful, "
                f"{w['able_in_goal']} in the goal zone",
            ]
            lines += [f"   failed: {f['team']} {f['mode']} fault {f['fault']} seed {f['seed']} "
                      f"(pulled {f['pulled_m']} m, status {f['status']})"
                      for f in w.get("failed", ()) if len(str(f['team']).split(",")) >= 2]
        for name, t in self.targets.items():
            lines.append(f"target {name}: {t['value']:.1f} {t['unit']} vs {t['op']} {t['target']:g}: "
                         f"{'PASS' if t['pass'] else 'FAIL'}")
        return "\n".join(lines)


def _pin(cpus: Sequence[int]) -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(cpus))


def _quiet() -> None:
    import logging

    logging.basicConfig(level=logging.ERROR)


def _cpu_s() -> float:
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime


def _physics_only(fleet: Any, mission: Any, seed: int, sim_time: float, tick: float, mass_g: float) -> float:
    """Steps per wall second of the rescue world alone (robots driving in arcs), as a real-time factor."""
    from ubswarm_mesh.hal.base import WHEELS
    from ubswarm_sim.world.hal import VirtualHal
    from ubswarm_sim.world.world import World

    name = mission.param("world") or mission.scenario or "arena"
    world = World.from_layout(str(name), seed, dt=0.02)
    world.add_dummy(mass_g / 1000.0)
    hals = [VirtualHal(world, r) for r in fleet.robots if not mission.robots or r.id in mission.robots]
    for h in hals:
        h.open()
    ticks = max(1, round(sim_time / tick))
    t0 = time.perf_counter()
    for k in range(ticks):
        if k % 20 == 0:  # new wheel commands every 2 s, as the behaviours would
            for i, h in enumerate(hals):
                h.write(WHEELS, (0.15, 0.5 if (k // 20 + i) % 2 else -0.5))
        world.step(tick)
    wall = time.perf_counter() - t0
    for h in hals:
        h.close()
    return ticks * tick / wall if wall > 0 else float("inf")


def measure_rtf(cpus: Sequence[int] = (0,), seed: int = 0, max_time: float | None = None) -> dict[str, Any]:
    """Run the five-robot rescue in this process (pinned to ``cpus``) and the physics-only baseline."""
    _pin(cpus)
    from ubswarm_sim.experiments.rescue import scenario as rescue
    from ubswarm_sim.run.compare import default_grid, resolve

    fleet, mission, _mpath, _fpath = resolve(default_grid("rescue"))
    fault = rescue.mission_fault(mission)
    with rescue.build(fleet, mission, mode="decentralized", seed=seed) as run:
        run.start()  # the mesh is up and the mission launched: time the ticks only
        cpu0, w0 = _cpu_s(), time.perf_counter()
        run.run(max_time=max_time)
        cpu, span = _cpu_s() - cpu0, time.perf_counter() - w0
        run.extra.update(rescue.metrics(run))
        res = run.result()
    base = _physics_only(fleet, mission, seed, res.sim_time, res.tick, float(res.extra.get("dummy_mass_g") or 800))
    return {
        "robots": len(run.proxies), "mode": res.mode, "seed": seed,
        "fault": f"{fault.describe()} at {fault.t:g} s" if fault else "none",
        "cpus": ",".join(str(c) for c in sorted(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else "?",
        "sim_time_s": round(res.sim_time, 2), "wall_s": round(res.wall_s, 3), "rtf": round(res.rtf, 2),
        "cpu_s": round(cpu, 3), "cpu_rtf": round(res.sim_time / cpu, 2) if cpu > 0 else None, "cores_busy": round(cpu / span, 2) if span > 0 else None, "complete": res.complete, "success": bool(res.extra.get("success")),
        "completed_at_s": res.completed_at, "ticks": res.ticks,
        "physics_only_rtf": round(base, 1), "overhead_x": round(base / res.rtf, 2) if res.rtf > 0 else None,
        "split_s": dict(res.timing),
    }


def _grid_wall(trials: int | None, teams: Sequence[str] | None, max_time: float | None, jobs: int,
               progress: Callable[[str], None], *, sweep: int | None = None) -> dict[str, Any]:
    """Run the default grid (or, with ``sweep``, the first ``sweep`` runs of its seed sweep) and time it."""
    import math
    from dataclasses import replace

    from ubswarm_sim.run import compare as cmp

    grid = cmp.default_grid("rescue")
    changes: dict[str, Any] = {}
    if trials is not None:
        changes["trials"] = trials
    if teams:
        changes["teams"] = tuple(cmp.parse_team(t, "--teams") for t in teams)
    if max_time is not None:
        changes["max_time"] = max_time
    if sweep is not None:
        faults = (cmp.FaultPlan("none"), *(f for f in grid.faults if f.name == "camera"))
        per_seed = len(changes.get("teams", grid.teams)) * len(grid.modes) * len(faults)
        changes.update(faults=faults, trials=math.ceil(sweep / per_seed), seed=0)
    grid = replace(grid, **changes)
    fleet, _m, mpath, fpath = cmp.resolve(grid)
    specs, _notes = cmp.expand(grid, fleet, mpath, fpath)
    what = "grid"
    if sweep is not None:
        specs, what = sorted(specs, key=lambda s: (s.trial, s.index))[:sweep], "sweep"

    def tick(done: int, total: int, rec: dict[str, Any], elapsed: float) -> None:
        progress(f"  {what}: {done}/{total} runs, {elapsed:.0f} s")

    t0 = time.perf_counter()
    records = cmp.run_grid(specs, fleet, jobs=jobs, progress=tick)
    wall = time.perf_counter() - t0
    ran = [r for r in records if r["status"] == "ok"]
    # teams able to pull 800 g: two or more pullers (the sweep's one-robot team cannot, by its physics)
    able = [r for r in records if len(str(r.get("team", "")).split(",")) >= 2]
    return {
        "in_goal": sum(1 for r in records if r.get("dummy_in_goal")),
        "able_runs": len(able), "able_successes": sum(1 for r in able if r.get("success")),
        "able_in_goal": sum(1 for r in able if r.get("dummy_in_goal")),
        "failed": [{k: r.get(k) for k in ("team", "mode", "fault", "seed", "pulled_m", "dummy_in_goal", "status")}
                   for r in records if not r.get("success")],
        "teams": len(grid.teams), "modes": len(grid.modes), "trials": grid.trials,
        "faults": ",".join(f.name for f in grid.faults), "runs": len(records), "jobs": min(jobs, len(specs)),
        "wall_s": round(wall, 2), "successes": sum(1 for r in records if r.get("success")),
        "errors": sum(1 for r in records if r["status"] == "error"),
        "run_wall_mean_s": round(sum(r["process_wall_s"] for r in ran) / len(ran), 3) if ran else 0.0,
        "max_time_s": grid.max_time,
        "seeds": f"{min(s.seed for s in specs)}-{max(s.seed for s in specs)}" if specs else "-",
    }


def bench_sim(
    *,
    seed: int = 0,
    max_time: float | None = None,
    trials: int | None = None,
    teams: Sequence[str] | None = None,
    jobs: int | None = None,
    sweep: int | None = None,
    progress: Callable[[str], None] = lambda _m: None,
) -> SimBenchReport:
    jobs = jobs or os.cpu_count() or 1
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if max_time is not None and not max_time > 0:
        raise ValueError(f"--max-time must be > 0 s, got {max_time}")
    if trials is not None and trials < 1:
        raise ValueError(f"--trials must be >= 1, got {trials}")
    if sweep is not None and sweep < 1:
        raise ValueError(f"--sweep must be >= 1 runs, got {sweep}")
    progress("bench sim: five-robot rescue in one process pinned to one CPU ...")
    cpu = sorted(os.sched_getaffinity(0))[-1] if hasattr(os, "sched_getaffinity") else 0
    ctx = multiprocessing.get_context("spawn")  # a fresh process: Zenoh's threads start on the pinned CPU
    with ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_quiet) as pool:
        rtf = pool.submit(measure_rtf, (cpu,), seed, max_time).result()
    progress(f"  {rtf['rtf']:.1f}x real time ({rtf['sim_time_s']:.0f} s in {rtf['wall_s']:.2f} s); "
             f"physics only {rtf['physics_only_rtf']:.0f}x")
    progress(f"bench sim: compare grid, {jobs} processes at a time ...")
    grid = _grid_wall(trials, teams, max_time, jobs, progress)
    swept = None
    if sweep is not None:
        progress(f"bench sim: seed sweep of {sweep} runs, {jobs} processes at a time ...")
        swept = _grid_wall(None, teams, max_time, jobs, progress, sweep=sweep)
    targets = {
        "real-time factor": {"value": rtf["rtf"], "unit": "x", "op": ">=", "target": RTF_TARGET,
                             "pass": rtf["rtf"] >= RTF_TARGET},
        f"{grid['runs']}-run grid wall time": {"value": grid["wall_s"], "unit": "s", "op": "<",
                                                "target": GRID_TARGET_S, "pass": grid["wall_s"] < GRID_TARGET_S},
    }
    return SimBenchReport(rtf, grid, targets, swept)


def _grid_file() -> dict[str, Any]:
    """The ``[compare]`` table of the shipped rescue grid, read as text (no simulator import)."""
    import tomllib
    from importlib import resources

    try:
        res = resources.files("ubswarm_sim").joinpath("grids", "compare-rescue.toml")
        return dict(tomllib.loads(res.read_text(encoding="utf-8")).get("compare", {}))
    except (ModuleNotFoundError, OSError, tomllib.TOMLDecodeError):
        return {}


def grid_summary(table: dict[str, Any] | None = None) -> str:
    """The shipped grid in words, e.g. ``5 teams x 2 modes x 3 trials = 30 runs, fault: none, floor 1``."""
    g = _grid_file() if table is None else table
    if not g:
        return "the simulator is not installed"
    teams, modes, trials = len(g.get("teams", ())), len(g.get("modes", ())), int(g.get("trials", 1))
    masses, faults = g.get("masses", [800]), g.get("faults", ["none"])
    runs = teams * modes * trials * max(1, len(masses)) * max(1, len(faults))
    out = f"{teams} teams x {modes} modes x {trials} trials"
    if len(masses) > 1:
        out += f" x {len(masses)} masses"
    if len(faults) > 1:
        out += f" x {len(faults)} faults"
    out += f" = {runs} runs, fault: {', '.join(faults)}"
    if "floor" in g:
        out += f", floor {g['floor']} (a pull starts with {g['floor']} and grows by calls for help)"
    return out


def sweep_summary(table: dict[str, Any] | None = None) -> str:
    """What one seed of ``--sweep`` runs with the shipped grid, e.g. ``5 teams x 2 modes x faults none = 10 runs a seed``."""
    g = _grid_file() if table is None else table
    if not g:
        return "the simulator is not installed"
    faults = ["none", *(["camera"] if "camera" in g.get("faults", ()) else [])]
    teams, modes = len(g.get("teams", ())), len(g.get("modes", ()))
    per_seed = teams * modes * len(faults) * max(1, len(g.get("masses", [800])))
    return f"{teams} teams x {modes} modes x faults {', '.join(faults)} = {per_seed} runs a seed"


def describe() -> str:
    """This bench's ``--help`` text, with the shipped grid as it is now."""
    return (__doc__ or "").format(grid=grid_summary(), sweep=sweep_summary())


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="seed of the timed rescue and of trial 1 (0)")
    p.add_argument("--max-time", type=float, default=None, metavar="S",
                   help="simulated seconds per run at most (default: each run goes to its end)")
    p.add_argument("--trials", type=int, default=None, metavar="N", help="trials per grid setting (default 3)")
    p.add_argument("--teams", nargs="+", default=None, metavar="TEAM",
                   help="grid teams, e.g. R1,R2,R3 (default: the teams of compare-rescue.toml)")
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="grid runs at once (default: cores)")
    p.add_argument("--sweep", type=int, default=None, metavar="N",
                   help="also time an N-run seed sweep (teams x modes x faults, trial k on seed k; "
                        "docs/benchmarks.md's figure is --sweep 200); default: off")


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> SimBenchReport:
    from ..extras import require

    require("sim", "ubswarm bench sim")
    return bench_sim(seed=args.seed, max_time=args.max_time, trials=args.trials, teams=args.teams,
                     jobs=args.jobs, sweep=args.sweep, progress=progress)
