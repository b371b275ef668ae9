"""Re-localisation against a known plan: wheel odometry corrected by range readings.

A robot given the layout of its arena (the walls and fixed obstacles of the
world file, as a building plan is given; never the simulator's poses) keeps
its pose in the :class:`~.ekf.PoseEKF` of the mapping experiment: encoder
increments predict, a front range reading that matches the plan's nearest
wall along the beam corrects.  Readings of what the plan does not show (a
teammate, the dummy) disagree with it and are gated out by the filter.

:class:`PlanLocaliser` has the interface of the proxy's
:class:`~ubswarm_mesh.mesh.behaviours.Odometry` (``x``, ``y``, ``theta``,
``pose``, ``travelled``, ``update(ticks)``), so behaviours steer by it
unchanged; :meth:`PlanLocaliser.correct` folds in one reading.

Cost: the filter's prediction runs once per few centimetres or degrees of
travel (the midpoint rule over an arc of constant curvature is exact in
heading, and its chord error is below 0.05 % at the 0.1 rad batches used),
the pose in between is dead-reckoned from the filter's last state.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

from ubswarm_mesh.errors import HalError
from ubswarm_mesh.kb.model import DeviceClass, Pose, Robot

from ..world.world import WorldLayout
from .ekf import OdometryParams, PoseEKF, RangeSensor, RangeUpdate, SegmentMap, _motion, wrap_angle

__all__ = ["RANGERS", "plan_map", "range_sensors", "PlanLocaliser"]

#: the device classes that range (a robot's sensors the plan can correct against)
RANGERS = (DeviceClass.ULTRASONIC, DeviceClass.INFRARED, DeviceClass.SONAR)

Segment = tuple[tuple[float, float], tuple[float, float]]

_BATCH_M, _BATCH_RAD = 0.05, 0.1  # pending wheel travel folded into the filter beyond these
_LOST_RUN = 6  # readings gated in a row: the estimate may have lost the plan, widen it ...
_WIDEN = (0.05**2, 0.05**2, math.radians(3.0) ** 2)
_WIDE_M, _WIDE_RAD = 0.1, math.radians(6.0)  # ... unless it is at least this uncertain already
OFF_PLAN_M = 0.3  # a reading this far from the plan's range saw something else (a teammate, the dummy)


def plan_map(layout: WorldLayout, *, obstacles: bool = True) -> SegmentMap:
    """The faces of the layout's walls (each as the rectangle of its thickness) and, with
    ``obstacles``, the edges of its fixed obstacles, as a :class:`SegmentMap`."""
    segs: list[Segment] = []
    for w in layout.walls:
        (ax, ay), (bx, by) = w.a, w.b
        length = math.hypot(bx - ax, by - ay)
        if length <= 0:
            continue
        h = 0.5 * w.thickness
        nx, ny = -(by - ay) / length * h, (bx - ax) / length * h
        corners = [(ax + nx, ay + ny), (bx + nx, by + ny), (bx - nx, by - ny), (ax - nx, ay - ny)]
        segs.extend(_ring(corners))
    if obstacles:
        for box in layout.obstacles:
            segs.extend(_ring(box.corners()))
    return SegmentMap(segs)


def range_sensors(robot: Robot, hal: Any) -> list[RangeSensor]:
    """The robot's range sensors as the filter models them, from what their HAL says of them."""
    out = []
    for d in robot.devices:
        if d.kind not in RANGERS:
            continue
        try:
            a = hal.get_attributes(d.name)
        except HalError:
            continue
        if "max_range_m" not in a:
            continue
        out.append(RangeSensor(d.name, float(a.get("mount_x", 0.0)), float(a.get("mount_y", 0.0)),
                               float(a.get("mount_angle", 0.0)), float(a["max_range_m"]),
                               float(a.get("min_range_m", 0.03)),
                               # the datasheet's noise, the reading's rounding and the plan's own error
                               float(a.get("noise_sigma_m", 0.01)) + float(a.get("resolution_m", 0.0)) + 0.01,
                               float(a.get("noise_rel", 0.01))))
    return out


def _ring(corners: Sequence[tuple[float, float]]) -> Iterable[Segment]:
    n = len(corners)
    return ((corners[i], corners[(i + 1) % n]) for i in range(n))


class PlanLocaliser:
    """Odometry-compatible pose estimate: an EKF over encoder ticks, corrected against a plan."""

    def __init__(self, start: Pose, odo: OdometryParams, plan: SegmentMap | None,
                 sensors: Iterable[RangeSensor] = (), *, gate: float = 3.0) -> None:
        self.ekf = PoseEKF(odo, start, gate=gate)
        self.plan = plan
        self.sensors = {s.name: s for s in sensors}
        self._mpt = odo.metres_per_tick
        self._base = odo.wheel_base
        self._last: tuple[int, int] | None = None
        self._pending = [0, 0]  # ticks not yet folded into the filter
        self.x, self.y, self.theta = start.x, start.y, start.theta
        self._at = (start.x, start.y, start.theta)  # the filter's state, which pending ticks move on from
        self.travelled = 0.0
        self.corrections = 0  # readings accepted
        self.off_plan = 0  # readings of something the plan does not show
        self.widened = 0  # times the estimate was widened after a run of gated readings
        self._gated_run = 0

    @property
    def pose(self) -> Pose:
        return Pose(self.x, self.y, self.theta)

    @property
    def can_correct(self) -> bool:
        return self.plan is not None and bool(self.sensors)

    def update(self, ticks: tuple[int, int]) -> tuple[float, float]:
        """Fold in a cumulative encoder reading; returns (distance, turn) since the last one."""
        if self._last is None:
            self._last = ticks
            return 0.0, 0.0
        dl_t, dr_t = ticks[0] - self._last[0], ticks[1] - self._last[1]
        self._last = ticks
        if dl_t == 0 and dr_t == 0:
            return 0.0, 0.0
        p = self._pending
        p[0] += dl_t
        p[1] += dr_t
        dl, dr = dl_t * self._mpt, dr_t * self._mpt
        d, dth = (dl + dr) / 2, (dr - dl) / self._base
        self.travelled += abs(d)
        sl, sr = p[0] * self._mpt, p[1] * self._mpt
        if abs(sl + sr) / 2 >= _BATCH_M or abs(sr - sl) / self._base >= _BATCH_RAD:
            self._flush()
        else:
            self.x, self.y, self.theta = _motion(self._at, sl, sr, self._base)
        return d, dth

    def _flush(self) -> None:
        if self._pending != [0, 0]:
            self.ekf.predict(self._pending[0], self._pending[1])
            self._pending = [0, 0]
        p = self.ekf.pose
        self.x, self.y, self.theta = self._at = (p.x, p.y, wrap_angle(p.theta))

    def skid(self, var: float, most_m: float = _WIDE_M) -> None:
        """The robot may have been dragged sideways by up to about ``sqrt(var)`` m since the last call
        (it holds a load others pull): the estimate's uncertainty across its heading grows by ``var``,
        to at most ``most_m`` (a robot held still for minutes is not a metre unsure: past that the
        gate would take any wall for the one it sees), so a side reading can pull it back
        (:meth:`PoseEKF.widen_across`)."""
        if var > 0:
            self._flush()
            self.ekf.widen_across(var, most_m**2)

    def correct(self, sensor: str, reading: float) -> RangeUpdate | None:
        """Correct the pose with one reading of ``sensor`` against the plan (None: no plan or sensor).

        A run of gated readings means the estimate has drifted past its own confidence (a
        wheel spun against an obstacle): its covariance is widened, within bounds, so the plan can
        pull it back.  A reading more than ``OFF_PLAN_M`` from the plan's range is refused at once."""
        s = self.sensors.get(sensor)
        if s is None or self.plan is None:
            return None
        self._flush()
        expected = self.ekf.expected_range(s, self.plan)
        if math.isfinite(expected) and abs(reading - expected) > OFF_PLAN_M:
            self.off_plan += 1
            return RangeUpdate(s.name, reading, False, "off-plan", expected, reading - expected)
        res = self.ekf.update_range(s, reading, self.plan)
        if res.accepted:
            self.corrections += 1
            self._gated_run = 0
        elif res.reason == "gated":
            self._gated_run += 1
            cov = self.ekf.cov
            if (self._gated_run >= _LOST_RUN and max(cov[0, 0], cov[1, 1]) < _WIDE_M**2
                    and cov[2, 2] < _WIDE_RAD**2):
                self.ekf.widen(_WIDEN)
                self.widened += 1
                self._gated_run = 0
        self._flush()
        return res
