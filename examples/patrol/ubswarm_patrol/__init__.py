"""A patrol behaviour for ubswarm-mesh: visit waypoints in turn, stopping short of obstacles.

The mission names it per sub-task (``behaviour = "patrol"``, the entry point
this package declares in ``ubswarm.behaviours``) and gives its parameters in
``[subtask.params]``:

``waypoints``  ``[[x, y], ...]`` metres, visited in order (required)
``stop_m``     stop this far from what the front range sensor sees (0.3)
``wait_s``     mission seconds to wait at an obstacle before giving its waypoint up (3)
``tol_m``      a waypoint is reached within this distance (0.1)

The robot steers by its wheel odometry and sees the world only through its
front range sensor, both read through the HAL.  It never drives more than
half the free range beyond ``stop_m`` in one step, halts once the range ahead
reads ``stop_m + 0.05`` or less, and stays put until the way is clear by
0.25 m more (the obstacle moved) or ``wait_s`` is over.  A robot that takes the patrol over (its
holder crashed) walks the whole round again from where it stands.
"""

from __future__ import annotations

import logging
import math

from ubswarm_mesh.errors import BehaviourError, DeviceFailed, HalError
from ubswarm_mesh.hal.base import WHEELS
from ubswarm_mesh.kb.model import DeviceClass, SubTask
from ubswarm_mesh.mesh.behaviours import BehaviourContext, Step, StepFn
from ubswarm_mesh.wire.messages import RobotState

__all__ = ["patrol", "waypoints_of", "check"]

log = logging.getLogger(__name__)

_RANGERS = (DeviceClass.ULTRASONIC, DeviceClass.SONAR, DeviceClass.INFRARED)
_MARGIN_M = 0.05  # slack above stop_m: noise must not keep the robot creeping
_CLEAR_M = 0.25  # a stopped robot drives on once the way ahead is this much clearer than stop_m
_AHEAD_RAD = 0.35  # the goal lies "ahead" (where the ranger looks) within this bearing


def waypoints_of(st: SubTask) -> list[tuple[float, float]]:
    """The sub-task's ``waypoints`` parameter as (x, y) pairs; BehaviourError if malformed."""
    raw = st.param("waypoints")
    if not isinstance(raw, tuple | list) or not raw:
        raise BehaviourError("patrol needs waypoints; add waypoints = [[x, y], ...] to [subtask.params]")
    out = []
    for p in raw:
        if (not isinstance(p, tuple | list) or len(p) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in p)):
            raise BehaviourError(f"waypoint {p!r} is not [x, y] in metres; write waypoints = [[x, y], ...]")
        out.append((float(p[0]), float(p[1])))
    return out


def _number(st: SubTask, name: str, default: float) -> float:
    v = st.param(name, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
        raise BehaviourError(f"{name} = {v!r} must be a number > 0")
    return float(v)


_KNOWN = {"waypoints", "stop_m", "wait_s", "tol_m"}


def check(st: SubTask) -> None:
    """What the loader calls when a mission file names ``patrol``: bad parameters fail at load."""
    for key, _ in st.params:
        if key not in _KNOWN:
            raise BehaviourError(f"patrol has no parameter {key!r}; use {', '.join(sorted(_KNOWN))}")
    waypoints_of(st)
    for name in ("stop_m", "wait_s", "tol_m"):
        _number(st, name, 1.0)


class _Patrol:
    def __init__(self, ctx: BehaviourContext) -> None:
        self.ctx = ctx
        st = ctx.subtask
        self.points = waypoints_of(st)
        self.stop_m = _number(st, "stop_m", 0.3)
        self.wait_s = _number(st, "wait_s", 3.0)
        self.tol_m = _number(st, "tol_m", 0.1)
        rangers = [d for d in ctx.robot.devices if d.kind in _RANGERS]
        if not rangers:
            raise BehaviourError(f"patrol: robot {ctx.rid} has no range sensor; require one in the sub-task")
        front = [d for d in rangers if "front" in d.name.lower()]
        self.ranger = (front or rangers)[0].name
        self.next = 0
        self.blocked_since: float | None = None
        self.last_t: float | None = None
        self.last_range = math.inf
        self.reached: list[int] = []  # waypoint indices, in ctx.notes for whoever looks
        self.given_up: list[int] = []
        ctx.notes.update(reached=self.reached, given_up=self.given_up)
        ctx.hal.set_attributes("power", **{self.ranger: True})

    def _free_ahead(self) -> float:
        r = float(self.ctx.hal.read(self.ranger))
        if r > 0.0:
            self.last_range = r
        return self.last_range  # 0.0 is the URM's known bad reading, not a wall at 0 m: keep the last one

    def step(self, now: float) -> Step:
        ctx = self.ctx
        dt = 0.1 if self.last_t is None else max(1e-3, now - self.last_t)
        self.last_t = now
        try:
            ctx.read_ticks()
            if self.next >= len(self.points):
                ctx.hal.write(WHEELS, (0.0, 0.0))
                return Step(1.0, RobotState.IDLE, done=True)
            gx, gy = self.points[self.next]
            o = ctx.odometry
            dist = math.hypot(gx - o.x, gy - o.y)
            if dist <= self.tol_m:
                self._advance(now, reached=True)
                return self.step(now)
            free = self._free_ahead()
            err = (math.atan2(gy - o.y, gx - o.x) - o.theta + math.pi) % (2 * math.pi) - math.pi
            held = self.blocked_since is not None and free <= self.stop_m + _CLEAR_M  # noise never lets it creep
            if held or (free <= self.stop_m + _MARGIN_M and abs(err) < _AHEAD_RAD):
                ctx.hal.write(WHEELS, (0.0, 0.0))  # something stands between us and the waypoint
                if self.blocked_since is None:
                    self.blocked_since = now
                    log.info("patrol: %s stopped %.2f m short of an obstacle on the way to waypoint %d",
                             ctx.rid, free, self.next)
                elif now - self.blocked_since >= self.wait_s:
                    self._advance(now, reached=False)
                return self._progress()
            self.blocked_since = None
            omega = math.copysign(min(2.0 * abs(err), 0.8 * abs(err) / dt), err)
            v = min(ctx.robot.speed_mps, 0.8 * dist / max(dt, 1.0)) * max(0.0, math.cos(err))
            v = min(v, 0.5 * max(0.0, free - self.stop_m) / dt)  # never past the stop distance in one step
            ctx.hal.write(WHEELS, (v, omega))
        except DeviceFailed as exc:
            ctx.hal.write(WHEELS, (0.0, 0.0))
            return Step(0.0, RobotState.FAILED, failed=exc.device or self.ranger)
        return self._progress()

    def _progress(self) -> Step:
        return Step(0.99 * self.next / len(self.points), RobotState.NAVIGATING)

    def _advance(self, now: float, *, reached: bool) -> None:
        (self.reached if reached else self.given_up).append(self.next)
        log.info("patrol: %s %s waypoint %d of %d at t=%.1f", self.ctx.rid,
                 "reached" if reached else "gave up", self.next, len(self.points), now)
        self.next += 1
        self.blocked_since = None

    def stop(self) -> None:
        try:
            self.ctx.hal.write(WHEELS, (0.0, 0.0))
            self.ctx.hal.set_attributes("power", **{self.ranger: False})
        except HalError as exc:  # the board may be gone; the proxy reports it
            log.debug("patrol stop: %s", exc)


def patrol(ctx: BehaviourContext) -> StepFn:
    """The ``patrol`` behaviour: visit ``waypoints`` in order, stopping short of obstacles."""
    p = _Patrol(ctx)
    ctx.on_stop(p.stop)
    return p.step


patrol.check = check  # type: ignore[attr-defined]
