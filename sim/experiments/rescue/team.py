"""One robot's view of the rescue team: sightings of the dummy, grips, pulls, who stands where.

A :class:`RescueLink` lives in the robot's behaviour memory for the mission
(``ctx.store``), made by the first rescue behaviour the robot runs.  It folds
what the team said (the typed :class:`~ubswarm_mesh.wire.messages.Sighting`
and :class:`~ubswarm_mesh.wire.messages.Sync` messages and the pull's
claims, from ``ctx.team`` in the order they arrived) into its view, and says
this robot's part through the robot's outbox.  Its pose estimate is wheel
odometry (corrected by the robot's known slip factor) re-localised with its
range sensors against the arena's plan, the walls and fixed obstacles of the
mission's world file (:mod:`ubswarm_sim.estimation.localiser`); without a
plan it is odometry alone.
"""

from __future__ import annotations

import logging
import math
import statistics
from typing import Any

from ubswarm_mesh.errors import ConfigError, HalError
from ubswarm_mesh.hal.base import WHEELS
from ubswarm_mesh.kb.model import DeviceClass, Mission
from ubswarm_mesh.mesh.behaviours import BehaviourContext, Odometry
from ubswarm_mesh.wire.messages import Claim, ClaimState, Sighting, SightingBasis, Sync, SyncKind

from ...estimation.ekf import OdometryParams
from ...estimation.localiser import RANGERS, PlanLocaliser, plan_map, range_sensors
from ...world.camera import CameraParams
from ...world.world import load_layout

log = logging.getLogger(__name__)

__all__ = ["RescueLink", "link_of", "link_in", "store_link", "DUMMY_SIZE_M", "scenario_pair", "gripper_name"]

#: what the rescuers are told of the dummy (length, width in m) unless [scenario] dummy_size_m says
DUMMY_SIZE_M = (0.40, 0.15)
_STORE_KEY = "rescue"
# a range reading for re-localisation after this much travel or turn, at most every few steps
RELOC_M, RELOC_RAD, RELOC_STEPS = 0.04, 0.1, 3
# holding the dummy, the variance across the robot's heading grows this much a second (m^2/s: about
# 7 cm in a second, to at most 10 cm), the drag sideways a team may move it by unseen by the encoders
SKID_VAR_PER_S = 0.005
PARKED_RELOC_S = 1.0  # a parked robot re-localises this often even when its encoders show nothing (a side push)
OFF_PLAN_NEAR_M = 0.6  # an echo this near the dummy's estimate or a parked teammate is not the plan
ODO_DIST_NOISE, ODO_SLIP = 0.003, 0.01  # how far the robot distrusts its encoders (EKF process noise)


def scenario_pair(mission: Mission, what: str, value: Any) -> tuple[float, float]:
    """``[scenario] <what>`` as an (x, y) pair in metres."""
    try:
        x, y = value
        return float(x), float(y)
    except (TypeError, ValueError):
        raise ConfigError(f"must be [x, y] in metres, got {value!r}", file=mission.source,
                          entry=f"[scenario] {what}") from None


def gripper_name(robot: Any) -> str | None:
    """The device a robot grips with: its gripper, else its arm (an arm listed first is not the
    jaws: it reads its joint angles, never whether it holds)."""
    for kind in (DeviceClass.GRIPPER, DeviceClass.ARM):
        for d in robot.devices:
            if d.kind is kind:
                return str(d.name)
    return None


def _mm(v: float) -> float:
    """A position as the team is told it: to the millimetre."""
    return round(v, 3)


class RescueLink:
    """One robot's rescue state: sightings, syncs, slots, pull holders, its pose estimate."""

    def __init__(self, ctx: BehaviourContext) -> None:
        robot, hal, mission = ctx.robot, ctx.hal, ctx.mission
        self.robot = robot
        self.rid = robot.id
        self.hal = hal
        self.mission = mission
        self.outbox = ctx.outbox
        self.team = ctx.team
        self.rng = ctx.rng
        self.goal = scenario_pair(mission, "goal", mission.param("goal"))
        self.pull_m = float(mission.param("pull_m", 2.5))  # type: ignore[arg-type]
        arena = mission.param("arena_m")
        self.arena = scenario_pair(mission, "arena_m", arena) if arena is not None else None
        self.sightings: list[tuple[str, float, float, bool]] = []  # (robot, x, y, final)
        self.synced: dict[str, set[str]] = {}
        self.slots: dict[str, int] = {}  # robot -> slot it gripped at (from the syncs; own included)
        self.parked: dict[str, tuple[float, float]] = {}  # teammates standing still, where they say
        self.grip_order: list[str] = []  # who gripped, in the order their syncs came
        self.ever_gripped: set[str] = set()  # who gripped the body at some time (their syncs; own included)
        self.regrips: dict[str, int] = {}  # robot -> how often it let go to grip elsewhere (its syncs; own included)
        self.pull_holders: tuple[str, ...] = ()
        size = mission.param("dummy_size_m")
        self.dummy_size = scenario_pair(mission, "dummy_size_m", size) if size is not None else DUMMY_SIZE_M
        self._heard = 0  # how much of the team log is folded in
        attrs = hal.get_attributes(WHEELS)
        self.length_m = float(attrs.get("length_m", 0.2))
        self.reach_m = float(attrs.get("reach_m", 0.05))
        self.ranger = next((d.name for d in robot.devices
                            if d.kind in RANGERS and "left" not in d.name and "right" not in d.name), None)
        self.odo = self._localiser(attrs, ctx)
        self.gripper = gripper_name(robot)
        # dead reckoning alone, for the report's comparison (behaviours steer by self.odo)
        self.dead = Odometry(robot.pose, self.odo.ekf.odo.ticks_per_rev, self.odo.ekf.odo.wheel_radius,
                             self.odo.ekf.odo.wheel_base)
        self._reloc_from: tuple[float, float, float, int] | None = None
        self._steps = 0
        self.read_at: float | None = None  # mission-clock time of the latest encoder read
        self._parked_reloc_at = -1e9
        self._held_at: float | None = None  # when a read last found the gripper holding (with side rangers)
        self._hold_checked_at = -1e9
        self.camera = next((d.name for d in robot.devices if d.kind is DeviceClass.CAMERA), None)
        self.cam_params = self._camera_params() if self.camera else None

    def _localiser(self, wheels: dict[str, Any], ctx: BehaviourContext) -> PlanLocaliser:
        # The robot knows its own slip factor (fleet file): it divides the encoders' over-reading.
        odo = OdometryParams(int(wheels.get("ticks_per_rev", 64)),
                             float(wheels.get("wheel_radius_m", 0.033)) / self.robot.slip,
                             float(wheels.get("wheel_base_m", 0.14)), dist_noise=ODO_DIST_NOISE, slip=ODO_SLIP)
        plan = None
        world = self.mission.param("world") or self.mission.scenario or "arena"  # as scenario.build picks it
        try:
            plan = plan_map(load_layout(str(world)))
        except ConfigError as exc:
            log.warning("%s: no plan of world %r to re-localise against (%s): odometry only", self.rid, world, exc)
        return PlanLocaliser(self.robot.pose, odo, plan, range_sensors(self.robot, self.hal))

    def _camera_params(self) -> CameraParams:
        assert self.camera is not None
        a = self.hal.get_attributes(self.camera)
        keys = ("width", "height", "hfov", "mount_height", "mount_x", "max_distance", "pixel_noise")
        return CameraParams(**{k: a[k] for k in keys if k in a})

    # -- what the team said
    def catch_up(self) -> None:
        """Fold in what the team log received since the last call, in arrival order."""
        items, self._heard = self.team.since(self._heard)
        mid = self.mission.id
        for body in items:
            if getattr(body, "mission", None) != mid:
                continue
            if isinstance(body, Sighting):
                self.sightings.append((body.robot, body.x, body.y, body.final))
            elif isinstance(body, Sync):
                self._on_sync(body)
            elif isinstance(body, Claim) and body.subtask == "pull" and body.state == ClaimState.HELD:
                self.pull_holders = body.holders

    def _on_sync(self, s: Sync) -> None:
        k, rid = s.kind, s.robot
        if k in (SyncKind.GRIPPED, SyncKind.PULLED):
            tag = f"{s.subtask}:pulled" if k is SyncKind.PULLED else s.subtask
            self.synced.setdefault(tag, set()).add(rid)
            if k is SyncKind.GRIPPED:
                self.ever_gripped.add(rid)
                self.grip_order = [r for r in self.grip_order if r != rid] + [rid]
                if s.slot >= 0:
                    self.slots[rid] = s.slot
        elif k is SyncKind.RELEASED:
            self.synced.get(s.subtask, set()).discard(rid)
            self.slots.pop(rid, None)
            self.grip_order = [r for r in self.grip_order if r != rid]
            self.regrips[rid] = self.regrips.get(rid, 0) + 1
        elif k is SyncKind.PARKED:
            self.parked[rid] = (s.x, s.y)
        elif k is SyncKind.MOVING:
            self.parked.pop(rid, None)

    # -- saying this robot's part
    def sight(self, subtask: str, x: float, y: float, basis: SightingBasis, confidence: float = 0.0) -> None:
        """Tell the team where the dummy is (a frame's detection or an estimate)."""
        if math.isfinite(x) and math.isfinite(y):
            self.outbox.send(Sighting(self.rid, self.mission.id, subtask, _mm(x), _mm(y), basis,
                                      round(confidence, 2)))

    def sync(self, subtask: str, kind: SyncKind, *, slot: int = -1, at: tuple[float, float] | None = None) -> None:
        """Tell co-workers where this robot is in the work (gripped, pulled, parked ...)."""
        x, y = at if at is not None else (0.0, 0.0)
        if not (math.isfinite(x) and math.isfinite(y)):
            return
        self.outbox.send(Sync(self.rid, self.mission.id, subtask, kind, slot, _mm(x), _mm(y)))

    # -- what the robot senses
    def read_ticks(self, ctx: BehaviourContext, *, parked: bool = False) -> None:
        """Fold in the encoders; after enough travel, one range reading per ranger against the plan
        (echoes of the dummy or a parked teammate left out; the side rangers only while the robot
        holds the dummy, when its uncertainty across its heading grows with time, ``SKID_VAR_PER_S``
        up to 10 cm, as the team may drag it sideways unseen by the encoders).  ``parked`` (no
        sub-task running): also every ``PARKED_RELOC_S`` without travel, as a teammate may push
        the robot sideways.  The proxy's odometry (its status pose) follows the corrected estimate."""
        now = ctx.clock.now()
        self.read_at = now
        ticks = ctx.read_ticks()
        if ticks is None:
            return
        o = self.odo
        o.update(ticks)
        self.dead.update(ticks)
        self._steps += 1
        ref = self._reloc_from
        travelled = ref is None or (self._steps - ref[3] >= RELOC_STEPS and (
            math.hypot(o.x - ref[0], o.y - ref[1]) >= RELOC_M or abs(_wrap(o.theta - ref[2])) >= RELOC_RAD))
        across = self._across() if o.can_correct else []
        if across and (travelled or now - self._hold_checked_at >= PARKED_RELOC_S):
            # a held load others pull may drag the robot sideways, which no encoder counts: its
            # uncertainty across its heading grows with the time held (to a bound), so its side
            # rangers, read as it travels, can pull the estimate back.  Not read while it stands
            # still holding: a robot already lost (seed 22's R5, 0.74 m off for minutes while its
            # helpers came) would take some wall for the one it sees, once a second
            self._hold_checked_at = now
            if self._holding():
                if self._held_at is not None:
                    o.skid(SKID_VAR_PER_S * (now - self._held_at))
                self._held_at = now
            else:
                self._held_at = None
        holding = self._held_at is not None
        due = parked and now - self._parked_reloc_at >= PARKED_RELOC_S
        if due:
            self._parked_reloc_at = now
        if o.can_correct and (travelled or due):
            self._reloc_from = (o.x, o.y, o.theta, self._steps)
            # the side rangers are for a drag while holding (a side beam beside the body sees the
            # body, which the plan does not explain: left out, as the front beam's echo of it)
            for name in list(o.sensors) if holding else [n for n in o.sensors if n not in across]:
                try:
                    reading = float(self.hal.read(name))
                except HalError as exc:  # a failed ranger: steer by the rest, never fail the sub-task for it
                    log.debug("%s: %s out of re-localisation: %s", self.rid, name, exc)
                    del o.sensors[name]
                    continue
                if not self._off_plan_echo(o.sensors[name], reading):
                    o.correct(name, reading)
        odo = ctx.odometry
        odo.x, odo.y, odo.theta = o.x, o.y, o.theta

    def _off_plan_echo(self, sensor: Any, reading: float) -> bool:
        """Does the echo come from near what the plan does not show: the dummy where the team
        believes it is, or a teammate standing where it said?"""
        ox, oy, ang = sensor.ray((self.odo.x, self.odo.y, self.odo.theta))
        ex, ey = ox + reading * math.cos(ang), oy + reading * math.sin(ang)
        near = [*self.parked.values()]
        est = self.estimate()
        if est is not None:
            near.append(est)
        return any(math.hypot(ex - px, ey - py) < OFF_PLAN_NEAR_M for px, py in near)

    def _across(self) -> list[str]:
        """The rangers whose beam points across the robot (side-mounted), by the filter's model."""
        return [n for n, sn in self.odo.sensors.items() if abs(abs(_wrap(sn.angle)) - 0.5 * math.pi) < 0.25 * math.pi]

    def _holding(self) -> bool:
        """Gripping the dummy (by the gripper's own reading)."""
        if self.gripper is None:
            return False
        try:
            return self.hal.read(self.gripper) is True
        except HalError:
            return False

    def front_range(self) -> float | None:
        """Front range (m), a zero reading repeated as the paper did; None without a ranger."""
        if self.ranger is None:
            return None
        r = 0.0
        for _ in range(3):
            r = float(self.hal.read(self.ranger))
            if r > 0:
                break
        return r if r > 0 else None

    def front_beam(self) -> tuple[float, float, float, float] | None:
        """The front ranger's beam from this robot's own pose estimate, ``(x, y, angle, plan_range)``
        (the range the plan says it should read there: ``inf`` for no wall within its reach), or None
        without a plan or a working front ranger."""
        o = self.odo
        sensor = o.sensors.get(self.ranger) if self.ranger is not None else None
        if sensor is None or o.plan is None:
            return None
        x, y, ang = sensor.ray((o.x, o.y, o.theta))
        return x, y, ang, o.plan.ray_cast(x, y, ang, sensor.max_range)

    def estimate(self) -> tuple[float, float] | None:
        """The dummy's position: this robot's own camera if it saw the body three times since the
        latest final report (detect's result, a grip, or where the pullers moved it), else that
        report, else its own sightings if it has three, else everyone's (median)."""
        last = max((i for i, s in enumerate(self.sightings) if s[3]), default=-1)
        if last >= 0:
            fresh = [(x, y) for r, x, y, f in self.sightings[last + 1:] if r == self.rid and not f][-10:]
            if len(fresh) >= 3:
                return statistics.median(p[0] for p in fresh), statistics.median(p[1] for p in fresh)
            _, x, y, _ = self.sightings[last]
            return x, y
        own = [(x, y) for r, x, y, _ in self.sightings if r == self.rid]
        pts = own if len(own) >= 3 else [(x, y) for _, x, y, _ in self.sightings]
        if not pts:
            return None
        return statistics.median(p[0] for p in pts), statistics.median(p[1] for p in pts)

    def own_sightings(self) -> list[tuple[float, float]]:
        return [(x, y) for r, x, y, f in self.sightings if r == self.rid and not f]

    def front_point(self) -> tuple[float, float]:
        """Where the gripper is, by this robot's own odometry."""
        o = self.odo
        h = 0.5 * self.length_m
        return o.x + h * math.cos(o.theta), o.y + h * math.sin(o.theta)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def link_of(ctx: BehaviourContext) -> RescueLink:
    """The robot's link for this mission (made on first use), up to date with the team log."""
    link = link_in(ctx.store) or store_link(ctx)
    link.catch_up()
    return link


def store_link(ctx: BehaviourContext) -> RescueLink:
    """A new link for the robot of ``ctx``, kept in its behaviour memory."""
    link = ctx.store[_STORE_KEY] = RescueLink(ctx)
    return link


def link_in(store: dict[str, Any]) -> RescueLink | None:
    """The link a robot's behaviour memory holds, if a rescue behaviour made one."""
    return store.get(_STORE_KEY)
