"""The rescue behaviours: search, detect, grip and pull, each a behaviour factory.

Sub-tasks of ``sim/scenarios/rescue.toml`` and the behaviours that carry
them out (entry points ``rescue.search``, ``rescue.detect``, ``rescue.grip`` and
``rescue.pull`` of the group ``ubswarm.behaviours``;
:func:`~.scenario.with_behaviours` names them in a mission):

* **navigate** (``rescue.search``): a seeded random walk that turns away
  from what the front range sensor sees and from the arena's edges (by the
  robot's own pose estimate), the camera on; stripe sightings are shared.
* **detect**: frames through the HAL at 2 Hz, the stripe found by
  :func:`ubswarm_sim.estimation.vision.detect_stripe`, turned into a world point with the
  robot's *own* pose estimate (wheel odometry corrected by its known slip
  factor), never the simulator's truth.  Each sighting goes on the mesh as a
  typed ``Sighting`` (basis ``camera``); a robot that knows a sighting goes and
  looks from about a metre away.  Done after the sub-task's time with at
  least three own sightings; the final estimate is a ``Sighting`` of basis
  ``estimate``.
  A run of dark, uniform frames (a covered lens) is a failed camera: the
  step reports it and the proxy hands the sub-task over by auction.
* **grip**: go to a slot around the dummy's estimated position (slot 0: the end
  facing the goal; then the long sides, then behind), face it, sweep the front
  range sensor to find an end, creep in and write ``close`` to the gripper
  until it reads back that it holds.  A slot missed twice, or a staging point
  not reached in time (an obstacle, a teammate on it), gives way to the next
  slot no teammate holds (the syncs carry each puller's slot).  A robot whose
  wheels turn no encoder ticks is wedged: it backs off and turns (a detour round
  what the front ranger sees stops while it is still ahead, where the wheels
  would skid and the encoders count the skid); wedged where
  the body should be, it tries its jaws first (its odometry may have drifted).
  A robot with a camera keeps looking on its way: its own fresh sightings beat
  an older estimate.  Jaws that crept through where the body's middle is said to
  be refute the estimate, a teammate's grip report too, unless this robot gripped the body
  before (:func:`scan_for_body`):
  the robot turns once in place with its front ranger and takes the nearest echo
  the plan does not explain for the body (:func:`body_from_scan`), at most
  ``MAX_SCANS`` times an approach.  On the grip it publishes the body's position as measured
  by its own gripper (a ``Sighting`` of basis ``grip``).
* **pull**: grip (if not yet), publish a ``Sync`` ``gripped`` with its slot,
  wait for every co-holder's, then pull towards the goal: the end puller backs
  towards it, side pullers face it and tow, their bodies swinging away from the
  end (so no two lock into each other), each steering back to the line from
  the grip to the goal when the team has drifted off it.  Teammates parked on
  the way (each behaviour that ends says where it stands: a ``Sync``
  ``parked``) are passed round.  Progress is the distance the robot's gripper
  (where the body is held) travelled along the pull direction by its own
  estimate; a puller ``PULL_MARGIN_M`` beyond ``pull_m`` says so (a ``Sync``
  ``pulled``) and the first holder ends the pull once two pullers have (one
  pulling alone), or once it has and the body no longer moves: a single
  puller's estimate errs as its wheels skid and the team turns.  No progress
  for 5 s is ``Step(stuck=True)``: the proxy calls for
  help and the auction sends one more robot.  Stuck for longer, the last robot
  to grip lets go (a ``Sync`` ``released``) and grips again at a free slot.  Skid, stalls
  and crowding come from the physics, nothing is scripted.
* A detecting robot that has reported steps out of the way the body will be
  pulled before it declares ``detect`` done.

Each robot's behaviours share one :class:`~.team.RescueLink` (its view of the
team, kept in the robot's behaviour memory) and speak through the robot's
outbox.  Ground truth is read only by :func:`~.scenario.metrics`, for the report.
"""

from __future__ import annotations

import logging
import math
import statistics
from collections.abc import Mapping, Sequence, Set

import numpy as np

from ubswarm_mesh.errors import DeviceFailed, HalError
from ubswarm_mesh.hal.base import WHEELS
from ubswarm_mesh.mesh.behaviours import BehaviourContext, Step, StepFn
from ubswarm_mesh.wire.messages import RobotState, SightingBasis, SyncKind

from ...estimation.vision import detect_stripe, detection_world_point
from .team import OFF_PLAN_NEAR_M, RescueLink, gripper_name, link_in, link_of, scenario_pair

__all__ = [
    "search",
    "detect",
    "grip",
    "pull",
    "SearchBehaviour",
    "DetectBehaviour",
    "GripBehaviour",
    "PullBehaviour",
    "next_to_regrip",
    "pull_waits_for",
    "estimate_refuted",
    "scans_left",
    "scan_for_body",
    "body_from_scan",
]

log = logging.getLogger(__name__)

FRAME_PERIOD_S = 0.5  # the camera streams at 2 Hz
DARK_MEAN, DARK_STD, DARK_RUN = 25.0, 6.0, 4  # a covered lens: 4 dark uniform frames in a row
STUCK_WINDOW_S, STUCK_MIN_M = 5.0, 0.02
STALL_S, STALL_M, STALL_RAD = 1.5, 0.01, 0.05  # wheels driven this long, the encoders show less: wedged
STAGE_M = 0.6  # staging distance from the dummy's estimated centre
RING_M = 1.0  # robots circle the dummy at this distance to reach their slot
# Slots around the dummy, in degrees from the goal direction: slot 0 is the end facing the goal
# (its puller backs towards the goal); the others face the goal and tow forward, their bodies
# swinging away from the goal end, so no two pullers lock into each other.
SLOT_DEG = (0.0, 90.0, -90.0, 135.0, -135.0, 180.0)
SLOT_TRIES = 2  # missed grips at one slot before moving to a free one
PULL_MARGIN_M = 0.05  # pull this much beyond pull_m by the encoders: their error must not fall short
LOOKAHEAD_M = 0.6  # a pull drifted off its line steers back to it this far ahead
CORRIDOR_M = 0.6  # half-width of the dummy's way to the goal, which a robot done with its part leaves
CLEAR_S = 25.0  # at most this long to step out of it
# An estimate of the body the robot's own jaws crept through is wrong (the body would have stopped
# them): before anyone has gripped the body, the robot turns once in place with its front ranger and
# takes the nearest echo the plan does not explain for the body, at most MAX_SCANS times per approach.
MAX_SCANS = 2
SCAN_W = 0.8  # rad/s, the scan's turn
SCAN_NEAR_M = 1.0  # echoes further than this are not taken for the body
SCAN_OFF_PLAN_M = 0.3  # an echo this much nearer than the plan's wall saw something else
CLUSTER_M = 0.15  # echoes this near the nearest one are the same thing


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _caught_up(ctx: BehaviourContext) -> RescueLink | None:
    """The robot's link if a rescue behaviour made one, up to date (for ``stop``)."""
    link = link_in(ctx.store)
    if link is not None:
        link.catch_up()
    return link


# --------------------------------------------------------------------------- motion
def _drive(ctx: BehaviourContext, v: float, w: float) -> None:
    ctx.hal.write(WHEELS, (v, w))
    ctx.notes["cmd"] = (v, w)


class _Unstick:
    """Own-encoder stall watch: wheels driven for ``STALL_S`` while the odometry stays put means the
    robot is wedged (on an obstacle, the dummy, a teammate): back off, turn, then go on."""

    BACK_S, TURN_S = 1.5, 1.0

    def __init__(self) -> None:
        self.ref: tuple[float, float, float, float] | None = None  # (t, x, y, theta)
        self.until = -1.0
        self.count = 0

    def active(self, ctx: BehaviourContext, now: float) -> bool:
        """Drive the recovery while it lasts; True while it does."""
        if now >= self.until:
            return False
        turn = 1.2 if self.count % 2 else -1.2
        if now < self.until - self.TURN_S:
            _drive(ctx, -0.1, 0.3 * turn)
        else:
            _drive(ctx, 0.0, turn)
        return True

    def watch(self, ctx: BehaviourContext, link: RescueLink, now: float) -> bool:
        """After a motion command: True when a stall was found and the recovery begins."""
        v, w = ctx.notes.get("cmd", (0.0, 0.0))
        o = link.odo
        if (abs(v) < 0.03 and abs(w) < 0.3) or self.ref is None:
            self.ref = (now, o.x, o.y, o.theta)
            return False
        t0, x0, y0, th0 = self.ref
        if math.hypot(o.x - x0, o.y - y0) > STALL_M or abs(_wrap(o.theta - th0)) > STALL_RAD:
            self.ref = (now, o.x, o.y, o.theta)
            return False
        if now - t0 < STALL_S:
            return False
        self.count += 1
        self.ref = None
        self.until = now + self.BACK_S + self.TURN_S
        log.debug("%s: t=%.1f wedged at (%.2f, %.2f): backing off (%d)", link.rid, now, o.x, o.y, self.count)
        return True


def _goto(ctx: BehaviourContext, link: RescueLink, goal: tuple[float, float], tol: float = 0.08,
          speed: float | None = None) -> float:
    o = link.odo
    dx, dy = goal[0] - o.x, goal[1] - o.y
    dist = math.hypot(dx, dy)
    if dist <= tol:
        _drive(ctx, 0.0, 0.0)
        return dist
    err = _wrap(math.atan2(dy, dx) - o.theta)
    top = speed or ctx.robot.speed_mps
    v = min(top, 0.8 * dist) * max(0.0, math.cos(err)) ** 2
    _drive(ctx, v, max(-2.0, min(2.0, 2.5 * err)))
    return dist


def _turn_to(ctx: BehaviourContext, link: RescueLink, heading: float, tol: float = 0.06) -> bool:
    err = _wrap(heading - link.odo.theta)
    if abs(err) <= tol:
        _drive(ctx, 0.0, 0.0)
        return True
    _drive(ctx, 0.0, max(-1.5, min(1.5, 3.0 * err)) if abs(err) > 0.15 else math.copysign(0.4, err))
    return False


class _Wander:
    """A seeded random walk that avoids what the front ranger sees and the arena's edges."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.turn_until = -1.0
        self.turn_rate = 0.0
        self.next_change = -1.0
        self.curve = 0.0
        self.unstick = _Unstick()

    def step(self, ctx: BehaviourContext, link: RescueLink, now: float) -> None:
        if self.unstick.active(ctx, now):
            return
        self._step(ctx, link, now)
        self.unstick.watch(ctx, link, now)

    def _step(self, ctx: BehaviourContext, link: RescueLink, now: float) -> None:
        if now < self.turn_until:
            _drive(ctx, 0.0, self.turn_rate)
            return
        o = link.odo
        r = link.front_range()
        outward = False
        if link.arena is not None:
            ahead = (o.x + 0.5 * math.cos(o.theta), o.y + 0.5 * math.sin(o.theta))
            outward = not (0.3 < ahead[0] < link.arena[0] - 0.3 and 0.3 < ahead[1] < link.arena[1] - 0.3)
        if (r is not None and r < 0.4) or outward:
            if outward and link.arena is not None:
                to_centre = math.atan2(0.5 * link.arena[1] - o.y, 0.5 * link.arena[0] - o.x)
                sign = 1.0 if _wrap(to_centre - o.theta) >= 0 else -1.0
            else:
                sign = 1.0 if self.rng.random() < 0.5 else -1.0
            self.turn_rate = 1.5 * sign
            self.turn_until = now + float(self.rng.uniform(0.6, 1.6))
            _drive(ctx, 0.0, self.turn_rate)
            return
        if now >= self.next_change:
            self.curve = float(self.rng.uniform(-0.7, 0.7))
            self.next_change = now + float(self.rng.uniform(2.0, 5.0))
        _drive(ctx, 0.9 * ctx.robot.speed_mps, self.curve)


# --------------------------------------------------------------------------- behaviours
class _Base:
    """Shared plumbing: read the encoders, turn a failed device into ``Step(failed=...)``."""

    def __init__(self) -> None:
        self._t0: float | None = None

    def step(self, ctx: BehaviourContext, now: float) -> Step:
        link = link_of(ctx)
        if self._t0 is None:
            self._t0 = now
            link.sync(ctx.subtask.id, SyncKind.MOVING)
        try:
            link.read_ticks(ctx)
            return self._step(ctx, link, now)
        except DeviceFailed as exc:
            try:
                _drive(ctx, 0.0, 0.0)
            except HalError:
                pass
            return Step(0.0, RobotState.FAILED, failed=exc.device or "?")

    def _step(self, ctx: BehaviourContext, link: RescueLink, now: float) -> Step:
        raise NotImplementedError

    def stop(self, ctx: BehaviourContext) -> None:
        try:
            _drive(ctx, 0.0, 0.0)
        except HalError as exc:
            log.debug("%s: stop: %s", ctx.robot.id, exc)
        link = _caught_up(ctx)
        if link is not None and self._t0 is not None:  # standing still from now on: say where
            o = link.odo
            link.sync(ctx.subtask.id, SyncKind.PARKED, at=(o.x, o.y))


class _Looking(_Base):
    """A behaviour with the camera on: frames at 2 Hz, sightings shared, a covered lens detected."""

    def __init__(self) -> None:
        super().__init__()
        self._next_frame = -1.0
        self._dark = 0
        self._last_pub = -1e9
        self.wander: _Wander | None = None

    def _look(self, ctx: BehaviourContext, link: RescueLink, now: float) -> bool:
        """Process a frame when one is due; True when this frame saw the stripe."""
        if link.camera is None or link.cam_params is None or now < self._next_frame:
            return False
        self._next_frame = now + FRAME_PERIOD_S
        frame = ctx.hal.read(link.camera)
        if float(frame.mean()) < DARK_MEAN and float(frame.std()) < DARK_STD:
            self._dark += 1
            if self._dark >= DARK_RUN:
                raise DeviceFailed(
                    f"{ctx.robot.id}: camera {link.camera} streams dark uniform frames (covered lens?)",
                    op="read", device=link.camera,
                )
            return False
        self._dark = 0
        det = detect_stripe(frame, link.cam_params)
        if det is None or not det.found or det.partial:
            return False
        x, y = detection_world_point(det, link.odo.pose, link.cam_params)
        link.sightings.append((link.rid, x, y, False))  # own sightings count at once
        if now - self._last_pub >= 1.0:
            self._last_pub = now
            link.sight(ctx.subtask.id, x, y, SightingBasis.CAMERA, det.confidence)
        return True


class SearchBehaviour(_Looking):
    """navigate: wander with the camera on for the sub-task's time."""

    def _step(self, ctx: BehaviourContext, link: RescueLink, now: float) -> Step:
        assert self._t0 is not None
        if self.wander is None:
            self.wander = _Wander(link.rng)
        self._look(ctx, link, now)
        frac = min(1.0, (now - self._t0) / max(ctx.subtask.duration_s, 1e-6))
        if frac >= 1.0:
            _drive(ctx, 0.0, 0.0)
            return Step(1.0, RobotState.IDLE, done=True)
        self.wander.step(ctx, link, now)
        return Step(0.99 * frac, RobotState.NAVIGATING)


class DetectBehaviour(_Looking):
    """detect: find the stripe, look at it from about a metre, report the estimate."""

    VIEW_M = 0.9
    LOOK_S = 8.0
    LEG_S = 25.0  # a view point not reached in this time is blocked: try another

    def __init__(self) -> None:
        super().__init__()
        self.view_angle: float | None = None
        self.arrived: float | None = None
        self.n_own = 0
        self.last_seen = -1e9
        self.leg_t0 = 0.0
        self.unstick = _Unstick()
        self.result = (0.0, 0.0)
        self.cleared_from: float | None = None

    def _step(self, ctx: BehaviourContext, link: RescueLink, now: float) -> Step:
        assert self._t0 is not None
        if self.wander is None:
            self.wander = _Wander(link.rng)
        if self.cleared_from is not None:  # reported: out of the way the body will be pulled
            spot = _clear_point(link, self.result)
            if spot is None or now - self.cleared_from > CLEAR_S:
                _drive(ctx, 0.0, 0.0)
                return Step(1.0, RobotState.IDLE, done=True)
            if not self.unstick.active(ctx, now):
                _goto(ctx, link, spot, tol=0.1)
                self.unstick.watch(ctx, link, now)
            return Step(0.99, RobotState.NAVIGATING)
        self._look(ctx, link, now)
        own = link.own_sightings()
        elapsed = now - self._t0
        if elapsed >= ctx.subtask.duration_s and len(own) >= 3:
            _drive(ctx, 0.0, 0.0)
            x = statistics.median(p[0] for p in own)
            y = statistics.median(p[1] for p in own)
            link.sight(ctx.subtask.id, x, y, SightingBasis.ESTIMATE)
            link.sightings.append((link.rid, x, y, True))
            self.result, self.cleared_from = (x, y), now
            return Step(0.99, RobotState.NAVIGATING)
        if len(own) != self.n_own:
            self.n_own, self.last_seen = len(own), now
        est = link.estimate()
        if est is None:
            self.wander.step(ctx, link, now)
            state = RobotState.NAVIGATING
        else:
            o = link.odo
            if self.view_angle is None:
                self.view_angle, self.leg_t0 = math.atan2(o.y - est[1], o.x - est[0]), now
            if self.arrived is None and now - self.leg_t0 > self.LEG_S:
                self.view_angle, self.leg_t0 = self.view_angle + math.radians(70.0), now  # blocked: go round
            view = (est[0] + self.VIEW_M * math.cos(self.view_angle), est[1] + self.VIEW_M * math.sin(self.view_angle))
            if self.arrived is None and self.unstick.active(ctx, now):
                pass
            elif self.arrived is None and _goto(ctx, link, view, tol=0.1) <= 0.1:
                self.arrived = now
            elif self.arrived is None:
                self.unstick.watch(ctx, link, now)
            if self.arrived is None:
                state = RobotState.NAVIGATING
            else:
                _turn_to(ctx, link, math.atan2(est[1] - o.y, est[0] - o.x), tol=0.08)
                state = RobotState.WORKING
                if now - max(self.arrived, self.last_seen) > self.LOOK_S:
                    # nothing seen from here: look from another side of where it was reported
                    self.view_angle += math.radians(70.0)
                    self.arrived, self.leg_t0 = None, now
        frac = min(elapsed / max(ctx.subtask.duration_s, 1e-6), 1.0) * (0.5 + 0.5 * min(1.0, len(own) / 3))
        return Step(0.99 * frac, state)


def _clear_point(link: RescueLink, est: tuple[float, float]) -> tuple[float, float] | None:
    """A spot beside the dummy's way to the goal, or None if this robot already stands clear of it.

    The way runs from just behind the body (where its pullers stand) to the goal,
    ``CORRIDOR_M`` either side; the spot is off it on the robot's own side, far enough along
    not to sit on a side slot, inside the arena.
    """
    gx, gy = link.goal
    o = link.odo
    length = math.hypot(gx - est[0], gy - est[1]) or 1.0
    ux, uy = (gx - est[0]) / length, (gy - est[1]) / length
    nx, ny = -uy, ux
    px, py = o.x - est[0], o.y - est[1]
    along, across = px * ux + py * uy, px * nx + py * ny
    if along < -STAGE_M - 0.3 or along > length + 0.5 or abs(across) >= CORRIDOR_M:
        return None
    a = max(0.8, min(length, along))
    for side in ((1.0, -1.0) if across >= 0 else (-1.0, 1.0)):
        x = est[0] + a * ux + side * (CORRIDOR_M + 0.2) * nx
        y = est[1] + a * uy + side * (CORRIDOR_M + 0.2) * ny
        if link.arena is None or (0.25 < x < link.arena[0] - 0.25 and 0.25 < y < link.arena[1] - 0.25):
            return x, y
    return None


def _dummy_estimate(ctx: BehaviourContext, link: RescueLink) -> tuple[float, float]:
    """Where the dummy is believed to be: the mesh's estimate, else the sub-task's location."""
    est = link.estimate()
    if est is None:
        est = scenario_pair(link.mission, "dummy", ctx.subtask.location or link.mission.param("dummy"))
    return est


def estimate_refuted(closest_m: float, body_width_m: float) -> bool:
    """Did this robot's jaws reach where the body's middle is said to be (``closest_m``: the least
    distance of its gripper from the estimate in the creep) and close on nothing?  The body would
    have stopped them half its width short: the estimate is wrong, not the slot."""
    return closest_m < 0.5 * body_width_m


def scans_left(scans_done: int) -> bool:
    """May the approach scan for the body again?  At most ``MAX_SCANS`` scans: each is one turn in
    place, bounded in time, so the scans add a bounded time to an approach."""
    return scans_done < MAX_SCANS


def scan_for_body(closest_m: float, body_width_m: float, scans_done: int, gripped_before: bool) -> bool:
    """After a creep that closed on nothing: scan for the body?  When the jaws refuted the estimate
    (:func:`estimate_refuted`), scans are left (:func:`scans_left`), and this robot has not gripped
    the body before (``gripped_before``).  A helper coming to a body a teammate holds scans too:
    the estimate is then the gripper's report, made from its own odometry, which can be far off
    (seed 22 of the 400-run sweep: 0.86 m, and the helpers crept through nothing until the budget
    ran out), and the gripper echoes beside the body, near enough to find it from.  A puller that
    let go to grip elsewhere does not: it crept through the pullers' estimate, and scanning there
    took another puller for the body (seed 2 at 300 g)."""
    return not gripped_before and estimate_refuted(closest_m, body_width_m) and scans_left(scans_done)


def body_from_scan(echoes: Sequence[tuple[float, float, float, float, float]],
                   avoid: Sequence[tuple[float, float]], depth_m: float) -> tuple[float, float] | None:
    """Where the body is by a scan of the front ranger, or None.

    ``echoes``: ``(x, y, angle, range, plan_range)`` per reading (the beam from the robot's own
    pose estimate, what it read, what the plan says it should read).  The body is the nearest echo
    within ``SCAN_NEAR_M`` that reads ``SCAN_OFF_PLAN_M`` nearer than the plan and lies farther than
    ``OFF_PLAN_NEAR_M`` from every point of ``avoid`` (teammates standing where they said); its
    centre lies ``depth_m`` beyond the mean of the echoes within ``CLUSTER_M`` of that one."""
    pts = []
    for x, y, ang, r, plan_r in echoes:
        if not (0.0 < r <= SCAN_NEAR_M) or r > plan_r - SCAN_OFF_PLAN_M:
            continue
        ex, ey = x + r * math.cos(ang), y + r * math.sin(ang)
        if any(math.hypot(ex - px, ey - py) < OFF_PLAN_NEAR_M for px, py in avoid):
            continue
        pts.append((r, ex, ey, ang))
    if not pts:
        return None
    _, nx, ny, _ = min(pts)
    near = [(ex, ey, ang) for _, ex, ey, ang in pts if math.hypot(ex - nx, ey - ny) <= CLUSTER_M]
    mx, my = sum(p[0] for p in near) / len(near), sum(p[1] for p in near) / len(near)
    ang = math.atan2(sum(math.sin(p[2]) for p in near), sum(math.cos(p[2]) for p in near))
    return mx + depth_m * math.cos(ang), my + depth_m * math.sin(ang)


class _Approach:
    """Place around the dummy and grip it: goto a slot, face, sweep the ranger, creep, close.

    A robot that misses its slot ``SLOT_TRIES`` times (or cannot reach its staging point: an
    obstacle or a teammate in the way) moves on to the next slot no teammate has gripped at
    (the syncs say who holds where).  Wedged on the way, it backs off (:class:`_Unstick`).  A
    robot with a camera keeps looking while it approaches: its own fresh sightings beat an old
    estimate.  On the grip it publishes where the body is by its own gripper position.
    """

    SWEEP = math.radians(25.0)

    def __init__(self, slot: int) -> None:
        self.slot = slot
        self.phase = "goto"
        self.face = 0.0
        self.sweep: list[tuple[float, float]] = []
        self.sweep_to = 0.0
        self.creep_from: tuple[float, float] = (0.0, 0.0)
        self.next_try = 0.0
        self.creep_t0 = 0.0
        self.back_until = 0.0
        self.attempts = 0
        self.misses_here = 0
        self.avoid_until = -1.0
        self.avoid_turn = 0.0
        self.goto_deadline: float | None = None
        self.unstick = _Unstick()
        self.next_frame = -1.0
        self.placed = False
        self.ring_dir = 0.0
        self.closest = math.inf  # the creep's least distance of the jaws from the estimate
        self.scans = 0
        self.scan_echoes: list[tuple[float, float, float, float, float]] = []
        self.scan_turned = 0.0
        self.scan_last = 0.0
        self.scan_t0 = 0.0

    def target(self, ctx: BehaviourContext, link: RescueLink) -> tuple[tuple[float, float], float]:
        est = _dummy_estimate(ctx, link)
        gx, gy = link.goal
        to_goal = math.atan2(gy - est[1], gx - est[0])
        a = to_goal + math.radians(SLOT_DEG[self.slot % len(SLOT_DEG)])
        return est, a

    def _free_slot(self, link: RescueLink, start: int) -> int:
        taken = {s % len(SLOT_DEG) for r, s in link.slots.items() if r != link.rid}
        for k in range(len(SLOT_DEG)):
            cand = (start + k) % len(SLOT_DEG)
            if cand not in taken:
                return cand
        return start % len(SLOT_DEG)

    def _slot_facing(self, link: RescueLink, est: tuple[float, float]) -> int:
        """The slot whose approach heading is nearest this robot's heading (which drifts less than its position)."""
        gx, gy = link.goal
        rel = _wrap(link.odo.theta - math.pi - math.atan2(gy - est[1], gx - est[0]))
        return min(range(len(SLOT_DEG)), key=lambda i: abs(_wrap(rel - math.radians(SLOT_DEG[i]))))

    def _missed(self, link: RescueLink, now: float, why: str) -> None:
        self.attempts += 1
        self.misses_here += 1
        self.phase, self.back_until, self.goto_deadline = "back", now + 3.0, None
        if self.misses_here >= SLOT_TRIES:
            new = self._free_slot(link, self.slot + 1)
            log.debug("%s: t=%.1f slot %d missed %d times (%s): trying slot %d", link.rid, now, self.slot,
                      self.misses_here, why, new)
            self.slot, self.misses_here = new, 0

    def _glance(self, ctx: BehaviourContext, link: RescueLink, now: float) -> None:
        """A frame now and then if this robot has a working camera; never fails the approach."""
        if link.camera is None or link.cam_params is None or now < self.next_frame:
            return
        self.next_frame = now + FRAME_PERIOD_S
        try:
            frame = ctx.hal.read(link.camera)
        except HalError:
            self.next_frame = math.inf  # a failed camera: go on by the mesh's estimate
            return
        if float(frame.mean()) < DARK_MEAN and float(frame.std()) < DARK_STD:
            return
        det = detect_stripe(frame, link.cam_params)
        if det is not None and det.found and not det.partial:
            x, y = detection_world_point(det, link.odo.pose, link.cam_params)
            link.sightings.append((link.rid, x, y, False))

    def _gripped(self, ctx: BehaviourContext, link: RescueLink, now: float) -> None:
        """Record the slot and tell the team where the body is.

        The grip measures the body along this robot's heading only (its face is a jaw's reach
        ahead, its centre half the body's depth beyond); across the heading the estimate stays.
        """
        link.slots[link.rid] = self.slot
        link.ever_gripped.add(link.rid)
        o = link.odo
        fx, fy = link.front_point()
        end = SLOT_DEG[self.slot % len(SLOT_DEG)] in (0.0, 180.0)
        depth = 0.5 * (link.dummy_size[0] if end else link.dummy_size[1]) + 0.5 * link.reach_m
        c, s = math.cos(o.theta), math.sin(o.theta)
        ex, ey = _dummy_estimate(ctx, link)
        across = (ex - fx) * -s + (ey - fy) * c
        across = max(-0.5 * link.dummy_size[0], min(0.5 * link.dummy_size[0], across))  # it is in the jaws
        x, y = fx + depth * c - across * s, fy + depth * s + across * c
        link.sightings.append((link.rid, x, y, True))
        link.sight(ctx.subtask.id, x, y, SightingBasis.GRIP)
        log.debug("%s: t=%.1f gripped at slot %d; body at (%.2f, %.2f)", link.rid, now, self.slot, x, y)

    def step(self, ctx: BehaviourContext, link: RescueLink, now: float, grip_dev: str) -> bool:
        """One control step; True once the gripper reads back that it holds the body."""
        if not self.placed:  # a teammate may already hold this robot's slot
            self.placed, self.slot = True, self._free_slot(link, self.slot)
        if self.phase in ("goto", "back"):
            self._glance(ctx, link, now)
        est, a = self.target(ctx, link)
        o = link.odo
        if self.phase == "goto":
            stage = (est[0] + STAGE_M * math.cos(a), est[1] + STAGE_M * math.sin(a))
            if self.goto_deadline is None:
                d = math.hypot(stage[0] - o.x, stage[1] - o.y)
                self.goto_deadline = now + 30.0 + 2.5 * d / max(ctx.robot.speed_mps, 0.05)
            if now > self.goto_deadline:
                self._missed(link, now, "staging point not reached")
                return False
            if self.unstick.active(ctx, now):
                return False
            self._goto_stage(ctx, link, now, est, a, stage)
            if self.unstick.watch(ctx, link, now) and math.hypot(est[0] - o.x, est[1] - o.y) < RING_M + 0.3:
                # wedged near where the body should be: it may be the body (odometry drifts), try the jaws
                ctx.hal.write(grip_dev, "close")
                if ctx.hal.read(grip_dev) is True:
                    _drive(ctx, 0.0, 0.0)
                    self.phase, self.slot = "held", self._slot_facing(link, est)
                    self._gripped(ctx, link, now)
                    return True
                ctx.hal.write(grip_dev, "open")
        elif self.phase == "back":  # a missed attempt: back off before staging again
            _drive(ctx, -0.08, 0.0)
            if now >= self.back_until:
                self.phase = "goto"
        elif self.phase == "scan":
            self._scan(ctx, link, now)
        elif self.phase in ("face", "sweep", "aim") and self.unstick.watch(ctx, link, now):
            # turning in place and the heading does not change: wedged against a teammate, the body
            # or an obstacle, it would turn for ever; back off and stage again (a miss at this slot)
            self.unstick.until = -1.0  # the miss backs off: no recovery of its own
            self._missed(link, now, "the turn is blocked")
            return False
        elif self.phase == "face" and SLOT_DEG[self.slot % len(SLOT_DEG)] not in (0.0, 180.0):
            # a long side: aim at the centre, the side is long enough for the estimate's error
            self.face = math.atan2(est[1] - o.y, est[0] - o.x)
            self.phase = "aim"
        elif self.phase == "face":  # a short end: find it with the ranger
            if _turn_to(ctx, link, _wrap(self.face - self.SWEEP)):
                self.phase, self.sweep, self.sweep_to = "sweep", [], _wrap(self.face + self.SWEEP)
        elif self.phase == "sweep":
            r = link.front_range()
            if r is not None:
                self.sweep.append((o.theta, r))
            if abs(_wrap(self.sweep_to - o.theta)) < 0.05:
                near = [h for h, rr in self.sweep if rr <= min(rr2 for _, rr2 in self.sweep) + 0.03] if self.sweep else []
                if near and min(rr for _, rr in self.sweep) < STAGE_M + 0.3:
                    self.face = math.atan2(sum(math.sin(h) for h in near), sum(math.cos(h) for h in near))
                self.phase = "aim"
            else:
                _drive(ctx, 0.0, 0.5 if _wrap(self.sweep_to - o.theta) > 0 else -0.5)
        elif self.phase == "aim":
            if _turn_to(ctx, link, self.face, tol=0.04):
                self.phase, self.creep_from, self.next_try, self.creep_t0 = "creep", (o.x, o.y), now, now
                self.closest = math.inf
        elif self.phase == "creep":
            if now >= self.next_try:
                self.next_try = now + 0.3
                ctx.hal.write(grip_dev, "close")
                if ctx.hal.read(grip_dev) is True:
                    _drive(ctx, 0.0, 0.0)
                    self.phase = "held"
                    self._gripped(ctx, link, now)
                    return True
                ctx.hal.write(grip_dev, "open")
            moved = math.hypot(o.x - self.creep_from[0], o.y - self.creep_from[1])
            fx, fy = link.front_point()
            self.closest = min(self.closest, math.hypot(fx - est[0], fy - est[1]))
            r = link.front_range()
            if moved > STAGE_M + 0.3 or now - self.creep_t0 > 15.0 or (r is not None and r < 0.015 and moved > 0.2):
                self._missed(link, now, "nothing in the jaws")  # back off, stage and sweep again
                if scan_for_body(self.closest, link.dummy_size[1], self.scans, link.rid in link.ever_gripped) \
                        and link.front_beam() is not None:
                    # the jaws went through where the body should be: the estimate is wrong, look for it
                    self.phase, self.scan_echoes, self.scan_turned = "scan", [], 0.0
                    self.scan_last, self.scan_t0, self.misses_here = o.theta, now, 0
                    self.unstick.ref = None
                    # it stands here while it turns: teammates (another one scanning) take it for no body
                    link.sync(ctx.subtask.id, SyncKind.PARKED, at=(o.x, o.y))
                    log.debug("%s: t=%.1f crept through the estimate (%.2f, %.2f): scanning", link.rid, now, *est)
                return False
            err = _wrap(self.face - o.theta)
            _drive(ctx, 0.06, 2.0 * err)
        return self.phase == "held"

    def _scan(self, ctx: BehaviourContext, link: RescueLink, now: float) -> None:
        """One turn in place with the front ranger; then the body is the nearest echo the plan does
        not explain (:func:`body_from_scan`), this robot's own report of it.  A blocked turn (the
        stall watch) or ``2 pi / SCAN_W`` plus 5 s end it with what it has."""
        o = link.odo
        beam, r = link.front_beam(), link.front_range()
        if beam is not None and r is not None:
            self.scan_echoes.append((*beam[:3], r, beam[3]))
        self.scan_turned += abs(_wrap(o.theta - self.scan_last))
        self.scan_last = o.theta
        blocked = self.unstick.watch(ctx, link, now)
        if blocked:
            self.unstick.until = -1.0
        if self.scan_turned < 2 * math.pi and now - self.scan_t0 < 2 * math.pi / SCAN_W + 5.0 and not blocked:
            _drive(ctx, 0.0, SCAN_W)
            return
        _drive(ctx, 0.0, 0.0)
        link.sync(ctx.subtask.id, SyncKind.MOVING)
        self.scans += 1
        depth = 0.5 * link.dummy_size[1]  # the echo is a face; the centre is half the width beyond
        found = body_from_scan(self.scan_echoes, [p for rid, p in link.parked.items() if rid != link.rid], depth)
        if found is not None:
            link.sightings.append((link.rid, found[0], found[1], True))
            log.debug("%s: t=%.1f scan: the body at (%.2f, %.2f)", link.rid, now, *found)
        self.phase, self.back_until, self.goto_deadline = "back", now, None

    def _goto_stage(self, ctx: BehaviourContext, link: RescueLink, now: float, est: tuple[float, float], a: float,
                    stage: tuple[float, float]) -> None:
        o = link.odo
        if now < self.avoid_until - 2.0:  # detour: turn away, then drive on ...
            _drive(ctx, 0.0, self.avoid_turn)
            return
        r = link.front_range()
        if now < self.avoid_until:
            if r is not None and r < 0.2:  # ... unless it is still ahead: pushing on, the wheels
                self.avoid_until = now + 1.3 + 2.0  # would skid and the encoders count the skid
                _drive(ctx, 0.0, self.avoid_turn)
            else:
                _drive(ctx, 0.7 * ctx.robot.speed_mps, 0.0)
            return
        # something ahead nearer than the body can be: a teammate or an obstacle, go round it
        if r is not None and r < 0.3 and r < math.hypot(est[0] - o.x, est[1] - o.y) - 0.4:
            side = _wrap(math.atan2(stage[1] - o.y, stage[0] - o.x) - o.theta)
            self.avoid_turn = 1.2 if side >= 0 else -1.2
            self.avoid_until = now + 1.3 + 2.0
            _drive(ctx, 0.0, self.avoid_turn)
            return
        b = math.atan2(o.y - est[1], o.x - est[0])
        off = _wrap(a - b)
        if abs(off) > 0.5:  # on the wrong side: go round on a 1 m circle, not through the others
            if self.ring_dir == 0.0 or abs(off) < 2.5:  # keep the way round once chosen (no dithering)
                self.ring_dir = 1.0 if off >= 0 else -1.0
            step = self.ring_dir * min(0.8, abs(off))
            _goto(ctx, link, (est[0] + RING_M * math.cos(b + step), est[1] + RING_M * math.sin(b + step)), tol=0.12)
            return
        self.ring_dir = 0.0
        if _goto(ctx, link, stage, tol=0.06) <= 0.06:
            self.phase, self.face, self.goto_deadline = "face", _wrap(a + math.pi), None


def _gripper(ctx: BehaviourContext) -> str:
    name = gripper_name(ctx.robot)
    if name is not None:
        return name
    raise DeviceFailed(f"{ctx.robot.id} has no gripper or arm", op="write", device="gripper")


def _holding(ctx: BehaviourContext, dev: str) -> bool:
    return ctx.hal.read(dev) is True


class GripBehaviour(_Base):
    """grip: place around the dummy (in this robot's pull slot) and grip it."""

    def __init__(self) -> None:
        super().__init__()
        self.approach: _Approach | None = None

    def _step(self, ctx: BehaviourContext, link: RescueLink, now: float) -> Step:
        dev = _gripper(ctx)
        if self.approach is None:
            holders = link.pull_holders
            self.approach = _Approach(holders.index(link.rid) if link.rid in holders else 0)
        if _holding(ctx, dev) or self.approach.step(ctx, link, now, dev):
            _drive(ctx, 0.0, 0.0)
            return Step(1.0, RobotState.IDLE, done=True)
        return Step(0.5 if self.approach.phase in ("creep", "sweep", "aim") else 0.2, RobotState.NAVIGATING)

    def stop(self, ctx: BehaviourContext) -> None:
        super().stop(ctx)
        link = _caught_up(ctx)
        if link is not None and link.rid not in link.pull_holders:
            try:  # not one of the pullers: a robot standing still on the dummy would brake the pull
                ctx.hal.write(_gripper(ctx), "open")
            except HalError as exc:
                log.debug("%s: opening the gripper: %s", ctx.robot.id, exc)


def next_to_regrip(grip_order: Sequence[str], holders: Sequence[str], regrips: Mapping[str, int],
                   most: int) -> str | None:
    """Of a stuck team all gripping, who lets go to grip elsewhere: the last holder to have gripped
    among those that let go fewer than ``most`` times (None when every one has)."""
    order = [r for r in grip_order if r in holders and regrips.get(r, 0) < most]
    return order[-1] if order else None


def pull_waits_for(holders: Sequence[str], synced: Set[str], waited_s: float, wait_s: float, *,
                   pulled_before: bool) -> frozenset[str]:
    """The co-holders a puller that has gripped still waits for before it pulls (none: pull).

    Every holder that has not said it grips, for ``wait_s`` after the team last changed if the
    pull had begun (a helper on its way), twice that if not (the team's first grips; the other
    may have further to come).  A helper that has not gripped by then is wedged on its way: the
    others pull without it and it joins when it grips.  The wait always ends: it is bounded by
    the time since the holders last changed, and they change only when a call for help adds a
    free robot, of which there are finitely many."""
    if waited_s >= (1.0 if pulled_before else 2.0) * wait_s:
        return frozenset()
    return frozenset(holders) - set(synced)


class PullBehaviour(_Base):
    """pull: grip, sync with the co-holders, pull towards the goal by the encoders' progress."""

    HELPER_WAIT_S = 60.0  # pullers pause this long at most for a helper's sync
    SPEED = 0.12
    REPLACE_AFTER = 2  # stuck windows in a row before the last gripper tries another slot
    MAX_REGRIPS = 2

    def __init__(self) -> None:
        super().__init__()
        self.approach: _Approach | None = None
        self.synced = False
        self.waiting_since: float | None = None
        self.holders: tuple[str, ...] = ()
        self.start: tuple[float, float] | None = None
        self.u = (0.0, 0.0)
        self.progress = 0.0
        self.check: tuple[float, float] | None = None
        self.paused = False
        self.grip_est: tuple[float, float] | None = None
        self.stuck_runs = 0

    def _publish_estimate(self, link: RescueLink) -> None:
        """The body's position now: where it was gripped plus how far this robot moved it."""
        if self.start is None or self.grip_est is None:
            return
        x, y = self._body(link)
        last = link.estimate()
        if last is not None and math.hypot(x - last[0], y - last[1]) < 0.05:
            return  # it has not moved: nothing new to say
        link.sightings.append((link.rid, x, y, True))
        link.sight("pull", x, y, SightingBasis.MOVED)

    def _step(self, ctx: BehaviourContext, link: RescueLink, now: float) -> Step:
        dev = _gripper(ctx)
        if not self.synced:
            pulled = link.synced.get(f"{ctx.subtask.id}:pulled", set())
            if ctx.holders and ctx.holders[0] == link.rid and self.start is None and self.approach is not None \
                    and len(pulled & set(ctx.holders)) >= min(2, len(ctx.holders)):
                # the first holder, gripping again elsewhere, while the others pulled it far enough:
                # it declares the pull done (only the first holder can)
                _drive(ctx, 0.0, 0.0)
                return Step(1.0, RobotState.IDLE, done=True)
            if not _holding(ctx, dev):
                if self.approach is None:
                    idx = ctx.holders.index(link.rid) if link.rid in ctx.holders else 0
                    self.approach = _Approach(idx)
                if not self.approach.step(ctx, link, now, dev):
                    return Step(0.0, RobotState.NAVIGATING)
            _drive(ctx, 0.0, 0.0)
            slot = link.slots.setdefault(link.rid, self.approach.slot if self.approach else 0)
            link.sync(ctx.subtask.id, SyncKind.GRIPPED, slot=slot)
            link.synced.setdefault(ctx.subtask.id, set()).add(link.rid)
            link.grip_order = [r for r in link.grip_order if r != link.rid] + [link.rid]
            self.synced = True
        if ctx.holders != self.holders:
            self.holders, self.waiting_since = ctx.holders, now
        synced = link.synced.get(ctx.subtask.id, set())
        waited = 0.0 if self.waiting_since is None else now - self.waiting_since
        if pull_waits_for(ctx.holders, synced, waited, self.HELPER_WAIT_S, pulled_before=self.start is not None):
            if self.start is not None and not self.paused:
                self.paused = True
                self._publish_estimate(link)  # where the helper should go: the body has moved
            _drive(ctx, 0.0, 0.0)  # every co-holder must have gripped first (the sync)
            if self.check is not None:
                self.check = (now, self.progress)  # waiting is not being stuck: the window starts again
            return Step(self._frac(link), RobotState.WORKING)
        self.paused = False
        if self.start is None:
            self.start = link.front_point()
            gx, gy = link.goal
            est = _dummy_estimate(ctx, link)
            self.grip_est = est
            d = math.hypot(gx - est[0], gy - est[1]) or 1.0
            self.u = ((gx - est[0]) / d, (gy - est[1]) / d)
            self.check = (now, 0.0)
        o = link.odo
        gx, gy = link.front_point()
        self.progress = (gx - self.start[0]) * self.u[0] + (gy - self.start[1]) * self.u[1]
        pulled = link.synced.get(f"{ctx.subtask.id}:pulled", set())
        if self.progress >= link.pull_m + PULL_MARGIN_M and link.rid not in pulled:
            link.sync(ctx.subtask.id, SyncKind.PULLED)
            pulled.add(link.rid)
            link.synced[f"{ctx.subtask.id}:pulled"] = pulled
        if ctx.holders and ctx.holders[0] == link.rid and self._pulled_enough(ctx, pulled):
            _drive(ctx, 0.0, 0.0)  # the first holder declares the pull done for the team
            return Step(1.0, RobotState.IDLE, done=True)
        dx, dy = self._heading(ctx, link)
        if link.slots.get(link.rid, 0) % len(SLOT_DEG) == 0:
            # the end facing the goal: back towards the goal, facing away from it; the body follows
            err = _wrap(math.atan2(-dy, -dx) - o.theta)
            _drive(ctx, -self.SPEED, max(-0.6, min(0.6, 1.0 * err)))
        else:
            # any other slot: turn to face the goal and tow forward, the robot's body swinging away
            # from the goal end (where it would lock into the end's puller)
            err = _wrap(math.atan2(dy, dx) - o.theta)
            _drive(ctx, self.SPEED * max(0.0, math.cos(err)), max(-0.6, min(0.6, 1.0 * err)))
        stuck = False
        assert self.check is not None
        if now - self.check[0] >= STUCK_WINDOW_S:
            stuck = self.progress - self.check[1] < STUCK_MIN_M
            self.check = (now, self.progress)
            self.stuck_runs = self.stuck_runs + 1 if stuck else 0
            if stuck:
                self._publish_estimate(link)
            gripping = [h for h in ctx.holders if h in synced]  # a helper not yet gripped is not in the lock
            if self.stuck_runs >= self.REPLACE_AFTER and self._replace(ctx, link, now, dev, gripping):
                return Step(self._frac(link), RobotState.NAVIGATING, stuck=True)
        return Step(self._frac(link), RobotState.WORKING, stuck=stuck)

    def _replace(self, ctx: BehaviourContext, link: RescueLink, now: float, dev: str,
                 gripping: Sequence[str]) -> bool:
        """Stuck, pulling with co-pullers that grip (``gripping``, this robot among them; a helper
        still on its way is no part of it): the last to grip may be locked into a teammate; it lets
        go and grips again at a free slot.  Each puller does so a few times at most, then the one
        who gripped before it is next (the lock may be theirs).  True if it did."""
        if len(gripping) < 2 or next_to_regrip(link.grip_order, gripping, link.regrips,
                                               self.MAX_REGRIPS) != link.rid:
            return False
        others = [h for h in gripping if h != link.rid]
        old = link.slots.pop(link.rid, 0)
        ctx.hal.write(dev, "open")
        link.sync(ctx.subtask.id, SyncKind.RELEASED)
        link.synced.get(ctx.subtask.id, set()).discard(link.rid)
        link.grip_order.remove(link.rid)
        log.debug("%s: t=%.1f no progress with %s: letting go at slot %d to grip elsewhere", link.rid, now,
                  ",".join(others), old)
        self.approach = _Approach(old + 1)
        self.approach.phase, self.approach.back_until = "back", now + 3.0
        self.synced, self.start, self.stuck_runs = False, None, 0
        return True

    def _pulled_enough(self, ctx: BehaviourContext, pulled: set[str]) -> bool:
        """Two pullers (one if it pulls alone) say they pulled far enough: a puller's estimate of
        the body's motion errs (its wheels skid, the team turns), two err less than the most
        optimistic one.  Or this one has and the body no longer moves (against a wall, say)."""
        if not pulled:
            return False
        if len(pulled & set(ctx.holders)) >= min(2, len(ctx.holders)):
            return True
        return ctx.robot.id in pulled and self.stuck_runs >= self.REPLACE_AFTER

    def _body(self, link: RescueLink) -> tuple[float, float]:
        """Where the body is now: where it was gripped, moved as this robot's gripper moved (not its
        centre: the team turning about the body swings a puller's centre round the gripper)."""
        assert self.start is not None and self.grip_est is not None
        gx, gy = link.front_point()
        return self.grip_est[0] + gx - self.start[0], self.grip_est[1] + gy - self.start[1]

    def _heading(self, ctx: BehaviourContext, link: RescueLink) -> tuple[float, float]:
        """Where to pull now: along the way to the goal, or round the nearest teammate parked on it.

        Every puller reckons it from the same parked positions (the mesh) and its own share of
        the body's motion, so they bend together.
        """
        bx, by = self._body(link)
        ux, uy = self.u
        nx, ny = -uy, ux
        ahead = []
        for rid, (px, py) in link.parked.items():
            if rid in ctx.holders:
                continue
            along, across = (px - bx) * ux + (py - by) * uy, (px - bx) * nx + (py - by) * ny
            if -0.1 < along < link.pull_m + 0.5 and abs(across) < CORRIDOR_M:
                ahead.append((along, across))
        if not ahead:
            # back to the line from where it was gripped to the goal, aiming LOOKAHEAD_M along it
            gx, gy = self.grip_est
            off = (bx - gx) * nx + (by - gy) * ny
            vx, vy = LOOKAHEAD_M * ux - off * nx, LOOKAHEAD_M * uy - off * ny
            d = math.hypot(vx, vy) or 1.0
            return vx / d, vy / d
        along, across = min(ahead)
        side = -1.0 if across > 0 else 1.0
        # be beside it (a margin for where it says it is) half a metre before reaching it
        lat = across + side * (CORRIDOR_M + 0.15)
        reach = max(0.3, along - 0.5)
        vx, vy = reach * ux + lat * nx, reach * uy + lat * ny
        d = math.hypot(vx, vy) or 1.0
        return vx / d, vy / d

    def _frac(self, link: RescueLink) -> float:
        return max(0.0, min(0.99, self.progress / link.pull_m))

    def stop(self, ctx: BehaviourContext) -> None:
        super().stop(ctx)
        try:
            ctx.hal.write(_gripper(ctx), "open")
        except HalError as exc:
            log.debug("%s: opening the gripper: %s", ctx.robot.id, exc)


# --------------------------------------------------------------------------- the factories
def _bind(b: _Base, ctx: BehaviourContext) -> StepFn:
    ctx.on_stop(lambda: b.stop(ctx))
    return lambda now: b.step(ctx, now)


def search(ctx: BehaviourContext) -> StepFn:
    """``rescue.search``: wander with the camera on, sharing sightings."""
    return _bind(SearchBehaviour(), ctx)


def detect(ctx: BehaviourContext) -> StepFn:
    """``rescue.detect``: find the stripe, look from about a metre, report the estimate."""
    return _bind(DetectBehaviour(), ctx)


def grip(ctx: BehaviourContext) -> StepFn:
    """``rescue.grip``: place around the dummy and grip it."""
    return _bind(GripBehaviour(), ctx)


def pull(ctx: BehaviourContext) -> StepFn:
    """``rescue.pull``: grip, sync with the co-holders, pull to the goal."""
    return _bind(PullBehaviour(), ctx)
