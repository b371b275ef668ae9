"""VirtualHal: the seven HAL operations over a pymunk robot, faults, scan, threads."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from ubswarm_mesh.errors import DeviceFailed, HalError
from ubswarm_mesh.hal.base import BATTERY, WHEELS, Hal
from ubswarm_mesh.kb import load_fleet
from ubswarm_mesh.kb.model import Device, DeviceClass, Pose, Robot
from ubswarm_sim.world.hal import VirtualHal
from ubswarm_sim.world.world import World

DEVICES = (
    Device("wheel_left", DeviceClass.SERVO, "Parallax continuous-rotation servo", (5,), 150.0),
    Device("wheel_right", DeviceClass.SERVO, "Parallax continuous-rotation servo", (6,), 150.0),
    Device("enc_left", DeviceClass.ENCODER, "optical wheel encoder", (2,), 10.0),
    Device("enc_right", DeviceClass.ENCODER, "optical wheel encoder", (3,), 10.0),
    Device("front_us", DeviceClass.ULTRASONIC, "URM V3.2", (7, 8), 20.0),
    Device("sonar_left", DeviceClass.SONAR, "MaxBotix LV-MaxSonar-EZ1", (14,), 3.0),
    Device("sonar_right", DeviceClass.SONAR, "MaxBotix LV-MaxSonar-EZ1", (15,), 3.0),
    Device("front_ir", DeviceClass.INFRARED, "Sharp GP2Y0A21YK0F", (16,), 30.0),
    Device("cam", DeviceClass.CAMERA, "LinkSprite serial JPEG camera", (), 100.0),
    Device("arm", DeviceClass.ARM, "2-DoF arm", (9, 10), 400.0, dof=2),
    Device("gripper", DeviceClass.GRIPPER, "MG90S gripper", (11,), 250.0),
)


CENTRE = Pose(3.0, 3.0, 0.0)


def make_robot(rid: str = "R1", pose: Pose = CENTRE, slip: float = 1.0) -> Robot:
    return Robot(rid, "uno", "virtual", slip, 2000.0, 2500.0, DEVICES, pose)


@pytest.fixture
def world() -> World:
    return World(11, layout="arena")


@pytest.fixture
def hal(world: World) -> VirtualHal:
    h = VirtualHal(world, make_robot())
    h.open()
    yield h
    h.close()


def run(world: World, seconds: float, tick: float = 0.1) -> None:
    for _ in range(round(seconds / tick)):
        world.step(tick)


def test_is_a_hal_and_needs_open(world: World) -> None:
    h = VirtualHal(world, make_robot())
    assert isinstance(h, Hal) and h.backend == "virtual"
    with pytest.raises(HalError, match="open"):
        h.read("front_us")
    with h:
        assert h.is_open
        assert h.read(BATTERY) == pytest.approx(2000.0)
    assert not h.is_open


def test_one_hal_per_robot(world: World) -> None:
    VirtualHal(world, make_robot())
    with pytest.raises(ValueError, match="already"):
        VirtualHal(world, make_robot())


def test_write_wheels_and_read_encoders(world: World, hal: VirtualHal) -> None:
    attrs = hal.get_attributes(WHEELS)
    m_per_tick = 2 * math.pi * attrs["wheel_radius_m"] / attrs["ticks_per_rev"]
    hal.write(WHEELS, (0.2, 0.0))
    assert hal.read(WHEELS) == (0.2, 0.0)
    run(world, 5.0)
    left, right = hal.read("enc_left"), hal.read("enc_right")
    assert isinstance(left, int) and isinstance(right, int)
    moved = world.truth_pose("R1").x - 3.0
    assert moved == pytest.approx(1.0, rel=0.1)
    assert 0.5 * (left + right) * m_per_tick == pytest.approx(moved, rel=0.03)


def test_one_wheel_servo_written_alone_turns_the_robot(world: World, hal: VirtualHal) -> None:
    hal.write("wheel_right", 0.1)
    v, w = hal.read(WHEELS)
    assert v == pytest.approx(0.05) and w == pytest.approx(0.1 / hal.get_attributes(WHEELS)["wheel_base_m"])
    assert hal.read("wheel_right") == pytest.approx(0.1) and hal.read("wheel_left") == pytest.approx(0.0)
    run(world, 2.0)
    assert world.truth_pose("R1").theta > 0.5


def test_range_sensors_and_their_attributes(world: World, hal: VirtualHal) -> None:
    # robot at (3, 3) facing east: the east wall's surface is at x = 6
    attrs = hal.get_attributes("front_us")
    assert attrs["max_range_m"] == 5.0 and attrs["pins"] == (7, 8) and attrs["state"] == "ok"
    hal.set_attributes("front_us", zero_rate=0.0)
    reads = [hal.read("front_us") for _ in range(20)]
    expected = 6.0 - 3.0 - attrs["mount_x"]
    assert np.mean(reads) == pytest.approx(expected, abs=0.05)
    left = hal.read("sonar_left")
    assert 0.1 < left < 6.45
    assert hal.read("front_ir") == pytest.approx(hal.get_attributes("front_ir")["max_range_m"])
    # pan the ultrasonic to face north: the north wall is 3 m away from the centre too
    hal.set_attributes("front_us", mount_angle=math.pi / 2)
    north = np.mean([hal.read("front_us") for _ in range(20)])
    assert north == pytest.approx(3.0 - hal.get_attributes("front_us")["mount_y"], abs=0.05)


def test_bad_attribute_and_unknown_device_raise_hal_errors(hal: VirtualHal) -> None:
    with pytest.raises(HalError, match="settable"):
        hal.set_attributes("front_us", max_range_m=99)
    with pytest.raises(HalError, match="no device"):
        hal.read("laser")
    with pytest.raises(HalError, match="cannot be written"):
        hal.write("front_us", 1.0)
    with pytest.raises(HalError, match="two numbers"):
        hal.write(WHEELS, 0.2)
    with pytest.raises(HalError, match="finite"):
        hal.write(WHEELS, (math.inf, 0.0))
    with pytest.raises(HalError):
        hal.set_attributes(BATTERY, remaining_mah=9999)


def test_failures_raise_device_failed_and_restore(hal: VirtualHal) -> None:
    for dev in ("front_us", "sonar_left", "front_ir", "enc_left", "cam"):
        hal.fail(dev)
        with pytest.raises(DeviceFailed) as err:
            hal.read(dev)
        assert err.value.device == dev and err.value.op == "read"
        hal.restore(dev)
        hal.read(dev)


def test_covered_sensors(hal: VirtualHal) -> None:
    hal.cover("front_us")
    with pytest.raises(DeviceFailed, match="covered"):
        hal.read("front_us")
    bright = hal.read("cam")
    hal.cover("cam")
    dark = hal.read("cam")  # a covered camera still streams: dark and uniform
    assert dark.shape == bright.shape and dark.mean() < 10 < bright.mean()
    states = {d.name: d.state for d in hal.scan()}
    assert states["cam"] == "covered" and states["front_us"] == "covered"


def test_scan_lists_devices_with_pins_and_states(hal: VirtualHal) -> None:
    hal.fail("sonar_right")
    info = {d.name: d for d in hal.scan()}
    assert list(info) == [d.name for d in DEVICES]
    assert info["front_us"].pin == 7 and info["front_us"].kind is DeviceClass.ULTRASONIC
    assert info["cam"].pin == -1
    assert info["sonar_right"].state == "failed" and not info["sonar_right"].ok
    assert info["sonar_left"].ok


def test_failed_wheel_servo_stops_the_robot(world: World, hal: VirtualHal) -> None:
    hal.write(WHEELS, (0.2, 0.0))
    run(world, 1.0)
    hal.fail("wheel_left")
    with pytest.raises(DeviceFailed):
        hal.write(WHEELS, (0.2, 0.0))
    at = world.truth_pose("R1").x
    run(world, 2.0)
    assert world.truth_pose("R1").x == pytest.approx(at, abs=0.02)


def test_a_failed_encoder_stops_counting_its_wheel(world: World, hal: VirtualHal) -> None:
    hal.write(WHEELS, (0.2, 0.0))
    run(world, 1.0)
    hal.fail("enc_left")
    right0 = hal.read("enc_right")
    run(world, 2.0)
    assert hal.read("enc_right") > right0 + 50
    hal.restore("enc_left")
    assert hal.read("enc_left") < hal.read("enc_right") - 50  # it missed two seconds


def test_power_switch_and_battery(world: World, hal: VirtualHal) -> None:
    def drained(seconds: float) -> float:
        before = hal.read(BATTERY)
        run(world, seconds)
        return before - hal.read(BATTERY)

    all_on = drained(10.0)
    hal.set_attributes("power", cam=False, front_us=False, sonar_left=False, sonar_right=False, front_ir=False)
    with pytest.raises(HalError, match="powered off"):
        hal.read("cam")
    some_off = drained(10.0)
    assert 0 < some_off < all_on
    assert hal.get_attributes(BATTERY)["remaining_mah"] == hal.read(BATTERY)
    with pytest.raises(HalError, match="no device"):
        hal.set_attributes("power", nonsense=False)


def test_drain_drops_the_charge_never_raises_it_and_a_flat_battery_stops_the_wheels(world: World, hal: VirtualHal) -> None:
    full = hal.read(BATTERY)
    hal.drain(full / 2)
    assert hal.read(BATTERY) == pytest.approx(full / 2)
    hal.drain(full)  # never rises
    assert hal.read(BATTERY) == pytest.approx(full / 2)
    with pytest.raises(ValueError, match=">= 0 mAh"):
        hal.drain(-1.0)
    hal.drain(0.0)
    with pytest.raises(DeviceFailed, match="flat"):
        hal.write(WHEELS, (0.2, 0.0))


def test_gripper_and_arm(world: World) -> None:
    dummy = world.add_dummy(0.3, Pose(1.0, 1.0, math.pi / 2))
    # robot facing the dummy's long side from the east, front face 0.03 m away
    h = VirtualHal(world, make_robot(pose=Pose(1.0 + 0.075 + 0.1 + 0.03, 1.0, math.pi)))
    h.open()
    h.write("gripper", "close")
    assert h.read("gripper") is True
    assert h.get_attributes("gripper")["holding"]
    h.write(WHEELS, (-0.2, 0.0))
    run(world, 3.0)
    assert world.truth_dummy_pose().x > 1.3
    h.write("gripper", "open")
    assert h.read("gripper") is False
    assert dummy.body is not None
    h.write("arm", (0.5, -0.25))
    assert h.read("arm") == (0.5, -0.25)
    with pytest.raises(HalError, match="joint angle"):
        h.write("arm", (0.5,))
    with pytest.raises(HalError, match="close"):
        h.write("gripper", 0.3)


def test_gripper_closing_on_nothing_holds_nothing(hal: VirtualHal) -> None:
    hal.write("gripper", "close")
    assert hal.read("gripper") is False


def test_paper_fleet_builds_and_reads(world: World) -> None:
    fleet = load_fleet("deploy/fleets/paper.toml")
    for i, r in enumerate(fleet.robots):
        h = VirtualHal(world, r, pose=world.start_pose(i))
        h.open()
        for name in h.device_names:
            h.read(name)
        assert h.read(BATTERY) == r.battery_mah


def test_hals_are_safe_across_threads(world: World) -> None:
    hals = [VirtualHal(world, make_robot(f"R{i}", Pose(1.0 + i, 2.0, 0.5))) for i in range(3)]
    for h in hals:
        h.open()
        # drive before the threads start: whether a reader thread gets the GIL before
        # the world has run is up to the scheduler, and the robots must move either way
        h.write(WHEELS, (0.1, 0.2))
    errors: list[BaseException] = []
    done = threading.Event()

    def reader(h: VirtualHal) -> None:
        try:
            while not done.is_set():
                h.read("front_us")
                h.read("enc_left")
                h.write(WHEELS, (0.1, 0.2))
        except BaseException as exc:  # noqa: BLE001 - surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=reader, args=(h,)) for h in hals]
    for t in threads:
        t.start()
    try:
        run(world, 20.0)
    finally:
        done.set()
        for t in threads:
            t.join(timeout=30)
    assert not errors
    assert not any(t.is_alive() for t in threads)
    assert all(h.read("enc_left") > 0 for h in hals)
