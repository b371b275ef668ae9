"""How a proxy carries out a sub-task through its HAL: behaviours, their context, odometry.

A **behaviour** is a factory: ``factory(ctx) -> step``.  The proxy calls it
when a sub-task starts on this robot, with the robot's
:class:`BehaviourContext`, and then calls ``step(now)`` on the mission clock
(``now``: mission seconds since the mission began) until the returned
:class:`Step` says done or failed; a behaviour that needs to clean up (stop
the wheels, open a gripper) registers it with ``ctx.on_stop``.  A behaviour
sees the robot only through its context: the HAL (encoder ticks, ranges,
frames), never the simulator's ground truth.

Everything a behaviour keeps lives in its context, never in module state:
``ctx.notes`` for this sub-task, ``ctx.memory`` for what the robot's
behaviours keep across its sub-tasks of one mission (a pose estimator, a
map), ``ctx.team`` for what teammates said (typed messages heard on
``robot/*/team`` and the claims of the mission), ``ctx.outbox`` to say
something (a :class:`~ubswarm_mesh.wire.messages.Sighting`, a
:class:`~ubswarm_mesh.wire.messages.Sync`), ``ctx.rng`` for chance (seeded:
a run repeats).

Missions choose a behaviour per sub-task with ``behaviour = "<name>"`` in
its ``[[subtask]]`` (its parameters in ``[subtask.params]``, read with
``ctx.subtask.param``), or with ``[scenario] behaviours = { <sid> = "<name>" }``.
A factory may carry a ``check(subtask)`` attribute that raises
:class:`BehaviourError` on bad parameters: the loader calls it, so a mission
file with bad parameters fails when it is read, not on a robot.  A name is looked up in this process's table
(:func:`register`, which holds ``generic``), then in the entry-point group
``ubswarm.behaviours`` (add your own in your package's ``pyproject.toml``);
``"package.module:function"`` names a factory directly.  ``generic``
navigates to the sub-task's location by wheel odometry, then works for
``duration_s`` using the devices the sub-task requires; a device that fails
raises the failure to the proxy, which hands the sub-task over.
"""

from __future__ import annotations

import importlib
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from ..clock import Clock
from ..errors import BehaviourError, DeviceFailed, HalError
from ..hal.base import WHEELS, Hal
from ..kb.model import DeviceClass, Mission, Pose, Robot, SubTask, WorkType
from ..wire.messages import Claim, RobotState

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

__all__ = [
    "ENTRY_POINT_GROUP",
    "Odometry",
    "Step",
    "StepFn",
    "BehaviourFactory",
    "TeamLog",
    "RobotMemory",
    "BehaviourContext",
    "behaviour_rng",
    "drive_towards",
    "generic",
    "register",
    "factory_named",
    "name_for",
    "factory_for",
]

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "ubswarm.behaviours"

_SENSING = (
    DeviceClass.ULTRASONIC,
    DeviceClass.SONAR,
    DeviceClass.INFRARED,
    DeviceClass.CAMERA,
    DeviceClass.ENCODER,
)

# sensors a behaviour switches on for its sub-task and off after it
_POWERED = frozenset({DeviceClass.ULTRASONIC, DeviceClass.SONAR, DeviceClass.INFRARED, DeviceClass.CAMERA})


class Odometry:
    """Dead reckoning from cumulative encoder ticks (differential drive)."""

    def __init__(self, start: Pose, ticks_per_rev: float, wheel_radius_m: float, wheel_base_m: float) -> None:
        self.x, self.y, self.theta = start.x, start.y, start.theta
        self._m_per_tick = 2 * math.pi * wheel_radius_m / ticks_per_rev
        self._base = wheel_base_m
        self._last: tuple[int, int] | None = None
        self.travelled = 0.0

    def update(self, ticks: tuple[int, int]) -> tuple[float, float]:
        """Fold in a new encoder reading; returns (distance, turn) since the last one."""
        if self._last is None:
            self._last = ticks
            return 0.0, 0.0
        dl = (ticks[0] - self._last[0]) * self._m_per_tick
        dr = (ticks[1] - self._last[1]) * self._m_per_tick
        self._last = ticks
        d, dth = (dl + dr) / 2, (dr - dl) / self._base
        mid = self.theta + dth / 2
        self.x += d * math.cos(mid)
        self.y += d * math.sin(mid)
        self.theta = (self.theta + dth + math.pi) % (2 * math.pi) - math.pi
        self.travelled += abs(d)
        return d, dth

    @property
    def pose(self) -> Pose:
        return Pose(self.x, self.y, self.theta)


@dataclass(frozen=True, slots=True)
class Step:
    progress: float  # 0..1
    state: RobotState
    done: bool = False
    failed: str | None = None  # name of a device that failed
    stuck: bool = False  # commanded motion, no progress: call for help


StepFn = Callable[[float], Step]


class TeamLog:
    """What a robot heard from its team during one mission, in the order it arrived.

    The proxy appends, as they are delivered, the typed team messages
    (``Sighting``, ``Sync``) of the mission and its claims; a behaviour folds
    them into its own view with :meth:`since`.  At most ``cap`` entries are
    kept (the oldest go first); :meth:`since` skips what is gone.  A claim is
    kept without its round's bids (the coordinator checks those; a behaviour
    needs the holders), and one equal to the last kept of its sub-task (a
    republication, every few seconds from every holder) is not kept again:
    with 50 robots' bids each claim was kilobytes, and the log grew a gateway
    by 0.2 MiB a second.
    """

    def __init__(self, cap: int = 100_000) -> None:
        self._items: list[Any] = []
        self._first = 0  # absolute index of _items[0]
        self._cap = cap
        self._lock = threading.Lock()
        self._last: dict[tuple[str, str], Claim] = {}  # sub-task -> the last claim kept

    def append(self, body: Any) -> None:
        with self._lock:
            if isinstance(body, Claim):
                if body.bids:
                    body = replace(body, bids=())
                k = (body.mission, body.subtask)
                if self._last.get(k) == body:
                    return
                if len(self._last) >= self._cap:  # claims arrive before they are checked: sub-task ids are any writer's
                    self._last.clear()
                self._last[k] = body
            self._items.append(body)
            if len(self._items) > self._cap:
                drop = len(self._items) - self._cap
                del self._items[:drop]
                self._first += drop

    def since(self, n: int) -> tuple[list[Any], int]:
        """The entries from absolute index ``n`` on, and the index to ask from next."""
        with self._lock:
            start = max(0, n - self._first)
            return self._items[start:], self._first + len(self._items)

    def __len__(self) -> int:
        return self._first + len(self._items)


def behaviour_rng(seed: int, rid: str) -> np.random.Generator:
    """A robot's random stream for one run: the run's seed and the robot's id decide it."""
    import numpy as np

    return np.random.default_rng([int(seed), sum(ord(c) for c in rid), 7])


@dataclass(slots=True)
class RobotMemory:
    """One robot's memory of one mission, shared by the behaviours of its sub-tasks."""

    source: Any  # a numpy Generator, or a no-argument callable making it on first use (numpy stays unloaded)
    team: TeamLog = field(default_factory=TeamLog)
    store: dict[str, Any] = field(default_factory=dict)

    @property
    def rng(self) -> np.random.Generator:
        if callable(self.source):
            self.source = self.source()
        return self.source  # type: ignore[no-any-return]


@dataclass(slots=True)
class BehaviourContext:
    """Everything a behaviour may use, for one sub-task on one robot (see the module docstring)."""

    robot: Robot
    hal: Hal
    clock: Clock
    mission: Mission
    subtask: SubTask
    odometry: Odometry  # the proxy's wheel odometry (its status pose), shared by the robot's jobs
    outbox: Any  # mesh.outbox.Outbox: the robot's one publishing path
    memory: RobotMemory
    holders: tuple[str, ...]  # who holds this sub-task now (updated by the proxy every step)
    started: float  # mission-clock time the behaviour started
    notes: dict[str, Any] = field(default_factory=dict)  # scratch space for this sub-task
    _stops: list[Callable[[], None]] = field(default_factory=list)

    @property
    def rid(self) -> str:
        return self.robot.id

    @property
    def rng(self) -> np.random.Generator:
        return self.memory.rng

    @property
    def team(self) -> TeamLog:
        return self.memory.team

    @property
    def store(self) -> dict[str, Any]:
        """What the robot's behaviours keep across its sub-tasks of this mission."""
        return self.memory.store

    def on_stop(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` when this sub-task ends here (done, failed, handed over, the mission stopped)."""
        self._stops.append(fn)

    def stop(self) -> None:
        """Run the stop hooks once (the proxy calls this)."""
        todo, self._stops = self._stops, []
        for fn in todo:
            fn()

    def read_ticks(self) -> tuple[int, int] | None:
        """Fold the wheel encoders into the odometry and return them: one device read as
        (left, right), or two devices named ``*left*`` / ``*right*`` read as one count each."""
        encs = [d for d in self.robot.devices if d.kind == DeviceClass.ENCODER]
        if not encs:
            return None
        if len(encs) == 1:
            left, right = self.hal.read(encs[0].name)
        else:
            by_side = {("left" if "left" in d.name.lower() else "right"): d.name for d in encs}
            left, right = self.hal.read(by_side["left"]), self.hal.read(by_side["right"])
        ticks = (int(left), int(right))
        self.odometry.update(ticks)
        return ticks


BehaviourFactory = Callable[[BehaviourContext], StepFn]


def drive_towards(ctx: BehaviourContext, goal: tuple[float, float], now: float, *, tol: float = 0.1) -> float:
    """One control step of go-to-goal on the odometry estimate; returns remaining distance.

    The turn rate is capped so that one control period never turns past the
    goal's bearing: at a high ``--speed`` a period is seconds of mission time,
    and a plain proportional turn would overshoot and spin.
    """
    o = ctx.odometry
    dx, dy = goal[0] - o.x, goal[1] - o.y
    dist = math.hypot(dx, dy)
    last = ctx.notes.get("drive_t")
    dt = max(1e-3, now - last) if isinstance(last, float) else 0.1
    ctx.notes["drive_t"] = now
    if dist <= tol:
        ctx.hal.write(WHEELS, (0.0, 0.0))
        ctx.notes["forward"] = False
        return dist
    err = (math.atan2(dy, dx) - o.theta + math.pi) % (2 * math.pi) - math.pi
    omega = math.copysign(min(2.0 * abs(err), 0.8 * abs(err) / dt), err)
    v = min(ctx.robot.speed_mps, 0.8 * dist / max(dt, 1.0)) * max(0.0, math.cos(err))
    ctx.hal.write(WHEELS, (v, omega))
    ctx.notes["forward"] = v > 0.02  # driving forward, not turning in place
    return dist


class _Generic:
    """Navigate to the location (if any), then work for ``duration_s``."""

    def __init__(self, ctx: BehaviourContext) -> None:
        self.ctx = ctx
        self._arrived: float | None = None
        self._d0: float | None = None
        self._last_check: tuple[float, float] | None = None  # (time, travelled)

    def step(self, now: float) -> Step:
        ctx = self.ctx
        st = ctx.subtask
        try:
            ctx.read_ticks()
            if self._arrived is None:
                if st.location is None:
                    self._arrived = now
                else:
                    dist = drive_towards(ctx, st.location, now)
                    if self._d0 is None:
                        self._d0 = max(dist, 1e-6)
                    if dist <= 0.1:
                        self._arrived = now
                    else:
                        stuck = self._stuck(now)
                        nav_only = st.work == frozenset({WorkType.NAVIGATION})
                        frac = max(0.0, 1.0 - dist / self._d0) if nav_only else 0.0
                        return Step(frac * (0.99 if nav_only else 0.0), RobotState.NAVIGATING, stuck=stuck)
            self._use_devices()
        except DeviceFailed as exc:  # the proxy ends the job, and its stop hook stops the wheels
            return Step(0.0, RobotState.FAILED, failed=exc.device or "?")
        if st.work == frozenset({WorkType.NAVIGATION}) and st.location is not None:
            return Step(1.0, RobotState.IDLE, done=True)
        elapsed = now - self._arrived
        frac = min(1.0, elapsed / st.duration_s) if st.duration_s > 0 else 1.0
        if frac >= 1.0:
            return Step(1.0, RobotState.IDLE, done=True)
        return Step(frac, RobotState.WORKING)

    def _stuck(self, now: float) -> bool:
        # no encoder progress over 5 s of mission time while driving forward
        # (turning in place moves no distance and is not being stuck)
        ctx = self.ctx
        if not ctx.notes.get("forward"):
            self._last_check = None
            return False
        if self._last_check is None or now - self._last_check[0] >= 5.0:
            prev = self._last_check
            self._last_check = (now, ctx.odometry.travelled)
            return prev is not None and ctx.odometry.travelled - prev[1] < 0.02
        return False

    def _use_devices(self) -> None:
        ctx = self.ctx
        if not ctx.notes.get("powered"):
            on = {d.name: True for d in ctx.robot.devices if d.kind in ctx.subtask.requires and d.kind in _POWERED}
            if on:
                ctx.hal.set_attributes("power", **on)
            ctx.notes["powered"] = True
        for dev in ctx.robot.devices:
            if dev.kind not in ctx.subtask.requires:
                continue
            if dev.kind in _SENSING:
                ctx.hal.read(dev.name)
            elif dev.kind in (DeviceClass.ARM, DeviceClass.GRIPPER):
                if not ctx.notes.get(f"closed:{dev.name}"):
                    ctx.hal.write(dev.name, "close")
                    ctx.notes[f"closed:{dev.name}"] = True
                ctx.hal.read(dev.name)

    def stop(self) -> None:
        ctx = self.ctx
        try:
            ctx.hal.write(WHEELS, (0.0, 0.0))
            # the sensors this sub-task used stop drawing current (switched on again at first use)
            used = {d.name: False for d in ctx.robot.devices if d.kind in ctx.subtask.requires and d.kind in _POWERED}
            if used:
                ctx.hal.set_attributes("power", **used)
        except HalError as exc:  # the board may be gone; the proxy reports it
            log.debug("stop: %s", exc)


def generic(ctx: BehaviourContext) -> StepFn:
    """The ``generic`` behaviour: go to the sub-task's location, then work for its duration."""
    b = _Generic(ctx)
    ctx.on_stop(b.stop)
    return b.step


_REGISTRY: dict[str, BehaviourFactory] = {"generic": generic}
_LOADED: dict[str, BehaviourFactory] = {}  # entry points and "module:function" names, once loaded


def register(name: str, factory: BehaviourFactory) -> None:
    """Make ``factory`` available to missions of this process under ``name``."""
    if not callable(factory):
        raise BehaviourError(f"behaviour {name!r}: the factory must be callable, got {factory!r}")
    _REGISTRY[name] = factory


def _known() -> list[str]:
    from importlib.metadata import entry_points

    return sorted({*_REGISTRY, *(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))})


def factory_named(name: str) -> BehaviourFactory:
    """The factory a behaviour name stands for (the table, the entry points, ``module:function``)."""
    found = _REGISTRY.get(name) or _LOADED.get(name)
    if found is not None:
        return found
    from importlib.metadata import entry_points

    eps = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    try:
        if name in eps:
            obj = eps[name].load()
        elif ":" in name:
            mod, _, attr = name.partition(":")
            obj = importlib.import_module(mod)
            for part in attr.split("."):
                obj = getattr(obj, part)
        else:
            raise BehaviourError(
                f"unknown behaviour {name!r}; known: {', '.join(_known())} (install a package that declares it "
                f"in the entry-point group {ENTRY_POINT_GROUP!r}, e.g. pip install examples/patrol, "
                f"or name a factory as 'package.module:function')"
            )
    except (ImportError, AttributeError) as exc:
        raise BehaviourError(f"behaviour {name!r} cannot be loaded ({exc}); is its package installed?") from exc
    if not callable(obj):
        raise BehaviourError(f"behaviour {name!r} is {obj!r}, not a factory (a callable taking the context)")
    _LOADED[name] = obj
    return obj  # type: ignore[no-any-return]


def name_for(mission: Mission, subtask: SubTask) -> str:
    """The behaviour name a mission gives a sub-task: its ``behaviour``, else ``[scenario] behaviours``, else ``generic``."""
    if subtask.behaviour:
        return subtask.behaviour
    chosen = mission.param("behaviours") or {}
    if isinstance(chosen, dict):
        return str(chosen.get(subtask.id, "generic"))
    if isinstance(chosen, tuple):  # stored as sorted pairs
        return str(dict(chosen).get(subtask.id, "generic"))  # type: ignore[arg-type]
    return "generic"


def factory_for(mission: Mission, subtask: SubTask) -> BehaviourFactory:
    """The factory of the behaviour the mission names for ``subtask``."""
    name = name_for(mission, subtask)
    try:
        return factory_named(name)
    except BehaviourError as exc:
        raise BehaviourError(f"mission {mission.id}: sub-task {subtask.id}: {exc}") from None
