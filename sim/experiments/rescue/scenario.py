"""The rescue as a simulated run: the mission's behaviours and fault, the world with the dummy, metrics.

:func:`build` makes a :class:`~ubswarm_sim.run.driver.SimRun` of the
mission (``sim/scenarios/rescue.toml``) with the dummy placed and weighed and
every rescue sub-task on its behaviour (:mod:`.behaviours`);
:func:`run_rescue` runs it and measures it.  Ground truth is read only by
:func:`metrics`, for the report.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

from ubswarm_mesh.errors import ConfigError, HalError
from ubswarm_mesh.faults import Fault
from ubswarm_mesh.kb.model import Fleet, Mission, Pose
from ubswarm_mesh.mesh.behaviours import BehaviourContext
from ubswarm_mesh.wire.messages import SightingBasis

from ...run.driver import RunResult, SimRun
from ...world.world import World
from .team import RescueLink, link_in, scenario_pair, store_link

__all__ = [
    "BEHAVIOURS",
    "with_behaviours",
    "mission_fault",
    "build",
    "link",
    "ParkedSensing",
    "estimate_pose",
    "metrics",
    "run_rescue",
]

#: sub-task id -> behaviour name (entry points of ``ubswarm.behaviours``), for the rescue's sub-tasks
BEHAVIOURS: dict[str, str] = {
    "navigate": "rescue.search",
    "detect": "rescue.detect",
    "grip": "rescue.grip",
    "pull": "rescue.pull",
}


def with_behaviours(mission: Mission) -> Mission:
    """The mission with ``[scenario] behaviours`` naming the rescue behaviours (unless it names its own)."""
    if mission.param("behaviours"):
        return mission
    chosen = tuple(sorted((sid, BEHAVIOURS[sid]) for sid in mission.ids if sid in BEHAVIOURS))
    params = tuple(sorted((*mission.params, ("behaviours", chosen))))
    return replace(mission, params=params)


def mission_fault(mission: Mission) -> Fault | None:
    """The mission's ``[scenario] fault = {at, robot, device}`` as a camera-cover fault."""
    raw = mission.param("fault")
    if not raw:
        return None
    f = dict(raw) if not isinstance(raw, dict) else raw  # type: ignore[arg-type]
    try:
        return Fault(float(f["at"]), str(f["robot"]), str(f.get("action", "cover")), str(f["device"]))
    except KeyError as exc:
        raise ConfigError(f"needs at, robot and device; {exc} is missing", file=mission.source,
                          entry="[scenario] fault") from None


def build(
    fleet: Fleet,
    mission: Mission,
    *,
    mode: str = "decentralized",
    seed: int = 0,
    faults: Sequence[Fault] | None = None,
    dummy_mass_g: float | None = None,
    tick: float = 0.1,
    swarm: str | None = None,
    pki: Any = None,
    liar: tuple[str, str] | None = None,
) -> SimRun:
    """A :class:`SimRun` of the rescue: world with the dummy, the behaviours named.  ``faults=None``: the mission's.

    ``pki`` (a :class:`ubswarm_mesh.security.pki.Pki`): every session on mutual TLS as its own identity."""
    mission = with_behaviours(mission)
    name = mission.param("world") or mission.scenario or "arena"
    world = World.from_layout(str(name), seed, dt=0.02)
    mass_g = float(dummy_mass_g if dummy_mass_g is not None else mission.param("dummy_mass_g", 800))  # type: ignore[arg-type]
    if not mass_g > 0:
        raise ValueError(f"dummy mass must be > 0 g, got {mass_g}")
    pose = None
    if mission.param("dummy") is not None:
        x, y = scenario_pair(mission, "dummy", mission.param("dummy"))
        pose = Pose(x, y, world.layout.dummy.theta if world.layout and world.layout.dummy else 0.0)
    world.add_dummy(mass_g / 1000.0, pose)
    if faults is None:
        f = mission_fault(mission)
        faults = (f,) if f is not None else ()
    run = SimRun(fleet, mission, mode=mode, seed=seed, tick=tick, faults=faults, swarm=swarm, world=world, pki=pki,
                 liar=liar)
    run.extra["dummy_mass_g"] = mass_g
    run.add_participant(ParkedSensing(run), "parked-sensing")
    run.estimate_pose = lambda rid: estimate_pose(run, rid)
    return run


class ParkedSensing:
    """What each robot's own software does while no rescue sub-task runs on it: it reads its
    encoders and re-localises with its rangers (through its own HAL, as its behaviours do), so a
    teammate pushing a parked robot does not leave it lost.  Stepped by the run after the
    proxies; a robot whose behaviour read its encoders this tick is left alone."""

    def __init__(self, run: SimRun) -> None:
        self.run = run
        self._ctx: dict[str, BehaviourContext] = {}

    def step(self) -> None:
        run, mid = self.run, self.run.mission.id
        for rid, p in run.proxies.items():
            if not run.alive(rid):
                continue
            ctx = self._ctx.get(rid)
            if ctx is None:
                mem = p.behaviour_memory(mid)
                ctx = self._ctx[rid] = BehaviourContext(p.robot, p.hal, p.clock, run.mission, run.mission.subtasks[0],
                                                        p.odometry, p.outbox, mem, (), 0.0)
            lk = link_in(ctx.store) or store_link(ctx)
            if lk.read_at is not None and lk.read_at >= p.clock.now():
                continue  # a sub-task's behaviour read them this tick
            lk.catch_up()
            try:
                lk.read_ticks(ctx, parked=True)
            except HalError:
                pass  # a failed encoder or ranger: the sub-task that needs it will say so


def link(run: SimRun, rid: str) -> RescueLink | None:
    """Robot ``rid``'s view of the team, once one of its rescue behaviours has run."""
    return link_in(run.proxies[rid].behaviour_memory(run.mission.id).store)


def estimate_pose(run: SimRun, rid: str) -> Pose:
    """What robot ``rid``'s behaviours steer by: its link's odometry (the start pose before)."""
    lk = link(run, rid)
    return lk.odo.pose if lk is not None else run.proxies[rid].robot.pose


def metrics(run: SimRun) -> dict[str, Any]:
    """Ground-truth outcome of a rescue run (report only): pulled distance, success, time."""
    m = run.mission
    goal = scenario_pair(m, "goal", m.param("goal"))
    start = scenario_pair(m, "dummy", m.param("dummy")) if m.param("dummy") is not None else None
    traj = run.result().trajectories.get("dummy", ())
    p = run.world.truth_dummy_pose(0)
    if start is None:
        start = (traj[0][1], traj[0][2]) if traj else (p.x, p.y)
    d = math.hypot(goal[0] - start[0], goal[1] - start[1]) or 1.0
    u = ((goal[0] - start[0]) / d, (goal[1] - start[1]) / d)
    pulled = (p.x - start[0]) * u[0] + (p.y - start[1]) * u[1]
    pull_m = float(m.param("pull_m", 2.5))  # type: ignore[arg-type]
    in_goal = run.world.in_goal(p.x, p.y)
    det = [e for e in run.recorder.team
           if e["type"] == "sighting" and e["subtask"] == "detect" and e["basis"] == SightingBasis.ESTIMATE.value]
    est_err = math.hypot(det[-1]["x"] - start[0], det[-1]["y"] - start[1]) if det else None
    est_pose, dead_pose = [], []
    for rid in run.proxies:
        lk = link(run, rid)
        if lk is None:
            continue
        t = run.world.truth_pose(rid)
        est_pose.append(math.hypot(lk.odo.x - t.x, lk.odo.y - t.y))
        dead_pose.append(math.hypot(lk.dead.x - t.x, lk.dead.y - t.y))
    return {
        "dummy_mass_g": run.extra.get("dummy_mass_g"),
        # the worst robot's position error at the end: re-localised estimate, odometry alone
        "pose_error_m": round(max(est_pose), 3) if est_pose else None,
        "odometry_error_m": round(max(dead_pose), 3) if dead_pose else None,
        "pulled_m": round(pulled, 3),
        "pull_m": pull_m,
        "dummy_in_goal": in_goal,
        "success": bool(in_goal or pulled >= pull_m - 1e-9),
        "completed_at_s": run.recorder.completed_at,
        "detection_error_m": None if est_err is None else round(est_err, 3),
        "dummy_final": [round(p.x, 3), round(p.y, 3)],
    }


def run_rescue(
    fleet: Fleet,
    mission: Mission,
    *,
    mode: str = "decentralized",
    seed: int = 0,
    faults: Sequence[Fault] | None = None,
    dummy_mass_g: float | None = None,
    max_time: float | None = None,
    on_progress: Callable[[SimRun], None] | None = None,
    record: str | None = None,
) -> RunResult:
    """Build, run to completion (or ``max_time``), measure, close; the result carries the metrics.

    ``record``: an MCAP file to record every message of the run into (:mod:`ubswarm_sim.run.recording`)."""
    with build(fleet, mission, mode=mode, seed=seed, faults=faults, dummy_mass_g=dummy_mass_g) as run:
        if record:
            from ...run.recording import record_run

            record_run(run, record)
        run.run(max_time=max_time, on_progress=on_progress)
        run.extra.update(metrics(run))
        return run.result()
