"""Sensor models on real pymunk geometry: ranges, URM zeros, sonar cones, encoders, battery, camera."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ubswarm_mesh.errors import DeviceFailed
from ubswarm_mesh.kb.model import DeviceClass, Pose
from ubswarm_sim.world.camera import CameraParams, render_view
from ubswarm_sim.world.robot import SimRobot
from ubswarm_sim.world.sensors import (
    Battery,
    Camera,
    EncoderChannel,
    Encoders,
    Mount,
    RangeSensor,
    WheelServo,
    range_spec,
)
from ubswarm_sim.world.world import World

FRONT = Mount(0.1, 0.0, 0.0)


def run(world: World, seconds: float, tick: float = 0.1) -> None:
    for _ in range(round(seconds / tick)):
        world.step(tick)


def ranger(world: World, kind: DeviceClass, model: str, mount: Mount = FRONT) -> RangeSensor:
    return RangeSensor("r", kind, model, 20.0, world.rng, mount=mount)


def wall_world(seed: int = 3, x: float = 2.0) -> tuple[World, SimRobot]:
    world = World(seed)
    world.add_wall((x, -3.0), (x, 3.0), 0.1)
    return world, world.add_robot("a", Pose(0.0, 0.0, 0.0))


# --- range sensors --------------------------------------------------------------------

def test_ultrasonic_range_to_a_known_wall_is_within_noise() -> None:
    world, robot = wall_world()
    us = ranger(world, DeviceClass.ULTRASONIC, "Parallax PING)))")
    true = 2.0 - 0.05 - 0.1  # wall surface minus the sensor's mount
    reads = np.array([us.read(world, robot) for _ in range(300)])
    sigma = us.spec.sigma_m + us.spec.sigma_rel * true
    assert abs(reads.mean() - true) < 0.01
    assert 0.5 * sigma < reads.std() < 1.5 * sigma
    assert np.all(np.abs(reads - true) < 6 * sigma)


def test_nothing_in_range_reads_max_range() -> None:
    world, robot = wall_world(x=9.0)
    us = ranger(world, DeviceClass.ULTRASONIC, "Parallax PING)))")
    assert us.read(world, robot) == pytest.approx(us.spec.max_m)


def test_urm_reads_zero_at_about_the_configured_rate() -> None:
    world, robot = wall_world()
    urm = ranger(world, DeviceClass.ULTRASONIC, "URM V3.2")
    ping = ranger(world, DeviceClass.ULTRASONIC, "Parallax PING)))")
    assert urm.zero_rate > 0 and ping.zero_rate == 0
    urm.set_attributes({"zero_rate": 0.2})
    n = 3000
    zeros = sum(urm.read(world, robot) == 0.0 for _ in range(n)) / n
    assert zeros == pytest.approx(0.2, abs=0.03)  # ~4 sigma
    assert all(ping.read(world, robot) > 0.0 for _ in range(500))
    urm.set_attributes({"zero_rate": 0.0})
    assert all(urm.read(world, robot) > 0.0 for _ in range(500))


def test_side_sonars_see_their_own_side_walls() -> None:
    world = World(5)
    world.add_wall((-3.0, 0.6), (3.0, 0.6), 0.1)  # left, surface at y = 0.55
    world.add_wall((-3.0, -1.0), (3.0, -1.0), 0.1)  # right, surface at y = -0.95
    robot = world.add_robot("a", Pose(0.0, 0.0, 0.0))
    half_w = robot.params.width_m / 2
    model = "MaxBotix LV-MaxSonar-EZ1"
    left = ranger(world, DeviceClass.SONAR, model, Mount(0.0, half_w, math.pi / 2))
    right = ranger(world, DeviceClass.SONAR, model, Mount(0.0, -half_w, -math.pi / 2))
    lefts = [left.read(world, robot) for _ in range(50)]
    rights = [right.read(world, robot) for _ in range(50)]
    assert np.mean(lefts) == pytest.approx(0.55 - half_w, abs=0.03)
    assert np.mean(rights) == pytest.approx(0.95 - half_w, abs=0.03)


def test_a_sonar_cone_sees_what_a_single_ray_misses() -> None:
    world = World(5)
    # a post 1 m ahead, 0.15 m off the axis (about 8.5 degrees)
    world.add_wall((1.1, 0.13), (1.1, 0.17), 0.04)
    robot = world.add_robot("a", Pose(0.0, 0.0, 0.0))
    us = ranger(world, DeviceClass.ULTRASONIC, "Parallax PING)))")
    sonar = ranger(world, DeviceClass.SONAR, "MaxBotix LV-MaxSonar-EZ1")
    assert us.read(world, robot) == pytest.approx(us.spec.max_m)
    assert sonar.read(world, robot) == pytest.approx(1.0, abs=0.1)


def test_infrared_is_short_range() -> None:
    far_world, far_robot = wall_world(x=1.5)
    ir = ranger(far_world, DeviceClass.INFRARED, "Sharp GP2Y0A21YK0F")
    assert ir.read(far_world, far_robot) == pytest.approx(0.8)
    near_world, near_robot = wall_world(x=0.55)
    ir = ranger(near_world, DeviceClass.INFRARED, "Sharp GP2Y0A21YK0F")
    assert np.mean([ir.read(near_world, near_robot) for _ in range(50)]) == pytest.approx(0.4, abs=0.02)


def test_unknown_models_fall_back_to_their_class() -> None:
    assert range_spec(DeviceClass.SONAR, "home-made") is range_spec(DeviceClass.SONAR, "MaxSonar")
    with pytest.raises(ValueError):
        range_spec(DeviceClass.CAMERA, "x")


def test_a_failed_or_covered_ranger_raises() -> None:
    world, robot = wall_world()
    us = ranger(world, DeviceClass.ULTRASONIC, "URM V3.2")
    us.cover()
    with pytest.raises(DeviceFailed, match="covered"):
        us.read(world, robot)
    us.fail()
    with pytest.raises(DeviceFailed, match="failed"):
        us.read(world, robot)
    us.restore()
    assert us.read(world, robot) >= 0.0


# --- encoders ---------------------------------------------------------------------------

def encoders_on(world: World, robot: SimRobot) -> tuple[Encoders, EncoderChannel]:
    pair = Encoders(world.rng, wheel_radius_m=robot.params.wheel_radius_m,
                    wheel_base_m=robot.params.wheel_base_m, slip=robot.slip)
    ch = EncoderChannel("enc", "optical", 10.0, pair, None, owner=True)
    robot.attach(ch)
    return pair, ch


def encoder_distance(pair: Encoders, ch: EncoderChannel, world: World, robot: SimRobot) -> float:
    left, right = ch.read(world, robot)
    return 0.5 * (left + right) * pair.metres_per_tick


def test_encoders_agree_with_real_motion_without_slip() -> None:
    world = World(2)
    robot = world.add_robot("a", Pose(0.0, 0.0, 0.0))
    pair, ch = encoders_on(world, robot)
    robot.set_wheels(0.2, 0.0)
    run(world, 6.0)
    true = world.truth_pose("a").x
    assert true == pytest.approx(1.2, rel=0.1)
    assert encoder_distance(pair, ch, world, robot) == pytest.approx(true, abs=0.01 * true + 2 * pair.metres_per_tick)


def test_encoders_over_read_by_the_slip_factor() -> None:
    world = World(2)
    robot = world.add_robot("a", Pose(0.0, 0.0, 0.0), slip=1.5)
    pair, ch = encoders_on(world, robot)
    robot.set_wheels(0.2, 0.0)
    run(world, 6.0)
    true = world.truth_pose("a").x
    assert true == pytest.approx(1.2 / 1.5, rel=0.1)
    assert encoder_distance(pair, ch, world, robot) / true == pytest.approx(1.5, abs=0.1)


def test_encoders_follow_a_turn() -> None:
    world = World(2)
    robot = world.add_robot("a", Pose(0.0, 0.0, 0.0))
    pair, ch = encoders_on(world, robot)
    robot.set_wheels(0.0, 1.0)
    run(world, 3.0)
    left, right = ch.read(world, robot)
    turn = (right - left) * pair.metres_per_tick / robot.params.wheel_base_m
    assert turn == pytest.approx(world.truth_pose("a").theta, rel=0.05)


def test_a_stalled_robot_shows_no_encoder_progress() -> None:
    world, robot = wall_world(x=0.3)  # front face already against the wall
    pair, ch = encoders_on(world, robot)
    robot.set_wheels(0.25, 0.0)
    run(world, 1.0)
    before = ch.read(world, robot)
    run(world, 4.0)
    after = ch.read(world, robot)
    assert all(abs(a - b) <= 1 for a, b in zip(before, after, strict=True))


# --- battery and draw --------------------------------------------------------------------

def test_battery_drains_monotonically_and_faster_with_more_devices() -> None:
    world = World(1)
    few = world.add_robot("few", Pose(0.0, 0.0, 0.0))
    many = world.add_robot("many", Pose(0.0, 1.0, 0.0))
    for r in (few, many):
        r.battery = Battery(2500.0, 2000.0)
        r.attach(ranger(world, DeviceClass.ULTRASONIC, "URM V3.2"))
    for i in range(3):
        many.attach(RangeSensor(f"s{i}", DeviceClass.SONAR, "MaxSonar", 50.0, world.rng))
    levels = []
    for _ in range(100):
        world.step(0.5)
        levels.append((few.battery.remaining_mah, many.battery.remaining_mah))
    for col in (0, 1):
        series = [lv[col] for lv in levels]
        assert all(b < a for a, b in zip(series, series[1:], strict=False))
    used_few, used_many = 2000.0 - levels[-1][0], 2000.0 - levels[-1][1]
    # 50 s at base 40 mA + 20 mA, and 150 mA more: exactly what was drawn
    assert used_few == pytest.approx(60.0 * 50.0 / 3600.0)
    assert used_many == pytest.approx(210.0 * 50.0 / 3600.0)


def test_powered_off_devices_draw_nothing() -> None:
    world = World(1)
    robot = world.add_robot("a", Pose())
    robot.battery = Battery(2500.0, base_ma=0.0)
    s = RangeSensor("s", DeviceClass.SONAR, "MaxSonar", 50.0, world.rng)
    robot.attach(s)
    s.set_attributes({"powered": False})
    run(world, 10.0)
    assert robot.battery.remaining_mah == 2500.0


def test_servos_draw_more_with_speed_and_under_load() -> None:
    world = World(1)
    world.add_wall((1.0, -3.0), (1.0, 3.0), 0.1)
    idle = world.add_robot("idle", Pose(-1.0, 2.0, 0.0))
    free = world.add_robot("free", Pose(-2.0, -2.0, math.pi))
    stalled = world.add_robot("stalled", Pose(0.85, 0.0, 0.0))  # against the wall
    servos = {}
    for r in (idle, free, stalled):
        servos[r.rid] = WheelServo("wl", "servo", 150.0, 0)
        r.attach(servos[r.rid])
    free.set_wheels(0.2, 0.0)
    stalled.set_wheels(0.2, 0.0)
    run(world, 2.0)
    assert servos["idle"].draw_ma() < servos["free"].draw_ma() < servos["stalled"].draw_ma()


def test_a_flat_battery_stops_the_robot_and_its_sensors() -> None:
    world = World(1)
    robot = world.add_robot("a", Pose())
    robot.battery = Battery(2500.0, 0.01)
    us = ranger(world, DeviceClass.ULTRASONIC, "URM V3.2")
    robot.attach(us)
    robot.set_wheels(0.2, 0.0)
    run(world, 2.0)
    assert robot.battery.empty and not robot.powered
    at = world.truth_pose("a").x
    run(world, 2.0)
    assert world.truth_pose("a").x == pytest.approx(at, abs=0.02)
    with pytest.raises(DeviceFailed, match="battery"):
        us.read(world, robot)


# --- camera ---------------------------------------------------------------------------

def test_camera_renders_the_world_from_the_robot_pose() -> None:
    world = World(4, layout="arena")
    world.add_dummy(0.8)
    d = world.truth_dummy_pose()
    robot = world.add_robot("a", Pose(d.x, d.y - 0.6, math.pi / 2))  # looking at the dummy
    calls = []

    def render(shapes, pose, params, rng):
        calls.append((tuple(shapes), pose))
        return render_view(shapes, pose, params, rng)

    cam = Camera("cam", "LinkSprite", 100.0, world.rng, render=render, params=CameraParams())
    frame = cam.read(world, robot)
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    shapes, pose = calls[0]
    assert any(s.tag == "stripe" for s in shapes)
    assert pose == world.truth_pose("a")
    # the white stripe is in view: some pixels are far brighter than the floor
    assert (frame.min(axis=2) > 200).sum() > 20


def test_covered_camera_streams_dark_uniform_frames_and_failed_one_raises() -> None:
    world = World(4, layout="arena")
    robot = world.add_robot("a")
    cam = Camera("cam", "LinkSprite", 100.0, world.rng)
    assert cam.read(world, robot).mean() > 40
    cam.cover()
    dark = cam.read(world, robot)
    assert dark.shape == (120, 160, 3) and dark.max() < 10 and np.ptp(dark) == 0
    cam.fail()
    with pytest.raises(DeviceFailed):
        cam.read(world, robot)
