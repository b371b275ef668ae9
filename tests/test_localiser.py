"""Re-localisation against the arena's plan: drifted wheel odometry pulled back by range readings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ubswarm_mesh.hal.base import WHEELS
from ubswarm_mesh.kb.model import Device, DeviceClass, Pose, Robot
from ubswarm_sim.estimation.ekf import OdometryParams, RangeSensor
from ubswarm_sim.estimation.localiser import PlanLocaliser, plan_map, range_sensors
from ubswarm_sim.world.hal import VirtualHal
from ubswarm_sim.world.world import World, load_layout

ODO = OdometryParams(ticks_per_rev=64, wheel_radius=0.033, wheel_base=0.14, dist_noise=0.003, slip=0.01)


def test_the_arena_plan_ranges_its_inner_wall_faces_and_obstacles() -> None:
    plan = plan_map(load_layout("arena"))
    assert plan.ray_cast(3.0, 3.0, 0.0, 10.0) == pytest.approx(3.0, abs=1e-6)  # east wall's face at x = 6
    assert plan.ray_cast(3.0, 3.0, math.pi / 2, 10.0) == pytest.approx(3.0, abs=1e-6)
    assert plan.ray_cast(2.0, 1.0, math.pi / 2, 10.0) == pytest.approx(0.6, abs=1e-6)  # obstacle at y = 1.6


SCALE, BIAS = 1.0, 1.003  # the right encoder over-reads 0.3 %: heading drifts about 0.06 rad per 3 m leg


def _ticks(travel: float) -> int:
    return math.floor(travel / ODO.metres_per_tick)


def test_drifted_odometry_is_corrected_to_within_10_cm_on_average_against_the_walls() -> None:
    """Drive laps of a 3 m square in the arena; the right encoder over-reads (``BIAS``, a drift
    the robot does not know), the front ranger reads the wall ahead with noise."""
    rng = np.random.default_rng(3)
    plan = plan_map(load_layout("arena"))
    front = RangeSensor("front", x=0.1, max_range=5.0, sigma=0.02, sigma_rel=0.01)
    start = Pose(1.5, 1.5, 0.0)
    loc = PlanLocaliser(start, ODO, plan, [front])
    dead = PlanLocaliser(start, ODO, None)
    x, y, th = start.x, start.y, start.theta
    tl = tr = 0.0
    dt = 0.1
    leg, turned = 0, 0.0  # legs east, north, west, south; turning while turned < pi/2
    loc.update((0, 0))
    dead.update((0, 0))
    errs: list[float] = []
    for k in range(3000):  # 300 s
        past = (x > 4.5, y > 4.5, x < 1.5, y < 1.5)[leg % 4]
        if turned > 0.0 or past:
            v, w = 0.0, 0.8
        else:
            v, w = 0.15, 0.0
        dl, dr = (v - w * ODO.wheel_base / 2) * dt, (v + w * ODO.wheel_base / 2) * dt
        ds, dth = (dl + dr) / 2, (dr - dl) / ODO.wheel_base
        x, y = x + ds * math.cos(th + dth / 2), y + ds * math.sin(th + dth / 2)
        th += dth
        if w:
            turned += dth
            if turned >= math.pi / 2 - 1e-9:
                leg, turned = leg + 1, 0.0
        tl += dl * SCALE
        tr += dr * SCALE * BIAS
        ticks = (_ticks(tl), _ticks(tr))
        loc.update(ticks)
        dead.update(ticks)
        if k % 3 == 0:
            ox, oy, ang = front.ray((x, y, th))
            true_r = plan.ray_cast(ox, oy, ang, front.max_range)
            if math.isfinite(true_r):
                loc.correct("front", true_r + rng.normal(0.0, front.std(true_r)))
        errs.append(math.hypot(loc.x - x, loc.y - y))
    worst, mean, final = max(errs), sum(errs) / len(errs), errs[-1]
    odo_err = math.hypot(dead.x - x, dead.y - y)
    assert odo_err > 0.5, f"the test's drift is too small to show anything ({odo_err:.2f} m)"
    assert mean < 0.08 and final < 0.10 and worst < 0.4, \
        f"re-localised error mean {mean:.3f} m, final {final:.3f} m, worst {worst:.3f} m (odometry alone: {odo_err:.2f} m)"
    assert loc.corrections > 100


def test_readings_of_things_off_the_plan_are_refused() -> None:
    plan = plan_map(load_layout("arena"))
    front = RangeSensor("front", x=0.1, max_range=5.0)
    loc = PlanLocaliser(Pose(3.0, 3.0, 0.0), ODO, plan, [front])
    res = loc.correct("front", 0.5)  # a teammate 0.5 m ahead; the wall is 2.9 m away
    assert res is not None and not res.accepted and res.reason == "off-plan"
    assert loc.pose == Pose(3.0, 3.0, 0.0) and loc.corrections == 0
    assert loc.correct("no-such-sensor", 1.0) is None


DEVICES = (
    Device("wheel_left", DeviceClass.SERVO, "Parallax continuous-rotation servo", (5,), 150.0),
    Device("wheel_right", DeviceClass.SERVO, "Parallax continuous-rotation servo", (6,), 150.0),
    Device("enc_left", DeviceClass.ENCODER, "optical wheel encoder", (2,), 10.0),
    Device("enc_right", DeviceClass.ENCODER, "optical wheel encoder", (3,), 10.0),
    Device("front_us", DeviceClass.ULTRASONIC, "URM V3.2", (7, 8), 20.0),
)


BUMP_M, SIM_TICKS = 0.1, 2400  # it turns away only 10 cm short of what is ahead, often too late


def test_a_simulated_robot_bumping_into_things_stays_localised_while_its_odometry_drifts() -> None:
    """pymunk robot with slip 1.15 (its encoders over-read and are noisy; the robot divides out
    the known factor, as the rescue's do), wandering the arena for 240 s and turning away
    from what is ahead only when nearly touching it: odometry drifts, the plan keeps the estimate close."""
    world = World(5, layout="arena", dt=0.02)
    start = Pose(3.0, 3.0, 0.3)
    robot = Robot("R1", "uno", "virtual", 1.15, 2000.0, 2500.0, DEVICES, start)
    hal = VirtualHal(world, robot)
    hal.open()
    try:
        attrs = hal.get_attributes(WHEELS)
        odo = OdometryParams(int(attrs["ticks_per_rev"]), float(attrs["wheel_radius_m"]) / robot.slip,
                             float(attrs["wheel_base_m"]), dist_noise=0.003, slip=0.01)
        loc = PlanLocaliser(start, odo, plan_map(load_layout("arena")), range_sensors(robot, hal))
        dead = PlanLocaliser(start, odo, None)
        turning = 0
        for k in range(SIM_TICKS):
            ticks = (int(hal.read("enc_left")), int(hal.read("enc_right")))
            loc.update(ticks)
            dead.update(ticks)
            r = float(hal.read("front_us"))
            if k % 3 == 0:
                loc.correct("front_us", r)
            if turning:
                turning -= 1
            elif 0.0 < r < BUMP_M:
                turning = 12  # turn away from what is ahead for 1.2 s
            hal.write(WHEELS, (0.0, 1.2) if turning else (0.15, 0.1))
            world.step(0.1)
        t = world.truth_pose("R1")
        err = math.hypot(loc.x - t.x, loc.y - t.y)
        odo_err = math.hypot(dead.x - t.x, dead.y - t.y)
    finally:
        hal.close()
    assert odo_err > 0.4, f"odometry should drift here ({odo_err:.2f} m)"
    assert err < 0.10 and err < odo_err / 3, f"re-localised {err:.3f} m vs odometry {odo_err:.2f} m"
