"""``VirtualHal``: one robot of a :class:`~ubswarm_sim.world.world.World` behind the seven HAL operations.

Built from a knowledge-base :class:`~ubswarm_mesh.kb.model.Robot`: each fleet
device becomes a simulated device of its class (:mod:`.sensors`), mounted by
its name (``*left*`` / ``*right*`` on the sides, ``*rear*`` / ``*back*``
behind, ``*top*`` at the centre, anything else at the front; unnamed sonars
alternate left, right).  Plus the two virtual devices of every HAL:
``wheels`` (write ``(v_mps, omega_radps)``) and ``battery`` (read mAh).

======================  =====================================================
read(encoder)           cumulative ticks, quantised: an int for a per-wheel
                        device (``*left*`` / ``*right*``, else by order), or
                        ``(left_ticks, right_ticks)`` when the robot has one
read(ultrasonic/sonar/  range in metres; ``max_range_m`` when nothing echoes;
infrared)               URM V3.2 reads ``0.0`` at ``zero_rate``
read(camera)            BGR frame (H x W x 3 uint8); *covered*: a dark uniform
                        frame (a covered lens still streams), *failed*: raises
read(servo)             that wheel's commanded rim speed (m/s)
read(gripper) / (arm)   True when closed on a body / joint angles (rad)
write(wheels, (v, w))   drive, within the robot's limits
write(servo, v)         one wheel's rim speed (m/s), the other kept
write(gripper|arm, x)   ``"close"`` grips the body in reach, ``"open"``; an arm
                        also takes joint angles
get_attributes(wheels)  ``ticks_per_rev``, ``wheel_radius_m``, ``wheel_base_m``,
                        ``max_speed_mps``, ``max_omega_radps`` (for odometry)
set_attributes("power", name=bool) or (device, powered=bool, ...)
======================  =====================================================

Reads of a failed or covered device (other than a covered camera) raise
:class:`~ubswarm_mesh.errors.DeviceFailed`; ``scan()`` reports each device's
state (``ok``, ``failed``, ``covered``) as the simulator's fault injection
set it.  A proxy that must also work on real boards should detect a covered
camera from its frames (dark, uniform), which a real poll cannot see.

All operations hold the HAL's lock and the world's lock, so HALs of one world
may be used from several threads while another thread steps the world.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from ubswarm_mesh.errors import DeviceFailed, HalError
from ubswarm_mesh.hal.base import BATTERY, WHEELS, DeviceInfo, Hal
from ubswarm_mesh.kb.model import Device, DeviceClass, Pose, Robot

from .robot import RobotParams, SimRobot
from .sensors import (
    Battery,
    Camera,
    DeviceState,
    EncoderChannel,
    Encoders,
    Manipulator,
    Mount,
    PollButton,
    RangeSensor,
    Renderer,
    SimDevice,
    WheelServo,
)
from .world import World

__all__ = ["VirtualHal", "mount_for"]

_RANGE_CLASSES = frozenset({DeviceClass.ULTRASONIC, DeviceClass.SONAR, DeviceClass.INFRARED})


def _side(name: str) -> int | None:
    n = name.lower()
    if "left" in n:
        return 0
    if "right" in n:
        return 1
    return None


def mount_for(dev: Device, params: RobotParams, order: int) -> Mount:
    """Where a fleet device sits on the robot, from its name (``order``: its rank in its class)."""
    n = dev.name.lower()
    half_l, half_w = 0.5 * params.length_m, 0.5 * params.width_m
    side = _side(n)
    if side is None and dev.kind is DeviceClass.SONAR:
        side = order % 2
    if side == 0:
        return Mount(0.0, half_w, 0.5 * math.pi)
    if side == 1:
        return Mount(0.0, -half_w, -0.5 * math.pi)
    if "rear" in n or "back" in n:
        return Mount(-half_l, 0.0, math.pi)
    if "top" in n:
        return Mount(0.0, 0.0, 0.0)
    return Mount(half_l, 0.0, 0.0)


class VirtualHal(Hal):
    """A pymunk robot of ``world`` as a HAL backend (see the module docstring)."""

    backend = "virtual"

    def __init__(
        self,
        world: World,
        robot: Robot,
        *,
        pose: Pose | None = None,
        params: RobotParams | None = None,
        render: Renderer | None = None,
        camera_params: Any = None,
        mounts: Mapping[str, Mount] | None = None,
        ticks_per_rev: int = 64,
        base_ma: float = 40.0,
    ) -> None:
        super().__init__()
        self.world = world
        self.robot = robot
        with world.lock:
            self.sim: SimRobot = world.add_robot(
                robot.id, pose if pose is not None else robot.pose, params=params, slip=robot.slip
            )
            self.sim.battery = self.battery = Battery(robot.capacity_mah, robot.battery_mah, base_ma=base_ma)
            p = self.sim.params
            self.encoders = Encoders(
                world.rng,
                wheel_radius_m=p.wheel_radius_m,
                wheel_base_m=p.wheel_base_m,
                ticks_per_rev=ticks_per_rev,
                slip=robot.slip,
            )
            self._devices: dict[str, SimDevice] = {}
            self._fleet: dict[str, Device] = {}
            self._build(robot.devices, mounts or {}, render, camera_params)

    def _build(
        self, devices: Sequence[Device], mounts: Mapping[str, Mount], render: Renderer | None, camera_params: Any
    ) -> None:
        rng = self.world.rng
        p = self.sim.params
        order: dict[DeviceClass, int] = {}
        encoders = [d for d in devices if d.kind is DeviceClass.ENCODER]
        for d in devices:
            k = order.get(d.kind, 0)
            order[d.kind] = k + 1
            dev: SimDevice
            if d.kind in _RANGE_CLASSES:
                mount = mounts.get(d.name) or mount_for(d, p, k)
                dev = RangeSensor(d.name, d.kind, d.model, d.current_ma, rng, mount=mount)
            elif d.kind is DeviceClass.ENCODER:
                side = None if len(encoders) == 1 else (_side(d.name) if _side(d.name) is not None else k % 2)
                dev = EncoderChannel(d.name, d.model, d.current_ma, self.encoders, side, owner=k == 0)
            elif d.kind is DeviceClass.CAMERA:
                dev = Camera(d.name, d.model, d.current_ma, rng, render=render, params=camera_params)
            elif d.kind is DeviceClass.SERVO:
                side = _side(d.name)
                dev = WheelServo(d.name, d.model, d.current_ma, side if side is not None else k % 2)
            elif d.kind in (DeviceClass.ARM, DeviceClass.GRIPPER):
                dev = Manipulator(d.name, d.kind, d.model, d.current_ma, d.dof)
            else:
                dev = PollButton(d.name, d.kind, d.model, d.current_ma)
            self._devices[d.name] = dev
            self._fleet[d.name] = d
            self.sim.attach(dev)

    # --- fault injection ------------------------------------------------------------
    def fail(self, device: str) -> None:
        """The device breaks: reads raise DeviceFailed, it draws nothing; a wheel servo stops the robot."""
        with self._lock, self.world.lock:
            dev = self._device(device, "fail")
            dev.fail()
            if dev.kind is DeviceClass.SERVO:
                self.sim.set_wheels(0.0, 0.0)

    def cover(self, device: str) -> None:
        """Something covers the device (a camera then streams dark frames)."""
        with self._lock, self.world.lock:
            self._device(device, "cover").cover()

    def restore(self, device: str) -> None:
        with self._lock, self.world.lock:
            self._device(device, "restore").restore()

    def drain(self, to_mah: float = 0.0) -> None:
        """The battery drops to ``to_mah`` at once (never rises); flat, the wheels stop (an operator's fault)."""
        if isinstance(to_mah, bool) or not isinstance(to_mah, int | float) or not (math.isfinite(to_mah) and to_mah >= 0):
            raise ValueError(f"drain the battery to a charge >= 0 mAh, got {to_mah!r}")
        with self._lock, self.world.lock:
            self.battery.remaining_mah = min(self.battery.remaining_mah, float(to_mah))
            if self.battery.empty and self.sim.powered:  # as the robot's own tick does when it runs flat
                self.sim.powered = False
                self.sim.set_wheels(0.0, 0.0)

    def device_state(self, device: str) -> str:
        with self._lock:
            return str(self._device(device, "get").state)

    @property
    def device_names(self) -> tuple[str, ...]:
        return tuple(self._devices)

    def _device(self, name: str, op: str) -> SimDevice:
        dev = self._devices.get(name)
        if dev is None:
            known = ", ".join([*self._devices, WHEELS, BATTERY])
            raise HalError(f"{self.robot.id}: no device {name!r}; devices are {known}", op=op, device=name)
        return dev

    # --- HAL hooks ------------------------------------------------------------------
    def _open(self) -> None:
        pass

    def _close(self) -> None:
        with self.world.lock:
            self.sim.set_wheels(0.0, 0.0)

    def _read(self, device: str) -> Any:
        with self.world.lock:
            if device == BATTERY:
                return self.battery.remaining_mah
            if device == WHEELS:
                return self.sim.command
            dev = self._device(device, "read")
            try:
                return dev.read(self.world, self.sim)
            except HalError as exc:
                exc.op = exc.op or "read"
                raise

    def _write(self, device: str, value: Any) -> None:
        with self.world.lock:
            if device == WHEELS:
                v, w = _pair(value)
                self._drive_check()
                self.sim.set_wheels(v, w)
                return
            if device == BATTERY:
                raise HalError(f"{self.robot.id}: the battery cannot be written", op="write", device=device)
            dev = self._device(device, "write")
            if isinstance(dev, WheelServo):
                self._write_wheel(dev, value)
            elif isinstance(dev, Manipulator):
                try:
                    dev.write(value, self.world, self.sim)
                except HalError as exc:
                    exc.op = exc.op or "write"
                    raise
            else:
                raise HalError(
                    f"{self.robot.id}: {device} ({dev.kind}) cannot be written; write wheels, servos, arms or grippers",
                    op="write",
                    device=device,
                )

    def _drive_check(self) -> None:
        if not self.sim.powered:
            raise DeviceFailed(f"{self.robot.id}: battery is flat; the wheels do not turn", op="write", device=WHEELS)
        for dev in self._devices.values():
            if isinstance(dev, WheelServo):
                if dev.state is DeviceState.FAILED:
                    raise DeviceFailed(f"{self.robot.id}: wheel servo {dev.name} has failed", op="write", device=dev.name)
                if not dev.powered:
                    raise HalError(
                        f"{self.robot.id}: wheel servo {dev.name} is powered off; set_attributes('power', "
                        f"{dev.name}=True) first",
                        op="write",
                        device=dev.name,
                    )

    def _write_wheel(self, dev: WheelServo, value: Any) -> None:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"{dev.name}: write a wheel rim speed in m/s, got {value!r}")
        self._drive_check()
        wheels = list(self.sim.wheel_command())
        wheels[dev.side] = float(value)
        base = self.sim.params.wheel_base_m
        self.sim.set_wheels(0.5 * (wheels[0] + wheels[1]), (wheels[1] - wheels[0]) / base)

    def _get_attributes(self, device: str) -> Mapping[str, Any]:
        with self.world.lock:
            if device == WHEELS:
                p = self.sim.params
                return {
                    "ticks_per_rev": self.encoders.ticks_per_rev,
                    "wheel_radius_m": p.wheel_radius_m,
                    "wheel_base_m": p.wheel_base_m,
                    "max_speed_mps": p.max_wheel_speed_mps,
                    "max_omega_radps": p.max_omega_radps,
                    "length_m": p.length_m,
                    "width_m": p.width_m,
                    "reach_m": p.reach_m,
                }
            if device == BATTERY:
                return self.battery.attributes()
            dev = self._device(device, "get")
            out = dev.attributes()
            out["pins"] = self._fleet[device].pins
            return out

    def _set_attributes(self, device: str, attrs: Mapping[str, Any]) -> None:
        with self.world.lock:
            if device == "power":
                for name in attrs:
                    self._device(name, "set")
                for name, on in attrs.items():
                    self._devices[name].set_attributes({"powered": on})
                return
            if device == WHEELS:
                bad = sorted(set(attrs) - {"ticks_per_rev"})
                if bad:
                    raise ValueError(f"wheels: cannot set {', '.join(bad)}; settable attributes are ticks_per_rev")
                tpr = attrs["ticks_per_rev"]
                if isinstance(tpr, bool) or not isinstance(tpr, int) or tpr < 1:
                    raise ValueError(f"wheels: ticks_per_rev must be a positive integer, got {tpr!r}")
                self.encoders.ticks_per_rev = tpr
                return
            if device == BATTERY:
                raise HalError(f"{self.robot.id}: battery attributes are read-only", op="set", device=device)
            self._device(device, "set").set_attributes(attrs)

    def _scan(self) -> tuple[DeviceInfo, ...]:
        out = []
        for name, d in self._fleet.items():
            state = str(self._devices[name].state)
            out.append(
                DeviceInfo(
                    name=name,
                    kind=d.kind,
                    model=d.model,
                    pin=d.pins[0] if d.pins else -1,
                    ok=state == "ok",
                    state=state,
                )
            )
        return tuple(out)


def _pair(value: Any) -> tuple[float, float]:
    try:
        v, w = value
        v, w = float(v), float(w)
    except (TypeError, ValueError):
        raise ValueError(f"wheels: write (v_mps, omega_radps), two numbers; got {value!r}") from None
    if not (math.isfinite(v) and math.isfinite(w)):
        raise ValueError(f"wheels: the command must be finite, got {value!r}")
    return v, w


def make(robot: Robot, clock: Any, *, world: World | None = None, seed: int = 0) -> VirtualHal:
    """Entry point ``sim`` of the ``ubswarm_mesh.hal`` group: a robot of ``world``."""
    if world is None:
        raise HalError("the sim backend needs a world (ubswarm_sim.world.world.World)", op="open")
    return VirtualHal(world, robot)
