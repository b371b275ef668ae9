"""End to end: the real firmware in simavr behind a real pty, driven through the real SerialHal."""

from __future__ import annotations

import os
import queue
import random
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from tests.firmware_tools import build_firmware_and_sim
from ubswarm_mesh.clock import WallClock
from ubswarm_mesh.errors import DeviceFailed, HalError, HalTimeoutError
from ubswarm_mesh.hal import make_hal
from ubswarm_mesh.kb.model import Device, DeviceClass, Mission, Robot, SubTask, WorkType
from ubswarm_mesh.mesh.behaviours import BehaviourContext, Odometry, RobotMemory, generic
from ubswarm_mesh.serial.hal import SerialHal
from ubswarm_mesh.serial.simboard import SimBoard
from ubswarm_mesh.wire.messages import RobotState

UID = "a1b2c3d4e5f60718"
US, SONAR, SERVO = 7, 15, 9  # D7, A1, D9

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def built() -> tuple[Path, Path]:
    return build_firmware_and_sim()


def robot(url: str) -> Robot:
    return Robot(
        id="U1", board="uno", url=url, slip=1.0, battery_mah=2000.0, capacity_mah=2500.0,
        devices=(
            Device("front_us", DeviceClass.ULTRASONIC, "PING)))", (US,), 30.0),
            Device("side_sonar", DeviceClass.SONAR, "MaxBotix LV-EZ", (SONAR,), 3.0),
            Device("pan", DeviceClass.SERVO, "SG90", (SERVO,), 100.0),
            Device("poll", DeviceClass.BUTTON, "poll button", (2,), 0.0),
        ),
    )


class Events:
    def __init__(self) -> None:
        self.q: queue.Queue[tuple[str, Any]] = queue.Queue()

    def __call__(self, what: str, detail: Any) -> None:
        self.q.put((what, detail))

    def wait(self, what: str, pred: Any = lambda d: True, timeout: float = 30.0) -> Any:
        while True:
            try:
                got, detail = self.q.get(timeout=timeout)
            except queue.Empty:
                raise AssertionError(f"no {what!r} event within {timeout} s") from None
            if got == what and pred(detail):
                return detail


@pytest.fixture()
def board(built: tuple[Path, Path], tmp_path: Path):
    elf, sim = built
    link = tmp_path / "uno0"
    b = SimBoard(elf=elf, sim=sim, link=link, uid=UID).start()
    b.attach(US, "ultrasonic", 1.0)
    b.attach(SERVO, "servo")
    yield b
    b.stop()


@pytest.fixture()
def hal(board: SimBoard):
    h = SerialHal(robot(board.link), WallClock(), timeout_s=5.0, reconnect_s=0.2)
    events = Events()
    h.subscribe(events)
    h.open()
    h.events = events  # type: ignore[attr-defined]
    yield h
    h.close()


def states(devices: Any) -> dict[str, str]:
    return {d.name: d.state for d in devices}


def test_handshake_returns_board_type_firmware_version_and_unique_id(hal: SerialHal) -> None:
    attrs = hal.get_attributes("board")
    assert attrs["board"] == "uno" and attrs["firmware"] == "0.1.0" and attrs["uid"] == UID
    assert attrs["connected"] is True


def test_entry_point_makes_a_serial_hal_for_a_serial_url(board: SimBoard) -> None:
    h = make_hal(robot(board.link), WallClock())
    assert isinstance(h, SerialHal)


def test_scan_reports_the_attached_devices_and_the_missing_ones(hal: SerialHal) -> None:
    assert states(hal.scan()) == {"front_us": "ok", "side_sonar": "absent", "pan": "ok", "poll": "ok"}


def test_scan_finds_a_device_the_fleet_file_does_not_list(hal: SerialHal, board: SimBoard) -> None:
    board.attach(5, "ultrasonic", 0.5)
    found = {d.name: (d.kind, d.pin, d.state) for d in hal.scan()}
    assert found["ultrasonic_D5"] == (DeviceClass.ULTRASONIC, 5, "ok")
    assert hal.read("ultrasonic_D5") == pytest.approx(0.5, abs=0.01)


def test_attach_sonar_press_scan_button_the_new_device_appears(hal: SerialHal, board: SimBoard) -> None:
    events: Events = hal.events  # type: ignore[attr-defined]
    board.attach(SONAR, "sonar", 1.5)
    board.click()
    inv = events.wait("scan", lambda devs: states(devs)["side_sonar"] == "ok")
    assert states(inv)["front_us"] == "ok"
    assert states(hal.scan())["side_sonar"] == "ok"
    # sonar: Vcc/512 per inch on a 10-bit ADC is about 1.3 cm per count
    assert hal.read("side_sonar") == pytest.approx(1.5, abs=0.02)


@pytest.mark.parametrize("metres", [0.3, 1.0, 2.5])
def test_ultrasonic_read_returns_the_distance_the_test_set(hal: SerialHal, board: SimBoard, metres: float) -> None:
    board.distance(US, metres)
    # the firmware reports whole millimetres; micros() ticks 4 us = 0.7 mm of range
    assert hal.read("front_us") == pytest.approx(metres, abs=0.005)


def test_servo_write_drives_the_pwm_the_simulator_reads_back(hal: SerialHal, board: SimBoard) -> None:
    hal.write("pan", 45)
    assert hal.read("pan") == 45
    # 0..180 degrees = 544..2400 us; a pulse every 20 ms
    def settled() -> tuple[int, int, int]:
        for _ in range(200):
            pulse, period, n = board.servo(SERVO)
            if abs(pulse - 1008) <= 8 and n > 3:
                return pulse, period, n
            threading.Event().wait(0.02)
        return board.servo(SERVO)
    pulse, period, _ = settled()
    assert pulse == pytest.approx(1008, abs=8) and period == pytest.approx(20000, abs=50)
    with pytest.raises(HalError, match="RANGE"):
        hal.write("pan", 200)


def test_a_sensor_that_stops_answering_is_a_failed_device_and_its_return_is_reported(
    hal: SerialHal, board: SimBoard
) -> None:
    events: Events = hal.events  # type: ignore[attr-defined]
    board.detach(US)
    with pytest.raises(DeviceFailed, match="no_echo"):
        hal.read("front_us")
    assert events.wait("device_error") == "front_us"
    assert states(hal.inventory)["front_us"] == "failed"
    board.attach(US, "ultrasonic", 0.7)
    assert hal.read("front_us") == pytest.approx(0.7, abs=0.005)
    events.wait("scan", lambda devs: states(devs)["front_us"] == "ok")


def test_random_bytes_on_the_line_are_rejected_and_the_link_recovers(hal: SerialHal, board: SimBoard) -> None:
    before = hal.get_attributes("board")["rx_errors"]
    rng = random.Random(9)
    for _ in range(4):
        hal.link.send_raw(bytes(rng.randrange(256) for _ in range(300)))
        assert hal.read("front_us") == pytest.approx(1.0, abs=0.005)
    after = hal.get_attributes("board")
    assert after["rx_errors"] > before
    assert after["connected"] is True


def test_killing_the_simulator_is_a_board_loss_and_a_restart_reconnects(
    hal: SerialHal, board: SimBoard, built: tuple[Path, Path]
) -> None:
    events: Events = hal.events  # type: ignore[attr-defined]
    board.kill()
    events.wait("board_lost")
    with pytest.raises(DeviceFailed, match="lost"):
        hal.read("front_us")
    assert set(states(hal.scan()).values()) == {"failed"}
    # a board comes back at the same path, with a different world: nothing stale survives
    elf, sim = built
    again = SimBoard(elf=elf, sim=sim, link=board.link, uid=UID).start()
    try:
        again.attach(US, "ultrasonic", 1.8)
        again.attach(SONAR, "sonar", 1.0)
        events.wait("board_back")
        assert states(hal.scan()) == {"front_us": "ok", "side_sonar": "ok", "pan": "absent", "poll": "ok"}
        assert hal.read("front_us") == pytest.approx(1.8, abs=0.005)
        assert hal.link.reconnects == 1
    finally:
        again.stop()


def test_a_request_the_board_loss_cuts_short_is_a_failed_device_never_a_line_error(
    hal: SerialHal, board: SimBoard
) -> None:
    events: Events = hal.events  # type: ignore[attr-defined]
    port = hal.link._port
    assert port is not None
    up_at_close: list[bool] = []
    close = port.close

    def spy_close() -> None:  # a request failing on the closed port must already find the board lost
        up_at_close.append(hal.link.is_up)
        close()

    port.close = spy_close  # type: ignore[method-assign]
    errors: list[BaseException] = []
    stop = threading.Event()

    def hammer() -> None:
        while not stop.is_set():
            try:
                hal.write("pan", 90.0)
                hal.read("front_us")
            except HalError as exc:
                errors.append(exc)

    workers = [threading.Thread(target=hammer) for _ in range(3)]
    for w in workers:
        w.start()
    try:
        board.kill()
        events.wait("board_lost")
    finally:
        stop.set()
        for w in workers:
            w.join(30)
    assert up_at_close == [False]
    assert errors and all(isinstance(e, DeviceFailed) for e in errors), [repr(e) for e in errors if
                                                                       not isinstance(e, DeviceFailed)]


def test_a_write_on_a_port_the_reader_is_closing_is_a_failed_device_not_a_type_error(
    hal: SerialHal, board: SimBoard
) -> None:
    # pyserial's close() drops the fd before is_open goes False: a write that looked the port up just
    # before hands select()/os.write() None.  That is the board lost, as the reader sees it too.
    events: Events = hal.events  # type: ignore[attr-defined]
    port = hal.link._port
    assert port is not None
    fd, port.fd = port.fd, None
    try:
        with pytest.raises(DeviceFailed):
            hal.write("pan", 90.0)
        events.wait("board_lost")
    finally:
        os.close(fd)
    events.wait("board_back")  # the board never went: the link reopens it
    assert hal.read("front_us") == pytest.approx(1.0, abs=0.005)


def test_the_generic_behaviour_on_a_board_that_went_reports_its_failed_device_and_raises_nothing(
    board: SimBoard
) -> None:
    for pin in (10, 11):
        board.attach(pin, "servo")
    r = robot(board.link)
    r = replace(r, devices=(*r.devices, Device("wheel_left", DeviceClass.SERVO, "FS90R", (10,), 100.0),
                            Device("wheel_right", DeviceClass.SERVO, "FS90R", (11,), 100.0)))
    hal = SerialHal(r, WallClock(), timeout_s=5.0, reconnect_s=0.2)
    events = Events()
    hal.subscribe(events)
    hal.open()
    try:
        st = SubTask("range", frozenset({WorkType.SENSING}), 60.0, requires=frozenset({DeviceClass.ULTRASONIC}))
        m = Mission("survey", "survey", (st,))
        ctx = BehaviourContext(hal.robot, hal, WallClock(), m, st, Odometry(hal.robot.pose, 360, 0.03, 0.15), None,
                               RobotMemory(lambda: None), ("U1",), 0.0)
        step = generic(ctx)
        assert step(0.0).state is RobotState.WORKING
        board.kill()
        events.wait("board_lost")
        out = step(0.1)  # the proxy then ends the job; the stop hook's wheel stop finds the board gone too
        assert out.failed == "front_us" and out.state is RobotState.FAILED
        ctx.stop()
    finally:
        hal.close()


def test_a_port_with_no_board_fails_the_handshake_with_a_clear_timeout() -> None:
    h = SerialHal(robot("loop://"), WallClock(), reset_s=0.5, retry_s=0.1, reconnect=False)
    with pytest.raises(HalTimeoutError, match="no handshake.*ubswarm flash"):
        h.open()
    assert not h.is_open


def test_a_bad_device_path_is_one_clear_hal_error(tmp_path: Path) -> None:
    h = SerialHal(robot(str(tmp_path / "nothing")), WallClock(), reconnect=False)
    with pytest.raises(HalError, match="cannot open board"):
        h.open()


def test_what_the_proxy_asks_of_every_hal_works_on_a_board_without_wheels_or_encoders(board: SimBoard) -> None:
    r = robot(board.link)
    r = Robot(id=r.id, board=r.board, url=r.url, slip=r.slip, battery_mah=r.battery_mah, capacity_mah=r.capacity_mah,
              devices=(*r.devices, Device("enc", DeviceClass.ENCODER, "optical encoder", (3,), 10.0)))
    h = SerialHal(r, WallClock(), timeout_s=5.0, poll_s=0.0)
    with h:
        assert h.get_attributes("wheels")["driven"] is False  # geometry for the odometry, no wheel servos
        h.write("wheels", (0.0, 0.0))  # standing still is nothing to do
        with pytest.raises(HalError, match="no left/right wheel servos"):
            h.write("wheels", (0.2, 0.0))
        h.set_attributes("power", front_us=True)  # recorded: the Uno cannot switch a sensor's supply
        assert h.get_attributes("power")["front_us"] is True
        with pytest.raises(HalError, match="no device 'radar'"):
            h.set_attributes("power", radar=True)
        assert states(h.scan())["enc"] == "absent"
        with pytest.raises(DeviceFailed, match="not served by the ubswarm firmware"):
            h.read("enc")  # a behaviour that reads it hands its sub-task over instead of erroring forever


def test_only_scans_the_host_did_not_ask_for_are_news_and_a_closed_subscription_hears_none(board: SimBoard) -> None:
    h = SerialHal(robot(board.link), WallClock(), timeout_s=5.0, poll_s=0.0)
    events = Events()
    sub = h.subscribe(events)
    with h:
        h.scan()
        board.attach(SONAR, "sonar", 1.0)
        board.click()
        assert states(events.wait("scan"))["side_sonar"] == "ok"  # the button's report, not the host's scan
        sub.close()
        sub.close()  # twice is harmless
        scans = h.get_attributes("board")["scans"]
        board.detach(SONAR)
        board.click()
        deadline = time.monotonic() + 30
        while h.get_attributes("board")["scans"] == scans:  # the report goes out before this reply
            assert time.monotonic() < deadline, "the button press never ran the polling routine"
            time.sleep(0.05)
        assert states(h.inventory)["side_sonar"] == "absent"  # the report was taken, not told
    assert events.q.empty()


def test_the_periodic_poll_tells_scans_nobody_asked_for(board: SimBoard) -> None:
    h = SerialHal(robot(board.link), WallClock(), timeout_s=5.0, poll_s=0.2)
    events = Events()
    h.subscribe(events)
    with h:
        board.attach(SONAR, "sonar", 1.0)  # no button press
        events.wait("scan", lambda devs: states(devs)["side_sonar"] == "ok")
    with pytest.raises(ValueError, match="poll_s"):
        SerialHal(robot(board.link), WallClock(), poll_s=-1.0)
