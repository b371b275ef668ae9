"""Simulated devices of a robot: noisy sensors, servos, grippers and the battery.

Every device has a current draw (mA), a power switch and a state (``ok``,
``failed``, ``covered``).  Sensors see the world only through the world's
ray casts and camera drawables, with noise from the world's one RNG:

* :class:`Encoders` count the *real* wheel-ground travel of each wheel (lateral
  skid turns no wheel) times ``w + noise``: a slipping wheel turns more than the
  robot moves, so encoders over-read by about the slip factor ``w``.  A robot
  that is stuck (pulling a too-heavy dummy) shows no progress.  Counts are
  quantised to whole ticks; a failed encoder stops counting.
* :class:`RangeSensor` casts rays from its mount: ultrasonic and infra-red one
  ray, sonar a cone of a few rays (the nearest echo wins).  Gaussian noise
  grows with range; no echo reads ``max_range_m``; readings are clipped to
  ``[min_range_m, max_range_m]`` and quantised.  The URM V3.2 returns ``0.0``
  at ``zero_rate`` (the paper's fault; the fix is to read again).
* :class:`Camera` calls a renderer (default :func:`ubswarm_sim.world.camera.render_view`)
  with the world's drawables and the robot pose.  A *covered* camera still
  delivers frames, dark and uniform, as a real covered lens does; a *failed*
  one raises :class:`~ubswarm_mesh.errors.DeviceFailed`.
* :class:`WheelServo`, :class:`Manipulator` draw more under load (measured from
  the traction and gripper joint impulses) and with commanded speed.
* :class:`Battery` drains by the sum of what is drawn, over simulated time.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ubswarm_mesh.errors import DeviceFailed, HalError
from ubswarm_mesh.kb.model import DeviceClass, Pose

from .robot import SimRobot

if TYPE_CHECKING:
    from .world import World

__all__ = [
    "DeviceState",
    "Mount",
    "RangeSpec",
    "RANGE_MODELS",
    "range_spec",
    "SimDevice",
    "Encoders",
    "EncoderChannel",
    "RangeSensor",
    "Camera",
    "Renderer",
    "WheelServo",
    "Manipulator",
    "PollButton",
    "Battery",
]

#: ``render(drawables, robot_pose, params, rng) -> frame`` (H x W x 3 uint8 BGR).
Renderer = Callable[[Iterable[Any], Pose, Any, np.random.Generator], np.ndarray]


class DeviceState(StrEnum):
    OK = "ok"
    FAILED = "failed"
    COVERED = "covered"


@dataclass(frozen=True, slots=True)
class Mount:
    """Where a device sits on the robot: metres ahead (x) and left (y), facing ``angle`` rad."""

    x: float = 0.0
    y: float = 0.0
    angle: float = 0.0


class SimDevice:
    """Base of simulated devices: name, model, draw, power switch and fault state."""

    kind: DeviceClass
    settable: ClassVar[frozenset[str]] = frozenset({"powered"})

    def __init__(self, name: str, kind: DeviceClass, model: str, current_ma: float) -> None:
        if not current_ma >= 0:
            raise ValueError(f"device {name}: current_ma must be >= 0, got {current_ma!r}")
        self.name = name
        self.kind = kind
        self.model = model
        self.current_ma = float(current_ma)
        self.state = DeviceState.OK
        self.powered = True

    # --- power and faults ----------------------------------------------------------
    def draw_ma(self) -> float:
        if not self.powered or self.state is DeviceState.FAILED:
            return 0.0
        return self.current_ma

    def on_tick(self, robot: SimRobot, dt: float) -> None:
        """Called by the robot after every control tick."""

    def read(self, world: World, robot: SimRobot) -> Any:
        raise HalError(f"{robot.rid}: {self.name} ({self.kind}) cannot be read", op="read", device=self.name)

    def fail(self) -> None:
        self.state = DeviceState.FAILED

    def cover(self) -> None:
        self.state = DeviceState.COVERED

    def restore(self) -> None:
        self.state = DeviceState.OK

    def check(self, robot: SimRobot, *, covered_ok: bool = False) -> None:
        """Raise unless the device can be used now."""
        if not robot.powered:
            raise DeviceFailed(f"{robot.rid}: {self.name}: battery is flat", device=self.name)
        if self.state is DeviceState.FAILED:
            raise DeviceFailed(f"{robot.rid}: {self.name} has failed", device=self.name)
        if self.state is DeviceState.COVERED and not covered_ok:
            raise DeviceFailed(f"{robot.rid}: {self.name} is covered", device=self.name)
        if not self.powered:
            raise HalError(
                f"{robot.rid}: {self.name} is powered off; set_attributes({self.name!r}, powered=True) first",
                device=self.name,
            )

    # --- attributes ---------------------------------------------------------------
    def attributes(self) -> dict[str, Any]:
        return {
            "kind": str(self.kind),
            "model": self.model,
            "current_ma": self.current_ma,
            "draw_ma": self.draw_ma(),
            "state": str(self.state),
            "powered": self.powered,
        }

    def set_attributes(self, attrs: Mapping[str, Any]) -> None:
        bad = sorted(set(attrs) - self.settable)
        if bad:
            raise ValueError(
                f"{self.name}: cannot set {', '.join(bad)}; settable attributes are {', '.join(sorted(self.settable))}"
            )
        for key, value in attrs.items():
            self._set(key, value)

    def _set(self, key: str, value: Any) -> None:
        if key == "powered":
            if not isinstance(value, bool):
                raise ValueError(f"{self.name}: powered must be True or False, got {value!r}")
            self.powered = value


def _number(name: str, key: str, value: Any, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
        raise ValueError(f"{name}: {key} must be a number in [{lo}, {hi}], got {value!r}")
    return float(value)


# --- encoders ----------------------------------------------------------------------

class Encoders:
    """The pair of wheel encoders of one robot (shared by its encoder devices)."""

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        wheel_radius_m: float,
        wheel_base_m: float,
        ticks_per_rev: int = 64,
        slip: float = 1.0,
        noise: float = 0.004,
        slip_noise: float = 0.15,
    ) -> None:
        self._rng = rng
        self.wheel_radius_m = wheel_radius_m
        self.wheel_base_m = wheel_base_m
        self.ticks_per_rev = ticks_per_rev
        self.slip = slip
        self._sigma = noise + slip_noise * (slip - 1.0)
        self.travel = [0.0, 0.0]  # measured travel (m) per wheel, before quantisation
        self.counting = [True, True]

    @property
    def metres_per_tick(self) -> float:
        return 2.0 * math.pi * self.wheel_radius_m / self.ticks_per_rev

    def update(self, robot: SimRobot) -> None:
        dl, dr = robot.wheel_travel
        if dl == 0.0 and dr == 0.0:
            return
        n = self._rng.standard_normal(2)
        w, s = self.slip, self._sigma
        if self.counting[0]:
            self.travel[0] += dl * (w + s * n[0])
        if self.counting[1]:
            self.travel[1] += dr * (w + s * n[1])

    def ticks(self) -> tuple[int, int]:
        m = self.metres_per_tick
        return math.floor(self.travel[0] / m), math.floor(self.travel[1] / m)


class EncoderChannel(SimDevice):
    """One encoder device of the pair.

    A per-wheel device (``side`` 0 = left, 1 = right) reads its own cumulative
    tick count; a single device for both wheels (``side`` None) reads
    ``(left_ticks, right_ticks)``.  A failed one stops counting its wheel(s).
    """

    settable = frozenset({"powered", "ticks_per_rev"})

    def __init__(
        self, name: str, model: str, current_ma: float, pair: Encoders, side: int | None, *, owner: bool
    ) -> None:
        super().__init__(name, DeviceClass.ENCODER, model, current_ma)
        self.pair = pair
        self.side = side  # 0 left, 1 right, None both
        self._owner = owner  # exactly one channel advances the pair each tick

    def _sides(self) -> tuple[int, ...]:
        return (0, 1) if self.side is None else (self.side,)

    def on_tick(self, robot: SimRobot, dt: float) -> None:
        if self._owner:
            self.pair.update(robot)

    def _sync(self) -> None:
        ok = self.powered and self.state is not DeviceState.FAILED
        for s in self._sides():
            self.pair.counting[s] = ok

    def fail(self) -> None:
        super().fail()
        self._sync()

    def restore(self) -> None:
        super().restore()
        self._sync()

    def read(self, world: World, robot: SimRobot) -> int | tuple[int, int]:
        self.check(robot)
        ticks = self.pair.ticks()
        return ticks if self.side is None else ticks[self.side]

    def attributes(self) -> dict[str, Any]:
        out = super().attributes()
        out.update(
            side={0: "left", 1: "right", None: "both"}[self.side],
            ticks_per_rev=self.pair.ticks_per_rev,
            wheel_radius_m=self.pair.wheel_radius_m,
            wheel_base_m=self.pair.wheel_base_m,
        )
        return out

    def _set(self, key: str, value: Any) -> None:
        if key == "ticks_per_rev":
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{self.name}: ticks_per_rev must be a positive integer, got {value!r}")
            self.pair.ticks_per_rev = value
        else:
            super()._set(key, value)
            self._sync()


# --- range sensors ----------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class RangeSpec:
    """Datasheet-level behaviour of a range sensor model."""

    min_m: float
    max_m: float
    sigma_m: float  # noise floor
    sigma_rel: float  # noise growing with range (fraction of the range)
    half_cone_rad: float  # half the beam width
    rays: int  # rays cast across the cone (the nearest echo wins)
    resolution_m: float
    zero_rate: float = 0.0  # probability that a reading is 0.0 (URM V3.2 fault)


#: Known models, matched by a case-insensitive key contained in the fleet's model string.
RANGE_MODELS: dict[str, RangeSpec] = {
    "urm": RangeSpec(0.04, 5.0, 0.01, 0.01, math.radians(7.5), 1, 0.01, zero_rate=0.05),
    "ping": RangeSpec(0.02, 3.0, 0.005, 0.01, math.radians(10.0), 1, 0.005),
    "maxsonar": RangeSpec(0.15, 6.45, 0.02, 0.01, math.radians(15.0), 5, 0.0254),
    "gp2y0a21": RangeSpec(0.10, 0.80, 0.005, 0.03, 0.0, 1, 0.002),
    "gp2y0a02": RangeSpec(0.20, 1.50, 0.008, 0.03, 0.0, 1, 0.002),
}
_KIND_DEFAULT: dict[DeviceClass, str] = {
    DeviceClass.ULTRASONIC: "ping",
    DeviceClass.SONAR: "maxsonar",
    DeviceClass.INFRARED: "gp2y0a21",
}


def range_spec(kind: DeviceClass, model: str) -> RangeSpec:
    """The spec of a range sensor model (by name), else the default of its class."""
    key = model.lower().replace(" ", "").replace("-", "")
    for name, spec in RANGE_MODELS.items():
        if name in key:
            return spec
    if kind not in _KIND_DEFAULT:
        raise ValueError(f"{kind} is not a range sensor class; use ultrasonic, sonar or infrared")
    return RANGE_MODELS[_KIND_DEFAULT[kind]]


class RangeSensor(SimDevice):
    """An ultrasonic, sonar or infra-red ranger that ray-casts from its mount."""

    settable = frozenset({"powered", "mount_angle", "zero_rate"})

    def __init__(
        self,
        name: str,
        kind: DeviceClass,
        model: str,
        current_ma: float,
        rng: np.random.Generator,
        *,
        mount: Mount = Mount(),
        spec: RangeSpec | None = None,
    ) -> None:
        super().__init__(name, kind, model, current_ma)
        self.spec = spec or range_spec(kind, model)
        self.mount = mount
        self.zero_rate = self.spec.zero_rate
        self._rng = rng
        k = self.spec.rays
        h = self.spec.half_cone_rad
        self._offsets = [0.0] if k <= 1 else [h * (2.0 * i / (k - 1) - 1.0) for i in range(k)]

    def true_range(self, world: World, robot: SimRobot) -> float | None:
        """Distance to the nearest echo across the beam, or None (the sensor model's input)."""
        body = robot.body
        pos = body.position
        a = body.angle
        c, s = math.cos(a), math.sin(a)
        m = self.mount
        ox = pos.x + m.x * c - m.y * s
        oy = pos.y + m.x * s + m.y * c
        heading = a + m.angle
        reach = self.spec.max_m
        best: float | None = None
        for off in self._offsets:
            th = heading + off
            frac = world.ray((ox, oy), (ox + reach * math.cos(th), oy + reach * math.sin(th)), robot.query_filter)
            if frac is not None and (best is None or frac < best):
                best = frac
        return None if best is None else best * reach

    def read(self, world: World, robot: SimRobot) -> float:
        self.check(robot)
        spec = self.spec
        d = self.true_range(world, robot)
        rng = self._rng
        if d is None:
            value = spec.max_m
        else:
            value = d + rng.normal(0.0, spec.sigma_m + spec.sigma_rel * d)
            value = min(spec.max_m, max(spec.min_m, value))
        if self.zero_rate > 0.0 and rng.random() < self.zero_rate:
            return 0.0
        return round(value / spec.resolution_m) * spec.resolution_m

    def attributes(self) -> dict[str, Any]:
        out = super().attributes()
        s = self.spec
        out.update(
            min_range_m=s.min_m,
            max_range_m=s.max_m,
            fov_rad=2.0 * s.half_cone_rad,
            rays=s.rays,
            resolution_m=s.resolution_m,
            noise_sigma_m=s.sigma_m,
            noise_rel=s.sigma_rel,
            zero_rate=self.zero_rate,
            mount_x=self.mount.x,
            mount_y=self.mount.y,
            mount_angle=self.mount.angle,
        )
        return out

    def _set(self, key: str, value: Any) -> None:
        if key == "mount_angle":
            angle = _number(self.name, key, value, -2 * math.pi, 2 * math.pi)
            self.mount = dataclasses.replace(self.mount, angle=angle)
        elif key == "zero_rate":
            self.zero_rate = _number(self.name, key, value, 0.0, 1.0)
        else:
            super()._set(key, value)


# --- camera ------------------------------------------------------------------------

class Camera(SimDevice):
    """A camera looking ahead of the robot through an injected renderer."""

    settable = frozenset({"powered", "hfov", "max_distance", "mount_height", "pixel_noise"})

    def __init__(
        self,
        name: str,
        model: str,
        current_ma: float,
        rng: np.random.Generator,
        *,
        render: Renderer | None = None,
        params: Any = None,
    ) -> None:
        super().__init__(name, DeviceClass.CAMERA, model, current_ma)
        self._rng = rng
        if render is None or params is None:
            from .camera import CameraParams, render_view

            render = render or render_view
            params = params if params is not None else CameraParams()
        self.render = render
        self.params = params

    def read(self, world: World, robot: SimRobot) -> np.ndarray:
        self.check(robot, covered_ok=True)
        if self.state is DeviceState.COVERED:
            level = int(self._rng.integers(0, 8))
            return np.full((self.params.height, self.params.width, 3), level, dtype=np.uint8)
        return self.render(world.drawables(), robot.pose(), self.params, self._rng)

    def attributes(self) -> dict[str, Any]:
        out = super().attributes()
        p = self.params
        for key in ("width", "height", "hfov", "mount_height", "mount_x", "max_distance", "pixel_noise"):
            if hasattr(p, key):
                out[key] = getattr(p, key)
        return out

    def _set(self, key: str, value: Any) -> None:
        if key == "powered":
            super()._set(key, value)
            return
        limits = {"hfov": (0.1, 3.0), "max_distance": (0.2, 20.0), "mount_height": (0.02, 2.0),
                  "pixel_noise": (0.0, 50.0)}
        lo, hi = limits[key]
        self.params = dataclasses.replace(self.params, **{key: _number(self.name, key, value, lo, hi)})


# --- actuators ---------------------------------------------------------------------

class WheelServo(SimDevice):
    """A continuous-rotation wheel servo; draws with speed and with traction load."""

    def __init__(self, name: str, model: str, current_ma: float, side: int) -> None:
        super().__init__(name, DeviceClass.SERVO, model, current_ma)
        self.side = side  # 0 left, 1 right
        self._load = 0.0

    def on_tick(self, robot: SimRobot, dt: float) -> None:
        speed = abs(robot.wheel_command()[self.side]) / robot.params.max_wheel_speed_mps
        self._load = min(1.5, 0.1 + 0.6 * speed + 0.8 * robot.drive_load)

    def draw_ma(self) -> float:
        return super().draw_ma() * self._load

    def read(self, world: World, robot: SimRobot) -> float:
        self.check(robot)
        return robot.wheel_command()[self.side]

    def attributes(self) -> dict[str, Any]:
        out = super().attributes()
        out["side"] = "left" if self.side == 0 else "right"
        return out


class Manipulator(SimDevice):
    """A gripper or an n-DoF arm ending in a gripper; both close on the body in reach.

    ``write("close")`` grips the movable body within reach in front (if any),
    ``write("open")`` lets go; an arm also takes joint angles (rad, one per DoF).
    """

    settable = frozenset({"powered"})
    JOINT_SPEED = 1.5  # rad/s
    CLOSE_TIME = 0.5  # s

    def __init__(self, name: str, kind: DeviceClass, model: str, current_ma: float, dof: int = 1) -> None:
        super().__init__(name, kind, model, current_ma)
        self.dof = max(1, dof)
        self.closed = False
        self.joints = (0.0,) * self.dof
        self._busy = 0.0  # seconds of motion left
        self._load = 0.0
        self._holding = False

    def write(self, value: Any, world: World, robot: SimRobot) -> None:
        self.check(robot)
        if value == "close" or value is True:
            if robot.held is None:
                target = world.grip_target(robot.rid)
                if target is not None:
                    robot.grip(target)
            self.closed = True
            self._busy = self.CLOSE_TIME
        elif value == "open" or value is False:
            robot.release()
            self.closed = False
            self._busy = self.CLOSE_TIME
        elif self.kind is DeviceClass.ARM and isinstance(value, int | float | tuple | list):
            angles = (value,) if isinstance(value, int | float) else tuple(value)
            if len(angles) != self.dof:
                raise ValueError(f"{self.name}: expected {self.dof} joint angle(s), got {value!r}")
            new = tuple(_number(self.name, "joint angle", a, -math.pi, math.pi) for a in angles)
            self._busy = max(abs(a - b) for a, b in zip(new, self.joints, strict=True)) / self.JOINT_SPEED
            self.joints = new
        else:
            hint = '"close", "open" or joint angles (rad)' if self.kind is DeviceClass.ARM else '"close" or "open"'
            raise ValueError(f"{self.name}: cannot write {value!r}; write {hint}")
        self._holding = self.holding(robot)

    def holding(self, robot: SimRobot) -> bool:
        return self.closed and robot.held is not None

    def read(self, world: World, robot: SimRobot) -> bool | tuple[float, ...]:
        self.check(robot)
        if self.kind is DeviceClass.ARM:
            return self.joints
        return self.holding(robot)

    def on_tick(self, robot: SimRobot, dt: float) -> None:
        self._busy = max(0.0, self._busy - dt)
        if self._busy > 0:
            self._load = 1.0
        elif self.holding(robot):
            self._load = 0.4 + 0.6 * robot.grip_load()
        else:
            self._load = 0.05
        self._holding = self.holding(robot)

    def draw_ma(self) -> float:
        return super().draw_ma() * self._load

    def attributes(self) -> dict[str, Any]:
        out = super().attributes()
        out.update(dof=self.dof, closed=self.closed, joints=self.joints, holding=self._holding)
        return out


class PollButton(SimDevice):
    """The poll trigger button: reads False (not pressed)."""

    def read(self, world: World, robot: SimRobot) -> bool:
        self.check(robot)
        return False


# --- battery -----------------------------------------------------------------------

class Battery:
    """A battery pack drained by the current drawn over simulated time (mAh)."""

    def __init__(self, capacity_mah: float, remaining_mah: float | None = None, *, base_ma: float = 40.0) -> None:
        if not capacity_mah > 0:
            raise ValueError(f"battery capacity must be > 0 mAh, got {capacity_mah!r}")
        remaining = capacity_mah if remaining_mah is None else remaining_mah
        if not 0 <= remaining <= capacity_mah:
            raise ValueError(f"battery charge must be in [0, {capacity_mah}] mAh, got {remaining!r}")
        self.capacity_mah = float(capacity_mah)
        self.remaining_mah = float(remaining)
        self.base_ma = float(base_ma)  # the board itself
        self.current_ma = 0.0  # total drawn during the last tick

    @property
    def empty(self) -> bool:
        return self.remaining_mah <= 0.0

    def drain(self, current_ma: float, dt: float) -> None:
        self.current_ma = self.base_ma + current_ma
        self.remaining_mah = max(0.0, self.remaining_mah - self.current_ma * dt / 3600.0)

    def attributes(self) -> dict[str, Any]:
        return {
            "capacity_mah": self.capacity_mah,
            "remaining_mah": self.remaining_mah,
            "current_ma": self.current_ma,
            "base_ma": self.base_ma,
        }
