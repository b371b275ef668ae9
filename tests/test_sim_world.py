"""The pymunk world: layouts, driving, slip, dummies, collisions, repeatability (real physics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb.model import Device, DeviceClass, Pose, Robot
from ubswarm_sim.world.hal import VirtualHal
from ubswarm_sim.world.world import World, layout_names, load_layout


def run(world: World, seconds: float, tick: float = 0.1) -> None:
    for _ in range(round(seconds / tick)):
        world.step(tick)


def distance(a: Pose, b: Pose) -> float:
    return math.hypot(b.x - a.x, b.y - a.y)


# --- layouts -------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["arena", "building"])
def test_shipped_layouts_place_robots_clear_of_walls(name: str) -> None:
    assert name in layout_names()
    world = World(0, layout=name)
    layout = world.layout
    assert layout is not None and len(layout.starts) >= 4
    for i, start in enumerate(layout.starts):
        world.add_robot(f"r{i}", start)
        # half the robot's diagonal is ~0.13 m: each start must leave room to turn
        assert world.truth_wall_distance(start.x, start.y) > 0.2
    run(world, 0.5)
    for i, start in enumerate(layout.starts):
        assert distance(world.truth_pose(f"r{i}"), start) < 1e-6  # nothing pushed them


def test_building_has_rooms_and_doorways() -> None:
    layout = load_layout("building")
    assert {r.name for r in layout.rooms} >= {"A", "B", "C", "D", "corridor"}
    world = World(0, layout=layout)
    # a doorway in the wall y = 2.5 at x = 2.0 is open, the wall beside it is not
    assert world.truth_wall_distance(2.0, 2.5) > 0.3
    assert world.truth_wall_distance(1.0, 2.5) < 0
    # corners of the building are in different rooms
    rooms = {r.name for s in layout.starts for r in layout.rooms
             if r.bounds[0] <= s.x <= r.bounds[2] and r.bounds[1] <= s.y <= r.bounds[3]}
    assert len(rooms) == 4


def test_arena_has_a_goal_west_of_the_dummy() -> None:
    world = World(0, layout="arena")
    world.add_dummy(0.8)
    d = world.truth_dummy_pose()
    assert not world.in_goal(d.x, d.y)
    assert world.in_goal(d.x - 2.5, d.y)


@pytest.mark.parametrize(
    ("text", "entry"),
    [
        ('name = "x"\nbounds = [0, 0, 1]\n', "bounds"),
        ('name = "x"\nbounds = [0, 0, 2, 2]\ncolour = 3\n', "colour"),
        ('name = "x"\nbounds = [0, 0, 2, 2]\n[[walls]]\na = [0, 1]\nb = [2, 1]\ndoors = [[1.9, 0.5]]\n',
         "walls[0].doors"),
        ('name = "x"\nbounds = [0, 0, 2, 2]\n[[starts]]\npose = [3, 1, 0]\n', "starts[0]"),
    ],
)
def test_bad_world_files_name_file_and_entry(tmp_path, text: str, entry: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_layout(path)
    assert err.value.entry == entry
    assert str(path) in str(err.value)


def test_unknown_world_name_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="arena"):
        load_layout("moon")


# --- driving -------------------------------------------------------------------------

def test_driving_straight_covers_about_v_times_t() -> None:
    world = World(1)
    world.add_robot("a", Pose(0.0, 0.0, 0.3)).set_wheels(0.2, 0.0)
    run(world, 5.0)
    p = world.truth_pose("a")
    assert distance(Pose(), p) == pytest.approx(1.0, rel=0.1)
    assert p.theta == pytest.approx(0.3, abs=0.01)
    assert math.atan2(p.y, p.x) == pytest.approx(0.3, abs=0.01)


def test_turning_in_place() -> None:
    world = World(1)
    world.add_robot("a", Pose()).set_wheels(0.0, 1.0)
    run(world, 2.0)
    p = world.truth_pose("a")
    assert p.theta == pytest.approx(2.0, rel=0.1)
    assert math.hypot(p.x, p.y) < 0.01


def test_commands_are_limited() -> None:
    world = World(1)
    r = world.add_robot("a", Pose())
    v, w = r.set_wheels(5.0, 0.0)
    assert v == pytest.approx(r.params.max_wheel_speed_mps)
    v, w = r.set_wheels(0.0, 99.0)
    assert abs(w) <= r.params.max_omega_radps
    with pytest.raises(ValueError, match="finite"):
        r.set_wheels(float("nan"), 0.0)


def test_high_slip_moves_less_than_commanded() -> None:
    world = World(1)
    world.add_robot("clean", Pose(0.0, 0.0, 0.0)).set_wheels(0.2, 0.0)
    world.add_robot("slippy", Pose(0.0, 1.0, 0.0), slip=2.0).set_wheels(0.2, 0.0)
    run(world, 5.0)
    clean = distance(Pose(0.0, 0.0), world.truth_pose("clean"))
    slippy = distance(Pose(0.0, 1.0), world.truth_pose("slippy"))
    assert slippy < 0.6 * clean
    assert slippy == pytest.approx(0.5, rel=0.15)


def test_walls_stop_robots() -> None:
    world = World(1)
    world.add_wall((1.0, -1.0), (1.0, 1.0), 0.1)
    world.add_robot("a", Pose(0.0, 0.0, 0.0)).set_wheels(0.25, 0.0)
    run(world, 8.0)
    p = world.truth_pose("a")
    assert p.x < 0.95 - 0.1 + 0.01  # front face against the wall's surface
    assert p.x > 0.7


def test_robots_collide_rather_than_pass_through() -> None:
    world = World(1)
    world.add_robot("a", Pose(0.0, 0.0, 0.0)).set_wheels(0.2, 0.0)
    world.add_robot("b", Pose(1.0, 0.0, math.pi)).set_wheels(0.2, 0.0)
    run(world, 6.0)
    a, b = world.truth_pose("a"), world.truth_pose("b")
    assert a.x < b.x
    assert b.x - a.x > 0.18  # two 0.20 m bodies, nose to nose, barely overlapping


# --- dummies and grippers ---------------------------------------------------------------

def pull(mass_kg: float, n: int, seconds: float = 5.0) -> tuple[float, list[float]]:
    """``n`` robots side by side grip a dummy and reverse at full speed; returns its travel."""
    world = World(1)
    dummy = world.add_dummy(mass_kg, Pose(0.0, 0.0, 0.0))
    xs = {1: [0.0], 2: [-0.09, 0.09], 3: [-0.17, 0.0, 0.17]}[n]
    robots = []
    for i, x in enumerate(xs):
        r = world.add_robot(f"r{i}", Pose(x, -0.075 - 0.1 - 0.02, math.pi / 2))
        assert world.grip_target(r.rid) is dummy.body
        assert r.grip(dummy.body)
        robots.append(r)
    start = world.truth_dummy_pose()
    travels = [world.truth_pose(r.rid) for r in robots]
    for r in robots:
        r.set_wheels(-r.params.max_wheel_speed_mps, 0.0)
    run(world, seconds)
    moved = distance(start, world.truth_dummy_pose())
    return moved, [distance(p, world.truth_pose(r.rid)) for p, r in zip(travels, robots, strict=True)]


def test_one_robot_cannot_move_the_heavy_dummy_but_three_can() -> None:
    one, _ = pull(1.2, 1)
    three, _ = pull(1.2, 3)
    assert one < 0.05
    assert three > 0.8


def test_one_robot_pulls_the_light_dummy() -> None:
    moved, _ = pull(0.3, 1)
    assert moved > 0.8


def test_load_slows_the_pullers() -> None:
    light, _ = pull(0.3, 2)
    heavy, _ = pull(1.2, 2)
    assert 0.1 < heavy < 0.95 * light


def test_grip_needs_the_body_within_reach_in_front() -> None:
    world = World(1)
    dummy = world.add_dummy(0.3, Pose(0.0, 0.0, 0.0))
    far = world.add_robot("far", Pose(0.0, -0.6, math.pi / 2))
    back = world.add_robot("back", Pose(0.0, 0.3, math.pi / 2))  # dummy is behind it
    assert world.grip_target("far") is None and not far.grip(dummy.body)
    assert not back.grip(dummy.body)
    near = world.add_robot("near", Pose(0.5, 0.0, math.pi))
    near.set_wheels(0.1, 0.0)
    run(world, 2.0)  # drive up to the dummy's end
    assert near.grip(dummy.body)
    near.set_wheels(-0.2, 0.0)
    start = world.truth_dummy_pose()
    run(world, 2.0)
    assert world.truth_dummy_pose().x - start.x > 0.2
    near.release()
    stop = world.truth_dummy_pose()
    run(world, 1.0)
    assert distance(stop, world.truth_dummy_pose()) < 0.01


def test_drawables_show_walls_dummy_stripe_and_robots() -> None:
    world = World(0, layout="arena")
    world.add_dummy(0.8)
    world.add_robot("a")
    tags = [d.tag for d in world.drawables()]
    assert tags.count("stripe") == 1 and "dummy" in tags and "robot:a" in tags
    assert tags.count("wall") == len(world.true_walls())
    stripe = next(d for d in world.drawables() if d.tag == "stripe")
    assert min(stripe.color) > 200  # white


def test_step_rejects_bad_dt() -> None:
    with pytest.raises(ValueError):
        World(0, dt=0.0)
    with pytest.raises(ValueError):
        World(0).step(-1.0)


# --- repeatability --------------------------------------------------------------------

def _robot() -> Robot:
    devices = (
        Device("enc_left", DeviceClass.ENCODER, "optical", (2,), 10.0),
        Device("enc_right", DeviceClass.ENCODER, "optical", (3,), 10.0),
        Device("us", DeviceClass.ULTRASONIC, "URM V3.2", (7,), 20.0),
        Device("sonar_left", DeviceClass.SONAR, "MaxBotix LV-MaxSonar-EZ1", (14,), 3.0),
    )
    return Robot("R1", "uno", "virtual", 1.2, 2000.0, 2500.0, devices, Pose(0.5, 0.5, 0.5))


def _trial(seed: int) -> tuple[list[tuple[float, float, float]], list[object]]:
    world = World(seed, layout="building")
    hal = VirtualHal(world, _robot())
    hal.open()
    poses, readings = [], []
    for k in range(60):
        hal.write("wheels", (0.2, 0.6 * math.sin(k / 10)))
        world.step(0.1)
        p = world.truth_pose("R1")
        poses.append((p.x, p.y, p.theta))
        readings.append((hal.read("enc_left"), hal.read("us"), hal.read("sonar_left")))
    return poses, readings


def test_same_seed_repeats_exactly_and_other_seeds_differ() -> None:
    a_poses, a_read = _trial(7)
    b_poses, b_read = _trial(7)
    c_poses, c_read = _trial(8)
    assert a_poses == b_poses
    assert a_read == b_read
    assert a_poses == c_poses  # physics has no noise: same commands, same motion
    assert a_read != c_read  # sensors do
    assert np.ptp([p[0] for p in a_poses]) > 0.3  # it did drive
