"""The mapping experiment (SPEC section 4): robots explore a building, a base station maps it.

Each robot holds one or more ``explore_*`` sub-tasks (a region around the
sub-task's location) and runs the ``explore`` behaviour registered here:

* **Pose.**  A :class:`~ubswarm_sim.ekf.PoseEKF` predicts from the wheel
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
  :mod:`ubswarm_sim.ekf`).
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
* **Mesh.**  Every tick's readings travel as one :class:`Scan` (estimated
  pose, covariance, readings) on ``robot/<rid>/scan`` to the
  :class:`~ubswarm_sim.basestation.BaseStation`, which builds the one map.

:func:`run_mapping` runs a whole experiment on a real loopback Zenoh mesh
(one driven proxy per robot plus the base station) and measures the map
against the true walls (ground truth is read **only** there, for metrics).
"""

from __future__ import annotations

import json
import logging
import math
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ubswarm_mesh.clock import Clock
from ubswarm_mesh.errors import ConfigError, DeviceFailed, HalError
from ubswarm_mesh.hal.base import WHEELS, Hal
from ubswarm_mesh.kb.model import DeviceClass, Fleet, Mission, Pose, Robot
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.behaviours import Step, WorkContext, register
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import RangeReading, RobotState, Scan
from ubswarm_mesh.wire.qos import qos_for

from .basestation import WIDE_BEAM_RAD, insert_beam
from .ekf import (
    OdometryIntegrator,
    OdometryParams,
    PoseEKF,
    RangeSensor,
    WallLine,
    valid_range,
    wrap_angle,
)
from .mapper import Mapper, point_segment_distance

__all__ = [
    "BEHAVIOUR",
    "MappingConfig",
    "ConeMap",
    "GridWalls",
    "ScanLink",
    "RobotMapping",
    "ExploreBehaviour",
    "attach",
    "mapping_of",
    "read_range",
    "distance_field",
    "truth_free_mask",
    "wall_point_errors",
    "run_mapping",
    "run_demo",
    "EXPERIMENTS",
]

log = logging.getLogger(__name__)

BEHAVIOUR = "explore"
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
    :class:`~ubswarm_sim.ekf.RangeMap` protocol (with ``resolution``).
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
    :class:`~ubswarm_sim.ekf.RangeMap` with ``local``).

    A grid drawn by one panning beam has walls of scattered cells: a ray cast
    through it slips between them or stops at a stray one, and its range jumps
    with every centimetre of pose; and a cell's centre is not where the echo was.
    So the robot keeps, per cell, the echo itself (``echo_xy``) with the std of the
    pose it was seen from (``echo_sigma``, ``inf`` where none), and a reading is
    matched once: the kept echo nearest to where the reading ends (within
    ``match_m``) and those around it (within ``fit_m``) must lie on a thin straight
    line, and the beam is then ranged against that line
    (:class:`~ubswarm_sim.ekf.WallLine`), smoothly.  A blob, a corner or too few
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


class ScanLink:
    """Publishes a robot's scans on ``robot/<rid>/scan`` through its proxy's session."""

    def __init__(self, session: Any, swarm: str, rid: str, clock: Clock, rate_hz: float = 10.0) -> None:
        self.session = session
        self.key = Keys(swarm).scan(rid)
        self.rid = rid
        self.clock = clock
        self.rate_hz = rate_hz
        self.sent = 0

    def publish(self, scan: Scan) -> None:
        self.sent += 1
        env = codec.envelope(scan, self.rid, self.sent, self.clock.now(), rate_hz=self.rate_hz)
        self.session.publish(self.key, codec.encode(env), qos_for(env.category, env.priority))


class RobotMapping:
    """One robot's estimator, sensors and working map; lives across its sub-tasks."""

    def __init__(self, robot: Robot, hal: Hal, cfg: MappingConfig, pose0: Pose, link: ScanLink | None = None) -> None:
        self.robot, self.hal, self.cfg, self.link = robot, hal, cfg, link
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

    def sense(self, ctx: WorkContext, now: float) -> None:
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
        if self.link is not None:
            self.link.publish(Scan(
                self.robot.id, now, pose.x, pose.y, pose.theta,
                tuple(float(v) for v in self.ekf.cov.ravel()),
                tuple(RangeReading(s.name, r, s.max_range, s.x, s.y, s.angle, s.std(r), c) for s, r, c in beams),
                self.zeros,
            ))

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


# --- the registry: a robot's mapping state, found by its HAL -----------------------

_STATE: weakref.WeakKeyDictionary[Hal, RobotMapping] = weakref.WeakKeyDictionary()
_LINKS: weakref.WeakKeyDictionary[Hal, tuple[ScanLink | None, MappingConfig | None]] = weakref.WeakKeyDictionary()


def attach(hal: Hal, link: ScanLink | None, cfg: MappingConfig | None = None) -> None:
    """Give the robot behind ``hal`` its scan link (and config) before its proxy starts."""
    _LINKS[hal] = (link, cfg)
    _STATE.pop(hal, None)


def mapping_of(hal: Hal) -> RobotMapping | None:
    """The mapping state of the robot behind ``hal`` (None until it explored)."""
    return _STATE.get(hal)


def _state_for(ctx: WorkContext) -> RobotMapping:
    st = _STATE.get(ctx.hal)
    if st is None:
        link, cfg = _LINKS.get(ctx.hal, (None, None))
        st = RobotMapping(ctx.robot, ctx.hal, cfg or MappingConfig.from_mission(ctx.mission), ctx.odometry.pose, link)
        _STATE[ctx.hal] = st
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

    def step(self, ctx: WorkContext, now: float) -> Step:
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

    def _plan(self, st: RobotMapping, ctx: WorkContext, now: float) -> None:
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

    def stop(self, ctx: WorkContext) -> None:
        try:
            ctx.hal.write(WHEELS, (0.0, 0.0))
        except HalError as exc:
            log.debug("explore stop: %s", exc)


register(BEHAVIOUR, ExploreBehaviour)


# --- metrics (ground truth: here only) ---------------------------------------------

def truth_free_mask(mapper: Mapper, world: Any, building: tuple[float, float]) -> np.ndarray:
    """Cells of ``mapper`` whose centre lies in the building's true free space."""
    rows, cols = np.indices(mapper.shape)
    pts = mapper.cell_centers(rows.ravel(), cols.ravel())
    inside = (pts[:, 0] > 0) & (pts[:, 0] < building[0]) & (pts[:, 1] > 0) & (pts[:, 1] < building[1])
    walls = world.true_walls()
    d = point_segment_distance(pts, [(w.a, w.b) for w in walls])
    half = max(w.thickness for w in walls) / 2.0
    free = inside & (d > half)
    for box in world.true_obstacles():
        free &= ~_box_mask(box, pts)
    return free.reshape(mapper.shape)


def _box_mask(box: Any, pts: np.ndarray) -> np.ndarray:
    c, s = math.cos(box.angle), math.sin(box.angle)
    dx, dy = pts[:, 0] - box.center[0], pts[:, 1] - box.center[1]
    lx, ly = dx * c + dy * s, -dx * s + dy * c
    return (np.abs(lx) <= 0.5 * box.size[0]) & (np.abs(ly) <= 0.5 * box.size[1])


def wall_point_errors(points: np.ndarray, world: Any) -> np.ndarray:
    """Distance of each map wall point to the nearest true wall or obstacle *surface*."""
    if len(points) == 0:
        return np.zeros(0)
    return np.array([max(0.0, world.truth_wall_distance(float(x), float(y))) for x, y in points])


# --- a whole run ---------------------------------------------------------------------

@dataclass(slots=True)
class _Series:
    t: list[float] = field(default_factory=list)
    coverage: list[float] = field(default_factory=list)
    truth: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)
    est: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)
    odo: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)


def with_explore(mission: Mission) -> Mission:
    """``mission`` with every sub-task on the ``explore`` behaviour unless it names its own."""
    chosen = dict(dict(mission.params).get("behaviours", ()) or ())  # type: ignore[arg-type]
    table = tuple(sorted({st.id: chosen.get(st.id, BEHAVIOUR) for st in mission.subtasks}.items()))
    params = dict(mission.params)
    params["behaviours"] = table
    return replace(mission, params=tuple(sorted(params.items())))


class _Sampler:
    """A lockstep participant after the base station: coverage and poses every ``sample_s``.

    It reads ground truth, for the metrics only; no robot and no base station sees it.
    """

    def __init__(self, run: Any, base: Any, truth_mask: np.ndarray, sample_s: float,
                 progress: Callable[[float, float], None] | None) -> None:
        self.run, self.base, self.mask, self.sample_s, self.progress = run, base, truth_mask, sample_s, progress
        self.series = _Series()
        self._next = 0.0

    def step(self) -> None:
        t = self.run.now
        if t < self._next - 1e-9:
            return
        self._next = t + self.sample_s
        self.sample()

    def sample(self) -> None:
        t = self.run.now
        c = self.base.mapper.record(t, self.mask)
        _sample(self.series, t, c, self.run.hals, self.run.world)
        if self.progress is not None:
            self.progress(t, c)


def run_mapping(
    fleet: Fleet,
    mission: Mission,
    seed: int = 0,
    out_dir: str | Path | None = None,
    *,
    mode: str = "decentralized",
    tick: float = 0.1,
    max_time: float | None = None,
    faults: Sequence[Any] = (),
    swarm: str | None = None,
    sample_s: float = 1.0,
    progress: Callable[[float, float], None] | None = None,
    tweak: Callable[[Mapping[str, Hal]], None] | None = None,
    record: str | None = None,
) -> dict[str, Any]:
    """Run a mapping mission over a real loopback mesh (:class:`ubswarm_sim.driver.SimRun`)
    with a base station on its own session; write ``map.png`` and ``run.json`` to
    ``out_dir`` (if given) and return the summary (what ``--json`` prints).

    The run ends when every sub-task is done or at ``max_time`` mission seconds
    (default: the mission's ``budget_s``).  ``progress(t, coverage)`` is called
    every ``sample_s``; ``tweak(hals)`` may change the virtual robots (e.g. raise a
    sensor's zero rate) before the run starts; ``faults`` are
    :class:`ubswarm_sim.driver.Fault` records; ``record``: an MCAP file to record the run into.
    """
    from .basestation import BASE_ID, BaseStation
    from .driver import SimRun

    mission = with_explore(mission)
    cfg = MappingConfig.from_mission(mission)
    with SimRun(fleet, mission, mode=mode, seed=seed, tick=tick, faults=faults, swarm=swarm) as run:
        if tweak is not None:
            tweak(run.hals)
        if record:
            from .recording import record_run

            record_run(run, record)
        links = {rid: ScanLink(run.sessions[rid], run.swarm, rid, run.clock, rate_hz=1.0 / tick) for rid in run.hals}
        for rid, hal in run.hals.items():
            attach(hal, links[rid], cfg)
        base = BaseStation(run.open_session(BASE_ID), run.swarm, cfg.bounds, run.clock, resolution=cfg.resolution)
        run.add_participant(base, BASE_ID)
        sampler = _Sampler(run, base, truth_free_mask(base.mapper, run.world, cfg.building_m), sample_s, progress)
        run.add_participant(sampler, "metrics")
        result = run.run(max_time=max_time)
        sampler.sample()
        robots = [fleet.robot(rid) for rid in run.hals]
        summary = _summary(mission, seed, robots, run.world, base, run.hals, sampler.series, run.now,
                           result.wall_s, result.complete, list(links.values()))
        summary["mode"] = mode
        summary["completed_at_s"] = result.completed_at
        summary["held"] = _holders(result.claims)
        summary["barrier"] = result.barrier
        if out_dir is not None:
            _write(Path(out_dir), summary, sampler.series, base, run.world)
        return summary


def _holders(claims: Sequence[Mapping[str, Any]]) -> dict[str, list[str]]:
    """Who held each sub-task, in order of the claims timeline."""
    out: dict[str, list[str]] = {}
    for c in claims:
        for h in c["holders"]:
            seen = out.setdefault(c["subtask"], [])
            if h not in seen:
                seen.append(h)
    return out


def _sample(series: _Series, t: float, cov: float, hals: Mapping[str, Hal], world: Any) -> None:
    series.t.append(t)
    series.coverage.append(cov)
    for rid, hal in hals.items():
        tp = world.truth_pose(rid)
        series.truth.setdefault(rid, []).append((tp.x, tp.y, tp.theta))
        st = mapping_of(hal)
        if st is not None:
            e, o = st.ekf.pose, st.dead.pose
            series.est.setdefault(rid, []).append((e.x, e.y, e.theta))
            series.odo.setdefault(rid, []).append((o.x, o.y, o.theta))
        else:
            p = (tp.x, tp.y, tp.theta)  # not moved yet: both estimates are the start pose
            series.est.setdefault(rid, []).append(p)
            series.odo.setdefault(rid, []).append(p)


def _pos_err(a: Sequence[tuple[float, float, float]], b: Sequence[tuple[float, float, float]]) -> np.ndarray:
    x, y = np.asarray(a)[:, :2], np.asarray(b)[:, :2]
    return np.hypot(*(x - y).T)


def _summary(
    mission: Mission, seed: int, robots: Sequence[Robot], world: Any, base: Any, hals: Mapping[str, Hal],
    series: _Series, t: float, wall: float, complete: bool, links: Sequence[ScanLink],
) -> dict[str, Any]:
    pts = base.mapper.wall_points()
    err = wall_point_errors(pts, world)
    poses: dict[str, dict[str, float]] = {}
    zeros: dict[str, int] = {}
    for r in robots:
        e = _pos_err(series.est[r.id], series.truth[r.id])
        o = _pos_err(series.odo[r.id], series.truth[r.id])
        poses[r.id] = {
            "ekf_mean_m": float(e.mean()), "ekf_max_m": float(e.max()), "ekf_final_m": float(e[-1]),
            "odometry_mean_m": float(o.mean()), "odometry_max_m": float(o.max()), "odometry_final_m": float(o[-1]),
        }
        st = mapping_of(hals[r.id])
        zeros[r.id] = 0 if st is None else st.zeros
        if st is not None:
            poses[r.id]["range_updates_accepted"] = st.ekf.accepted
            poses[r.id]["range_updates_rejected"] = st.ekf.rejected
    t90 = base.mapper.time_to(0.9)
    return {
        "mission": mission.id,
        "seed": seed,
        "robots": [r.id for r in robots],
        "complete": complete,
        "sim_time_s": round(t, 3),
        "wall_time_s": round(wall, 3),
        "real_time_factor": round(t / wall, 2) if wall > 0 else None,
        "coverage": round(series.coverage[-1], 4),
        "time_to_90_s": None if t90 is None else round(t90, 2),
        "wall_points": int(len(pts)),
        "wall_error_mean_m": float(err.mean()) if len(err) else None,
        "wall_error_max_m": float(err.max()) if len(err) else None,
        "wall_error_p95_m": float(np.percentile(err, 95)) if len(err) else None,
        "pose_error": poses,
        "zero_readings": zeros,
        "scans_sent": int(sum(lk.sent for lk in links)),
        "scans_received": int(base.received),
        "beams_mapped": int(base.inserted),
        "readings_refused_at_base": int(base.refused),
        "shortest_mapped_range_m": float(base.shortest) if math.isfinite(base.shortest) else None,
    }


def _write(out: Path, summary: dict[str, Any], series: _Series, base: Any, world: Any) -> None:
    out.mkdir(parents=True, exist_ok=True)
    trajectories = {}
    for rid in series.truth:
        trajectories[f"{rid} true"] = series.truth[rid]
        trajectories[f"{rid} EKF"] = series.est[rid]
    walls = [(w.a, w.b) for w in world.true_walls()]
    for box in world.true_obstacles():
        cs = box.corners()
        walls.extend((cs[i], cs[(i + 1) % 4]) for i in range(4))
    title = (f"{summary['mission']}: coverage {summary['coverage']:.0%}, wall error mean "
             f"{(summary['wall_error_mean_m'] or 0) * 100:.1f} cm / max {(summary['wall_error_max_m'] or 0) * 100:.1f} cm")
    base.mapper.render_png(out / "map.png", walls, trajectories=trajectories, title=title)
    data = dict(summary)
    data["series"] = {
        "t": series.t, "coverage": series.coverage,
        "truth": series.truth, "ekf": series.est, "odometry": series.odo,
    }
    (out / "run.json").write_text(json.dumps(data, indent=1), encoding="utf-8")
    summary["out_dir"] = str(out)


# --- ubswarm demo mapping ------------------------------------------------------------

EXPERIMENTS = ("mapping-exp1", "mapping-exp2")


def _load_experiment(name_or_path: str, fleet_file: str | None) -> tuple[Fleet, Mission]:
    from importlib import resources

    from ubswarm_mesh.kb.loader import (
        check_mission_against_fleet,
        load_fleet,
        load_fleet_for,
        load_mission,
    )

    if name_or_path in EXPERIMENTS:
        with resources.as_file(resources.files("ubswarm_sim").joinpath("scenarios", f"{name_or_path}.toml")) as p:
            mission = load_mission(p)
    else:
        mission = load_mission(name_or_path)
    if fleet_file:
        fleet = load_fleet(fleet_file)
        check_mission_against_fleet(mission, fleet)
        return fleet, mission
    try:
        return load_fleet_for(mission, cwd=Path.cwd()), mission
    except (OSError, ValueError):  # not in the repository: the mission's own folder and above
        return load_fleet_for(mission, cwd=Path(mission.source).resolve().parent), mission


def _report_lines(s: Mapping[str, Any]) -> list[str]:
    t90 = "not reached" if s["time_to_90_s"] is None else f"{s['time_to_90_s']:.0f} s"
    done = f"finished at {s['completed_at_s']:.0f} s" if s.get("completed_at_s") is not None else "not finished"
    lines = [
        f"{s['mission']}: robots {', '.join(s['robots'])} ({s.get('mode', '')}, seed {s['seed']}), map {done}",
        f"  coverage {s['coverage']:.0%}, 90 % reached at {t90}",
        f"  wall points {s['wall_points']}: error mean {(s['wall_error_mean_m'] or 0) * 100:.1f} cm, "
        f"max {(s['wall_error_max_m'] or 0) * 100:.1f} cm",
    ]
    for rid, p in s["pose_error"].items():
        lines.append(f"  {rid}: pose error EKF {p['ekf_mean_m'] * 100:.1f} cm mean (odometry "
                     f"{p['odometry_mean_m'] * 100:.1f} cm); {s['zero_readings'].get(rid, 0)} zero readings retried")
    for sid, holders in sorted(s["held"].items()):
        lines.append(f"  {sid}: {', '.join(holders)}")
    lines.append(f"  {s['sim_time_s']:.0f} simulated s in {s['wall_time_s']:.1f} wall s "
                 f"({s['real_time_factor']:.0f}x real time); report {s.get('out_dir', '-')}/ (map.png, run.json)")
    return lines


def run_demo(args: Any, out: Any = None, err: Any = None) -> int:
    """``ubswarm demo mapping``: both experiments (or ``--mission``), progress on stderr,
    the outcome (or ``--json``) on stdout; exit 1 if a map stayed below 90 % coverage."""
    import sys

    from ubswarm_mesh.cli.main import UsageError

    out = out or sys.stdout
    err = err or sys.stderr
    if getattr(args, "mass", None) is not None:
        raise UsageError("--mass is for the rescue; the mapping demo has no dummy")
    if args.max_time is not None and not args.max_time > 0:
        raise UsageError(f"--max-time must be > 0 s, got {args.max_time}")
    names = [args.mission] if args.mission else list(EXPERIMENTS)
    root = Path(args.out or "ubswarm-demo-mapping")
    summaries = []
    for name in names:
        fleet, mission = _load_experiment(name, args.fleet)
        err.write(f"ubswarm demo mapping: {mission.id} with {', '.join(mission.robots or fleet.ids)} "
                  f"({args.mode}, seed {args.seed}); every proxy and the base station on the Zenoh mesh\n")

        def progress(t: float, c: float) -> None:
            if int(round(t)) % 10 == 0:
                err.write(f"  [{t:6.1f} s] coverage {c:.0%}\n")
                err.flush()

        folder = root / mission.id if len(names) > 1 else root
        record = getattr(args, "record", None)
        if record and len(names) > 1:  # one file per experiment: run-mapping-exp1.mcap, ...
            record = str(Path(record).with_name(f"{Path(record).stem}-{mission.id}{Path(record).suffix or '.mcap'}"))
        summaries.append(run_mapping(fleet, mission, args.seed, folder, mode=args.mode,
                                     max_time=args.max_time, progress=progress, record=record))
    if args.json:
        data: Any = summaries[0] if len(summaries) == 1 else {s["mission"]: s for s in summaries}
        out.write(json.dumps(data, indent=1, default=str) + "\n")
    else:
        for s in summaries:
            out.write("\n".join(_report_lines(s)) + "\n")
    return 0 if all(s["coverage"] >= 0.9 for s in summaries) else 1
