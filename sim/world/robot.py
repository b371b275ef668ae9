"""Differential-drive robots and movable bodies in a pymunk space (top-down, SI units).

Traction follows pymunk's *tank* recipe: each dynamic body is tied to a
kinematic *control body* by a :class:`pymunk.PivotJoint` (linear) and a
:class:`pymunk.GearJoint` (angular), both with ``max_bias = 0`` so they only
correct velocity, and with a ``max_force`` that stands for what the wheels can
exert on the floor.  Pushing or pulling something heavier than that makes the
robot slow down, stall or skid; nothing of it is scripted.

* The available drive force follows a servo's torque-speed line
  (``stall_force_n`` at rest, falling to zero at ``free_speed_mps``) capped by
  tyre grip (``traction_mu * m * g``), so a loaded robot runs slower.
* Wheel slip ``w`` (1.0 = none) divides both the real motion a command
  produces and the grip.  Encoders (:mod:`.sensors`) count the real wheel-ground
  motion with the slip's error on top.
* A :class:`Dummy` (the rescue "human") is a box whose floor friction is a
  pivot/gear pair to the static body, with ``max_force = mu * m * g``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import pymunk
from pymunk._chipmunk import lib as _cp  # the C calls pymunk's properties wrap (see _substep)

from ubswarm_mesh.kb.model import Pose

__all__ = [
    "G",
    "CAT_STATIC",
    "CAT_ROBOT",
    "CAT_BODY",
    "RobotParams",
    "DummyParams",
    "SimRobot",
    "Dummy",
    "PoweredDevice",
    "BatteryLike",
    "nearest_in_reach",
]

G = 9.81  # m/s^2

# Collision categories (bit masks) for shape filters.
CAT_STATIC = 0b001
CAT_ROBOT = 0b010
CAT_BODY = 0b100


class PoweredDevice(Protocol):
    """What a robot needs of an attached device (see :mod:`.sensors`)."""

    name: str

    def draw_ma(self) -> float: ...

    def on_tick(self, robot: SimRobot, dt: float) -> None: ...


class BatteryLike(Protocol):
    """What a robot needs of its battery (see :class:`.sensors.Battery`)."""

    @property
    def empty(self) -> bool: ...

    def drain(self, current_ma: float, dt: float) -> None: ...


@dataclass(frozen=True, slots=True)
class RobotParams:
    """A small 6 V, two-servo robot (Arduino class).  Lengths in m, masses in kg."""

    mass_kg: float = 0.55
    length_m: float = 0.20
    width_m: float = 0.16
    wheel_base_m: float = 0.14
    wheel_radius_m: float = 0.033
    max_wheel_speed_mps: float = 0.30  # per wheel, clamps (v, omega) commands
    max_omega_radps: float = 2.5
    stall_force_n: float = 6.0  # both servos at stall, at the tyre
    free_speed_mps: float = 0.35  # no-load speed at which servo force reaches 0
    traction_mu: float = 0.6  # hard rubber tyres on a smooth floor
    turn_torque_nm: float = 0.30  # max torque the wheels can apply to turn
    reach_m: float = 0.06  # gripper reach beyond the front face
    grip_force_n: float = 40.0  # joint strength of a closed gripper
    contact_friction: float = 0.6  # body-on-body (robot rubbing robot/wall)

    def __post_init__(self) -> None:
        for name in ("mass_kg", "length_m", "width_m", "wheel_base_m", "wheel_radius_m",
                     "max_wheel_speed_mps", "max_omega_radps", "stall_force_n",
                     "free_speed_mps", "traction_mu", "turn_torque_nm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RobotParams.{name} must be > 0, got {getattr(self, name)!r}")

    @property
    def grip_limit_n(self) -> float:
        """Most force tyres can pass to the floor before skidding (no slip)."""
        return self.traction_mu * self.mass_kg * G


@dataclass(frozen=True, slots=True)
class DummyParams:
    """The rescue dummy: a box lying on the floor, with a white stripe along it."""

    mass_kg: float = 0.8
    length_m: float = 0.40
    width_m: float = 0.15
    floor_mu: float = 0.5  # cloth on floor
    contact_friction: float = 0.6

    def __post_init__(self) -> None:
        for name in ("mass_kg", "length_m", "width_m", "floor_mu"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DummyParams.{name} must be > 0, got {getattr(self, name)!r}")


def _floor_joints(
    anchor: pymunk.Body, body: pymunk.Body, force_n: float, torque_nm: float
) -> tuple[pymunk.PivotJoint, pymunk.GearJoint]:
    pivot = pymunk.PivotJoint(anchor, body, (0.0, 0.0), (0.0, 0.0))
    pivot.max_bias = 0.0
    pivot.max_force = force_n
    gear = pymunk.GearJoint(anchor, body, 0.0, 1.0)
    gear.error_bias = 0.0
    gear.max_bias = 0.0
    gear.max_force = torque_nm
    return pivot, gear


class Dummy:
    """A movable body resisting motion by floor friction proportional to its mass."""

    def __init__(self, space: pymunk.Space, pose: Pose, params: DummyParams) -> None:
        self.params = params
        size = (params.length_m, params.width_m)
        self.body = pymunk.Body(params.mass_kg, pymunk.moment_for_box(params.mass_kg, size))
        self.body.position = (pose.x, pose.y)
        self.body.angle = pose.theta
        self.shape = pymunk.Poly.create_box(self.body, size)
        self.shape.friction = params.contact_friction
        self.shape.filter = pymunk.ShapeFilter(categories=CAT_BODY)
        normal = params.floor_mu * params.mass_kg * G
        # Mean distance of a uniform rectangle's area from its centre, roughly.
        lever = 0.19 * (params.length_m + params.width_m)
        self.pivot, self.gear = _floor_joints(space.static_body, self.body, normal, normal * lever)
        space.add(self.body, self.shape, self.pivot, self.gear)

    @property
    def friction_n(self) -> float:
        return float(self.pivot.max_force)

    def pose(self) -> Pose:
        p = self.body.position
        return Pose(float(p.x), float(p.y), float(self.body.angle))

    def corners(self) -> list[tuple[float, float]]:
        return [tuple(self.body.local_to_world(v)) for v in self.shape.get_vertices()]  # type: ignore[misc]

    def stripe(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """End points of the white stripe along the long axis (world metres)."""
        h = 0.45 * self.params.length_m
        a = self.body.local_to_world((-h, 0.0))
        b = self.body.local_to_world((h, 0.0))
        return (float(a.x), float(a.y)), (float(b.x), float(b.y))


class SimRobot:
    """One differential-drive robot: body, traction joints, gripper, attached devices."""

    def __init__(
        self,
        space: pymunk.Space,
        rid: str,
        pose: Pose,
        params: RobotParams,
        *,
        slip: float = 1.0,
        group: int = 1,
    ) -> None:
        if not (math.isfinite(slip) and slip >= 1.0):
            raise ValueError(f"robot {rid}: slip must be a finite number >= 1.0 (1.0 = no slip), got {slip!r}")
        self.rid = rid
        self.params = params
        self.slip = float(slip)
        self.group = group
        self._space = space
        size = (params.length_m, params.width_m)
        self.body = pymunk.Body(params.mass_kg, pymunk.moment_for_box(params.mass_kg, size))
        self.body.position = (pose.x, pose.y)
        self.body.angle = pose.theta
        self.shape = pymunk.Poly.create_box(self.body, size)
        self.shape.friction = params.contact_friction
        self.shape.filter = pymunk.ShapeFilter(group=group, categories=CAT_ROBOT)
        self.control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.control.position = (pose.x, pose.y)
        self.control.angle = pose.theta
        self._grip_limit = params.grip_limit_n / self.slip
        self.pivot, self.gear = _floor_joints(
            self.control, self.body, self._grip_limit, params.turn_torque_nm / self.slip
        )
        space.add(self.body, self.shape, self.control, self.pivot, self.gear)
        # the C handles, for the sub-step's reads and writes without pymunk's Vec2d and property layers
        self._cbody, self._ccontrol, self._cpivot = self.body._body, self.control._body, self.pivot._constraint
        self.query_filter = pymunk.ShapeFilter(group=group)  # ray casts skip own shape
        self.devices: dict[str, PoweredDevice] = {}
        self.powered = True
        self._v = 0.0  # commanded (after limits)
        self._w = 0.0
        self._grip_joint: pymunk.PivotJoint | None = None
        self.held: pymunk.Body | None = None
        # Wheel-ground travel accumulated since the last control tick.
        self._last = (pose.x, pose.y, pose.theta)
        self.wheel_travel = (0.0, 0.0)
        self._acc_l = 0.0
        self._acc_r = 0.0
        self.drive_load = 0.0  # fraction of available drive force used at the last sub-step
        self.battery: BatteryLike | None = None

    # --- commands -------------------------------------------------------------
    def set_wheels(self, v_mps: float, omega_radps: float) -> tuple[float, float]:
        """Command forward speed and turn rate; returns the (v, omega) kept after limits."""
        v, w = float(v_mps), float(omega_radps)
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError(f"robot {self.rid}: wheel command must be finite, got ({v_mps!r}, {omega_radps!r})")
        p = self.params
        w = max(-p.max_omega_radps, min(p.max_omega_radps, w))
        half = 0.5 * w * p.wheel_base_m
        left, right = v - half, v + half
        peak = max(abs(left), abs(right))
        if peak > p.max_wheel_speed_mps:
            k = p.max_wheel_speed_mps / peak
            left, right = left * k, right * k
        if not self.powered:
            left = right = 0.0
        self._v = 0.5 * (left + right)
        self._w = (right - left) / p.wheel_base_m
        self.control.angular_velocity = self._w / self.slip
        return self._v, self._w

    @property
    def command(self) -> tuple[float, float]:
        return self._v, self._w

    def wheel_command(self) -> tuple[float, float]:
        """Commanded (left, right) wheel rim speeds, m/s."""
        half = 0.5 * self._w * self.params.wheel_base_m
        return self._v - half, self._v + half

    def front_point(self) -> tuple[float, float]:
        p = self.body.local_to_world((0.5 * self.params.length_m, 0.0))
        return float(p.x), float(p.y)

    def grip(self, target: pymunk.Body) -> bool:
        """Close the gripper on ``target`` if a shape of it is within reach in front."""
        if self._grip_joint is not None:
            return self.held is target
        front = self.body.local_to_world((0.5 * self.params.length_m, 0.0))
        best: tuple[float, pymunk.Vec2d] | None = None
        for shape in target.shapes:
            q = shape.point_query(front)
            if best is None or q.distance < best[0]:
                best = (q.distance, q.point)
        if best is None or best[0] > self.params.reach_m:
            return False
        contact = best[1]
        local = self.body.world_to_local(contact)
        # "In front": the contact lies ahead of the front face, within the gripper jaws.
        if local.x < 0.5 * self.params.length_m - 0.01 or abs(local.y) > 0.5 * self.params.width_m:
            return False
        joint = pymunk.PivotJoint(self.body, target, contact)
        joint.collide_bodies = False
        joint.max_force = self.params.grip_force_n
        self._space.add(joint)
        self._grip_joint = joint
        self.held = target
        return True

    def release(self) -> None:
        if self._grip_joint is not None:
            self._space.remove(self._grip_joint)
        self._grip_joint = None
        self.held = None

    def grip_load(self) -> float:
        """Fraction of the gripper joint's strength used at the last sub-step (0 if open)."""
        j = self._grip_joint
        if j is None or self._space.current_time_step <= 0:
            return 0.0
        return min(1.0, j.impulse / (self._space.current_time_step * j.max_force))

    # --- devices ---------------------------------------------------------------
    def attach(self, device: PoweredDevice) -> None:
        if device.name in self.devices:
            raise ValueError(f"robot {self.rid} already has a device named {device.name!r}")
        self.devices[device.name] = device

    # --- stepping (called by World) ---------------------------------------------
    def _track(self) -> float:
        """Add the wheel-ground travel since the last call; return the body angle."""
        cb = self._cbody
        pos = _cp.cpBodyGetPosition(cb)
        a = _cp.cpBodyGetAngle(cb)
        x, y = pos.x, pos.y
        x0, y0, a0 = self._last
        da = a - a0
        mid = a0 + 0.5 * da
        fwd = (x - x0) * math.cos(mid) + (y - y0) * math.sin(mid)
        half = 0.5 * da * self.params.wheel_base_m
        self._acc_l += fwd - half
        self._acc_r += fwd + half
        self._last = (x, y, a)
        return a

    def _substep(self) -> None:
        """Before each physics sub-step: track wheel travel, steer the control body."""
        a = self._track()
        ca, sa = math.cos(a), math.sin(a)
        v = self._v / self.slip
        _cp.cpBodySetVelocity(self._ccontrol, (v * ca, v * sa))
        # Servo torque-speed line, capped by tyre grip.
        vel = _cp.cpBodyGetVelocity(self._cbody)
        speed = abs(vel.x * ca + vel.y * sa)
        p = self.params
        force = p.stall_force_n * max(0.2, 1.0 - speed / p.free_speed_mps)
        _cp.cpConstraintSetMaxForce(self._cpivot, min(force, self._grip_limit))

    def _tick(self, dt: float, sub_dt: float) -> None:
        """After a control tick: publish wheel travel, measure load, run devices, drain power."""
        self._track()
        self.wheel_travel = (self._acc_l, self._acc_r)
        self._acc_l = self._acc_r = 0.0
        mf = self.pivot.max_force
        self.drive_load = min(1.0, self.pivot.impulse / (sub_dt * mf)) if mf > 0 else 0.0
        draw = 0.0
        for dev in self.devices.values():
            dev.on_tick(self, dt)
            draw += dev.draw_ma()
        battery = self.battery
        if battery is not None:
            battery.drain(draw, dt)
            if battery.empty and self.powered:
                self.powered = False
                self.set_wheels(0.0, 0.0)

    def pose(self) -> Pose:
        p = self.body.position
        return Pose(float(p.x), float(p.y), float(self.body.angle))

    def outline(self) -> list[tuple[float, float]]:
        return [tuple(self.body.local_to_world(v)) for v in self.shape.get_vertices()]  # type: ignore[misc]


def nearest_in_reach(robot: SimRobot, bodies: Sequence[pymunk.Body]) -> pymunk.Body | None:
    """The body among ``bodies`` whose surface is closest to the robot's front, if in reach."""
    front = robot.front_point()
    best: tuple[float, pymunk.Body] | None = None
    for b in bodies:
        for shape in b.shapes:
            d = shape.point_query(front).distance
            if d <= robot.params.reach_m and (best is None or d < best[0]):
                best = (d, b)
    return None if best is None else best[1]
