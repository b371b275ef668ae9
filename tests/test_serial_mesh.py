"""A serial board on the mesh: the real firmware in simavr -> pty -> SerialHal -> RobotProxy on a
real loopback Zenoh mesh, watched by a plain subscriber.

The fleet has three robots so that the coordinator has a quorum (a majority of the fleet's
ids) whatever happens to the board: S1 on the simulated Uno, V2 and V3 kinematic virtual
robots with the same ultrasonic ranger and less charge, so S1 wins the initial plan of a
sub-task the others can take over.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest

from tests.firmware_tools import build_firmware_and_sim
from tests.meshproc import Swarm
from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.hal.kinematic import KinematicHal
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.control import MissionControl
from ubswarm_mesh.mesh.net import open_loopback_mesh
from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy
from ubswarm_mesh.serial.hal import SerialHal
from ubswarm_mesh.serial.simboard import SimBoard
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import (
    Claim,
    ClaimState,
    Devices,
    Event,
    EventType,
    RobotState,
    Round,
    Status,
    Utility,
)

pytestmark = pytest.mark.timeout(240)

UID = "5e71a1b0a2d00001"
US, SONAR, SERVO = 7, 15, 9  # D7, A1, D9
SPEED = 10.0

FLEET = """
[fleet]
name = "serialmesh"

[[robot]]
id = "S1"
board = "uno"
url = "{url}"
battery_mah = 2400
capacity_mah = 2500

[[robot.device]]
name = "front_us"
kind = "ultrasonic"
model = "PING)))"
pins = ["D7"]
current_ma = 30

[[robot.device]]
name = "side_sonar"
kind = "sonar"
model = "MaxBotix LV-EZ"
pins = ["A1"]
current_ma = 3

[[robot.device]]
name = "pan"
kind = "servo"
model = "SG90"
pins = ["D9"]
current_ma = 100

[[robot.device]]
name = "poll"
kind = "button"
model = "poll push-button"
pins = ["D2"]
current_ma = 0
""" + "".join(f"""
[[robot]]
id = "{rid}"
board = "uno"
url = "virtual"
battery_mah = {mah}
capacity_mah = 2500

[[robot.device]]
name = "front_us"
kind = "ultrasonic"
model = "PING)))"
pins = ["D7"]
current_ma = 30
""" for rid, mah in (("V2", 2000), ("V3", 1800)))

# one long sub-task every robot may do: S1 (most charge) gets it in the initial plan
SURVEY = """
[mission]
id = "survey"
budget_s = 600

[mission.gains]
t_out = 2.0

[[subtask]]
id = "range"
work = ["sensing"]
duration_s = 500
requires = ["ultrasonic"]
"""

# a sub-task that needs a sonar, which nobody has until one is plugged into S1's board
LISTEN = """
[mission]
id = "listen"
budget_s = 600

[mission.gains]
t_out = 2.0

[[subtask]]
id = "listen"
work = ["sensing"]
duration_s = 500
requires = ["sonar"]
"""


# S1 holds "b" while it waits for "a", which only V2 may do: no job of S1 reads the board
RELAY = """
[mission]
id = "relay"
budget_s = 600

[mission.gains]
t_out = 2.0

[[subtask]]
id = "a"
work = ["sensing"]
duration_s = 500
requires = ["ultrasonic"]
allowed = ["V2"]

[[subtask]]
id = "b"
work = ["sensing"]
duration_s = 100
requires = ["ultrasonic"]
after = ["a"]
"""


@pytest.fixture(scope="module")
def built() -> tuple[Path, Path]:
    return build_firmware_and_sim()


class Seen:
    """Every message under the swarm's prefix, decoded, in arrival order."""

    def __init__(self, session: Any, keys: Keys) -> None:
        self.items: list[tuple[str, Any]] = []
        self._cv = threading.Condition()
        self.sub = session.subscribe(keys.all, self._rx)

    def _rx(self, key: str, payload: bytes) -> None:
        body = codec.decode(payload).body
        with self._cv:
            self.items.append((key, body))
            self._cv.notify_all()

    def mark(self) -> int:
        with self._cv:
            return len(self.items)

    def wait(self, pred: Callable[[Any], bool], what: str, *, since: int = 0, timeout: float = 60.0) -> Any:
        """The first body since ``since`` for which ``pred`` holds (it may already have arrived)."""
        deadline = time.monotonic() + timeout
        i = since
        with self._cv:
            while True:
                while i < len(self.items):
                    body = self.items[i][1]
                    i += 1
                    try:
                        if pred(body):
                            return body
                    except (AttributeError, KeyError, TypeError):
                        pass
                left = deadline - time.monotonic()
                if left <= 0:
                    tail = [type(b).__name__ for _, b in self.items[-30:]]
                    raise AssertionError(f"never saw {what} within {timeout} s (last: {tail})")
                self._cv.wait(left)

    def count(self, pred: Callable[[Any], bool], since: int = 0) -> int:
        with self._cv:
            return sum(1 for _, b in self.items[since:] if pred(b))


def devices_of(rid: str, want: dict[str, str]) -> Callable[[Any], bool]:
    def pred(b: Any) -> bool:
        if not (isinstance(b, Devices) and b.robot == rid):
            return False
        got = {d.name: d.state.value for d in b.devices}
        return all(got.get(n) == s for n, s in want.items())
    return pred


def fitness_of(b: Any, rid: str, mid: str, sid: str) -> float | None:
    if not (isinstance(b, Utility) and b.robot == rid):
        return None
    return next((v.fitness for v in b.values if (v.mission, v.subtask) == (mid, sid)), None)


def event_of(rid: str, kind: EventType, **fields: str) -> Callable[[Any], bool]:
    return lambda b: isinstance(b, Event) and b.robot == rid and b.event == kind and all(
        getattr(b, k) == v for k, v in fields.items())


def claim_of(mid: str, sid: str, holders: tuple[str, ...] | None = None) -> Callable[[Any], bool]:
    return lambda b: (isinstance(b, Claim) and (b.mission, b.subtask) == (mid, sid) and b.state == ClaimState.HELD
                      and (holders is None or b.holders == holders))


def sensor_round(mid: str, caller: str) -> Callable[[Any], bool]:
    return lambda b: isinstance(b, Round) and b.mission == mid and b.reason == "sensor_failed" and b.caller == caller


def write_fleet(tmp: Path, url: str) -> Path:
    path = tmp / "fleet.toml"
    path.write_text(FLEET.format(url=url))
    return path


def write_mission(tmp: Path, text: str, name: str) -> Path:
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


class Boards:
    """Simulated Unos at one stable path (``--link``): the first, and any restarted later."""

    def __init__(self, built: tuple[Path, Path], link: Path) -> None:
        self.elf, self.sim = built
        self.link = link
        self.all: list[SimBoard] = []

    def start(self, *devices: tuple[int, str, float | None]) -> SimBoard:
        b = SimBoard(elf=self.elf, sim=self.sim, link=self.link, uid=UID).start()
        self.all.append(b)
        for pin, kind, metres in devices:
            b.attach(pin, kind, metres)
        return b

    def stop(self) -> None:
        for b in self.all:
            b.stop()


class Mesh:
    """S1 over the simulated board, V2 and V3 kinematic, each with its own session; a tool session."""

    def __init__(self, tmp: Path, board_url: str, *, poll_s: float) -> None:
        self.tmp = tmp
        self.fleet = load_fleet(write_fleet(tmp, board_url))
        self.clock = ScaledClock(SPEED, epoch=0.0)
        self.keys = Keys("serial")
        self.mesh = open_loopback_mesh(4)
        self.seen = Seen(self.mesh[3], self.keys)
        self.ctl = MissionControl(self.mesh[3], self.keys, self.clock)
        self.proxies: dict[str, RobotProxy] = {}
        opts = ProxyOptions(swarm="serial", status_hz=5)
        for i, r in enumerate(self.fleet.robots):
            hal = (SerialHal(r, self.clock, timeout_s=5.0, reconnect_s=0.2, poll_s=poll_s) if r.id == "S1"
                   else KinematicHal(r, self.clock, seed=i))
            p = RobotProxy(r, self.mesh[i], hal, self.clock, opts, fleet=self.fleet)
            p.start()
            self.proxies[r.id] = p
        assert self.ctl.wait_for_peers(30, n=3)

    @property
    def s1_hal(self) -> SerialHal:
        hal = self.proxies["S1"].hal
        assert isinstance(hal, SerialHal)
        return hal

    def start(self, text: str, name: str) -> None:
        self.ctl.start(load_mission(write_mission(self.tmp, text, name)))

    def wait_working(self, rid: str, mid: str, sid: str, timeout: float = 60.0) -> None:
        p = self.proxies[rid]
        deadline = time.monotonic() + timeout
        while not ((mid, sid) in p._jobs and p.state == RobotState.WORKING):
            assert time.monotonic() < deadline, f"{rid} never worked on {mid}/{sid}: claims {p.claims.all()}"
            time.sleep(0.02)

    def close(self) -> None:
        for p in self.proxies.values():
            p.stop()
        for p in self.proxies.values():
            p.hal.close()
        self.seen.sub.close()
        self.mesh.close()


@pytest.fixture()
def boards(built: tuple[Path, Path], tmp_path: Path) -> Iterator[Boards]:
    b = Boards(built, tmp_path / "uno0")
    yield b
    b.stop()


@pytest.fixture()
def swarm(boards: Boards, tmp_path: Path) -> Iterator[Callable[..., Mesh]]:
    made: list[Mesh] = []

    def make(*, poll_s: float = 1.0) -> Mesh:
        m = Mesh(tmp_path, str(boards.link), poll_s=poll_s)
        made.append(m)
        return m

    yield make
    for m in made:
        m.close()


def test_a_plain_subscriber_sees_the_boards_scan_inventory_and_status_keeps_its_health(
    boards: Boards, swarm: Callable[..., Mesh]
) -> None:
    boards.start((US, "ultrasonic", 1.0), (SERVO, "servo", None))
    m = swarm()
    raw: list[dict[str, Any]] = []
    got = threading.Event()

    def on_devices(key: str, payload: bytes) -> None:
        raw.append(msgpack.unpackb(payload))  # what any tool gets, no ubswarm code involved
        got.set()

    sub = m.mesh[3].subscribe(m.keys.devices("S1"), on_devices)
    try:
        assert got.wait(30), "no devices message from S1 (the periodic poll republishes them)"
        body = raw[-1]["body"]
        states = {d["name"]: (d["pin"], d["kind"], d["state"]) for d in body["devices"]}
        assert states == {"front_us": (7, "ultrasonic", "ok"), "side_sonar": (15, "sonar", "absent"),
                          "pan": (9, "servo", "ok"), "poll": (2, "button", "ok")}
    finally:
        sub.close()
    status = m.seen.wait(lambda b: isinstance(b, Status) and b.robot == "S1", "a status from S1")
    assert dict((n, s.value) for n, s in status.devices) == {
        "front_us": "ok", "side_sonar": "absent", "pan": "ok", "poll": "ok"}


def test_attach_a_sonar_press_the_scan_button_and_the_new_device_appears_on_the_mesh(
    boards: Boards, swarm: Callable[..., Mesh]
) -> None:
    board = boards.start((US, "ultrasonic", 1.0), (SERVO, "servo", None))
    m = swarm(poll_s=0.0)  # no periodic poll: only the button can find the sonar
    m.seen.wait(devices_of("S1", {"side_sonar": "absent"}), "S1's first inventory")
    m.start(LISTEN, "listen")
    # nobody has a sonar: S1 publishes a zero fitness for it and the sub-task finds no holder
    m.seen.wait(lambda b: fitness_of(b, "S1", "listen", "listen") == 0.0, "S1's zero fitness for listen")
    mark = m.seen.mark()
    board.attach(SONAR, "sonar", 1.5)
    board.attach(5, "ultrasonic", 0.5)  # one the fleet file does not list
    board.click()
    found = m.seen.wait(devices_of("S1", {"side_sonar": "ok", "ultrasonic_D5": "ok"}), "the sonar on the mesh",
                        since=mark)
    extra = next(d for d in found.devices if d.name == "ultrasonic_D5")
    assert (extra.pin, extra.kind, extra.model) == (5, "ultrasonic", "found by scan")
    # the devices changed S1's utilities: republished, and S1 now takes the sub-task
    m.seen.wait(lambda b: (fitness_of(b, "S1", "listen", "listen") or 0.0) > 0.0, "S1's new fitness", since=mark)
    m.seen.wait(claim_of("listen", "listen", ("S1",)), "S1 to hold listen", since=mark)
    m.seen.wait(lambda b: isinstance(b, Status) and b.robot == "S1" and ("side_sonar", "ok") in
                [(n, s.value) for n, s in b.devices], "the sonar healthy in S1's status", since=mark)


def test_a_periodic_poll_republishes_the_devices_and_finds_what_was_plugged_in(
    boards: Boards, swarm: Callable[..., Mesh]
) -> None:
    board = boards.start((US, "ultrasonic", 1.0))
    m = swarm(poll_s=0.5)
    mark = m.seen.mark()
    is_s1 = devices_of("S1", {})
    deadline = time.monotonic() + 60
    while m.seen.count(is_s1, since=mark) < 3:  # nothing happens on the board, yet it is scanned
        assert time.monotonic() < deadline, "fewer than 3 devices messages from S1's periodic poll in 60 s"
        time.sleep(0.05)
    mark = m.seen.mark()
    board.attach(SONAR, "sonar", 1.0)  # no button press
    m.seen.wait(devices_of("S1", {"side_sonar": "ok"}), "the poll to find the sonar", since=mark)


def test_a_sensor_lost_mid_mission_is_an_event_and_its_subtask_is_re_auctioned_then_it_comes_back(
    boards: Boards, swarm: Callable[..., Mesh]
) -> None:
    board = boards.start((US, "ultrasonic", 1.0))
    m = swarm(poll_s=0.0)  # no poll: the failure is found by the job's own read, so the board reports it
    m.start(SURVEY, "survey")
    m.seen.wait(claim_of("survey", "range", ("S1",)), "S1 to win range in the initial plan")
    m.wait_working("S1", "survey", "range")
    mark = m.seen.mark()
    board.detach(US)
    rnd = m.seen.wait(sensor_round("survey", "S1"), "S1's call for bids on range", since=mark)
    assert rnd.winner in ("V2", "V3"), rnd
    assert not any(b.available for b in rnd.bids if b.robot == "S1"), rnd
    m.seen.wait(claim_of("survey", "range", (rnd.winner,)), "the new holder's claim", since=mark)
    # two events: the board's own report of the device, and the job that was using it
    m.seen.wait(event_of("S1", EventType.SENSOR_FAILED, detail="front_us", mission=""), "the board's report",
                since=mark)
    m.seen.wait(event_of("S1", EventType.SENSOR_FAILED, detail="front_us", mission="survey", subtask="range"),
                "the job's sensor_failed event", since=mark)
    m.seen.wait(devices_of("S1", {"front_us": "failed"}), "front_us failed on the mesh", since=mark)
    m.seen.wait(lambda b: isinstance(b, Status) and b.robot == "S1" and ("front_us", "failed") in
                [(n, s.value) for n, s in b.devices], "front_us failed in S1's status", since=mark)
    m.seen.wait(lambda b: fitness_of(b, "S1", "survey", "range") == 0.0, "S1's fitness for range gone", since=mark)
    # plugged back and the poll button pressed: the board's scan report brings it back
    mark = m.seen.mark()
    board.attach(US, "ultrasonic", 0.8)
    board.click()
    m.seen.wait(devices_of("S1", {"front_us": "ok"}), "front_us back on the mesh", since=mark)
    m.seen.wait(lambda b: (fitness_of(b, "S1", "survey", "range") or 0.0) > 0.0, "S1's fitness back", since=mark)
    claim = m.proxies["S1"].claims.get("survey", "range")
    assert claim is not None and claim.holders == (rnd.winner,)  # it does not take its work back


def test_stopping_the_simulator_mid_mission_re_auctions_its_subtask_and_a_restart_reconnects(
    boards: Boards, swarm: Callable[..., Mesh]
) -> None:
    board = boards.start((US, "ultrasonic", 1.0))
    m = swarm()
    m.start(SURVEY, "survey")
    m.seen.wait(claim_of("survey", "range", ("S1",)), "S1 to win range in the initial plan")
    m.wait_working("S1", "survey", "range")
    mark = m.seen.mark()
    board.kill()  # to its host, an unplugged board
    m.seen.wait(event_of("S1", EventType.BOARD_LOST), "S1's board_lost event", since=mark)
    rnd = m.seen.wait(sensor_round("survey", "S1"), "S1's call for bids on range", since=mark)
    assert rnd.winner in ("V2", "V3"), rnd
    m.seen.wait(claim_of("survey", "range", (rnd.winner,)), "the new holder's claim", since=mark)
    m.seen.wait(devices_of("S1", {"front_us": "failed", "side_sonar": "failed", "pan": "failed"}),
                "every device of S1 failed on the mesh", since=mark)
    m.seen.wait(lambda b: fitness_of(b, "S1", "survey", "range") == 0.0, "S1's fitness gone", since=mark)
    m.wait_working(rnd.winner, "survey", "range")
    # the board comes back at the same path, with its sonar plugged in this time
    mark = m.seen.mark()
    boards.start((US, "ultrasonic", 1.2), (SONAR, "sonar", 1.0))
    back = m.seen.wait(event_of("S1", EventType.BOARD_BACK), "S1's board_back event", since=mark)
    assert back.detail == f"uno firmware 0.1.0 id {UID}"
    m.seen.wait(devices_of("S1", {"front_us": "ok", "side_sonar": "ok", "pan": "absent"}),
                "S1's devices as the new board has them", since=mark)
    m.seen.wait(lambda b: (fitness_of(b, "S1", "survey", "range") or 0.0) > 0.0, "S1's fitness back", since=mark)
    assert m.s1_hal.link.reconnects == 1
    assert m.s1_hal.read("front_us") == pytest.approx(1.2, abs=0.005)
    claim = m.proxies["S1"].claims.get("survey", "range")
    assert claim is not None and claim.holders == (rnd.winner,)
    # a read on the line when the board died is a failed device, not an error of the proxy
    assert m.seen.count(event_of("S1", EventType.ERROR)) == 0, [b for _, b in m.seen.items if isinstance(b, Event)]


def test_a_held_subtask_waiting_its_turn_is_handed_over_when_the_board_goes(
    boards: Boards, swarm: Callable[..., Mesh]
) -> None:
    board = boards.start((US, "ultrasonic", 1.0))
    m = swarm()
    m.start(RELAY, "relay")
    m.seen.wait(claim_of("relay", "a", ("V2",)), "V2 to hold a")
    m.seen.wait(claim_of("relay", "b", ("S1",)), "S1 to hold b")
    m.wait_working("V2", "relay", "a")
    assert not m.proxies["S1"]._jobs  # b waits for a: S1 does not touch its board for it
    mark = m.seen.mark()
    board.kill()
    m.seen.wait(event_of("S1", EventType.BOARD_LOST), "S1's board_lost event", since=mark)
    # the view lost the ultrasonic b requires: the coordinator hands b over
    rnd = m.seen.wait(lambda b: sensor_round("relay", "S1")(b) and b.subtask == "b", "S1's call for bids on b",
                      since=mark)
    assert rnd.winner in ("V2", "V3"), rnd
    m.seen.wait(claim_of("relay", "b", (rnd.winner,)), "the new holder of b", since=mark)
    assert m.seen.count(event_of("S1", EventType.SENSOR_FAILED, mission="relay"), since=mark) == 0  # no job failed


def test_a_fleet_entry_with_the_boards_pty_joins_a_mission_through_ubswarm_peer_and_unplugging_re_auctions(
    boards: Boards, tmp_path: Path
) -> None:
    board = boards.start((US, "ultrasonic", 1.0))
    fleet = write_fleet(tmp_path, str(boards.link))
    sw = Swarm(tmp_path, ["S1", "V2", "V3"], speed=SPEED, fleet=fleet, swarm="serialcli")
    try:
        sw.start_robot("S1")  # returns once it printed "peer S1 up"
        assert "peer S1 up (uno, serial)" in sw.procs["S1"].log.read_text()
        sw.start_robot("V2")
        sw.start_robot("V3")
        sw.wait_robots({"S1", "V2", "V3"})
        ctl = sw.tool()
        seen = Seen(ctl.session, sw.keys)
        ctl.start(load_mission(write_mission(tmp_path, SURVEY, "survey")))
        seen.wait(claim_of("survey", "range", ("S1",)), "S1 to win range in the initial plan")
        seen.wait(lambda b: isinstance(b, Status) and b.robot == "S1" and b.state == RobotState.WORKING,
                  "S1 working on range")
        mark = seen.mark()
        board.kill()
        seen.wait(event_of("S1", EventType.BOARD_LOST), "S1's board_lost event", since=mark)
        rnd = seen.wait(sensor_round("survey", "S1"), "S1's call for bids on range", since=mark)
        assert rnd.winner in ("V2", "V3"), rnd
        seen.wait(claim_of("survey", "range", (rnd.winner,)), "the new holder's claim", since=mark)
        seen.wait(lambda b: isinstance(b, Status) and b.robot == rnd.winner and b.state == RobotState.WORKING,
                  "the new holder working", since=mark)
        mark = seen.mark()
        boards.start((US, "ultrasonic", 1.0))
        seen.wait(event_of("S1", EventType.BOARD_BACK), "S1's board_back event", since=mark)
        seen.wait(devices_of("S1", {"front_us": "ok"}), "S1's devices back", since=mark)
        assert ctl.stop("survey")
        seen.sub.close()
    finally:
        sw.close()
