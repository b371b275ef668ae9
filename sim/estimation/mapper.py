"""The base station's map: one log-odds occupancy grid fed by every robot.

Each range reading is a ray from the sensor at the robot's *estimated* pose:
cells along the beam become more likely free, the cell at the echo more
likely occupied.  A reading at max range ("no echo") only frees the beam; an
invalid one (0, NaN, below the minimum) is ignored.  The grid answers
:meth:`Mapper.ray_cast` so the EKF can localise against it, extracts
:meth:`Mapper.wall_points`, and measures itself against the true walls
(:meth:`Mapper.wall_error`) and the true free area (:meth:`Mapper.coverage`),
as the paper's mapping experiment did (map error, time to finish).
:meth:`Mapper.render_png` draws the map with matplotlib, imported lazily.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb.model import Pose

from .ekf import RangeSensor, valid_range

__all__ = ["Mapper", "WallError", "time_to_coverage", "point_segment_distance"]

Point = tuple[float, float]
Segment = tuple[Point, Point]


@dataclass(frozen=True, slots=True)
class WallError:
    """Distance of the map's wall points to the nearest true wall, metres."""

    mean: float
    max: float
    points: int


def point_segment_distance(points: np.ndarray, segments: Sequence[Segment]) -> np.ndarray:
    """For each of the (N, 2) ``points``, the distance to the nearest segment."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    if len(seg) == 0:
        raise ConfigError("need at least one true wall segment", entry="point_segment_distance")
    a, e = seg[None, :, 0:2], seg[None, :, 2:4] - seg[None, :, 0:2]
    w = pts[:, None, :] - a
    ee = np.maximum((e * e).sum(axis=2), 1e-18)
    t = np.clip((w * e).sum(axis=2) / ee, 0.0, 1.0)
    d = w - t[:, :, None] * e
    return np.sqrt((d * d).sum(axis=2)).min(axis=1)


def time_to_coverage(series: Iterable[tuple[float, float]], level: float = 0.9) -> float | None:
    """First time in a ``(t, coverage)`` series at which coverage reached ``level``."""
    for t, c in series:
        if c >= level:
            return float(t)
    return None


class Mapper:
    """A log-odds occupancy grid over ``bounds = (xmin, ymin, xmax, ymax)`` metres."""

    def __init__(
        self,
        bounds: tuple[float, float, float, float],
        resolution: float = 0.05,
        *,
        l_occ: float = 0.9,
        l_free: float = 0.35,
        clamp: float = 6.0,
        p_occupied: float = 0.7,
        p_free: float = 0.3,
    ) -> None:
        xmin, ymin, xmax, ymax = (float(v) for v in bounds)
        if not (xmax > xmin and ymax > ymin):
            raise ConfigError(f"bounds must be (xmin, ymin, xmax, ymax) with max > min, got {bounds}",
                              entry="Mapper.bounds")
        if not resolution > 0:
            raise ConfigError(f"resolution must be > 0 m, got {resolution}", entry="Mapper.resolution")
        if not (l_occ > 0 and l_free > 0 and clamp > 0 and 0 < p_free < 0.5 < p_occupied < 1):
            raise ConfigError("need l_occ, l_free, clamp > 0 and 0 < p_free < 0.5 < p_occupied < 1",
                              entry="Mapper")
        self.bounds = (xmin, ymin, xmax, ymax)
        self.resolution = float(resolution)
        self.nx = int(math.ceil((xmax - xmin) / resolution))
        self.ny = int(math.ceil((ymax - ymin) / resolution))
        self._l = np.zeros((self.ny, self.nx), dtype=np.float32)  # [row = y, col = x]
        self._l_occ, self._l_free, self._clamp = float(l_occ), float(l_free), float(clamp)
        self._t_occ = math.log(p_occupied / (1 - p_occupied))
        self._t_free = math.log(p_free / (1 - p_free))
        self._history: list[tuple[float, float]] = []
        self.beams: dict[str, int] = {}

    # --- geometry -------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    def cell_of(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) indices of world points (may fall outside the grid)."""
        col = np.floor((np.asarray(x) - self.bounds[0]) / self.resolution).astype(np.int64)
        row = np.floor((np.asarray(y) - self.bounds[1]) / self.resolution).astype(np.int64)
        return row, col

    def cell_centers(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(N, 2) world centres of cells."""
        r = self.resolution
        return np.column_stack([self.bounds[0] + (np.asarray(cols) + 0.5) * r,
                                self.bounds[1] + (np.asarray(rows) + 0.5) * r])

    def mask_from_polygon(self, polygon: Iterable[Sequence[float]]) -> np.ndarray:
        """Cells whose centre lies inside a world polygon (e.g. the true free area)."""
        pts = np.asarray([[p[0], p[1]] for p in polygon], dtype=np.float64)
        px = (pts - np.array(self.bounds[:2])) / self.resolution - 0.5  # cell-centre coordinates
        mask = np.zeros(self.shape, dtype=np.uint8)
        cv2.fillPoly(mask, [np.round(px * 16).astype(np.int32).reshape(-1, 1, 2)], 1, shift=4)
        return mask.astype(bool)

    # --- updates --------------------------------------------------------------
    def insert_ray(self, x: float, y: float, angle: float, r: float, max_range: float,
                   *, robot: str = "") -> bool:
        """One beam from world ``(x, y)`` along ``angle``; ``r >= max_range`` means no echo.

        Returns ``False`` (and changes nothing) for a reading that cannot be an echo.
        """
        if not (math.isfinite(r) and r > 0.0) or max_range <= 0:
            return False
        echo = r < max_range * 0.995
        length = r if echo else max_range
        n = max(2, int(math.ceil(length / (self.resolution / 3.0))) + 1)
        t = np.linspace(0.0, length, n)
        rows, cols = self.cell_of(x + t * math.cos(angle), y + t * math.sin(angle))
        inside = (rows >= 0) & (rows < self.ny) & (cols >= 0) & (cols < self.nx)
        lin = np.unique(rows[inside] * self.nx + cols[inside])
        flat = self._l.reshape(-1)
        if echo:
            hr, hc = rows[-1], cols[-1]
            hit = int(hr * self.nx + hc) if (0 <= hr < self.ny and 0 <= hc < self.nx) else -1
            lin = lin[lin != hit]
            if hit >= 0:
                flat[hit] = min(self._clamp, flat[hit] + self._l_occ)
        flat[lin] = np.maximum(-self._clamp, flat[lin] - self._l_free)
        self.beams[robot] = self.beams.get(robot, 0) + 1
        return True

    def insert_reading(self, pose: Pose | Sequence[float], sensor: RangeSensor, r: float,
                       *, robot: str = "") -> bool:
        """A reading of ``sensor`` on a robot believed to be at ``pose``."""
        if not (valid_range(r, sensor) or r >= sensor.max_range * 0.995):
            return False
        ox, oy, ang = sensor.ray(pose)
        return self.insert_ray(ox, oy, ang, r, sensor.max_range, robot=robot)

    # --- reading the map ---------------------------------------------------------
    @property
    def log_odds(self) -> np.ndarray:
        return self._l.copy()

    def probability(self) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self._l.astype(np.float64)))

    def occupied_mask(self) -> np.ndarray:
        return self._l >= self._t_occ

    def free_mask(self) -> np.ndarray:
        return self._l <= self._t_free

    def wall_points(self) -> np.ndarray:
        """(N, 2) world centres of the cells believed occupied."""
        rows, cols = np.nonzero(self.occupied_mask())
        return self.cell_centers(rows, cols)

    def ray_cast(self, x: float, y: float, angle: float, max_range: float) -> float:
        """Distance to the first occupied cell along a ray, ``inf`` if none in range
        (the :class:`ubswarm_sim.estimation.ekf.RangeMap` protocol)."""
        step = self.resolution / 4.0
        t = np.arange(0.0, max_range + step, step)
        rows, cols = self.cell_of(x + t * math.cos(angle), y + t * math.sin(angle))
        inside = (rows >= 0) & (rows < self.ny) & (cols >= 0) & (cols < self.nx)
        occ = np.zeros(t.shape, dtype=bool)
        occ[inside] = self._l[rows[inside], cols[inside]] >= self._t_occ
        hits = np.flatnonzero(occ)
        if len(hits) == 0:
            return math.inf
        # the echo lies inside the hit cell, on average half a cell past where the ray enters
        return float(t[hits[0]]) + 0.5 * self.resolution

    # --- metrics ---------------------------------------------------------------
    def wall_error(self, true_walls: Sequence[Segment]) -> WallError:
        pts = self.wall_points()
        if len(pts) == 0:
            return WallError(math.nan, math.nan, 0)
        d = point_segment_distance(pts, true_walls)
        return WallError(float(d.mean()), float(d.max()), len(pts))

    def coverage(self, truth: np.ndarray | float) -> float:
        """Fraction of the true free space mapped as free: ``truth`` is a boolean
        mask of the grid's shape (see :meth:`mask_from_polygon`) or an area in m^2."""
        free = self.free_mask()
        if isinstance(truth, np.ndarray):
            if truth.shape != self.shape:
                raise ConfigError(f"truth mask has shape {truth.shape}, the grid is {self.shape}",
                                  entry="Mapper.coverage")
            n = int(truth.sum())
            return float((free & truth).sum()) / n if n else 0.0
        area = float(truth)
        if area <= 0:
            raise ConfigError(f"free area must be > 0 m^2, got {area}", entry="Mapper.coverage")
        return min(1.0, float(free.sum()) * self.resolution**2 / area)

    def record(self, t: float, truth: np.ndarray | float) -> float:
        """Append ``(t, coverage)`` to :attr:`history` and return the coverage."""
        c = self.coverage(truth)
        self._history.append((float(t), c))
        return c

    @property
    def history(self) -> tuple[tuple[float, float], ...]:
        return tuple(self._history)

    def time_to(self, level: float = 0.9) -> float | None:
        return time_to_coverage(self._history, level)

    # --- drawing ------------------------------------------------------------------
    def render_png(
        self,
        path: str | Path,
        true_walls: Sequence[Segment] = (),
        *,
        trajectories: Mapping[str, Sequence[Sequence[float]]] | None = None,
        title: str = "",
        dpi: int = 100,
    ) -> Path:
        """Draw the map (grey: free/unknown/occupied), its wall points and the true
        walls (red), optionally robot trajectories; write a PNG at ``path``."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        xmin, ymin, xmax, ymax = self.bounds
        fig = Figure(figsize=(7, 7 * (ymax - ymin) / (xmax - xmin) + 0.6))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        ax.imshow(self.probability(), origin="lower", cmap="gray_r", vmin=0, vmax=1,
                  extent=(xmin, xmin + self.nx * self.resolution, ymin,
                          ymin + self.ny * self.resolution), interpolation="nearest")
        pts = self.wall_points()
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], ".", ms=2, color="tab:blue", label="wall points")
        for i, (a, b) in enumerate(true_walls):
            ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="red", lw=1,
                    label="true walls" if i == 0 else None)
        for name, traj in (trajectories or {}).items():
            arr = np.asarray(traj, dtype=np.float64).reshape(-1, np.shape(traj)[-1])
            ax.plot(arr[:, 0], arr[:, 1], "-", lw=1, label=name)
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        if title:
            ax.set_title(title)
        ax.legend(loc="upper right", fontsize=7)
        out = Path(path)
        fig.savefig(out, dpi=dpi)
        return out
