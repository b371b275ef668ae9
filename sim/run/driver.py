"""The lockstep simulation driver: a whole swarm on a real loopback Zenoh mesh, in simulated time.

:class:`SimRun` builds, for a fleet and a mission:

* the :class:`~ubswarm_sim.world.world.World` named by the mission's ``[scenario]
  world`` (or the one given), seeded;
* a :class:`~ubswarm_sim.world.hal.VirtualHal` per robot (camera renderer
  :func:`ubswarm_sim.world.camera.render_view`);
* one *driven* :class:`~ubswarm_mesh.mesh.proxy.RobotProxy` per robot, each on
  its own Zenoh session of a real loopback mesh; in centralized mode a driven
  :class:`~ubswarm_mesh.mesh.supervisor.Supervisor` on one more; a ``tool``
  session that launches the mission, injects faults as a user would and
  records the timeline;
* one :class:`LockstepClock` read by everything.

:meth:`SimRun.run` loops: ``world.step(tick)``; advance the clock; hand over
what was delivered during the previous tick
(:meth:`~ubswarm_sim.run.barrier.DeliveryBarrier.flush`, canonical order); apply
due faults (so what they send always arrives at the next flush); step
every participant in a fixed order (robots in fleet order, added
participants, supervisor, recorder); wait at the barrier until everything
published in the tick has reached every subscriber of the run.  With a fixed
seed a run repeats exactly: same claims timeline, same trajectories.
Publications between participants are held in-process by the barrier
(``local_delivery``, the default: the same bytes in the same order as over
Zenoh, without Zenoh's per-message cost); queries, liveliness, specs and
commands, and everything an outside tool hears, go over the Zenoh mesh.

Faults are ``ubswarm_mesh.faults.Fault(t, robot, kind, device)``: ``cover`` / ``fail`` /
``restore`` a device (sent as a Command on the robot's ``cmd`` key like a user
would, or straight into the HAL with ``via="hal"``), ``kill`` a proxy (its
session is closed abruptly, a crash), or ``kill`` the ``supervisor``.

Ground truth (true poses) is read here only for the run's record (metrics
and plots); no participant ever sees it.
"""

from __future__ import annotations

import logging
import math
import secrets
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from ubswarm_mesh.clock import ManualClock
from ubswarm_mesh.faults import INJECTED_KINDS, Fault, FaultKind
from ubswarm_mesh.kb.model import Fleet, Mission
from ubswarm_mesh.keys import Keys, harness_key
from ubswarm_mesh.mesh.control import MissionControl
from ubswarm_mesh.mesh.net import (
    LoopbackMesh,
    free_port,
    loopback_endpoint,
    open_loopback_mesh,
)
from ubswarm_mesh.mesh.proxy import SUPERVISOR_ID, ProxyOptions, RobotProxy
from ubswarm_mesh.mesh.session import MeshConfig, open_session
from ubswarm_mesh.mesh.supervisor import Supervisor
from ubswarm_mesh.wire.messages import (
    Action,
    Command,
    Mode,
)

from ..world.camera import render_view
from ..world.hal import VirtualHal
from ..world.world import World
from .barrier import CountingSession, DeliveryBarrier
from .recorder import Recorder

__all__ = [
    "LockstepClock",
    "Fault",
    "Participant",
    "RunResult",
    "SimRun",
]

log = logging.getLogger(__name__)

_CMD = {FaultKind.COVER: Action.COVER_DEVICE, FaultKind.FAIL: Action.FAIL_DEVICE, FaultKind.RESTORE: Action.RESTORE_DEVICE}


class LockstepClock(ManualClock):
    """Mission time that moves only with the driver's ticks.

    A call for bids is instantaneous in mission time; its *wall* timeout
    (what :meth:`to_wall` gives the proxies) stays generous, a safety net
    only: gets return as soon as every expected peer answered.
    """

    def to_wall(self, seconds: float) -> float:
        return max(1.0, float(seconds))


class Participant(Protocol):
    """Anything the driver steps once per tick (after the robots, before the supervisor)."""

    def step(self) -> None: ...


@dataclass(frozen=True, slots=True)
class RunResult:
    """The record of one run.  Times are mission seconds since the mission started."""

    mission: str
    mode: str
    seed: int
    tick: float
    complete: bool
    completed_at: float | None
    sim_time: float
    wall_s: float
    ticks: int
    claims: tuple[dict[str, Any], ...]
    rounds: tuple[dict[str, Any], ...]
    events: tuple[dict[str, Any], ...]
    team: tuple[dict[str, Any], ...]  # the robots' typed news to each other (robot/<rid>/team)
    faults: tuple[dict[str, Any], ...]
    utilities: tuple[dict[str, Any], ...]  # (t, team, per robot) whenever holdings change
    trajectories: dict[str, tuple[tuple[float, float, float, float], ...]]  # truth: t, x, y, theta
    estimates: dict[str, tuple[tuple[float, float, float, float], ...]]  # each proxy's own pose estimate
    barrier: dict[str, float | int]
    timing: dict[str, float]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def rtf(self) -> float:
        """Real-time factor: mission seconds per wall second."""
        return self.sim_time / self.wall_s if self.wall_s > 0 else math.inf

    def timeline_key(self) -> tuple[Any, ...]:
        """What must repeat exactly for a fixed seed (no wall-clock quantities)."""
        claims = tuple((round(c["t"], 6), c["subtask"], c["state"], c["epoch"], tuple(c["holders"])) for c in self.claims)
        rounds = tuple((round(r["t"], 6), r["subtask"], r["reason"], r["caller"], r["winner"], r["epoch"]) for r in self.rounds)
        return claims, rounds

    def as_dict(self) -> dict[str, Any]:
        return {
            "mission": self.mission,
            "mode": self.mode,
            "seed": self.seed,
            "tick_s": self.tick,
            "complete": self.complete,
            "completed_at_s": self.completed_at,
            "sim_time_s": round(self.sim_time, 3),
            "wall_s": round(self.wall_s, 3),
            "rtf": round(self.rtf, 1),
            "ticks": self.ticks,
            "claims": list(self.claims),
            "rounds": list(self.rounds),
            "events": list(self.events),
            "team": list(self.team),
            "faults": list(self.faults),
            "utilities": list(self.utilities),
            "trajectories": {k: [list(p) for p in v] for k, v in self.trajectories.items()},
            "estimates": {k: [list(p) for p in v] for k, v in self.estimates.items()},
            "barrier": dict(self.barrier),
            "timing": dict(self.timing),
            "extra": dict(self.extra),
        }



def _proxy_class(rid: str, liar: tuple[str, str] | None) -> Any:
    if liar is None or liar[0] != rid:
        return RobotProxy
    from ubswarm_mesh.chaos.liar_proxy import LyingProxy

    return LyingProxy

class SimRun:
    """One simulated mission over a real loopback Zenoh mesh (see the module docstring)."""

    def __init__(
        self,
        fleet: Fleet,
        mission: Mission,
        *,
        mode: str = "decentralized",
        seed: int = 0,
        tick: float = 0.1,
        faults: Sequence[Fault] = (),
        swarm: str | None = None,
        world: World | None = None,
        physics_dt: float = 0.02,
        sample_s: float = 0.5,
        eventlog_dir: str | Path | None = None,
        barrier_timeout_s: float = 10.0,
        pki: Any = None,
        liar: tuple[str, str] | None = None,
        local_delivery: bool = True,
    ) -> None:
        if mode not in ("decentralized", "centralized"):
            raise ValueError(f"mode {mode!r}: use 'decentralized' or 'centralized'")
        if not (math.isfinite(tick) and 0 < tick <= 1.0):
            raise ValueError(f"tick must be in (0, 1] s of simulated time, got {tick!r}")
        robots = [r for r in fleet.robots if not mission.robots or r.id in mission.robots]
        if not robots:
            raise ValueError(f"mission {mission.id} names no robot of fleet {fleet.name}; check its robots list")
        known = {r.id for r in robots} | {SUPERVISOR_ID}
        for f in faults:
            if f.robot not in known:
                raise ValueError(f"fault {f.describe()}: no robot {f.robot!r} in this run; robots are {', '.join(sorted(known))}")
            if f.kind not in INJECTED_KINDS:
                raise ValueError(f"fault {f.describe()}: a simulated run injects {', '.join(INJECTED_KINDS)} only")
            if f.robot == SUPERVISOR_ID and (f.kind is not FaultKind.KILL or mode != "centralized"):
                raise ValueError("only 'kill supervisor' is a supervisor fault, and only in centralized mode")
        self.fleet = fleet
        self.mission = mission
        self.mode = mode
        self.seed = int(seed)
        self.tick = float(tick)
        self.faults = tuple(sorted(faults, key=lambda f: f.t))
        # pki (a security.pki.Pki): every session runs mutual TLS as its own identity under the fleet's ACL
        self.pki = pki
        if pki is not None and swarm not in (None, pki.swarm):
            raise ValueError(f"swarm {swarm!r} is not the PKI's ({pki.swarm!r})")
        self.swarm = pki.swarm if pki is not None else swarm or f"sim{secrets.token_hex(4)}"
        self.keys = Keys(self.swarm)
        self.sample_s = float(sample_s)
        self.clock = LockstepClock(0.0)
        if world is None:
            name = mission.param("world") or mission.scenario
            if not name:
                raise ValueError(f"mission {mission.id} has no [scenario] world; name one or pass world=")
            world = World.from_layout(str(name), self.seed, dt=physics_dt)
        self.world = world
        # local_delivery: what outside tools send a run (mission start and stop, commands) stays on
        # Zenoh; the rest goes from participant to participant in-process, the same bytes in the same
        # order (barrier.py).  TLS runs keep it all on Zenoh, whose access rules they test.
        local = local_delivery and pki is None
        self.barrier = DeliveryBarrier(barrier_timeout_s, inbound=(
            self.keys.spec_all, self.keys.robots("cmd")) if local else None)
        self.hals: dict[str, VirtualHal] = {r.id: VirtualHal(world, r, render=render_view) for r in robots}
        names = [*(r.id for r in robots), SUPERVISOR_ID, "tool"]
        self._mesh: LoopbackMesh | None = open_loopback_mesh(
            len(names), tls=None if pki is None else [self._tls(n) for n in names])
        self._extra_inner: list[Any] = []
        self.sessions: dict[str, CountingSession] = {}
        for i, r in enumerate(robots):
            self.sessions[r.id] = self.barrier.session(self._mesh[i], r.id)
        self.sessions[SUPERVISOR_ID] = self.barrier.session(self._mesh[len(robots)], SUPERVISOR_ID)
        self.sessions["tool"] = self.barrier.session(self._mesh[len(robots) + 1], "tool")
        logdir = Path(eventlog_dir) if eventlog_dir is not None else None
        if logdir is not None:
            logdir.mkdir(parents=True, exist_ok=True)
        # liar: (robot id, behaviour): that robot runs a LyingProxy (chaos.liar_proxy), for demonstrations
        if liar is not None and liar[0] not in {r.id for r in robots}:
            raise ValueError(f"liar {liar[0]!r} is not a robot of this run; robots are {', '.join(r.id for r in robots)}")
        self.proxies: dict[str, RobotProxy] = {
            r.id: _proxy_class(r.id, liar)(
                r, self.sessions[r.id], self.hals[r.id], self.clock,
                # the paper's experiments model an honest fleet (liars = 0: a majority finishes, no
                # overrun watch), so their results are the protocol's; a run with a liar tolerates one
                ProxyOptions(swarm=self.swarm, driven=True, seed=self.seed, liars=0 if liar is None else 1,
                             eventlog=str(logdir / f"claims-{r.id}.jsonl") if logdir else None),
                fleet=[x.id for x in robots],  # the run's team is the quorum's fleet
                **({"behaviour": liar[1]} if liar is not None and liar[0] == r.id else {}),
            )
            for r in robots
        }
        self.supervisor: Supervisor | None = None
        if mode == "centralized":
            self.supervisor = Supervisor(fleet, self.sessions[SUPERVISOR_ID], self.clock, swarm=self.swarm, driven=True)
        self.control = MissionControl(self.sessions["tool"], self.keys, self.clock)
        self.recorder = Recorder(self.sessions["tool"], self.keys, mission)
        self._extras: list[tuple[str, Participant]] = []
        self._dead: set[str] = set()
        self._applied: list[dict[str, Any]] = []
        self._pending_faults = list(self.faults)
        self._started = False
        self._closed = False
        self._ticks = 0
        self._traj: dict[str, list[tuple[float, float, float, float]]] = {}
        self._est: dict[str, list[tuple[float, float, float, float]]] = {}
        self._next_sample = 0.0
        self._timing = {"physics_s": 0.0, "flush_s": 0.0, "robots_s": 0.0, "extras_s": 0.0,
                        "supervisor_s": 0.0, "barrier_s": 0.0}
        self._wall = 0.0
        self.extra: dict[str, Any] = {}  # scenario metrics, filled by scenario code
        # each robot's own pose estimate, for the record; a scenario may plug in a better one
        self.estimate_pose: Callable[[str], Any] = lambda rid: self.proxies[rid].odometry.pose

    # ------------------------------------------------------------------ building
    def open_session(self, name: str) -> CountingSession:
        """One more Zenoh peer on this run's mesh (e.g. a base station), counted by the barrier.

        Call before :meth:`start`.
        """
        if self._started:
            raise RuntimeError("open extra sessions before the run starts")
        if name in self.sessions:
            raise ValueError(f"a session named {name!r} already exists in this run")
        assert self._mesh is not None
        cfg = MeshConfig(mode="peer", listen=(loopback_endpoint(free_port()),), connect=self._mesh.endpoints,
                         multicast_scouting=False, scouting_delay_s=0.0,
                         tls=None if self.pki is None else self._tls(name))
        inner = open_session(cfg)
        self._extra_inner.append(inner)
        s = self.barrier.session(inner, name)
        self.sessions[name] = s
        return s

    def _tls(self, name: str) -> Any:
        """The TLS settings of session ``name``: its own identity if the PKI has one, else an operator's
        ("tool" and extra sessions such as a base station act for the operator)."""
        known = {i.id for i in self.pki.identities}
        ident = name if name in known else next(i.id for i in self.pki.identities if i.role == "operator")
        return self.pki.tls(ident, harness=True)

    def add_participant(self, obj: Participant, name: str | None = None) -> None:
        """Step ``obj`` every tick, after the robots (in the order added).  Before :meth:`start`."""
        if self._started:
            raise RuntimeError("add participants before the run starts")
        if not callable(getattr(obj, "step", None)):
            raise ValueError(f"a participant needs a step() method; {type(obj).__name__} has none")
        self._extras.append((name or type(obj).__name__, obj))

    # ------------------------------------------------------------------ running
    @property
    def now(self) -> float:
        """Mission seconds since the start."""
        return self.clock.now()

    @property
    def complete(self) -> bool:
        return self.recorder.complete

    def alive(self, rid: str) -> bool:
        return rid not in self._dead

    def start(self) -> None:
        if self._started:
            return
        self._started = True
        self._sync_declarations()  # the recorder's and extra sessions' subscriptions, before anyone publishes
        for p in self.proxies.values():
            p.start()
        if self.supervisor is not None:
            self.supervisor.start()
        for _, obj in self._extras:
            start = getattr(obj, "start", None)
            if callable(start):
                start()
        self._sync_declarations()
        self.barrier.wait()
        self.barrier.flush()
        mode = Mode.CENTRALIZED if self.mode == "centralized" else Mode.DECENTRALIZED
        spec = self.control.start(self.mission, mode)
        self.recorder.started_at = spec.started_at
        self._sample()
        self.barrier.wait()

    def _sync_declarations(self) -> None:
        """Wait until every session has seen every other's declarations made so far.

        Declarations travel in order on each link, so once each session sees a
        fresh liveliness token of every other, the subscriptions declared
        before it are known everywhere and the barrier's counts hold.
        """
        run = f"sync{secrets.token_hex(4)}"
        inner = {n: s.inner for n, s in self.sessions.items()}
        keys = {n: harness_key(run, n) for n in inner}
        toks = [s.declare_token(keys[n]) for n, s in inner.items()]
        try:
            for s in inner.values():
                s.wait_alive(harness_key(run, "*"), keys.values(), timeout=30.0)
        finally:
            for t in toks:
                t.close()

    def run(
        self,
        *,
        until: Callable[[SimRun], bool] | None = None,
        max_time: float | None = None,
        on_progress: Callable[[SimRun], None] | None = None,
        progress_every: float = 5.0,
    ) -> RunResult:
        """Tick until ``until(run)`` (default: the mission is complete) or ``max_time`` mission seconds."""
        self.start()
        limit = float(self.mission.budget_s if max_time is None else max_time)
        done = until or (lambda r: r.complete)
        next_progress = self.now
        t0 = time.perf_counter()
        while self.now < limit - 1e-9 and not done(self):
            self.step()
            if on_progress is not None and self.now >= next_progress - 1e-9:
                next_progress = self.now + progress_every
                on_progress(self)
        self._wall += time.perf_counter() - t0
        return self.result()

    def step(self) -> None:
        """One tick of simulated time (see the module docstring)."""
        tm = self._timing
        t = time.perf_counter()
        self.world.step(self.tick)
        self.clock.set((self._ticks + 1) * self.tick)  # no drift from summing floats
        t1 = time.perf_counter()
        self.barrier.flush()
        self._apply_faults()  # after the flush: what a fault sends arrives next tick, always
        t2 = time.perf_counter()
        for rid, p in self.proxies.items():
            if rid not in self._dead:
                p.step()
        t3 = time.perf_counter()
        for _, obj in self._extras:
            obj.step()
        t4 = time.perf_counter()
        if self.supervisor is not None and SUPERVISOR_ID not in self._dead:
            self.supervisor.step()
        t5 = time.perf_counter()
        self.barrier.wait()
        t6 = time.perf_counter()
        tm["physics_s"] += t1 - t
        tm["flush_s"] += t2 - t1
        tm["robots_s"] += t3 - t2
        tm["extras_s"] += t4 - t3
        tm["supervisor_s"] += t5 - t4
        tm["barrier_s"] += t6 - t5
        self._ticks += 1
        if self.now >= self._next_sample - 1e-9:
            self._sample()

    def _sample(self) -> None:
        t = round(self.now, 6)
        self._next_sample = self.now + self.sample_s
        for rid in self.hals:
            p = self.world.truth_pose(rid)
            self._traj.setdefault(rid, []).append((t, p.x, p.y, p.theta))
            o = self.estimate_pose(rid)
            self._est.setdefault(rid, []).append((t, o.x, o.y, o.theta))
        for i, _d in enumerate(self.world.dummies):
            p = self.world.truth_dummy_pose(i)
            self._traj.setdefault(f"dummy{i}" if i else "dummy", []).append((t, p.x, p.y, p.theta))

    # ------------------------------------------------------------------ faults
    def _apply_faults(self) -> None:
        while self._pending_faults and self._pending_faults[0].t <= self.now + 1e-9:
            f = self._pending_faults.pop(0)
            self.inject(f)

    def inject(self, f: Fault) -> None:
        """Apply a fault now (also used by the schedule)."""
        log.info("t=%.1f s: fault %s", self.now, f.describe())
        self._applied.append({"t": round(self.now, 6), "robot": f.robot, "action": f.kind.value,
                              "device": f.device, "via": f.via})
        if f.kind is FaultKind.KILL:
            self.kill(f.robot)
        elif f.via == "hal":
            getattr(self.hals[f.robot], f.kind.value)(f.device)
        else:
            self.control.command(Command(f.robot, _CMD[f.kind], args=(("device", f.device),)))

    def kill(self, who: str) -> None:
        """Crash a proxy (or the supervisor): its session closes abruptly, nothing is said."""
        if who in self._dead:
            return
        self._dead.add(who)
        self.sessions[who].kill()

    # ------------------------------------------------------------------ results
    def result(self) -> RunResult:
        rec = self.recorder
        return RunResult(
            mission=self.mission.id,
            mode=self.mode,
            seed=self.seed,
            tick=self.tick,
            complete=rec.complete,
            completed_at=rec.completed_at,
            sim_time=self.now,
            wall_s=self._wall,
            ticks=self._ticks,
            claims=tuple(rec.claims),
            rounds=tuple(rec.rounds),
            events=tuple(rec.events),
            team=tuple(rec.team),
            faults=tuple(self._applied),
            utilities=tuple(rec.utilities),
            trajectories={k: tuple(v) for k, v in self._traj.items()},
            estimates={k: tuple(v) for k, v in self._est.items()},
            barrier=self.barrier.stats.as_dict(),
            timing={k: round(v, 4) for k, v in self._timing.items()},
            extra=dict(self.extra),
        )

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for rid, p in self.proxies.items():
            if rid not in self._dead:
                try:
                    p.stop()
                except Exception:  # closing must go on for the others
                    log.exception("stopping proxy %s", rid)
        if self.supervisor is not None:
            self.supervisor.stop()
        for _, obj in self._extras:
            close = getattr(obj, "close", None)
            if callable(close):
                close()
        for s in self._extra_inner:
            s.close()
        if self._mesh is not None:
            self._mesh.close()
            self._mesh = None

    def __enter__(self) -> SimRun:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
