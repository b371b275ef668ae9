"""A puller dragged sideways while it holds the dummy: its encoders count nothing of it, its side
rangers see it against the plan (``RescueLink.read_ticks``, ``PlanLocaliser.skid``).

The drag is real physics: the floor tilts across the pull's line for two seconds (pymunk's
gravity on every body, the tyres' grip the only hold), while R1 of the paper's fleet backs the
300 g dummy west, as the end puller does."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ubswarm_mesh.clock import ManualClock
from ubswarm_mesh.hal.base import WHEELS
from ubswarm_mesh.kb.loader import load_fleet, load_mission
from ubswarm_mesh.kb.model import DeviceClass, Pose
from ubswarm_mesh.mesh.behaviours import BehaviourContext, Odometry, RobotMemory
from ubswarm_sim.experiments.rescue.team import gripper_name, store_link
from ubswarm_sim.world.hal import VirtualHal
from ubswarm_sim.world.robot import RobotParams
from ubswarm_sim.world.world import World

TILT = 5.0  # m/s^2 across the line, above what the tyres hold while they drive: the robot slides


def dragged(side_rangers: bool) -> tuple[float, float, float]:
    """(true y, estimated y, dead-reckoned y) of R1 at the end: it grips the dummy at its west end,
    backs west at 0.12 m/s for 20 s, and is dragged south between 4 and 6 s."""
    r1 = load_fleet("deploy/fleets/paper.toml").robot("R1")
    if not side_rangers:
        r1 = replace(r1, devices=tuple(d for d in r1.devices if d.name not in ("us_left", "us_right")))
    mission = load_mission("sim/scenarios/rescue.toml")
    r1 = replace(r1, pose=Pose(4.0 - 0.02 - RobotParams().length_m / 2, 4.0, 0.0))  # jaws at the body's end
    world = World(3, layout="arena")
    world.add_dummy(0.3)
    hal = VirtualHal(world, r1)
    hal.open()
    try:
        hal.write("gripper", "close")
        assert hal.read("gripper") is True
        clock = ManualClock(0.0)
        ctx = BehaviourContext(r1, hal, clock, mission, mission.subtask("pull"), Odometry(r1.pose, 64, 0.033, 0.14),
                               None, RobotMemory(lambda: np.random.default_rng(1)), ("R1",), 0.0)
        link = store_link(ctx)
        hal.write(WHEELS, (-0.12, 0.0))
        for k in range(200):
            world.space.gravity = (0.0, -TILT) if 40 <= k < 60 else (0.0, 0.0)
            world.step(0.1)
            clock.advance(0.1)
            link.read_ticks(ctx)
        assert hal.read("gripper") is True  # it held on throughout
        return world.truth_pose("R1").y, link.odo.y, link.dead.y
    finally:
        hal.close()


def test_a_puller_dragged_sideways_while_it_holds_the_dummy_is_re_localised_by_its_side_rangers() -> None:
    truth, est, dead = dragged(side_rangers=True)
    assert 4.0 - truth > 0.3, f"the drag should move it ({truth:.2f})"
    assert abs(dead - truth) > 0.3  # the encoders saw none of it
    assert abs(est - truth) < 0.1, f"estimate {est:.2f} against {truth:.2f}"


def test_without_side_rangers_the_same_drag_is_not_seen() -> None:
    truth, est, _ = dragged(side_rangers=False)
    assert 4.0 - truth > 0.3 and abs(est - truth) > 0.3, (truth, est)


def test_the_side_rangers_are_read_only_while_the_robot_holds_the_dummy() -> None:
    """A side ranger powered off fails when read (the link then drops it from its filter): it stays
    in the filter while R1 drives about without the dummy, and goes at the first read once R1 holds it."""
    r1 = load_fleet("deploy/fleets/paper.toml").robot("R1")
    mission = load_mission("sim/scenarios/rescue.toml")
    r1 = replace(r1, pose=Pose(4.0 - 0.02 - RobotParams().length_m / 2 - 0.5, 4.0, 0.0))  # 0.5 m short of the body
    world = World(3, layout="arena")
    world.add_dummy(0.3)
    hal = VirtualHal(world, r1)
    hal.open()
    try:
        hal.set_attributes("us_left", powered=False)
        clock = ManualClock(0.0)
        ctx = BehaviourContext(r1, hal, clock, mission, mission.subtask("grip"), Odometry(r1.pose, 64, 0.033, 0.14),
                               None, RobotMemory(lambda: np.random.default_rng(1)), ("R1",), 0.0)
        link = store_link(ctx)

        def drive(wheels: tuple[float, float], seconds: float) -> None:
            hal.write(WHEELS, wheels)
            for _ in range(round(seconds / 0.1)):
                world.step(0.1)
                clock.advance(0.1)
                link.read_ticks(ctx)

        drive((0.1, 0.0), 4.0)  # up to the body, turning no wheel sideways: many readings due
        assert link.odo.corrections + link.odo.off_plan > 0 and "us_left" in link.odo.sensors  # read the front one
        drive((0.03, 0.0), 6.0)  # creep on to the body
        hal.write("gripper", "close")
        assert hal.read("gripper") is True
        drive((-0.1, 0.0), 3.0)
        assert "us_left" not in link.odo.sensors and "us_right" in link.odo.sensors
    finally:
        hal.close()


@pytest.mark.parametrize("rid", ["R1", "R2", "R5"])
def test_a_robot_whose_arm_is_listed_before_its_gripper_grips_with_the_gripper(rid: str) -> None:
    robot = load_fleet("deploy/fleets/paper.toml").robot(rid)
    kinds = [d.kind for d in robot.devices]
    assert kinds.index(DeviceClass.ARM) < kinds.index(DeviceClass.GRIPPER)  # the order that hid it
    assert gripper_name(robot) == "gripper"
