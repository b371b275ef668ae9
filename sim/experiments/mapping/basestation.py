"""The mapping base station: one Zenoh peer that turns every robot's scans into ONE map.

It subscribes to ``robot/*/scan`` (:class:`~ubswarm_mesh.wire.messages.Scan`,
stream category), and on each :meth:`BaseStation.step` folds what arrived
into a :class:`~ubswarm_sim.estimation.mapper.Mapper`: every reading is a beam from the
sensor at the robot's *estimated* pose, as the robot sent it.  Readings that
cannot be echoes (the URM's 0, NaN, below the sensor's minimum) are refused
and counted, never mapped; scans whose pose is too uncertain are skipped.

The station never sees the simulator: what it knows came over the mesh.  It
is a lockstep participant (``step()`` once per tick) or can be stepped by
anyone; Zenoh's callback threads only decode and enqueue.
"""

from __future__ import annotations

import logging
import math
import queue
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ubswarm_mesh.clock import Clock
from ubswarm_mesh.keys import Keys, matches_key
from ubswarm_mesh.wire.guard import Decoder, DropCounter, DropReason
from ubswarm_mesh.wire.messages import Scan

from ...estimation.ekf import RangeSensor
from ...estimation.mapper import Mapper

__all__ = ["BaseStation", "BASE_ID", "WIDE_BEAM_RAD", "insert_beam"]

log = logging.getLogger(__name__)

BASE_ID = "base"
WIDE_BEAM_RAD = math.radians(10.0)  # half-cones wider than this are mapped as free space only


def insert_beam(mapper: Mapper, pose: tuple[float, float, float], sensor: RangeSensor, r: float,
                half_cone: float = 0.0, *, robot: str = "") -> bool:
    """Map one reading.  A narrow beam frees its ray and marks the echo; a wide one
    (a sonar) only says that nothing lies nearer than ``r`` anywhere in its cone, so
    it frees rays across the cone short of ``r`` and marks nothing: its echo could be
    anywhere on the arc, and a guess would draw walls in free space."""
    if half_cone <= WIDE_BEAM_RAD:
        return mapper.insert_reading(pose, sensor, r, robot=robot)
    if not math.isfinite(r) or r <= sensor.min_range:
        return False
    ox, oy, ang = sensor.ray(pose)
    reach = min(r, sensor.max_range) - 2.0 * mapper.resolution
    if reach <= 0:
        return True
    for off in (-0.8 * half_cone, 0.0, 0.8 * half_cone):
        mapper.insert_ray(ox, oy, ang + off, reach, reach, robot=robot)
    return True


class BaseStation:
    """Builds one occupancy grid from every robot's scans received over ``session``."""

    def __init__(
        self,
        session: Any,  # mesh.session.MeshSession
        swarm: str,
        bounds: tuple[float, float, float, float],
        clock: Clock,
        *,
        resolution: float = 0.05,
        max_pose_std_m: float = 0.5,
    ) -> None:
        if not max_pose_std_m > 0:
            raise ValueError(f"max_pose_std_m must be > 0 m, got {max_pose_std_m!r}")
        self.session = session
        self.keys = Keys(swarm)
        self.clock = clock
        self.mapper = Mapper(bounds, resolution)
        self.max_pose_std_m = float(max_pose_std_m)
        self.drops = DropCounter(time.monotonic)
        self._decoder = Decoder(self.drops)
        self._q: queue.Queue[Scan] = queue.Queue()
        self._sub: Any = None
        self.received = 0  # scans taken off the mesh (decoded, on their own key)
        self.integrated = 0  # scans folded into the map
        self.skipped = 0  # scans refused for an uncertain pose
        self.inserted = 0  # beams inserted
        self.refused = 0  # readings that could not be echoes (0 and the like)
        self.shortest = math.inf  # the shortest range that went into the map
        self.robot_zeros: dict[str, int] = {}  # zero readings each robot says it refused itself
        self.poses: dict[str, list[tuple[float, float, float, float]]] = {}  # rid -> (t, x, y, theta)

    # --- life -----------------------------------------------------------------
    def start(self) -> None:
        self._sub = self.session.subscribe(self.keys.robots("scan"), self._rx)

    def stop(self) -> None:
        if self._sub is not None:
            self._sub.close()
            self._sub = None

    def _rx(self, key: str, payload: bytes) -> None:
        env = self._decoder.decode_or_drop(payload, source=key, now=None)
        if env is None:
            return
        if not (isinstance(env.body, Scan) and matches_key(key, env.body)):
            self.drops.drop(key, DropReason.UNEXPECTED, f"{type(env.body).__name__} does not belong on this key")
            return
        assert isinstance(env.body, Scan)
        self._q.put(env.body)

    @property
    def seen(self) -> int:
        """Scans that arrived so far, folded in or still queued (for a lockstep barrier)."""
        return self.received + self._q.qsize()

    # --- work -----------------------------------------------------------------
    def step(self) -> int:
        """Fold every scan received so far into the map; returns how many were taken."""
        n = 0
        while True:
            try:
                scan = self._q.get_nowait()
            except queue.Empty:
                return n
            n += 1
            self.received += 1
            self.integrate(scan)

    def integrate(self, scan: Scan) -> bool:
        """One scan into the map (False if its pose was too uncertain to use)."""
        self.poses.setdefault(scan.robot, []).append((scan.t, scan.x, scan.y, scan.theta))
        self.robot_zeros[scan.robot] = scan.zeros
        if _position_std(scan.cov) > self.max_pose_std_m:
            self.skipped += 1
            return False
        pose = (scan.x, scan.y, scan.theta)
        for r in scan.readings:
            sensor = RangeSensor(r.sensor, r.x, r.y, r.angle, max_range=r.max_range_m)
            if insert_beam(self.mapper, pose, sensor, r.range_m, r.half_cone, robot=scan.robot):
                self.inserted += 1
                self.shortest = min(self.shortest, r.range_m)
            else:
                self.refused += 1
        self.integrated += 1
        return True

    def trajectories(self) -> dict[str, np.ndarray]:
        """Each robot's estimated trajectory as (N, 3) ``x, y, theta``."""
        return {rid: np.asarray([p[1:] for p in pts], dtype=np.float64).reshape(-1, 3) for rid, pts in self.poses.items()}


def _position_std(cov: Sequence[float]) -> float:
    if len(cov) != 9:
        return 0.0
    var = float(cov[0]) + float(cov[4])
    return math.sqrt(var) if var > 0 else 0.0
