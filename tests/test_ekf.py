"""EKF vs odometry in a known rectangular room, simulated here with seeded noise.

The ground truth, the slipping wheels and the sensor faults are generated in
this file (analytic ranges in an axis-aligned room, independent of the
filter's ray caster); the filter sees only ticks, readings and the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb.model import Pose
from ubswarm_sim.estimation.ekf import (
    OdometryIntegrator,
    OdometryParams,
    PoseEKF,
    RangeSensor,
    SegmentMap,
    WallLine,
    integrate_odometry,
    valid_range,
    wrap_angle,
)

ROOM_W, ROOM_H = 6.0, 4.0
WALLS = [((0, 0), (ROOM_W, 0)), ((ROOM_W, 0), (ROOM_W, ROOM_H)),
         ((ROOM_W, ROOM_H), (0, ROOM_H)), ((0, ROOM_H), (0, 0))]
ODO = OdometryParams(ticks_per_rev=360, wheel_radius=0.035, wheel_base=0.15,
                     dist_noise=0.01, slip=0.04)
SENSORS = (
    RangeSensor("ultrasonic", x=0.08, angle=0.0, max_range=4.0),
    RangeSensor("sonar_left", y=0.06, angle=math.pi / 2, max_range=3.0),
    RangeSensor("sonar_right", y=-0.06, angle=-math.pi / 2, max_range=3.0),
)
WAYPOINTS = [(5.0, 1.0), (5.0, 3.0), (1.0, 3.0), (1.0, 1.0)]


def room_range(ox: float, oy: float, ang: float) -> float:
    """Distance from (ox, oy) along ``ang`` to the walls of the rectangle, analytically."""
    c, s = math.cos(ang), math.sin(ang)
    ts = []
    if c > 1e-12:
        ts.append((ROOM_W - ox) / c)
    elif c < -1e-12:
        ts.append(-ox / c)
    if s > 1e-12:
        ts.append((ROOM_H - oy) / s)
    elif s < -1e-12:
        ts.append(-oy / s)
    return min(ts)


@dataclass
class Run:
    ekf_err: float
    odo_err: float
    faults_accepted: int
    faults: int
    zero_or_max_accepted: int
    accepted: int


def simulate(seed: int, steps: int = 1200, dt: float = 0.1) -> Run:
    rng = np.random.default_rng(seed)
    truth = np.array([1.0, 1.0, 0.0])
    start = Pose(*truth)
    ekf = PoseEKF(ODO, start)
    odo = OdometryIntegrator(ODO, start)
    wall_map = SegmentMap(WALLS)
    # a systematic slip on one wheel plus random slip per step
    bias = 1.0 + rng.uniform(-0.05, 0.05, size=2)
    rot = np.zeros(2)  # wheel rotation, in metres of rim travel
    ticks_prev = np.zeros(2, dtype=np.int64)
    wp = 0
    e_err, o_err = [], []
    faults = faults_acc = zm_acc = 0
    for k in range(steps):
        gx, gy = WAYPOINTS[wp]
        dx, dy = gx - truth[0], gy - truth[1]
        if math.hypot(dx, dy) < 0.2:
            wp = (wp + 1) % len(WAYPOINTS)
        head_err = wrap_angle(math.atan2(dy, dx) - truth[2])
        omega = float(np.clip(2.0 * head_err, -1.5, 1.5))
        v = 0.25 if abs(head_err) < 0.6 else 0.03
        wheel = np.array([v - omega * ODO.wheel_base / 2, v + omega * ODO.wheel_base / 2]) * dt
        rot += wheel
        ground = wheel * bias * (1.0 + rng.normal(0.0, 0.03, size=2))
        ds, dth = ground.mean(), (ground[1] - ground[0]) / ODO.wheel_base
        mid = truth[2] + dth / 2
        truth = np.array([truth[0] + ds * math.cos(mid), truth[1] + ds * math.sin(mid),
                          wrap_angle(truth[2] + dth)])
        ticks = np.floor(rot / ODO.metres_per_tick).astype(np.int64)
        dl, dr = (ticks - ticks_prev).tolist()
        ticks_prev = ticks
        ekf.predict(dl, dr)
        odo.step(dl, dr)
        if k % 2 == 0:
            for sensor in SENSORS:
                ox, oy, ang = sensor.ray(tuple(truth))
                r = room_range(ox, oy, ang)
                fault = None
                u = rng.uniform()
                if r >= sensor.max_range:
                    reading = sensor.max_range
                elif u < 0.05:
                    reading, fault = 0.0, "zero"
                elif u < 0.08:
                    reading, fault = sensor.max_range, "max"
                elif u < 0.12:
                    reading, fault = r * rng.uniform(0.2, 0.7), "obstacle"
                else:
                    reading = r + rng.normal(0.0, sensor.std(r))
                res = ekf.update_range(sensor, reading, wall_map)
                if fault:
                    faults += 1
                    faults_acc += res.accepted
                    zm_acc += res.accepted and fault in ("zero", "max")
        est, dead = ekf.pose, odo.pose
        e_err.append(math.hypot(est.x - truth[0], est.y - truth[1]))
        o_err.append(math.hypot(dead.x - truth[0], dead.y - truth[1]))
    return Run(float(np.mean(e_err)), float(np.mean(o_err)), faults_acc, faults, zm_acc,
               ekf.accepted)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_ekf_beats_odometry(seed: int) -> None:
    run = simulate(seed)
    assert run.accepted > 500, run
    assert run.ekf_err < 0.15, run
    assert run.ekf_err < 0.5 * run.odo_err, run
    # zero and max-range readings never reach the filter; most obstacle echoes are gated
    assert run.zero_or_max_accepted == 0
    assert run.faults > 100
    assert run.faults_accepted < 0.1 * run.faults, run


def test_valid_range() -> None:
    s = RangeSensor("us", max_range=4.0, min_range=0.03)
    assert valid_range(1.2, s)
    for bad in (0.0, 0.01, 4.0, 5.0, math.nan, math.inf, -1.0):
        assert not valid_range(bad, s), bad


def test_odometry_straight_and_turn() -> None:
    tpr = ODO.ticks_per_rev
    p = integrate_odometry(Pose(0, 0, 0), tpr, tpr, ODO)  # one revolution each
    assert p.x == pytest.approx(2 * math.pi * ODO.wheel_radius)
    assert p.y == pytest.approx(0.0) and p.theta == pytest.approx(0.0)
    # spin in place by a quarter turn: each wheel travels b * pi / 4
    n = round(ODO.wheel_base * math.pi / 4 / ODO.metres_per_tick)
    q = integrate_odometry(Pose(1, 2, 0), -n, n, ODO)
    assert (q.x, q.y) == pytest.approx((1, 2))
    assert q.theta == pytest.approx(math.pi / 2, abs=0.02)


def test_segment_map_ray_cast() -> None:
    m = SegmentMap(WALLS)
    assert m.ray_cast(1.0, 1.0, 0.0, 10.0) == pytest.approx(5.0)
    assert m.ray_cast(1.0, 1.0, math.pi / 2, 10.0) == pytest.approx(3.0)
    assert m.ray_cast(1.0, 1.0, math.pi / 4, 10.0) == pytest.approx(3.0 * math.sqrt(2))
    assert m.ray_cast(1.0, 1.0, 0.0, 4.0) == math.inf
    assert SegmentMap().ray_cast(0, 0, 0, 1) == math.inf
    assert len(m.with_segments([((2, 0), (2, 4))])) == 5


def test_process_noise_grows_with_distance_and_slip() -> None:
    def trace_after(ticks: int, slip: float) -> float:
        f = PoseEKF(ODO, Pose(1, 1, 0))
        f.set_slip(slip)
        f.predict(ticks, ticks)
        return float(np.trace(f.cov))

    assert trace_after(100, 0.04) > trace_after(10, 0.04) > trace_after(0, 0.04)
    assert trace_after(100, 0.2) > trace_after(100, 0.04)


def test_ranges_pull_a_wrong_estimate_back() -> None:
    truth = (4.0, 1.5, 0.3)  # all three beams see a wall from here
    f = PoseEKF(ODO, (4.25, 1.3, 0.35), cov0=(0.3**2, 0.3**2, 0.1**2))
    m = SegmentMap(WALLS)
    rng = np.random.default_rng(7)
    for _ in range(40):
        for s in SENSORS:
            r = room_range(*s.ray(truth))
            if r < s.max_range:
                f.update_range(s, r + rng.normal(0, 0.01), m)
        f.predict(0, 0)
    p = f.pose
    assert math.hypot(p.x - truth[0], p.y - truth[1]) < 0.05
    assert abs(wrap_angle(p.theta - truth[2])) < math.radians(3)


def test_bad_readings_are_refused_with_a_reason() -> None:
    f = PoseEKF(ODO, (2.0, 2.0, 0.0))
    m = SegmentMap(WALLS)
    us = SENSORS[0]
    assert f.update_range(us, 0.0, m).reason == "invalid"
    assert f.update_range(us, us.max_range, m).reason == "invalid"
    res = f.update_range(us, 0.5, m)  # a robot 0.5 m ahead; the wall is at ~3.9 m
    assert res.reason == "gated" and not res.accepted
    assert f.update_range(us, 1.0, SegmentMap()).reason == "no-wall"
    before = f.pose
    assert before == Pose(2.0, 2.0, 0.0)
    assert f.rejected == 4 and f.accepted == 0


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ConfigError):
        OdometryParams(ticks_per_rev=0, wheel_radius=0.03, wheel_base=0.1)
    with pytest.raises(ConfigError):
        RangeSensor("x", min_range=2.0, max_range=1.0)
    with pytest.raises(ConfigError):
        PoseEKF(ODO, (0, 0, 0), gate=0)


def test_wall_line_ranges_narrow_and_wide_beams_and_sees_nothing_from_behind() -> None:
    wall = WallLine((3.0, 0.0), (-1.0, 0.0))  # the wall x = 3, facing west
    assert wall.ray_cast(1.0, 2.0, 0.0, 5.0) == pytest.approx(2.0)
    assert wall.ray_cast(1.0, 2.0, math.radians(30), 5.0) == pytest.approx(2.0 / math.cos(math.radians(30)))
    assert math.isinf(wall.ray_cast(1.0, 2.0, math.pi, 5.0))  # turned away
    assert math.isinf(wall.ray_cast(4.0, 2.0, math.pi, 5.0))  # behind it
    assert math.isinf(wall.ray_cast(1.0, 2.0, 0.0, 1.5))  # beyond max range
    cone = WallLine((3.0, 0.0), (-1.0, 0.0), half_cone=math.radians(15))
    # the nearest echo of a wide beam is the perpendicular while the normal is in the cone...
    assert cone.ray_cast(1.0, 2.0, math.radians(10), 5.0) == pytest.approx(2.0)
    # ...else along the cone's edge nearest to it
    assert cone.ray_cast(1.0, 2.0, math.radians(40), 5.0) == pytest.approx(2.0 / math.cos(math.radians(25)))
    with pytest.raises(ConfigError):
        WallLine((0.0, 0.0), (0.0, 0.0))


class _OneWall:
    """A map that names the wall a reading saw (the ``local`` hook), or none."""

    def __init__(self, wall: WallLine | None) -> None:
        self.wall = wall
        self.asked = 0

    def ray_cast(self, x: float, y: float, angle: float, max_range: float) -> float:
        raise AssertionError("the filter must range against the matched wall only")

    def local(self, ox: float, oy: float, angle: float, reading: float, max_range: float) -> WallLine | None:
        self.asked += 1
        return self.wall


def test_a_reading_is_ranged_against_the_wall_the_map_matched_once() -> None:
    us = SENSORS[0]  # x = 0.08 ahead
    f = PoseEKF(ODO, (1.0, 2.0, 0.0), cov0=(0.1**2, 0.1**2, 0.05**2))
    m = _OneWall(WallLine((3.0, 0.0), (-1.0, 0.0)))
    res = f.update_range(us, 1.82, m)  # the robot is 10 cm further east than it thinks
    assert res.accepted and m.asked == 1
    assert res.expected == pytest.approx(1.92) and res.innovation == pytest.approx(-0.10)
    r_var = us.std(1.82) ** 2
    assert f.pose.x == pytest.approx(1.0 + 0.1 * 0.1**2 / (0.1**2 + r_var))  # the Kalman gain on x
    assert f.pose.y == pytest.approx(2.0) and f.pose.theta == pytest.approx(0.0)
    assert f.cov[0, 0] < 0.04**2 < 0.1**2 == pytest.approx(f.cov[1, 1])  # x is known now, y is not
    none = PoseEKF(ODO, (1.0, 2.0, 0.0))
    assert none.update_range(us, 1.82, _OneWall(None)).reason == "no-wall"


def test_a_wall_drawn_from_our_own_uncertain_pose_corrects_only_what_we_drifted_since() -> None:
    us = SENSORS[0]
    cov0 = (0.1**2, 0.1**2, 0.05**2)

    def after(shared: float) -> tuple[PoseEKF, bool]:
        f = PoseEKF(ODO, (1.0, 2.0, 0.0), cov0=cov0)
        res = f.update_range(us, 1.82, _OneWall(WallLine((3.0, 0.0), (-1.0, 0.0), shared_sigma=shared)))
        return f, res.accepted

    known, _ = after(0.0)  # a wall whose place is known outright (the outline, a survey)
    drawn, ok = after(0.06)  # drawn while we were 6 cm uncertain (now 10 cm)
    assert ok
    # the reading moves us less, and we cannot end up surer than the pose we drew it from
    assert 1.0 < drawn.pose.x < known.pose.x
    assert drawn.cov[0, 0] >= 0.06**2 > known.cov[0, 0]
    same, ok = after(0.099)  # drawn about as uncertain as we are now: it tells nothing
    assert not ok and same.pose == Pose(1.0, 2.0, 0.0) and same.rejected == 1


def test_corners_and_grazing_beams_are_refused() -> None:
    m = SegmentMap(WALLS)
    f = PoseEKF(ODO, (5.0, 3.0, 0.0), cov0=(0.05**2, 0.05**2, 0.02**2))
    corner = math.atan2(ROOM_H - 3.0, ROOM_W - 5.08)  # straight at the north-east corner
    aimed = RangeSensor("us", x=0.08, angle=corner, max_range=4.0)
    assert f.update_range(aimed, m.ray_cast(*aimed.ray((5.0, 3.0, 0.0)), 4.0), m).reason == "ambiguous"
    low = PoseEKF(ODO, (1.0, 0.5, 0.0), cov0=(0.05**2, 0.05**2, 0.02**2))
    flat = RangeSensor("us", angle=-math.radians(15), max_range=4.0)  # 75 degrees onto the floor wall
    r = m.ray_cast(*flat.ray((1.0, 0.5, 0.0)), 4.0)
    assert math.isfinite(r)
    assert low.update_range(flat, r, m).reason == "grazing"
    assert f.accepted == low.accepted == 0


def test_standing_still_adds_no_process_noise() -> None:
    f = PoseEKF(ODO, (1.0, 1.0, 0.0))
    before = f.cov
    for _ in range(1000):
        f.predict(0, 0)
    assert np.allclose(f.cov, before, atol=1e-6)
