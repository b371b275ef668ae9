"""The mapping experiment: robots explore a building, a base station maps it.

Each robot holds one or more ``explore_*`` sub-tasks (a region around the
sub-task's location) and runs the ``explore`` behaviour (:func:`explore`):

* **Pose.**  A :class:`~ubswarm_sim.estimation.ekf.PoseEKF` predicts from the wheel
  encoders (ticks scaled by the robot's known slip factor ``w`` from the
  knowledge base) and corrects with range readings against the robot's *own*
  map of what it has seen so far.  Why its own map and not the base
  station's: it is there at once (no round trip, no grid on the wire), it
  keeps working when the link drops, and it is consistent with the robot's
  own errors, so an update corrects drift since the robot last saw that wall
  instead of fighting another robot's offset.  The base station's map is the
  shared product; the robot's map is its working memory: an occupancy grid
  plus, per cell, the echo seen there from the best-known pose and how well
  that pose was known.  A reading is matched to the straight wall those
  echoes form near its end (:class:`GridWalls`); a wall drawn from a pose
  about as uncertain as the estimate is now cannot correct it (see
  :mod:`ubswarm_sim.estimation.ekf`).
* **Readings.**  The top ultrasonic pans on its servo through ``sweep``
  directions every ``scan_period_s``; side sonars (experiment 2) read every
  tick.  The URM V3.2 sometimes reads 0: the reading is repeated up to
  ``zero_retries`` times and every zero is counted; a reading that stays 0
  is dropped, never mapped.  With ``fuse = "average"`` the top ultrasonic
  pointing sideways and the side sonar on that side are fused by their
  inverse variances (the paper's average, weighted) for the map; the EKF
  takes each sensor alone, a sonar as the nearest echo over its wide cone,
  and only from a wall that faces it (one its cone's edge meets could lose
  to anything else in the cone).
* **Motion.**  Nearest-frontier exploration inside the region on the robot's
  grid (a wavefront over cells not near an obstacle, unknown counted
  passable), with a reactive stop when the beam ahead sees something close.
  A sub-task is done when the region has no reachable frontier left or its
  ``duration_s`` is over.
* **Mesh.**  Every step's readings travel as one :class:`Scan` (estimated
  pose, covariance, readings) through the robot's outbox on
  ``robot/<rid>/scan`` to the
  :class:`~ubswarm_sim.experiments.mapping.basestation.BaseStation`, which builds the one map.

:func:`~.scenario.run_mapping` runs a whole experiment on a real loopback
Zenoh mesh (one driven proxy per robot plus the base station) and measures
the map against the true walls (ground truth is read **only** there).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from ubswarm_mesh.errors import ConfigError, DeviceFailed, HalError
from ubswarm_mesh.hal.base import WHEELS, Hal
from ubswarm_mesh.kb.model import DeviceClass, Mission, Pose, Robot
from ubswarm_mesh.mesh.behaviours import BehaviourContext, Step, StepFn
from ubswarm_mesh.wire.messages import RangeReading, RobotState, Scan

from ...estimation.ekf import (
    OdometryIntegrator,
    OdometryParams,
    PoseEKF,
    RangeSensor,
    WallLine,
    valid_range,
    wrap_angle,
)
from ...estimation.mapper import Mapper
from .basestation import WIDE_BEAM_RAD, insert_beam

__all__ = [
    "BEHAVIOUR",
    "MappingConfig",
    "ConeMap",
    "GridWalls",
    "RobotMapping",
    "ExploreBehaviour",
    "explore",
    "mapping_of",
    "read_range",
    "distance_field",
]

log = logging.getLogger(__name__)

BEHAVIOUR = "explore"  # its entry point in ``ubswarm.behaviours``
SCAN_RATE_HZ = 10.0  # the stream rate a first scan announces (one scan per step after it)
_RANGERS = (DeviceClass.ULTRASONIC, DeviceClass.SONAR, DeviceClass.INFRARED)


# --- configuration -------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class MappingConfig:
    """The ``[scenario]`` parameters of a mapping mission."""

    world: str = "building"
    building_m: tuple[float, float] = (8.0, 6.0)
    scan_period_s: float = 0.5  # one full pan of the top ultrasonic
    sweep: int = 16  # directions per pan
    fuse: str = "ultrasonic"  # "ultrasonic": each reading alone; "average": fuse overlapping beams
    zero_retries: int = 5
    region_m: tuple[float, float] | None = None  # half-size of a sub-task's region; None: building / 4
    resolution: float = 0.05
    ekf_updates: int = 2  # range updates per tick at most (they share the map's errors)
    map_sigma_m: float = 0.01  # extra std of a kept echo's place, on top of its reading and its pose
    update_max_m: float = 3.0  # only readings shorter than this correct the pose
    margin_m: float = 0.3  # map margin around the building

    @classmethod
    def from_mission(cls, mission: Mission) -> MappingConfig:
        def bad(key: str, why: str) -> ConfigError:
            return ConfigError(why, file=mission.source, entry=f"[scenario] {key}")

        p = dict(mission.params)
        kw: dict[str, Any] = {"world": mission.scenario or "building"}
        if "building_m" in p:
            v = p["building_m"]
            if not (isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, int | float) and x > 0 for x in v)):
                raise bad("building_m", f"must be [width, height] in metres, both > 0; got {v!r}")
            kw["building_m"] = (float(v[0]), float(v[1]))
        if "region_m" in p:
            v = p["region_m"]
            if not (isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, int | float) and x > 0 for x in v)):
                raise bad("region_m", f"must be [half_width, half_height] in metres; got {v!r}")
            kw["region_m"] = (float(v[0]), float(v[1]))
        for key, lo in (("scan_period_s", 1e-3), ("resolution", 1e-3), ("map_sigma_m", 0.0), ("update_max_m", 0.1)):
            if key in p:
                v = p[key]
                if isinstance(v, bool) or not isinstance(v, int | float) or v < lo:
                    raise bad(key, f"must be a number >= {lo}; got {v!r}")
                kw[key] = float(v)
        for key, lo in (("sweep", 1), ("zero_retries", 0), ("ekf_updates", 0)):
            if key in p:
                v = p[key]
                if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                    raise bad(key, f"must be an integer >= {lo}; got {v!r}")
                kw[key] = v
        if "fuse" in p:
            if p["fuse"] not in ("ultrasonic", "average"):
                raise bad("fuse", f"must be \"ultrasonic\" or \"average\"; got {p['fuse']!r}")
            kw["fuse"] = p["fuse"]
        return cls(**kw)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        m = self.margin_m
        return (-m, -m, self.building_m[0] + m, self.building_m[1] + m)

    def region(self, location: tuple[float, float] | None) -> tuple[float, float, float, float]:
        w, h = self.building_m
        if location is None:
            return (0.0, 0.0, w, h)
        hw, hh = self.region_m or (w / 4.0, h / 4.0)
        return (location[0] - hw, location[1] - hh, location[0] + hw, location[1] + hh)


# --- sensing -------------------------------------------------------------------

class ConeMap:
    """Ray casts in a snapshot of a grid's occupied cells, the nearest echo over a cone.

    ``half_cone = 0`` is a plain ray.  A wide-beam sensor (sonar) reads the nearest
    echo anywhere in its cone, so its expected range is the minimum over ``rays``
    directions across it; all rays are cast at once.  Follows the
    :class:`~ubswarm_sim.estimation.ekf.RangeMap` protocol (with ``resolution``).
    """

    def __init__(self, mapper: Mapper, half_cone: float = 0.0, rays: int = 5,
                 occupied: np.ndarray | None = None) -> None:
        self.resolution = mapper.resolution
        self._occ = mapper.occupied_mask() if occupied is None else occupied
        self._x0, self._y0 = mapper.bounds[0], mapper.bounds[1]
        offs = [0.0] if rays <= 1 or half_cone <= 0 else np.linspace(-half_cone, half_cone, rays)
        self._offsets = np.asarray(offs, dtype=np.float64)[:, None]
        self._t: dict[float, np.ndarray] = {}

    def ray_cast(self, x: float, y: float, angle: float, max_range: float) -> float:
        t = self._t.get(max_range)
        if t is None:
            step = self.resolution / 2.0
            t = self._t[max_range] = np.arange(0.0, max_range + step, step)
        ang = angle + self._offsets
        cols = np.floor((x + t * np.cos(ang) - self._x0) / self.resolution).astype(np.intp)
        rows = np.floor((y + t * np.sin(ang) - self._y0) / self.resolution).astype(np.intp)
        ny, nx = self._occ.shape
        inside = (rows >= 0) & (rows < ny) & (cols >= 0) & (cols < nx)
        occ = np.zeros(rows.shape, dtype=bool)
        occ[inside] = self._occ[rows[inside], cols[inside]]
        hit = occ.any(axis=1)
        if not hit.any():
            return math.inf
        first = occ.argmax(axis=1)[hit]
        # the echo lies inside the hit cell, on average half a cell past where the ray enters
        return float(t[first].min()) + 0.5 * self.resolution


class GridWalls:
    """The echoes a robot kept, seen as short straight walls, for the EKF (a
    :class:`~ubswarm_sim.estimation.ekf.RangeMap` with ``local``).

    A grid drawn by one panning beam has walls of scattered cells: a ray cast
    through it slips between them or stops at a stray one, and its range jumps
    with every centimetre of pose; and a cell's centre is not where the echo was.
    So the robot keeps, per cell, the echo itself (``echo_xy``) with the std of the
    pose it was seen from (``echo_sigma``, ``inf`` where none), and a reading is
    matched once: the kept echo nearest to where the reading ends (within
    ``match_m``) and those around it (within ``fit_m``) must lie on a thin straight
    line, and the beam is then ranged against that line
    (:class:`~ubswarm_sim.estimation.ekf.WallLine`), smoothly.  A blob, a corner or too few
    echoes match nothing; so do echoes in cells the grid (``free``) has since seen
    empty (a robot that moved away) and walls whose sensor side is not known free.
    """

    def __init__(self, mapper: Mapper, echo_xy: np.ndarray, echo_sigma: np.ndarray, free: np.ndarray, *,
                 half_cone: float = 0.0, match_m: float = 0.3, fit_m: float = 0.2, min_echoes: int = 4,
                 min_length_m: float = 0.15, max_spread_m: float = 0.04, surface_m: float = 0.06) -> None:
        self.mapper, self._xy, self._sigma, self._free = mapper, echo_xy, echo_sigma, free
        self.half_cone = half_cone
        self.match_m, self.fit_m, self.surface_m = match_m, fit_m, surface_m
        self.min_echoes, self.min_length_m, self.max_spread_m = min_echoes, min_length_m, max_spread_m

    def ray_cast(self, x: float, y: float, angle: float, max_range: float) -> float:
        """The grid's plain ray cast (what :meth:`local` improves on)."""
        occ = np.isfinite(self._sigma) & ~self._free
        return ConeMap(self.mapper, self.half_cone, occupied=occ).ray_cast(x, y, angle, max_range)

    def local(self, ox: float, oy: float, angle: float, reading: float, max_range: float) -> WallLine | None:
        m = self.mapper
        px, py = ox + reading * math.cos(angle), oy + reading * math.sin(angle)
        k = int(math.ceil((self.match_m + self.fit_m) / m.resolution))
        r0, c0 = (int(v) for v in m.cell_of(px, py))
        rs, cs = max(0, r0 - k), max(0, c0 - k)
        win = (slice(rs, max(rs, r0 + k + 1)), slice(cs, max(cs, c0 + k + 1)))
        rows, cols = np.nonzero(np.isfinite(self._sigma[win]) & ~self._free[win])
        if len(rows) == 0:
            return None
        rows, cols = rows + rs, cols + cs
        pts = self._xy[rows, cols]
        d = np.hypot(pts[:, 0] - px, pts[:, 1] - py)
        near = int(np.argmin(d))
        if d[near] > self.match_m:
            return None
        sel = np.flatnonzero(np.hypot(pts[:, 0] - pts[near, 0], pts[:, 1] - pts[near, 1]) <= self.fit_m)
        if len(sel) < self.min_echoes:
            return None
        # a wall seen from both sides is two surfaces a wall's thickness apart: keep the
        # one facing the sensor (the echoes nearest to it across the wall), then fit again
        c, n, _, _ = _fit_line(pts[sel], (ox, oy))
        off = (pts[sel] - c) @ n
        sel = sel[off >= off.max() - self.surface_m]
        if len(sel) < self.min_echoes:
            return None
        c, n, _, _ = _fit_line(pts[sel], (ox, oy))
        # a corner, or a wall and something standing at it, is no line: nearly all the
        # echoes must lie close to it
        close = sel[np.abs((pts[sel] - c) @ n) <= self.max_spread_m]
        if len(close) < max(self.min_echoes, 0.8 * len(sel)):
            return None
        sel = close
        c, n, spread, length = _fit_line(pts[sel], (ox, oy))
        if spread > 0.5 * self.max_spread_m or length < self.min_length_m:
            return None
        if self.half_cone > 0.0 and abs(wrap_angle(angle - math.atan2(-n[1], -n[0]))) > self.half_cone:
            return None  # a wide beam meets this wall only with its cone's edge: any echo could win
        # and the sensor's side of it must be known free: else it is the back of a wall,
        # or a wall seen through one
        t = np.array([-n[1], n[0]])
        probes = c + 2.5 * m.resolution * n + np.outer((-0.1, 0.0, 0.1), t)
        pr, pc = m.cell_of(probes[:, 0], probes[:, 1])
        ok = (pr >= 0) & (pr < m.ny) & (pc >= 0) & (pc < m.nx)
        if int(self._free[pr[ok], pc[ok]].sum()) < 2:
            return None
        sig = self._sigma[rows[sel], cols[sel]]
        return WallLine((float(c[0]), float(c[1])), (float(n[0]), float(n[1])), half_cone=self.half_cone,
                        sigma=spread / math.sqrt(len(sel)), shared_sigma=float(np.median(sig)))


def _fit_line(pts: np.ndarray, toward: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Least-squares line through ``pts``: centroid, unit normal facing ``toward``,
    rms distance of the points to it and the length they span."""
    c = pts.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((pts - c).T))
    n = v[:, 0]
    if (toward[0] - c[0]) * n[0] + (toward[1] - c[1]) * n[1] < 0:
        n = -n
    return c, n, math.sqrt(max(float(w[0]), 0.0)), math.sqrt(12.0 * max(float(w[1]), 0.0))


def read_range(hal: Hal, device: str, retries: int) -> tuple[float | None, int]:
    """Read a ranger, repeating a 0 reading up to ``retries`` times (the paper's fix).

    Returns ``(reading or None if it stayed 0, zeros seen)``.
    """
    zeros = 0
    for _ in range(retries + 1):
        r = float(hal.read(device))
        if r != 0.0:
            return r, zeros
        zeros += 1
    return None, zeros


@dataclass(frozen=True, slots=True)
class _Ranger:
    device: str
    kind: DeviceClass
    sensor: RangeSensor  # at its resting mount angle
    half_cone: float
    pans: bool  # a top-mounted ultrasonic on a servo


def _rangers(robot: Robot, hal: Hal) -> list[_Ranger]:
    out = []
    for d in robot.devices:
        if d.kind not in _RANGERS:
            continue
        a = hal.get_attributes(d.name)
        mx, my = float(a.get("mount_x", 0.0)), float(a.get("mount_y", 0.0))
        sensor = RangeSensor(
            d.name, mx, my, float(a.get("mount_angle", 0.0)),
            max_range=float(a["max_range_m"]), min_range=float(a["min_range_m"]) * 1.001,  # a clipped reading is no echo
            sigma=max(1e-3, float(a.get("noise_sigma_m", 0.02)), float(a.get("resolution_m", 0.0))),
            sigma_rel=float(a.get("noise_rel", 0.01)),
        )
        pans = d.kind is DeviceClass.ULTRASONIC and abs(mx) < 1e-3 and abs(my) < 1e-3
        out.append(_Ranger(d.name, d.kind, sensor, 0.5 * float(a.get("fov_rad", 0.0)), pans))
    return out


class RobotMapping:
    """One robot's estimator, sensors and working map; lives across its sub-tasks."""

    def __init__(self, robot: Robot, hal: Hal, cfg: MappingConfig, pose0: Pose, outbox: Any = None) -> None:
        self.robot, self.hal, self.cfg, self.outbox = robot, hal, cfg, outbox
        self.sent = 0  # scans published
        self._last_sense: float | None = None
        w = hal.get_attributes(WHEELS)
        slip = max(1.0, robot.slip)
        # encoders over-read by the slip factor: scale it out; its spread is process noise
        self.odo = OdometryParams(
            int(w["ticks_per_rev"]), float(w["wheel_radius_m"]) / slip, float(w["wheel_base_m"]),
            dist_noise=0.002, slip=0.01 + (0.004 + 0.15 * (slip - 1.0)) / slip,
        )
        self.ekf = PoseEKF(self.odo, pose0, gate=3.0)
        self.dead = OdometryIntegrator(self.odo, pose0)
        self.map = Mapper(cfg.bounds, cfg.resolution)
        self.rangers = _rangers(robot, hal)
        self.speed = min(robot.speed_mps, float(w.get("max_speed_mps", robot.speed_mps)))
        self.max_omega = float(w.get("max_omega_radps", 2.0))
        self.zeros = 0  # zero readings seen (each retried)
        self.dropped = 0  # readings that stayed 0 after every retry
        self.readings = 0
        self.front: tuple[float, float] = (math.inf, -math.inf)  # (range ahead, time)
        self._ticks: tuple[int, int] | None = None
        self._pan_t: float | None = None
        self._pan_i = 0
        self._upd = 0
        self._map_sigma = cfg.map_sigma_m
        # per cell: the echo kept there (world x, y) and the std of the pose it was seen
        # from (inf: no echo yet)
        self._echo_xy = np.zeros((*self.map.shape, 2))
        self._echo_sigma = np.full(self.map.shape, np.inf)

    def _read_ticks(self) -> tuple[int, int] | None:
        encs = [d for d in self.robot.devices if d.kind is DeviceClass.ENCODER]
        if not encs:
            return None
        if len(encs) == 1:
            left, right = self.hal.read(encs[0].name)
        else:
            side = {("left" if "left" in d.name.lower() else "right"): d.name for d in encs}
            left, right = self.hal.read(side["left"]), self.hal.read(side["right"])
        return int(left), int(right)

    def _pan_angles(self, now: float) -> list[float]:
        """The pan directions due since the last tick (rate-independent)."""
        n = self.cfg.sweep
        step_t = self.cfg.scan_period_s / n
        if self._pan_t is None:
            self._pan_t = now - step_t
        out = []
        while self._pan_t + step_t <= now + 1e-9 and len(out) < n:
            self._pan_t += step_t
            out.append(wrap_angle(2.0 * math.pi * self._pan_i / n))
            self._pan_i = (self._pan_i + 1) % n
        if len(out) == n:  # fell behind: restart the phase
            self._pan_t = now
        return out

    def sense(self, ctx: BehaviourContext, now: float) -> None:
        """One tick: predict from the encoders, read, correct, map, publish."""
        ticks = self._read_ticks()
        if ticks is not None:
            if self._ticks is not None:
                dl, dr = ticks[0] - self._ticks[0], ticks[1] - self._ticks[1]
                self.ekf.predict(dl, dr)
                self.dead.step(dl, dr)
            self._ticks = ticks
            ctx.odometry.update(ticks)  # keeps the proxy's travelled distance for its stuck check
        beams: list[tuple[RangeSensor, float, float]] = []  # (sensor at its angle, range, half cone)
        for rg in self.rangers:
            angles = self._pan_angles(now) if rg.pans else [rg.sensor.angle]
            for ang in angles:
                if rg.pans:
                    self.hal.set_attributes(rg.device, mount_angle=ang)
                r, z = read_range(self.hal, rg.device, self.cfg.zero_retries)
                self.zeros += z
                self.readings += 1
                if r is None:
                    self.dropped += 1
                    continue
                beams.append((replace(rg.sensor, angle=ang), r, rg.half_cone))
        # the filter takes each sensor as it is (its own noise, its own cone); the
        # paper's average is for the map
        self._correct(beams)
        pose = self.ekf.pose
        for s, r, cone in beams:
            if cone <= WIDE_BEAM_RAD and valid_range(r, s):
                self._keep_echo(s, r)
        if self.cfg.fuse == "average":
            beams = _fuse(beams)
        for s, r, cone in beams:
            insert_beam(self.map, (pose.x, pose.y, pose.theta), s, r, cone, robot=self.robot.id)
            if abs(wrap_angle(s.angle)) < math.radians(20) and valid_range(r, s):
                self.front = (r, now)
            elif abs(wrap_angle(s.angle)) < math.radians(20):
                self.front = (s.max_range, now)
        ctx.odometry.x, ctx.odometry.y, ctx.odometry.theta = pose.x, pose.y, pose.theta
        # one scan per step: its stream rate is the rate this behaviour is stepped at
        last, self._last_sense = self._last_sense, now
        rate = 1.0 / (now - last) if last is not None and now > last else SCAN_RATE_HZ
        if self.outbox is not None:
            self.sent += 1
            self.outbox.send(Scan(
                self.robot.id, now, pose.x, pose.y, pose.theta,
                tuple(float(v) for v in self.ekf.cov.ravel()),
                tuple(RangeReading(s.name, r, s.max_range, s.x, s.y, s.angle, s.std(r), c) for s, r, c in beams),
                self.zeros,
            ), rate_hz=rate)

    def _keep_echo(self, s: RangeSensor, r: float) -> None:
        """Keep where a narrow beam's echo lies (not just its cell) and how well the pose
        it was seen from was known: the estimate's position std and its heading std at
        the echo's distance.  A cell keeps the echo seen from the best-known pose."""
        pose = self.ekf.pose
        ox, oy, ang = s.ray((pose.x, pose.y, pose.theta))
        ex, ey = ox + r * math.cos(ang), oy + r * math.sin(ang)
        row, col = (int(v) for v in self.map.cell_of(ex, ey))
        if not (0 <= row < self.map.ny and 0 <= col < self.map.nx):
            return
        cov = self.ekf.cov
        pos_var = float(np.linalg.eigvalsh(cov[:2, :2])[-1])
        sigma = math.sqrt(pos_var + ((ex - pose.x) ** 2 + (ey - pose.y) ** 2) * float(cov[2, 2]))
        if sigma < self._echo_sigma[row, col]:
            self._echo_sigma[row, col] = sigma
            self._echo_xy[row, col] = (ex, ey)

    def _correct(self, beams: Sequence[tuple[RangeSensor, float, float]]) -> None:
        if not beams or self.cfg.ekf_updates == 0:
            return
        usable = [b for b in beams if valid_range(b[1], b[0]) and b[1] <= self.cfg.update_max_m]
        if not usable:
            return
        k = self._upd % len(usable)  # rotate so every direction gets its turn
        self._upd += 1
        free = self.map.free_mask()
        views: dict[float, GridWalls] = {}
        for s, r, cone in (usable[k:] + usable[:k])[: self.cfg.ekf_updates]:
            c = cone if cone > WIDE_BEAM_RAD else 0.0
            m = views.get(c) or views.setdefault(
                c, GridWalls(self.map, self._echo_xy, self._echo_sigma, free, half_cone=c))
            # a wall far beyond the reading would be gated anyway: cast short
            s = replace(s, sigma=math.hypot(s.sigma, self._map_sigma), max_range=min(s.max_range, r + 0.75))
            self.ekf.update_range(s, r, m)


def _fuse(beams: list[tuple[RangeSensor, float, float]]) -> list[tuple[RangeSensor, float, float]]:
    """Fuse a narrow beam with a wide one pointing the same way (inverse-variance average)."""
    out: list[tuple[RangeSensor, float, float]] = []
    used: set[int] = set()
    for i, (s1, r1, c1) in enumerate(beams):
        if i in used:
            continue
        for j in range(i + 1, len(beams)):
            s2, r2, c2 = beams[j]
            if j in used or not (valid_range(r1, s1) and valid_range(r2, s2)):
                continue
            if abs(wrap_angle(s1.angle - s2.angle)) > max(c1, c2, math.radians(5)):
                continue
            # both as ranges from the narrow beam's origin: mounts differ (centre vs side)
            narrow, cone = (s1, c1) if c1 <= c2 else (s2, c2)
            ux, uy = math.cos(narrow.angle), math.sin(narrow.angle)
            a1 = r1 + (s1.x - narrow.x) * ux + (s1.y - narrow.y) * uy
            a2 = r2 + (s2.x - narrow.x) * ux + (s2.y - narrow.y) * uy
            v1, v2 = s1.std(a1) ** 2, s2.std(a2) ** 2
            if abs(a1 - a2) > 3.0 * math.sqrt(v1 + v2):
                continue  # they saw different things: keep both
            r = (a1 / v1 + a2 / v2) / (1 / v1 + 1 / v2)
            sigma = math.sqrt(1.0 / (1 / v1 + 1 / v2))
            out.append((replace(narrow, name=f"{s1.name}+{s2.name}", sigma=max(1e-3, sigma), sigma_rel=0.0), r, cone))
            used.update((i, j))
            break
        else:
            out.append(beams[i])
    return out


# --- a robot's mapping state, in its behaviour memory ------------------------------

_STORE_KEY = "mapping"


def mapping_of(store: dict[str, Any]) -> RobotMapping | None:
    """The mapping state a robot's behaviour memory holds (None until it explored)."""
    return store.get(_STORE_KEY)


def _state_for(ctx: BehaviourContext) -> RobotMapping:
    st = ctx.store.get(_STORE_KEY)
    if st is None:
        cfg = MappingConfig.from_mission(ctx.mission)
        st = ctx.store[_STORE_KEY] = RobotMapping(ctx.robot, ctx.hal, cfg, ctx.odometry.pose, ctx.outbox)
    return st


# --- motion ------------------------------------------------------------------------

_K8 = np.ones((3, 3), np.uint8)


def distance_field(passable: np.ndarray, start: tuple[int, int], max_steps: int = 100_000) -> np.ndarray:
    """8-connected step count from ``start`` over ``passable`` cells (-1: unreachable)."""
    dist = np.full(passable.shape, -1, np.int32)
    if not (0 <= start[0] < passable.shape[0] and 0 <= start[1] < passable.shape[1]):
        return dist
    front = np.zeros(passable.shape, np.uint8)
    front[start] = 1
    dist[start] = 0
    seen = front.astype(bool)
    k = 0
    while k < max_steps:
        k += 1
        grown = cv2.dilate(front, _K8).astype(bool) & passable & ~seen
        if not grown.any():
            break
        dist[grown] = k
        seen |= grown
        front = grown.astype(np.uint8)
    return dist


def _descend(dist: np.ndarray, goal: tuple[int, int]) -> list[tuple[int, int]]:
    """The cells from ``goal`` back to the field's source, following decreasing distance."""
    path = [goal]
    r, c = goal
    ny, nx = dist.shape
    while dist[r, c] > 0:
        d = dist[r, c]
        best = None
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr or dc) and 0 <= rr < ny and 0 <= cc < nx and dist[rr, cc] == d - 1:
                    best = (rr, cc)
                    if dr == 0 or dc == 0:
                        break
            if best is not None and (best[0] == r or best[1] == c):
                break
        if best is None:
            break
        r, c = best
        path.append(best)
    path.reverse()
    return path


class ExploreBehaviour:
    """Explore the sub-task's region (see the module docstring); a :class:`Behaviour`."""

    REPLAN_S = 2.0
    CLEARANCE_M = 0.2
    STOP_M = 0.22
    MIN_S = 10.0  # explore at least this long before calling a region done

    def __init__(self) -> None:
        self._started: float | None = None
        self._path: list[tuple[float, float]] = []
        self._planned = -math.inf
        self._goal: tuple[int, int] | None = None
        self._banned: set[tuple[int, int]] = set()
        self._progress_check: tuple[float, float, float] | None = None  # (t, x, y)
        self._exhausted = False

    def step(self, ctx: BehaviourContext, now: float) -> Step:
        try:
            st = _state_for(ctx)
            if self._started is None:
                self._started = now
            st.sense(ctx, now)
            elapsed = now - self._started
            if now - self._planned >= self.REPLAN_S or not self._path:
                self._plan(st, ctx, now)
            if elapsed >= ctx.subtask.duration_s or (self._exhausted and elapsed >= self.MIN_S):
                ctx.hal.write(WHEELS, (0.0, 0.0))
                return Step(1.0, RobotState.IDLE, done=True)
            self._drive(st, now)
        except DeviceFailed as exc:
            ctx.hal.write(WHEELS, (0.0, 0.0))
            return Step(0.0, RobotState.FAILED, failed=exc.device or "?")
        frac = min(0.99, elapsed / ctx.subtask.duration_s) if ctx.subtask.duration_s > 0 else 0.99
        return Step(frac, RobotState.WORKING)

    def _plan(self, st: RobotMapping, ctx: BehaviourContext, now: float) -> None:
        self._planned = now
        m = st.map
        occ = m.occupied_mask().astype(np.uint8)
        rad = max(1, int(math.ceil(self.CLEARANCE_M / m.resolution)))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rad + 1, 2 * rad + 1))
        blocked = cv2.dilate(occ, kernel).astype(bool)
        p = st.ekf.pose
        rows, cols = m.cell_of(p.x, p.y)
        start = (int(rows), int(cols))
        passable = ~blocked
        if 0 <= start[0] < m.ny and 0 <= start[1] < m.nx:
            passable[max(0, start[0] - rad):start[0] + rad + 1, max(0, start[1] - rad):start[1] + rad + 1] = True
        dist = distance_field(passable, start)
        free = m.free_mask()
        unknown = ~free & ~m.occupied_mask()
        near_unknown = cv2.boxFilter(unknown.astype(np.float32), -1, (5, 5), normalize=False) >= 4
        x0, y0, x1, y1 = st.cfg.region(ctx.subtask.location)
        centres_c = m.bounds[0] + (np.arange(m.nx) + 0.5) * m.resolution
        centres_r = m.bounds[1] + (np.arange(m.ny) + 0.5) * m.resolution
        in_region = np.outer((centres_r >= y0) & (centres_r <= y1), (centres_c >= x0) & (centres_c <= x1))
        frontier = free & near_unknown & in_region & (dist > 0)
        for b in self._banned:
            frontier[max(0, b[0] - 6):b[0] + 7, max(0, b[1] - 6):b[1] + 7] = False
        goal: tuple[int, int] | None = None
        if frontier.any():
            d = np.where(frontier, dist, np.iinfo(np.int32).max)
            # prefer frontiers a little away from the robot: a cell at its feet teaches nothing
            d = np.where(d < int(0.3 / m.resolution), d + 10_000, d)
            g = np.unravel_index(int(np.argmin(d)), d.shape)
            goal = (int(g[0]), int(g[1]))
            self._exhausted = False
        elif (centre := self._centre(m, ctx.subtask.location)) is not None and not free[centre]:
            if dist[centre] > 0:
                goal = centre  # the region is still unseen: head for its centre
            self._exhausted = goal is None
        else:
            self._exhausted = True
        self._goal = goal
        if goal is None:
            self._path = []
            return
        cells = _descend(dist, goal)
        pts = m.cell_centers(np.array([c[0] for c in cells]), np.array([c[1] for c in cells]))
        self._path = [(float(x), float(y)) for x, y in pts[1:]] or [(float(pts[0][0]), float(pts[0][1]))]

    @staticmethod
    def _centre(m: Mapper, location: tuple[float, float] | None) -> tuple[int, int] | None:
        if location is None:
            return None
        r, c = m.cell_of(location[0], location[1])
        return (int(r), int(c)) if 0 <= r < m.ny and 0 <= c < m.nx else None

    def _drive(self, st: RobotMapping, now: float) -> None:
        p = st.ekf.pose
        while self._path and math.hypot(self._path[0][0] - p.x, self._path[0][1] - p.y) < 0.25 and len(self._path) > 1:
            self._path.pop(0)
        if not self._path or (len(self._path) == 1 and math.hypot(self._path[0][0] - p.x, self._path[0][1] - p.y) < 0.15):
            self._path = []
            st.hal.write(WHEELS, (0.0, 0.6))  # look around while choosing the next frontier
            return
        look = self._path[min(len(self._path) - 1, 2)]
        err = wrap_angle(math.atan2(look[1] - p.y, look[0] - p.x) - p.theta)
        v = st.speed * max(0.0, math.cos(err)) if abs(err) < 0.7 else 0.0
        w = max(-st.max_omega, min(st.max_omega, 2.5 * err))
        front, seen = st.front
        if v > 0 and now - seen < 0.6 and front < self.STOP_M:
            v = 0.0
            self._path = []  # something close ahead: replan around it
            self._planned = -math.inf
        st.hal.write(WHEELS, (v, w))
        # no headway for a while: this goal is unreachable for now
        if self._progress_check is None or now - self._progress_check[0] >= 8.0:
            if self._progress_check is not None and self._goal is not None:
                moved = math.hypot(p.x - self._progress_check[1], p.y - self._progress_check[2])
                if moved < 0.1:
                    self._banned.add(self._goal)
                    self._path = []
                    self._planned = -math.inf
            self._progress_check = (now, p.x, p.y)

    def stop(self, ctx: BehaviourContext) -> None:
        try:
            ctx.hal.write(WHEELS, (0.0, 0.0))
        except HalError as exc:
            log.debug("explore stop: %s", exc)


def explore(ctx: BehaviourContext) -> StepFn:
    """The ``explore`` behaviour: map the sub-task's region (see the module docstring)."""
    b = ExploreBehaviour()
    ctx.on_stop(lambda: b.stop(ctx))
    return lambda now: b.step(ctx, now)
