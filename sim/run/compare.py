"""Grids of simulated runs: team compositions x modes x trials x faults (x dummy masses).

A :class:`Grid` says what to run (from a grid file, see
``sim/grids/compare-rescue.toml``, and/or arguments); :func:`expand` turns
it into :class:`RunSpec` records, one per run; :func:`run_grid` runs each in
its own freshly spawned process (``jobs`` at a time, so a grid uses every
core); :func:`aggregate` folds the run records into one row per (team, mode,
fault, mass), the form of the paper's tables; :func:`table_lines` and
:func:`write_outputs` present them (text, ``compare.json``, PNGs).

A team is a subset of the fleet: the mission is restricted to it through
``Mission.robots``.  A team that cannot do the mission (no robot with the
devices a sub-task requires, or fewer such robots than the sub-task needs at
once) is recorded as ``infeasible`` with the reason, and not run.

Fault settings: ``none``; ``camera`` (cover a camera at ``camera_at`` s, by
default the mission's fault time: the preferred robot's if it is in the team,
else the team's first camera robot); ``supervisor`` (the supervisor process
dies at ``supervisor_at`` s, centralized mode only: the proxies see its
liveliness token vanish and go on decentralized); ``supervisor+camera``
(both: the supervisor dies first, so the covered camera must be handed over
by the proxies' own auction, a case the paper could not try).  Trial ``k`` runs
with seed ``seed + k`` for every team and mode, so settings are compared on
the same random draws.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import statistics
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb.model import DeviceClass, Fleet, Mission

if TYPE_CHECKING:
    from ubswarm_mesh.faults import Fault

__all__ = [
    "SCENARIOS",
    "FAULTS",
    "MODES",
    "FaultPlan",
    "Grid",
    "RunSpec",
    "load_grid",
    "parse_grid",
    "default_grid",
    "parse_team",
    "resolve",
    "infeasible_reason",
    "faults_for",
    "expand",
    "run_one",
    "run_grid",
    "team_utility_mean",
    "aggregate",
    "table_lines",
    "mode_differences",
    "difference_lines",
    "write_outputs",
]

log = logging.getLogger(__name__)

SCENARIOS = ("rescue", "mapping")
FAULTS = ("none", "camera", "supervisor", "supervisor+camera")
MODES = ("centralized", "decentralized")
_DEFAULT_MISSION = {"rescue": "rescue", "mapping": "mapping-exp2"}
_GRID_KEYS = {"scenario", "mission", "fleet", "teams", "modes", "trials", "faults", "masses", "seed", "max_time",
              "floor"}


@dataclass(frozen=True, slots=True)
class FaultPlan:
    """A fault setting and its parameters.  ``camera_at`` None: the mission's fault time (else 100 s);
    ``camera_robot`` "": the mission's fault robot (the camera covered is that robot's if it is in
    the team, else the team's first camera robot's)."""

    name: str
    camera_at: float | None = None
    camera_robot: str = ""
    supervisor_at: float = 60.0

    def __post_init__(self) -> None:
        if self.name not in FAULTS:
            raise ValueError(f"fault {self.name!r}: use one of {', '.join(FAULTS)}")
        for what, t in (("camera at", self.camera_at), ("supervisor at", self.supervisor_at)):
            if t is not None and not (math.isfinite(t) and t >= 0):
                raise ValueError(f"fault {what} must be >= 0 s, got {t!r}")

    @property
    def parts(self) -> tuple[str, ...]:
        return () if self.name == "none" else tuple(self.name.split("+"))


@dataclass(frozen=True, slots=True)
class Grid:
    """What a comparison runs.  ``mission``: a scenario name of ``sim/scenarios`` or a file path."""

    scenario: str
    teams: tuple[tuple[str, ...], ...]
    modes: tuple[str, ...] = MODES
    trials: int = 3
    faults: tuple[FaultPlan, ...] = (FaultPlan("none"),)
    masses: tuple[float | None, ...] = (None,)  # rescue dummy masses (g); None: the mission's
    seed: int = 0
    max_time: float | None = None  # mission seconds; None: the mission's budget
    mission: str = ""
    fleet: str = ""  # a fleet file; "": the one the mission names
    source: str = "<arguments>"
    floor: int | None = None  # multi-robot sub-tasks start with at most this many robots; None: the mission's

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario {self.scenario!r}: use one of {', '.join(SCENARIOS)}")
        if not self.teams:
            raise ValueError("no team to compare: give at least one team, e.g. R1,R2,R3")
        for team in self.teams:
            if not team:
                raise ValueError("an empty team: name its robots, e.g. R1,R2,R3")
        if not self.modes or any(m not in MODES for m in self.modes):
            raise ValueError(f"modes {', '.join(self.modes) or '(none)'}: use centralized and/or decentralized")
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        if not self.faults:
            raise ValueError(f"no fault setting: give one or more of {', '.join(FAULTS)}")
        if self.scenario == "mapping":
            if any("camera" in f.parts for f in self.faults):
                raise ValueError("the camera fault is for the rescue; mapping takes the faults none and supervisor")
            if any(m is not None for m in self.masses):
                raise ValueError("dummy masses are for the rescue; the mapping has no dummy")
        for m in self.masses:
            if m is not None and not (math.isfinite(m) and m > 0):
                raise ValueError(f"dummy mass must be > 0 g, got {m}")
        if self.max_time is not None and not (math.isfinite(self.max_time) and self.max_time > 0):
            raise ValueError(f"max time must be > 0 s, got {self.max_time}")
        if self.floor is not None and self.floor < 1:
            raise ValueError(f"floor must be >= 1 robot, got {self.floor}")


@dataclass(frozen=True, slots=True)
class RunSpec:
    """One run of a grid, picklable: what a worker process needs and nothing else."""

    index: int
    scenario: str
    mission_path: str
    fleet_path: str
    team: tuple[str, ...]
    mode: str
    fault: FaultPlan
    mass_g: float | None
    trial: int
    seed: int
    max_time: float | None
    log_level: int = logging.ERROR
    record: str | None = None  # an MCAP file to record the run into (`compare --record DIR`)
    floor: int | None = None

    @property
    def label(self) -> str:
        mass = f" {self.mass_g:g} g" if self.mass_g is not None else ""
        return f"{','.join(self.team)} {self.mode} {self.fault.name}{mass} trial {self.trial + 1}"


# ------------------------------------------------------------------------- grid files
def parse_team(text: str, where: str = "team") -> tuple[str, ...]:
    """``"R1,R2,R5"`` -> ``("R1", "R2", "R5")``; empty names and repeats are refused."""
    names = tuple(n.strip() for n in str(text).split(","))
    if not any(names):
        raise ValueError(f"{where}: an empty team; name its robots, e.g. R1,R2,R3")
    if any(not n for n in names):
        raise ValueError(f"{where} {text!r}: an empty robot name; separate robot ids with single commas")
    if len(set(names)) != len(names):
        raise ValueError(f"{where} {text!r}: a robot is named twice")
    return names


def _team_entry(value: Any, source: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return parse_team(value, f"{source}: [compare] teams")
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return parse_team(",".join(value), f"{source}: [compare] teams")
    raise ConfigError(f"a team is a string 'R1,R2' or a list of robot ids, got {value!r}",
                      file=source, entry="[compare] teams")


def parse_grid(data: Mapping[str, Any], source: str = "<memory>", scenario: str | None = None) -> Grid:
    """Validate a grid document (as :mod:`tomllib` returns it); see ``compare-rescue.toml``."""
    head = data.get("compare")
    if not isinstance(head, Mapping):
        raise ConfigError("no [compare] table; start the file with [compare] (see sim/grids/compare-rescue.toml)",
                          file=source)
    extra = set(data) - {"compare", "faults"}
    if extra:
        raise ConfigError(f"unknown table(s) {', '.join(sorted(extra))}; use [compare] and [faults.<name>]", file=source)
    unknown = set(head) - _GRID_KEYS
    if unknown:
        raise ConfigError(f"unknown key(s) {', '.join(sorted(unknown))}; use {', '.join(sorted(_GRID_KEYS))}",
                          file=source, entry="[compare]")

    def typed(key: str, kind: type | tuple[type, ...], default: Any) -> Any:
        v = head.get(key, default)
        if v is not default and (not isinstance(v, kind) or isinstance(v, bool)):
            raise ConfigError(f"{key} has the wrong type ({type(v).__name__}: {v!r})", file=source,
                              entry=f"[compare] {key}")
        return v

    scen = typed("scenario", str, scenario or "rescue")
    if scenario is not None and scen != scenario:
        raise ConfigError(f"this grid is for {scen!r}, not {scenario!r}; run 'ubswarm compare {scen}'",
                          file=source, entry="[compare] scenario")
    teams_raw = typed("teams", list, [])
    teams = tuple(_team_entry(t, source) for t in teams_raw)
    modes = tuple(typed("modes", list, list(MODES)))
    if any(not isinstance(m, str) for m in modes):
        raise ConfigError("modes is a list of strings", file=source, entry="[compare] modes")
    fault_names = typed("faults", list, ["none"])
    fault_tables = data.get("faults", {})
    if not isinstance(fault_tables, Mapping) or set(fault_tables) - {"camera", "supervisor"}:
        raise ConfigError("fault parameters go in [faults.camera] (at, robot) and [faults.supervisor] (at)",
                          file=source, entry="[faults]")
    cam, sup = fault_tables.get("camera", {}), fault_tables.get("supervisor", {})
    if not isinstance(cam, Mapping) or set(cam) - {"at", "robot"}:
        raise ConfigError("takes 'at' (s) and 'robot'", file=source, entry="[faults.camera]")
    if not isinstance(sup, Mapping) or set(sup) - {"at"}:
        raise ConfigError("takes 'at' (s)", file=source, entry="[faults.supervisor]")
    for entry, t in (("[faults.camera] at", cam.get("at", 0)), ("[faults.supervisor] at", sup.get("at", 0))):
        if not isinstance(t, int | float) or isinstance(t, bool):
            raise ConfigError(f"a number of seconds, got {t!r}", file=source, entry=entry)
    if not isinstance(cam.get("robot", ""), str):
        raise ConfigError("a robot id", file=source, entry="[faults.camera] robot")
    faults = []
    for name in fault_names:
        if not isinstance(name, str) or name not in FAULTS:
            raise ConfigError(f"fault {name!r}: use one of {', '.join(FAULTS)}", file=source, entry="[compare] faults")
        try:
            faults.append(FaultPlan(name, None if "at" not in cam else float(cam["at"]), str(cam.get("robot", "")),
                                    float(sup.get("at", 60.0))))
        except ValueError as exc:
            raise ConfigError(str(exc), file=source, entry="[faults]") from None
    masses_raw = typed("masses", list, [])
    if any(not isinstance(m, int | float) or isinstance(m, bool) for m in masses_raw):
        raise ConfigError("masses is a list of grams, e.g. [300, 800, 1200]", file=source, entry="[compare] masses")
    max_time = typed("max_time", (int, float), None)
    try:
        return Grid(
            scenario=scen, teams=teams, modes=modes, trials=typed("trials", int, 3),
            faults=tuple(faults), masses=tuple(float(m) for m in masses_raw) or (None,),
            seed=typed("seed", int, 0), max_time=None if max_time is None else float(max_time),
            mission=typed("mission", str, ""), fleet=typed("fleet", str, ""), source=source,
            floor=typed("floor", int, None),
        )
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(str(exc), file=source, entry="[compare]") from None


def load_grid(path: str | Path, scenario: str | None = None) -> Grid:
    """Read and validate a grid file; relative mission/fleet paths are taken from its folder."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", file=str(p)) from None
    except OSError as exc:
        raise ConfigError(f"cannot read the grid file: {exc.strerror or exc}", file=str(p)) from None
    grid = parse_grid(data, str(p), scenario)
    base = p.resolve().parent
    mission = grid.mission
    if mission and (mission.endswith(".toml") or "/" in mission) and not Path(mission).is_absolute():
        mission = str(base / mission)
    fleet = str(base / grid.fleet) if grid.fleet and not Path(grid.fleet).is_absolute() else grid.fleet
    return replace(grid, mission=mission, fleet=fleet)


def default_grid(scenario: str) -> Grid:
    """The grid shipped in ``sim/grids/compare-<scenario>.toml`` (or a minimal one)."""
    res = resources.files("ubswarm_sim").joinpath("grids", f"compare-{scenario}.toml")
    if res.is_file():
        with resources.as_file(res) as path:
            return load_grid(path, scenario)
    if scenario == "mapping":
        return Grid("mapping", teams=(("M1", "M2"), ("M1", "M2", "M3")), source="<default>")
    return Grid("rescue", teams=(("R1", "R2", "R3", "R4", "R5"),), source="<default>")


# ------------------------------------------------------------------------- expansion
def resolve(grid: Grid, cwd: Path | None = None) -> tuple[Fleet, Mission, str, str]:
    """Load the grid's mission and fleet: ``(fleet, mission, mission_path, fleet_path)``, absolute paths."""
    from ubswarm_mesh.kb.loader import resolve as resolve_mission

    from ..scenarios import FOLDER

    try:
        r = resolve_mission(grid.mission or _DEFAULT_MISSION[grid.scenario], grid.fleet or None, cwd=cwd,
                            scenarios=FOLDER)
    except ConfigError as err:
        if err.file is None:  # the scenario name the grid gives is not shipped
            raise ConfigError(err.reason, file=grid.source, entry="[compare] mission") from None
        raise
    return r.fleet, r.mission, str(r.mission_path), str(r.fleet_path)


def _check_teams(grid: Grid, fleet: Fleet) -> None:
    ids = set(fleet.ids)
    for team in grid.teams:
        for rid in team:
            if rid not in ids:
                raise ValueError(f"team {','.join(team)}: no robot {rid!r} in fleet {fleet.name!r}; "
                                 f"use robots of {', '.join(fleet.ids)}")


def team_mission(mission: Mission, team: Sequence[str], floor: int | None = None) -> Mission:
    """The mission restricted to ``team``; with ``floor``, a sub-task needing more robots at once
    starts with ``floor`` of them and grows by calls for help (the physics decides the team)."""
    subtasks = mission.subtasks if floor is None else tuple(
        replace(s, robots=min(s.robots, floor)) for s in mission.subtasks)
    return replace(mission, robots=tuple(team), subtasks=subtasks)


def infeasible_reason(fleet: Fleet, mission: Mission, team: Sequence[str], floor: int | None = None) -> str | None:
    """Why ``team`` cannot do ``mission`` (a sub-task lacks enough able robots), or None."""
    from ubswarm_mesh.ruta import eligible

    m = team_mission(mission, team, floor)
    robots = [fleet.robot(rid) for rid in team]
    for s in m.subtasks:
        able = [r.id for r in robots if eligible(r, s, m)]
        if len(able) < s.robots:
            needs = ", ".join(sorted(str(k) for k in s.requires)) or "the devices for its work"
            have = f"only {', '.join(able)}" if able else "none"
            return (f"{s.id} needs {s.robots} robot{'s' if s.robots > 1 else ''} with {needs}; "
                    f"{have} in the team")
    return None


def _camera_fault(plan: FaultPlan, fleet: Fleet, mission: Mission, team: Sequence[str]) -> Fault | None:
    """The cover fault the camera setting means for this team, or None if no robot of it has a camera."""
    from ubswarm_mesh.faults import Fault

    raw = mission.param("fault")
    given = dict(raw) if isinstance(raw, Mapping) else {}
    preferred = plan.camera_robot or str(given.get("robot", ""))
    at = plan.camera_at if plan.camera_at is not None else float(given.get("at", 100.0))
    order = ([preferred] if preferred in team else []) + [r for r in fleet.ids if r in team and r != preferred]
    for rid in order:
        cams = [d.name for d in fleet.robot(rid).devices if d.kind is DeviceClass.CAMERA]
        if cams:
            return Fault(at, rid, "cover", cams[0])
    return None


def faults_for(plan: FaultPlan, fleet: Fleet, mission: Mission, team: Sequence[str]) -> tuple[list[Fault], str]:
    """The driver faults of a setting for this team, and a note when a part cannot apply."""
    from ubswarm_mesh.faults import Fault

    out: list[Fault] = []
    note = ""
    if "supervisor" in plan.parts:
        out.append(Fault(plan.supervisor_at, "supervisor", "kill"))
    if "camera" in plan.parts:
        f = _camera_fault(plan, fleet, mission, team)
        if f is None:
            note = "no camera in the team to cover"
        else:
            out.append(f)
    return out, note


def expand(grid: Grid, fleet: Fleet, mission_path: str, fleet_path: str,
           log_level: int = logging.ERROR) -> tuple[list[RunSpec], list[str]]:
    """The runs of ``grid`` in a fixed order, and notes on combinations that are skipped."""
    _check_teams(grid, fleet)
    runs: list[RunSpec] = []
    notes: list[str] = []
    for team in grid.teams:
        for mode in grid.modes:
            for plan in grid.faults:
                if "supervisor" in plan.parts and mode != "centralized":
                    note = "the supervisor fault needs centralized mode (there is no supervisor otherwise): skipped"
                    if note not in notes:
                        notes.append(note)
                    continue
                for mass in grid.masses:
                    for k in range(grid.trials):
                        runs.append(RunSpec(len(runs), grid.scenario, mission_path, fleet_path, tuple(team), mode,
                                            plan, mass, k, grid.seed + k, grid.max_time, log_level, floor=grid.floor))
    return runs, notes


# ------------------------------------------------------------------------- one run (in a worker)
def team_utility_mean(utilities: Sequence[Mapping[str, Any]], end: float) -> float:
    """Time-weighted mean of the team utility (a step function of time) over [0, end]."""
    if end <= 0 or not utilities:
        return 0.0
    total = 0.0
    for i, u in enumerate(utilities):
        t0 = min(max(float(u["t"]), 0.0), end)
        t1 = min(float(utilities[i + 1]["t"]) if i + 1 < len(utilities) else end, end)
        if t1 > t0:
            total += float(u["team"]) * (t1 - t0)
    return total / end


def _base_record(spec: RunSpec) -> dict[str, Any]:
    return {"index": spec.index, "team": ",".join(spec.team), "mode": spec.mode, "fault": spec.fault.name,
            "mass_g": spec.mass_g, "trial": spec.trial + 1, "seed": spec.seed}


def _rescue_record(spec: RunSpec, fleet: Fleet, mission: Mission) -> dict[str, Any]:
    from ..experiments.rescue import scenario as rescue
    from .report import summary

    faults, fault_note = faults_for(spec.fault, fleet, mission, spec.team)
    res = rescue.run_rescue(fleet, mission, mode=spec.mode, seed=spec.seed, faults=faults,
                            dummy_mass_g=spec.mass_g, max_time=spec.max_time, record=spec.record)
    s = summary(res)
    end = res.completed_at if res.completed_at is not None else res.sim_time
    pulls = [c for c in res.claims if c["subtask"] == "pull" and c["state"] in ("held", "done")]
    return {
        "pullers_start": len(pulls[0]["holders"]) if pulls else 0,
        "pullers": len(pulls[-1]["holders"]) if pulls else 0,  # how many the team ended with
        "status": "ok",
        "complete": res.complete,
        "success": bool(res.extra.get("success")) and res.complete,
        "completion_time_s": None if res.completed_at is None else round(res.completed_at, 2),
        "pulled_m": res.extra.get("pulled_m"),
        "dummy_in_goal": res.extra.get("dummy_in_goal"),
        "detection_error_m": res.extra.get("detection_error_m"),
        "pose_error_m": res.extra.get("pose_error_m"),
        "odometry_error_m": res.extra.get("odometry_error_m"),
        "mass_g": res.extra.get("dummy_mass_g", spec.mass_g),
        "team_utility_mean": round(team_utility_mean(res.utilities, end), 4),
        "team_utility_max": s["team_utility_max"],
        "faults_applied": list(res.faults),
        "fault_note": fault_note,
        "handovers": s["handovers"],
        "calls_for_help": len(s["calls_for_help"]),
        "auctions": len(res.rounds),
        "sim_time_s": round(res.sim_time, 2),
        "wall_s": round(res.wall_s, 3),
        "rtf": round(res.rtf, 1),
    }


def _mapping_record(spec: RunSpec, fleet: Fleet, mission: Mission) -> dict[str, Any]:
    from ..experiments.mapping.scenario import run_mapping

    faults, _note = faults_for(spec.fault, fleet, mission, spec.team)
    s = run_mapping(fleet, mission, spec.seed, None, mode=spec.mode, max_time=spec.max_time, faults=faults,
                    record=spec.record)
    t90 = s.get("time_to_90_s")
    return {
        "status": "ok",
        "complete": bool(s["complete"]),
        "success": t90 is not None,  # the map reached 90 % coverage
        "completion_time_s": None if s.get("completed_at_s") is None else round(s["completed_at_s"], 2),
        "time_to_90_s": t90,
        "coverage": s["coverage"],
        "wall_error_mean_m": s["wall_error_mean_m"],
        "wall_error_max_m": s["wall_error_max_m"],
        "wall_points": s["wall_points"],
        "sim_time_s": s["sim_time_s"],
        "wall_s": s["wall_time_s"],
        "rtf": s["real_time_factor"],
    }


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Run one grid point to its end in this process and return its record (what compare.json keeps)."""
    from ubswarm_mesh.kb.loader import load_fleet, load_mission

    fleet = load_fleet(spec.fleet_path)
    mission = team_mission(load_mission(spec.mission_path), spec.team, spec.floor)
    t0 = time.perf_counter()
    rec = _base_record(spec)
    body = _rescue_record(spec, fleet, mission) if spec.scenario == "rescue" else _mapping_record(spec, fleet, mission)
    rec.update(body)
    if spec.record:
        rec["recording"] = spec.record
    rec["process_wall_s"] = round(time.perf_counter() - t0, 3)
    rec["pid"] = os.getpid()
    return rec


def _worker_init(level: int) -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


# what every run imports (numpy, scipy through filterpy, pymunk, cv2, zenoh: seconds a process)
_PRELOAD = ("ubswarm_sim.run.compare", "ubswarm_sim.experiments.rescue.scenario",
            "ubswarm_sim.experiments.mapping.scenario", "zenoh")


def _fresh_processes() -> Any:
    """A fresh process for every run, without paying its imports each time: forked from a server
    that imported them once and has no threads of Zenoh's (spawn where there is no forkserver)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(_PRELOAD))
    return ctx


def _failed(spec: RunSpec, status: str, reason: str) -> dict[str, Any]:
    rec = _base_record(spec)
    rec.update({"status": status, "reason": reason, "complete": False, "success": False,
                "completion_time_s": None})
    return rec


def run_grid(
    specs: Sequence[RunSpec],
    fleet: Fleet,
    *,
    jobs: int | None = None,
    progress: Callable[[int, int, dict[str, Any], float], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every spec, each in a fresh process (forked from one that has imported what runs need),
    ``jobs`` at a time; records in spec order.

    Infeasible teams are recorded without starting a process.  A run that
    raises is recorded as ``error`` with the exception's message (and logged);
    the rest of the grid goes on.  ``progress(done, total, record, elapsed_s)``
    is called after each run.
    """
    from ubswarm_mesh.kb.loader import load_mission

    jobs = jobs or os.cpu_count() or 1
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    total = len(specs)
    records: dict[int, dict[str, Any]] = {}
    t0 = time.perf_counter()
    todo: list[RunSpec] = []
    missions: dict[str, Mission] = {}
    for spec in specs:
        mission = missions.setdefault(spec.mission_path, load_mission(spec.mission_path))
        why = infeasible_reason(fleet, mission, spec.team, spec.floor)
        if why is None:
            todo.append(spec)
            continue
        records[spec.index] = _failed(spec, "infeasible", why)
        if progress is not None:
            progress(len(records), total, records[spec.index], time.perf_counter() - t0)
    if todo:
        level = min(s.log_level for s in todo)
        ctx = _fresh_processes()
        with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx, initializer=_worker_init,
                                 initargs=(level,), max_tasks_per_child=1) as pool:
            pending: dict[Future[dict[str, Any]], RunSpec] = {pool.submit(run_one, s): s for s in todo}
            try:
                while pending:
                    finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        spec = pending.pop(fut)
                        exc = fut.exception()
                        if exc is not None:
                            log.error("run %s failed: %s: %s", spec.label, type(exc).__name__, exc)
                            rec = _failed(spec, "error", f"{type(exc).__name__}: {exc}")
                        else:
                            rec = fut.result()
                        records[spec.index] = rec
                        if progress is not None:
                            progress(len(records), total, rec, time.perf_counter() - t0)
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
    return [records[s.index] for s in specs]


# ------------------------------------------------------------------------- aggregation
def _mean(xs: Sequence[float]) -> float | None:
    return round(statistics.fmean(xs), 4) if xs else None


def _sd(xs: Sequence[float]) -> float | None:
    if not xs:
        return None
    return round(statistics.stdev(xs), 4) if len(xs) > 1 else 0.0


def aggregate(records: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (team, mode, fault, mass), in first-seen order: means, sd, k/n."""
    groups: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["team"], r["mode"], r["fault"], r.get("mass_g")), []).append(r)
    rows = []
    for (team, mode, fault, mass), rs in groups.items():
        ok = [r for r in rs if r["status"] == "ok"]
        done = [float(r["completion_time_s"]) for r in ok if r.get("success") and r.get("completion_time_s") is not None]
        row: dict[str, Any] = {
            "team": team, "mode": mode, "fault": fault, "mass_g": mass, "trials": len(rs),
            "successes": sum(1 for r in rs if r.get("success")),
            "status": "ok" if ok else rs[0]["status"],
            "reason": "" if ok else rs[0].get("reason", ""),
            "errors": sum(1 for r in rs if r["status"] == "error"),
            "completion_time_mean_s": _mean(done), "completion_time_sd_s": _sd(done),
            "completed": len(done),
            "wall_s_mean": _mean([float(r["wall_s"]) for r in ok]),
        }
        row["success_rate"] = row["successes"] / row["trials"]
        if any("pulled_m" in r for r in ok):
            row["team_utility_mean"] = _mean([float(r["team_utility_mean"]) for r in ok])
            row["pulled_m_mean"] = _mean([float(r["pulled_m"]) for r in ok if r.get("pulled_m") is not None])
            row["pulled_m_sd"] = _sd([float(r["pulled_m"]) for r in ok if r.get("pulled_m") is not None])
            won = [r for r in ok if r.get("success") and r.get("pullers")]
            row["pullers_mean"] = _mean([float(r["pullers"]) for r in won])
        if any("coverage" in r for r in ok):
            t90 = [float(r["time_to_90_s"]) for r in ok if r.get("time_to_90_s") is not None]
            werr = [float(r["wall_error_mean_m"]) for r in ok if r.get("wall_error_mean_m") is not None]
            wmax = [float(r["wall_error_max_m"]) for r in ok if r.get("wall_error_max_m") is not None]
            row.update({"time_to_90_mean_s": _mean(t90), "time_to_90_sd_s": _sd(t90), "reached_90": len(t90),
                        "wall_error_mean_m": _mean(werr), "wall_error_max_m": max(wmax) if wmax else None,
                        "coverage_mean": _mean([float(r["coverage"]) for r in ok])})
        rows.append(row)
    return rows


# two-sided 95 % quantiles of Student's t, by degrees of freedom (1..30; the normal's beyond)
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)


def mode_differences(records: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Decentralized minus centralized completion time per (team, fault, mass), paired by seed over the
    seeds where both modes succeeded: mean and its 95 % confidence interval (Student's t)."""
    times: dict[tuple[Any, ...], dict[str, dict[int, float]]] = {}
    for r in records:
        if r.get("success") and r.get("completion_time_s") is not None:
            key = (r["team"], r["fault"], r.get("mass_g"))
            times.setdefault(key, {}).setdefault(r["mode"], {})[int(r["seed"])] = float(r["completion_time_s"])
    out = []
    for (team, fault, mass), by in times.items():
        cen, dec = by.get("centralized", {}), by.get("decentralized", {})
        seeds = sorted(set(cen) & set(dec))
        if not seeds:
            continue
        d = [dec[k] - cen[k] for k in seeds]
        mean = statistics.fmean(d)
        half = None
        if len(d) > 1:
            t = _T95[len(d) - 2] if len(d) - 1 <= len(_T95) else 1.96
            half = t * statistics.stdev(d) / math.sqrt(len(d))
        out.append({"team": team, "fault": fault, "mass_g": mass, "pairs": len(d),
                    "centralized_mean_s": round(statistics.fmean(cen[k] for k in seeds), 2),
                    "decentralized_mean_s": round(statistics.fmean(dec[k] for k in seeds), 2),
                    "diff_mean_s": round(mean, 2), "diff_ci95_s": None if half is None else round(half, 2)})
    return out


def difference_lines(diffs: Sequence[Mapping[str, Any]]) -> list[str]:
    """The per-mode difference, one line per (team, fault, mass) with both modes successful."""
    lines = []
    for d in diffs:
        mass = "" if d["mass_g"] is None else f" {d['mass_g']:g} g"
        ci = "" if d["diff_ci95_s"] is None else f" ± {d['diff_ci95_s']:.1f}"
        lines.append(f"decentralized - centralized, {d['team']} {d['fault']}{mass}: {d['diff_mean_s']:+.1f}{ci} s "
                     f"(95 % CI, {d['pairs']} seed{'s' if d['pairs'] > 1 else ''} both succeeded; "
                     f"{d['centralized_mean_s']:.1f} s vs {d['decentralized_mean_s']:.1f} s)")
    return lines


def _pm(mean: float | None, sd: float | None, fmt: str = ".1f") -> str:
    if mean is None:
        return "-"
    return f"{mean:{fmt}} ± {sd or 0.0:{fmt}}"


def table_lines(rows: Sequence[Mapping[str, Any]], scenario: str) -> list[str]:
    """The comparison table in the paper's form, one line per row (plus header and notes)."""
    if scenario == "rescue":
        head = ("team", "mode", "fault", "mass", "team utility", "completion (s)", "pulled (m)", "pullers", "success",
                "trials")
    else:
        head = ("team", "mode", "fault", "time to 90 % (s)", "wall error mean/max (cm)", "coverage", "success",
                "trials")
    body: list[tuple[str, ...]] = []
    notes: list[str] = []
    why: list[str] = []  # reasons of rows that did not run, numbered in the table
    for r in rows:
        common = (r["team"], r["mode"], r["fault"])
        k_n = f"{r['successes']}/{r['trials']}"
        if r["status"] != "ok":
            note = f"{r['team']}: {r['status']}: {r['reason']}"
            if note not in why:
                why.append(note)
            cells = (f"{r['status']} [{why.index(note) + 1}]", "-", "-", *(("-",) if scenario == "rescue" else ()))
            mass = "-" if r["mass_g"] is None else f"{r['mass_g']:g} g"
            body.append((*common, *((mass,) if scenario == "rescue" else ()), *cells, k_n, str(r["trials"])))
            continue
        if scenario == "rescue":
            mass = "-" if r["mass_g"] is None else f"{r['mass_g']:g} g"
            util = "-" if r.get("team_utility_mean") is None else f"{r['team_utility_mean']:.2f}"
            comp = _pm(r["completion_time_mean_s"], r["completion_time_sd_s"])
            if r["completed"] and r["completed"] < r["trials"]:
                comp += f" (of {r['completed']})"
            pullers = "-" if r.get("pullers_mean") is None else f"{r['pullers_mean']:.3g}"
            body.append((*common, mass, util, comp, _pm(r.get("pulled_m_mean"), r.get("pulled_m_sd"), ".2f"),
                         pullers, k_n, str(r["trials"])))
        else:
            t90 = _pm(r.get("time_to_90_mean_s"), r.get("time_to_90_sd_s"))
            we = ("-" if r.get("wall_error_mean_m") is None
                  else f"{r['wall_error_mean_m'] * 100:.1f} / {(r['wall_error_max_m'] or 0) * 100:.1f}")
            cov = "-" if r.get("coverage_mean") is None else f"{r['coverage_mean']:.0%}"
            body.append((*common, t90, we, cov, k_n, str(r["trials"])))
        if r.get("errors"):
            notes.append(f"{r['team']} {r['mode']} {r['fault']}: {r['errors']} run(s) raised; see compare.json")
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [fmt.format(*head).rstrip(), fmt.format(*("-" * w for w in widths))]
    lines += [fmt.format(*b).rstrip() for b in body]
    return lines + [f"[{i}] {w}" for i, w in enumerate(why, 1)] + notes


# ------------------------------------------------------------------------- outputs
def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _series(rows: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[tuple[str, str, Any]]]:
    teams = list(dict.fromkeys(r["team"] for r in rows))
    series = list(dict.fromkeys((r["mode"], r["fault"], r.get("mass_g")) for r in rows))
    return teams, series


def _series_label(s: tuple[str, str, Any]) -> str:
    mode, fault, mass = s
    return f"{mode}, fault: {fault}" + (f", {mass:g} g" if mass is not None else "")


_MODE_COLOURS = {"centralized": ("#1f77b4", "#6baed6", "#08519c"), "decentralized": ("#d62728", "#fc9272", "#a50f15")}


def _bars(ax: Any, rows: Sequence[Mapping[str, Any]], value: Callable[[Mapping[str, Any]], float | None],
          err: Callable[[Mapping[str, Any]], float | None] | None, label: Callable[[Mapping[str, Any]], str]) -> None:
    teams, series = _series(rows)
    by = {(r["team"], (r["mode"], r["fault"], r.get("mass_g"))): r for r in rows}
    width = 0.8 / max(1, len(series))
    seen: dict[str, int] = {}
    top = 0.0
    for j, s in enumerate(series):
        shade = seen.get(s[0], 0)
        seen[s[0]] = shade + 1
        colour = _MODE_COLOURS.get(s[0], ("#555555",) * 3)[shade % 3]
        for i, team in enumerate(teams):
            r = by.get((team, s))
            if r is None:
                continue
            x = i - 0.4 + width * (j + 0.5)
            v = value(r)
            if v is None:
                ax.bar(x, 0.0, width * 0.9, color="none")
                why = f"none of {r['trials']}" if r["status"] == "ok" else r["status"]
                ax.text(x, 0.0, f" {why}", rotation=90, ha="center", va="bottom", fontsize=7, color="#444444")
                continue
            e = err(r) if err else None
            ax.bar(x, v, width * 0.9, color=colour, yerr=e if e else None, capsize=3,
                   label=_series_label(s) if i == 0 or not ax.get_legend_handles_labels()[1].count(_series_label(s))
                   else None)
            top = max(top, v + (e or 0.0))
            ax.text(x, v + (e or 0.0), label(r), ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(teams)))
    ax.set_xticklabels(teams, fontsize=8)
    ax.set_xlabel("team")
    ax.set_ylim(0, top * 1.18 if top > 0 else 1.0)
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=False))
    if uniq:
        ax.legend(uniq.values(), uniq.keys(), fontsize=8, loc="upper left", framealpha=0.85)
    ax.grid(axis="y", alpha=0.3)


def plot_time(rows: Sequence[Mapping[str, Any]], scenario: str, path: str | Path) -> None:
    """Completion time (rescue) or time to 90 % coverage (mapping) per team and mode, mean ± sd."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(7.0, 1.6 * len(_series(rows)[0]) + 3), 4.8), dpi=110)
    if scenario == "rescue":
        _bars(ax, rows, lambda r: r["completion_time_mean_s"], lambda r: r["completion_time_sd_s"],
              lambda r: f"{r['completed']}/{r['trials']}")
        ax.set_ylabel("completion time (s), mean ± sd of successful trials")
        ax.set_title("rescue: completion time per team and mode (label: successful trials)", fontsize=10)
    else:
        _bars(ax, rows, lambda r: r.get("time_to_90_mean_s"), lambda r: r.get("time_to_90_sd_s"),
              lambda r: f"{r.get('reached_90', 0)}/{r['trials']}")
        ax.set_ylabel("time to 90 % coverage (s), mean ± sd")
        ax.set_title("mapping: time to 90 % coverage per team and mode (label: trials that reached it)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_quality(rows: Sequence[Mapping[str, Any]], scenario: str, path: str | Path) -> None:
    """Success rate (rescue) or mean wall-point error (mapping) per team and mode."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(7.0, 1.6 * len(_series(rows)[0]) + 3), 4.8), dpi=110)
    if scenario == "rescue":
        _bars(ax, rows, lambda r: 100.0 * r["success_rate"] if r["status"] == "ok" else None, None,
              lambda r: f"{r['successes']}/{r['trials']}")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(0, 125)
        ax.set_title("rescue: success per team and mode (dummy pulled to the goal)", fontsize=10)
    else:
        _bars(ax, rows, lambda r: None if r.get("wall_error_mean_m") is None else 100 * r["wall_error_mean_m"], None,
              lambda r: f"max {100 * (r.get('wall_error_max_m') or 0):.0f}")
        ax.set_ylabel("wall-point error, mean over trials (cm)")
        ax.set_title("mapping: map error against the true walls (label: worst point, cm)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_pullers(rows: Sequence[Mapping[str, Any]], path: str | Path) -> None:
    """Rescue: how many pullers the successful runs ended with, per team, mode and mass."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(7.0, 1.6 * len(_series(rows)[0]) + 3), 4.8), dpi=110)
    _bars(ax, rows, lambda r: r.get("pullers_mean"), None, lambda r: f"{r['successes']}/{r['trials']}")
    ax.set_ylabel("pullers at the end, mean of successful trials")
    ax.set_title("rescue: pullers the team grew to (label: successful trials)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_outputs(out: str | Path, grid: Grid, records: Sequence[Mapping[str, Any]],
                  rows: Sequence[Mapping[str, Any]], notes: Sequence[str] = (), wall_s: float | None = None,
                  jobs: int | None = None) -> dict[str, str]:
    """``compare.json`` (grid, runs, aggregated rows) and two PNGs in ``out``; returns their paths."""
    import json

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    second = "success.png" if grid.scenario == "rescue" else "wall-error.png"
    paths = {"json": str(folder / "compare.json"), "time": str(folder / "time.png"),
             "quality": str(folder / second)}
    doc = {"grid": _grid_dict(grid), "notes": list(notes), "wall_s": wall_s, "jobs": jobs,
           "groups": list(rows), "differences": mode_differences(records), "runs": list(records)}
    Path(paths["json"]).write_text(json.dumps(doc, indent=1, default=str), encoding="utf-8")
    plot_time(rows, grid.scenario, paths["time"])
    plot_quality(rows, grid.scenario, paths["quality"])
    if grid.scenario == "rescue":
        paths["pullers"] = str(folder / "pullers.png")
        plot_pullers(rows, paths["pullers"])
    return paths


def _grid_dict(grid: Grid) -> dict[str, Any]:
    d = asdict(grid)
    d["teams"] = [",".join(t) for t in grid.teams]
    return d

