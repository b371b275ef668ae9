"""A simple kinematic robot behind the HAL: the stand-in body for mesh tests and ``ubswarm peer``.

It integrates wheel commands on the clock it is given (unicycle model, slip
scales real motion), counts encoder ticks from the real motion with the
slip's error, answers range sensors from a rectangular arena, drains the
battery by the current its devices draw, and lets faults be injected.
The pymunk robot (``ubswarm_sim``) and serial boards replace it behind the
same interface.
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping
from typing import Any

from ..clock import Clock
from ..errors import DeviceFailed, HalError
from ..kb.model import DeviceClass, Robot, WorkType
from .base import BATTERY, WHEELS, DeviceInfo, Hal

__all__ = ["KinematicHal"]

_RANGE = {DeviceClass.ULTRASONIC: 4.0, DeviceClass.SONAR: 6.0, DeviceClass.INFRARED: 0.8}


class KinematicHal(Hal):
    backend = "kinematic"

    def __init__(
        self,
        robot: Robot,
        clock: Clock,
        *,
        arena: tuple[float, float, float, float] = (-5.0, -5.0, 5.0, 5.0),
        seed: int = 0,
        ticks_per_rev: int = 360,
        wheel_radius_m: float = 0.03,
        wheel_base_m: float = 0.15,
        max_speed_mps: float = 0.5,
    ) -> None:
        super().__init__()
        self.robot = robot
        self.clock = clock
        self.arena = arena
        self._rng = random.Random(seed)
        self._attrs = {
            WHEELS: {
                "ticks_per_rev": ticks_per_rev,
                "wheel_radius_m": wheel_radius_m,
                "wheel_base_m": wheel_base_m,
                "max_speed_mps": max_speed_mps,
            }
        }
        self._x, self._y, self._th = robot.pose.x, robot.pose.y, robot.pose.theta
        self._v = self._w = 0.0
        self._ticks = [0.0, 0.0]
        self._battery = robot.battery_mah
        self._t = clock.now()
        self._devices = {d.name: d for d in robot.devices}
        self._state: dict[str, str] = {d.name: "ok" for d in robot.devices}
        self._active: set[str] = set()  # devices drawing current right now
        self._grip: dict[str, bool] = {}

    # -- fault injection -----------------------------------------------------
    def fail(self, device: str) -> None:
        self._set_state(device, "failed")

    def cover(self, device: str) -> None:
        self._set_state(device, "covered")

    def restore(self, device: str) -> None:
        self._set_state(device, "ok")

    def drain(self, to_mah: float = 0.0) -> None:
        """The battery drops to ``to_mah`` at once (never rises); flat, the wheels stop and do not turn."""
        if isinstance(to_mah, bool) or not isinstance(to_mah, int | float) or not (math.isfinite(to_mah) and to_mah >= 0):
            raise ValueError(f"drain the battery to a charge >= 0 mAh, got {to_mah!r}")
        with self._lock:
            self._advance()
            self._battery = min(self._battery, float(to_mah))
            if self._battery <= 0.0:
                self._v = self._w = 0.0

    def _set_state(self, device: str, state: str) -> None:
        with self._lock:
            if device not in self._devices:
                raise HalError(f"no device {device!r} on {self.robot.id}", op="set", device=device)
            self._state[device] = state

    # -- physics -------------------------------------------------------------
    def _advance(self) -> None:
        now = self.clock.now()
        dt = max(0.0, now - self._t)
        self._t = now
        if dt == 0.0:
            return
        slip = max(self.robot.slip, 1.0)
        real_v, real_w = self._v / slip, self._w / slip
        th_mid = self._th + 0.5 * real_w * dt
        self._x += real_v * dt * math.cos(th_mid)
        self._y += real_v * dt * math.sin(th_mid)
        self._th = (self._th + real_w * dt + math.pi) % (2 * math.pi) - math.pi
        a = self._attrs[WHEELS]
        base, r, tpr = a["wheel_base_m"], a["wheel_radius_m"], a["ticks_per_rev"]
        per_m = tpr / (2 * math.pi * r)
        # Encoders count wheel rotation: with slip the wheels turn more than the body moves.
        noise = 1.0 + self._rng.gauss(0.0, 0.01 * (slip - 1.0) + 0.002)
        self._ticks[0] += (self._v - self._w * base / 2) * dt * per_m * noise
        self._ticks[1] += (self._v + self._w * base / 2) * dt * per_m * noise
        draw = sum(self._devices[n].current_ma for n in self._active if n in self._devices)
        if self._v or self._w:
            draw += self.robot.draw_ma(WorkType.NAVIGATION)
        self._battery = max(0.0, self._battery - draw * dt / 3600.0)

    def _device(self, name: str) -> Any:
        dev = self._devices.get(name)
        if dev is None:
            raise HalError(f"no device {name!r} on {self.robot.id}", device=name)
        state = self._state[name]
        if state != "ok":
            raise DeviceFailed(f"{self.robot.id}: {name} is {state}", device=name)
        return dev

    def _range(self, heading: float, max_r: float) -> float:
        x0, y0, x1, y1 = self.arena
        c, s = math.cos(heading), math.sin(heading)
        ts = []
        if c > 1e-9:
            ts.append((x1 - self._x) / c)
        if c < -1e-9:
            ts.append((x0 - self._x) / c)
        if s > 1e-9:
            ts.append((y1 - self._y) / s)
        if s < -1e-9:
            ts.append((y0 - self._y) / s)
        d = min([t for t in ts if t >= 0] or [max_r])
        return min(max_r, max(0.02, d + self._rng.gauss(0.0, 0.01)))

    # -- HAL hooks -----------------------------------------------------------
    def _open(self) -> None:
        self._t = self.clock.now()

    def _close(self) -> None:
        self._v = self._w = 0.0

    def _read(self, device: str) -> Any:
        self._advance()
        if device == BATTERY:
            return self._battery
        if device == WHEELS:
            return (self._v, self._w)
        dev = self._device(device)
        self._active.add(device)
        if dev.kind == DeviceClass.ENCODER:
            name = dev.name.lower()
            if "left" in name:
                return int(self._ticks[0])
            if "right" in name:
                return int(self._ticks[1])
            return (int(self._ticks[0]), int(self._ticks[1]))
        if dev.kind in _RANGE:
            side = {"left": math.pi / 2, "right": -math.pi / 2}
            off = next((v for k, v in side.items() if k in dev.name.lower()), 0.0)
            return self._range(self._th + off, _RANGE[dev.kind])
        if dev.kind == DeviceClass.CAMERA:
            level = self._rng.randint(90, 110)
            import numpy as np  # lazy: a peer that never reads a camera does not load numpy (~15 MiB)

            return np.full((60, 80, 3), level, dtype=np.uint8)
        if dev.kind in (DeviceClass.GRIPPER, DeviceClass.ARM):
            return self._grip.get(device, False)
        return 0

    def _write(self, device: str, value: Any) -> None:
        self._advance()
        if device == WHEELS:
            v, w = (float(value[0]), float(value[1]))
            if not (math.isfinite(v) and math.isfinite(w)):
                raise ValueError(f"wheel command must be finite, got {value!r}")
            if self._battery <= 0.0 and (v or w):
                self._v = self._w = 0.0
                raise DeviceFailed(f"{self.robot.id}: battery is flat; the wheels do not turn", op="write", device=WHEELS)
            m = self._attrs[WHEELS]["max_speed_mps"]
            self._v = max(-m, min(m, v))
            self._w = max(-4.0, min(4.0, w))
            return
        dev = self._device(device)
        if dev.kind in (DeviceClass.GRIPPER, DeviceClass.ARM):
            self._grip[device] = value in ("close", True, 1)
            self._active.add(device)
            return
        raise HalError(f"{device} ({dev.kind}) cannot be written", op="write", device=device)

    def _get_attributes(self, device: str) -> Mapping[str, Any]:
        dev = self._devices.get(device)
        if dev is None:
            if device in self._attrs:
                return self._attrs[device]
            raise HalError(f"no device {device!r}", op="get", device=device)
        out: dict[str, Any] = {"kind": str(dev.kind), "model": dev.model, "current_ma": dev.current_ma}
        if dev.kind in _RANGE:
            out["max_range_m"] = _RANGE[dev.kind]
        out.update(self._attrs.get(device, {}))  # what set_attributes set
        return out

    def _set_attributes(self, device: str, attrs: Mapping[str, Any]) -> None:
        if device == "power":
            for name, on in attrs.items():
                (self._active.add if on else self._active.discard)(name)
            return
        self._attrs.setdefault(device, {}).update(attrs)

    def _scan(self) -> tuple[DeviceInfo, ...]:
        return tuple(
            DeviceInfo(
                name=d.name,
                kind=d.kind,
                model=d.model,
                pin=d.pins[0] if d.pins else -1,
                ok=self._state[d.name] == "ok",
                state=self._state[d.name],
            )
            for d in self.robot.devices
        )
