"""Pose estimation of a differential-drive robot: odometry and an EKF.

The state is ``[x, y, theta]``.  Prediction integrates wheel-encoder tick
increments (midpoint rule); its process noise grows with the distance each
wheel travelled and with the wheel-slip factor.  Updates are single range
readings (forward ultrasonic, side sonars) against a map: the expected range
is ray-cast in any :class:`RangeMap` (wall segments known so far,
:class:`SegmentMap`; one matched wall, :class:`WallLine`; or an occupancy
grid, :class:`ubswarm_sim.estimation.mapper.Mapper`), the Jacobian is taken numerically,
and an innovation gate rejects readings that disagree with the estimate (a
robot in the way, an echo lost).  Readings that no sensor can mean (0, max
range) are refused before that by :func:`valid_range`; the paper repeated a
zero reading until it was not zero, which the caller may still do.

A map may do better than ray casts: given ``local(ox, oy, angle, reading,
max_range)`` it names the one wall the reading saw (or none), and the filter
linearises against that wall alone.  Readings whose range jumps under a small
change of pose (a corner, a wall's end), or that graze a wall, are refused.
A wall the robot drew itself carries ``shared_sigma``: the error of the pose
it was drawn from, which the estimate shares; such a wall only tells how far
the robot drifted since, so the update uses only the part of the estimate's
variance that is newer than the wall, and a wall drawn about as uncertain as
the estimate is now tells nothing ("uninformative").

The filter uses only ticks, ranges and the map.  :func:`integrate_odometry`
is the odometry-only estimate for comparison.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb.model import Pose

__all__ = [
    "OdometryParams",
    "RangeSensor",
    "RangeMap",
    "SegmentMap",
    "WallLine",
    "RangeUpdate",
    "PoseEKF",
    "OdometryIntegrator",
    "integrate_odometry",
    "valid_range",
    "wrap_angle",
]

Point = tuple[float, float]
Segment = tuple[Point, Point]


def wrap_angle(a: float) -> float:
    """``a`` in (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True, slots=True)
class OdometryParams:
    """Wheel geometry, encoder resolution and how much to distrust them."""

    ticks_per_rev: int
    wheel_radius: float  # m
    wheel_base: float  # m, between the wheels' contact points
    dist_noise: float = 0.01  # m per sqrt(m) travelled by a wheel (random walk)
    slip: float = 0.03  # std of a wheel's travel as a fraction of it (the slip factor)

    def __post_init__(self) -> None:
        if self.ticks_per_rev <= 0:
            raise ConfigError(f"ticks_per_rev must be > 0, got {self.ticks_per_rev}",
                              entry="OdometryParams.ticks_per_rev")
        if self.wheel_radius <= 0 or self.wheel_base <= 0:
            raise ConfigError("wheel_radius and wheel_base must be > 0 m", entry="OdometryParams")
        if self.dist_noise < 0 or self.slip < 0:
            raise ConfigError("dist_noise and slip must be >= 0", entry="OdometryParams")

    @property
    def metres_per_tick(self) -> float:
        return 2.0 * math.pi * self.wheel_radius / self.ticks_per_rev


def _motion(pose: Sequence[float], sl: float, sr: float, base: float) -> tuple[float, float, float]:
    x, y, th = pose
    ds, dth = (sl + sr) / 2.0, (sr - sl) / base
    mid = th + dth / 2.0
    return (x + ds * math.cos(mid), y + ds * math.sin(mid), wrap_angle(th + dth))


def _as_xyt(pose: Pose | Sequence[float]) -> tuple[float, float, float]:
    if isinstance(pose, Pose):
        return (pose.x, pose.y, pose.theta)
    x, y, t = pose
    return (float(x), float(y), float(t))


def integrate_odometry(
    pose: Pose | Sequence[float], d_left_ticks: int, d_right_ticks: int, odo: OdometryParams
) -> Pose:
    """The pose after the wheels turned by the given tick increments (no correction)."""
    m = odo.metres_per_tick
    x, y, th = _motion(_as_xyt(pose), d_left_ticks * m, d_right_ticks * m, odo.wheel_base)
    return Pose(x, y, th)


class OdometryIntegrator:
    """Dead reckoning from encoder increments, the baseline the EKF must beat."""

    def __init__(self, odo: OdometryParams, pose0: Pose | Sequence[float]) -> None:
        self.odo = odo
        self._pose = Pose(*_as_xyt(pose0))

    @property
    def pose(self) -> Pose:
        return self._pose

    def step(self, d_left_ticks: int, d_right_ticks: int) -> Pose:
        self._pose = integrate_odometry(self._pose, d_left_ticks, d_right_ticks, self.odo)
        return self._pose


@dataclass(frozen=True, slots=True)
class RangeSensor:
    """A range finder mounted on the robot (robot frame: x forward, y left)."""

    name: str
    x: float = 0.0
    y: float = 0.0
    angle: float = 0.0  # rad, beam direction relative to the robot heading
    max_range: float = 4.0  # m; a reading at max range means "no echo"
    min_range: float = 0.03  # m; below this the sensor cannot read (0 is a fault)
    sigma: float = 0.02  # m, noise std at zero range
    sigma_rel: float = 0.01  # extra noise std per metre of range

    def __post_init__(self) -> None:
        if not 0 <= self.min_range < self.max_range:
            raise ConfigError(
                f"sensor {self.name!r}: need 0 <= min_range < max_range, got "
                f"{self.min_range}, {self.max_range}", entry="RangeSensor")
        if self.sigma <= 0 or self.sigma_rel < 0:
            raise ConfigError(f"sensor {self.name!r}: sigma must be > 0 and sigma_rel >= 0",
                              entry="RangeSensor")

    def ray(self, pose: Pose | Sequence[float]) -> tuple[float, float, float]:
        """World origin and direction ``(x, y, angle)`` of the beam for a robot pose."""
        x, y, th = _as_xyt(pose)
        c, s = math.cos(th), math.sin(th)
        return (x + c * self.x - s * self.y, y + s * self.x + c * self.y, th + self.angle)

    def std(self, r: float) -> float:
        return self.sigma + self.sigma_rel * max(r, 0.0)


def valid_range(r: float, sensor: RangeSensor) -> bool:
    """Can ``r`` be a real echo of ``sensor``?  ``False`` for NaN, 0 (the paper's
    ultrasonic fault), anything below ``min_range`` and "no echo" at max range."""
    return math.isfinite(r) and sensor.min_range < r < sensor.max_range * 0.995


@runtime_checkable
class RangeMap(Protocol):
    """Anything that can tell the distance to the first obstacle along a ray.

    A map whose answers are quantised (a grid) should also have a ``resolution``
    attribute (m): the filter then takes its numerical Jacobian over that step.
    """

    def ray_cast(self, x: float, y: float, angle: float, max_range: float) -> float:
        """Distance to the first obstacle, or ``math.inf`` if none within ``max_range``."""
        ...


class SegmentMap:
    """Walls as line segments (world metres), e.g. the walls known so far."""

    def __init__(self, segments: Iterable[Segment] = ()) -> None:
        segs = [((float(a[0]), float(a[1])), (float(b[0]), float(b[1]))) for a, b in segments]
        arr = np.asarray(segs, dtype=np.float64).reshape(-1, 4)
        self._a = arr[:, 0:2]
        self._e = arr[:, 2:4] - arr[:, 0:2]

    def __len__(self) -> int:
        return len(self._a)

    @property
    def segments(self) -> tuple[Segment, ...]:
        b = self._a + self._e
        return tuple(((float(p[0]), float(p[1])), (float(q[0]), float(q[1])))
                     for p, q in zip(self._a, b, strict=True))

    def with_segments(self, more: Iterable[Segment]) -> SegmentMap:
        """A new map with ``more`` walls added."""
        return SegmentMap([*self.segments, *more])

    def ray_cast(self, x: float, y: float, angle: float, max_range: float) -> float:
        if len(self._a) == 0:
            return math.inf
        dx, dy = math.cos(angle), math.sin(angle)
        ex, ey = self._e[:, 0], self._e[:, 1]
        wx, wy = self._a[:, 0] - x, self._a[:, 1] - y
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wx * ey - wy * ex) / den
            s = (wx * dy - wy * dx) / den
        hit = (np.abs(den) > 1e-12) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
        if not hit.any():
            return math.inf
        best = float(t[hit].min())
        return best if best <= max_range else math.inf


class WallLine:
    """One straight wall (a line through ``point`` with unit ``normal`` facing the
    sensor), as a :class:`RangeMap`: what a beam sees of the wall it was matched to.

    ``half_cone > 0`` is a wide beam (a sonar) reading the nearest echo anywhere in
    its cone: the perpendicular distance while the wall's normal lies inside the
    cone, else the distance along the cone's edge nearest to it.  A beam from behind
    the wall, or turned away from it, sees nothing.  How well the wall's place is
    known: ``sigma`` (m), errors of its own, and ``shared_sigma`` (m), the error of
    the pose it was drawn from, which a robot reading its own map shares.
    """

    def __init__(self, point: Point, normal: Point, *, half_cone: float = 0.0, sigma: float = 0.0,
                 shared_sigma: float = 0.0) -> None:
        n = math.hypot(normal[0], normal[1])
        if not n > 0:
            raise ConfigError("a wall's normal must not be zero", entry="WallLine.normal")
        self.point = (float(point[0]), float(point[1]))
        self.normal = (float(normal[0]) / n, float(normal[1]) / n)
        self.half_cone = float(half_cone)
        self.sigma = float(sigma)
        self.shared_sigma = float(shared_sigma)

    def ray_cast(self, x: float, y: float, angle: float, max_range: float) -> float:
        nx, ny = self.normal
        dist = (x - self.point[0]) * nx + (y - self.point[1]) * ny  # sensor to the wall
        if dist <= 0.0:
            return math.inf
        # how far the beam turns from the wall's inward direction (-normal)
        off = wrap_angle(angle - math.atan2(-ny, -nx))
        off = max(0.0, abs(off) - self.half_cone)
        if off >= math.pi / 2 - 1e-6:
            return math.inf
        r = dist / math.cos(off)
        return r if r <= max_range else math.inf


@dataclass(frozen=True, slots=True)
class RangeUpdate:
    """What the filter did with one range reading."""

    sensor: str
    reading: float
    accepted: bool
    reason: str  # "ok", "invalid", "no-wall", "ambiguous", "grazing", "uninformative", "gated"
    expected: float = math.nan
    innovation: float = math.nan
    mahalanobis: float = math.nan


_COV0 = (0.01**2, 0.01**2, (math.pi / 180.0) ** 2)  # 1 cm, 1 degree


class _DiffDriveEKF(ExtendedKalmanFilter):  # type: ignore[misc]
    """filterpy's EKF with the non-linear differential-drive state transition."""

    wheel_base: float = 1.0

    def predict_x(self, u: np.ndarray | float = 0) -> None:
        sl, sr = np.asarray(u, dtype=np.float64).ravel()
        x, y, th = _motion(self.x.ravel(), float(sl), float(sr), self.wheel_base)
        self.x = np.array([[x], [y], [th]])


class PoseEKF:
    """EKF over ``[x, y, theta]`` from encoder ticks and range readings."""

    def __init__(
        self,
        odo: OdometryParams,
        pose0: Pose | Sequence[float],
        cov0: Sequence[float] | np.ndarray = _COV0,
        *,
        gate: float = 3.0,
        jacobian_step: float = 1e-3,
        max_slope: float = 2.0,
        min_new: float = 0.1,
    ) -> None:
        if gate <= 0:
            raise ConfigError(f"gate must be > 0 sigmas, got {gate}", entry="PoseEKF.gate")
        if max_slope <= 0 or not 0 < min_new <= 1:
            raise ConfigError(f"need max_slope > 0 and 0 < min_new <= 1, got {max_slope}, {min_new}",
                              entry="PoseEKF")
        self.odo = odo
        self.gate = float(gate)
        self.max_slope = float(max_slope)
        self.min_new = float(min_new)
        self._h = float(jacobian_step)
        self._slip = odo.slip
        kf = _DiffDriveEKF(dim_x=3, dim_z=1)
        kf.wheel_base = odo.wheel_base
        kf.x = np.array(_as_xyt(pose0), dtype=np.float64).reshape(3, 1)
        cov = np.asarray(cov0, dtype=np.float64)
        kf.P = np.diag(cov) if cov.ndim == 1 else cov.copy()
        self._kf = kf
        self.accepted = 0
        self.rejected = 0

    # --- state -------------------------------------------------------------
    @property
    def pose(self) -> Pose:
        x, y, th = self._kf.x.ravel()
        return Pose(float(x), float(y), float(th))

    @property
    def cov(self) -> np.ndarray:
        return np.array(self._kf.P, copy=True)

    @property
    def slip(self) -> float:
        return self._slip

    def set_slip(self, slip: float) -> None:
        """Update the wheel-slip factor (e.g. from the robot's measured slip)."""
        if slip < 0:
            raise ConfigError(f"slip must be >= 0, got {slip}", entry="PoseEKF.set_slip")
        self._slip = float(slip)

    def widen(self, var: Sequence[float]) -> None:
        """Add ``var`` (x, y, theta variances) to the covariance: the estimate is known to be off
        by more than it believes (e.g. a run of readings gated out against a known map)."""
        self._kf.P = self._kf.P + np.diag(np.asarray(var, dtype=np.float64))

    def widen_across(self, var: float, most: float = math.inf) -> None:
        """Add ``var`` to the position variance across the robot's heading only, up to ``most``
        (m^2) there: it may have been pushed sideways, which no encoder counts (a skid under a
        load dragged across the line)."""
        th = self.pose.theta
        n = np.array([-math.sin(th), math.cos(th), 0.0])
        add = min(var, most - float(n @ self._kf.P @ n))
        if add > 0:
            self._kf.P = self._kf.P + add * np.outer(n, n)

    # --- prediction ----------------------------------------------------------
    def predict(self, d_left_ticks: int, d_right_ticks: int) -> Pose:
        m = self.odo.metres_per_tick
        sl, sr = d_left_ticks * m, d_right_ticks * m
        b = self.odo.wheel_base
        th = float(self._kf.x[2, 0])
        ds, dth = (sl + sr) / 2.0, (sr - sl) / b
        mid = th + dth / 2.0
        c, s = math.cos(mid), math.sin(mid)
        self._kf.F = np.array([[1.0, 0.0, -ds * s], [0.0, 1.0, ds * c], [0.0, 0.0, 1.0]])
        g = np.array([
            [0.5 * c + ds * s / (2 * b), 0.5 * c - ds * s / (2 * b)],
            [0.5 * s - ds * c / (2 * b), 0.5 * s + ds * c / (2 * b)],
            [-1.0 / b, 1.0 / b],
        ])
        # tick quantisation is left out: the encoders count whole ticks of the *total*
        # travel, so its error stays below one tick instead of adding up step by step
        var = [self.odo.dist_noise**2 * abs(w) + (self._slip * w) ** 2 for w in (sl, sr)]
        self._kf.Q = g @ np.diag(var) @ g.T + np.diag([1e-10, 1e-10, 1e-10])
        self._kf.predict(u=np.array([sl, sr]))
        self._kf.x[2, 0] = wrap_angle(float(self._kf.x[2, 0]))
        return self.pose

    # --- correction ----------------------------------------------------------
    def _cast(self, sensor: RangeSensor, range_map: RangeMap, st: np.ndarray) -> float:
        ox, oy, ang = sensor.ray((float(st[0]), float(st[1]), float(st[2])))
        return range_map.ray_cast(ox, oy, ang, sensor.max_range)

    def expected_range(self, sensor: RangeSensor, range_map: RangeMap,
                       state: np.ndarray | None = None) -> float:
        """Range ``sensor`` should read from ``state`` (default: the estimate)."""
        st = self._kf.x.ravel() if state is None else np.asarray(state).ravel()
        return self._cast(sensor, range_map, st)

    def update_range(self, sensor: RangeSensor, reading: float, range_map: RangeMap) -> RangeUpdate:
        """Correct the pose with one reading, unless it is invalid, cannot be
        linearised, tells less than the estimate knows, or is gated out."""
        if not valid_range(reading, sensor):
            return self._reject(RangeUpdate(sensor.name, reading, False, "invalid"))
        x0 = self._kf.x.ravel().copy()
        local = getattr(range_map, "local", None)
        if local is not None:  # the map picks the wall this reading saw, once
            wall = local(*sensor.ray((float(x0[0]), float(x0[1]), float(x0[2]))), reading, sensor.max_range)
            if wall is None:
                return self._reject(RangeUpdate(sensor.name, reading, False, "no-wall"))
            range_map = wall
        expected = self._cast(sensor, range_map, x0)
        if not math.isfinite(expected) or expected >= sensor.max_range * 0.995:
            return self._reject(RangeUpdate(sensor.name, reading, False, "no-wall"))
        # a grid's ranges are piecewise constant: difference over at least a cell
        cell = float(getattr(range_map, "resolution", 0.0))
        h = max(self._h, cell)
        jac = np.zeros((1, 3))
        for i, step_i in enumerate((h, h, h / max(expected, 1.0))):
            step = np.zeros(3)
            step[i] = step_i
            hp = self.expected_range(sensor, range_map, x0 + step)
            hm = self.expected_range(sensor, range_map, x0 - step)
            # across a corner, a wall's end or a gap the range jumps: the two one-sided
            # differences disagree and a straight line through them would be a lie
            if (not (math.isfinite(hp) and math.isfinite(hm))
                    or abs((hp - expected) - (expected - hm)) > 2.0 * cell + 2.0 * self._h):
                return self._reject(RangeUpdate(sensor.name, reading, False, "ambiguous",
                                                expected=expected))
            jac[0, i] = (hp - hm) / (2.0 * step_i)
        # a beam that grazes a wall (incidence past ~60 degrees) ranges mostly its own angle
        if math.hypot(jac[0, 0], jac[0, 1]) > self.max_slope:
            return self._reject(RangeUpdate(sensor.name, reading, False, "grazing", expected=expected))
        P = self._kf.P
        ph = P @ jac.T
        hph = float((jac @ ph)[0, 0])
        innov = reading - expected
        # a wall we drew ourselves shares our error from when we drew it (shared_sigma):
        # the reading only tells how far we drifted since, the part of our variance that
        # is new; a wall drawn about as uncertain as we are now tells nothing
        shared = float(getattr(range_map, "shared_sigma", 0.0))
        new = 1.0 - shared**2 / hph if hph > 0 else 0.0
        if new < self.min_new:
            return self._reject(RangeUpdate(sensor.name, reading, False, "uninformative",
                                            expected, innov))
        r_var = sensor.std(reading) ** 2 + float(getattr(range_map, "sigma", 0.0)) ** 2
        s_var = new * hph + r_var
        maha = abs(innov) / math.sqrt(s_var)
        if maha > self.gate:
            return self._reject(RangeUpdate(sensor.name, reading, False, "gated", expected,
                                            innov, maha))
        gain = new * ph / s_var
        self._kf.x = self._kf.x + gain * innov
        p_new = P + s_var * (gain @ gain.T) - new * (gain @ ph.T + ph @ gain.T)
        self._kf.P = 0.5 * (p_new + p_new.T)
        self._kf.x[2, 0] = wrap_angle(float(self._kf.x[2, 0]))
        self.accepted += 1
        return RangeUpdate(sensor.name, reading, True, "ok", expected, innov, maha)

    def update_ranges(
        self, readings: Iterable[tuple[RangeSensor, float]], range_map: RangeMap
    ) -> list[RangeUpdate]:
        return [self.update_range(s, r, range_map) for s, r in readings]

    def _reject(self, res: RangeUpdate) -> RangeUpdate:
        self.rejected += 1
        return res
