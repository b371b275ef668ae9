"""The remote HAL (Request-Reply on robot/<rid>/hal/<device>) over real loopback Zenoh.

* kinematic robots in a real ``ubswarm peer`` process running a mission, driven by the real
  ``ubswarm hal`` command: a read of a working robot's sensor, a refused write to a device
  its sub-task uses, ``lock ... -- COMMAND``, and a lock whose holder is killed with kill -9;
* an in-process kinematic proxy: late replies dropped and counted on both sides, bad
  requests dropped without harm;
* the pymunk robots of the lockstep simulator, and a serial board (the real firmware in
  simavr), behind the same requests.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest

from tests.meshproc import PAPER, ROOT, Proc
from tests.test_serial_mesh import SERVO, SURVEY, US, Boards, Mesh, boards, built, swarm  # noqa: F401
from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.errors import (
    DeviceBusy,
    DeviceFailed,
    HalTimeoutError,
    InvalidHalRequest,
    NoSuchDevice,
)
from ubswarm_mesh.hal.kinematic import KinematicHal
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.control import MissionControl
from ubswarm_mesh.mesh.halclient import RemoteHal
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint, open_loopback_mesh
from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy
from ubswarm_mesh.mesh.session import MeshConfig, open_session
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.guard import DropReason
from ubswarm_mesh.wire.messages import HalCode, HalOp, HalReply, HalRequest, Kind, Status

pytestmark = pytest.mark.timeout(180)

# R1 works on "watch" (its ultrasonic) for far longer than the tests take
WATCH = f"""
[mission]
id = "halwatch"
task = "remote hal"
budget_s = 100000
fleet = "{PAPER}"

[mission.gains]
t_out = 2.0

[[subtask]]
id = "watch"
work = ["sensing"]
duration_s = 100000
requires = ["ultrasonic"]
allowed = ["R1"]
"""


class Peers:
    """R1, R2, R3 (kinematic) in one real `ubswarm peer` process, a mission on R1, a tool session."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.swarm = f"hal{os.getpid()}"
        self.keys = Keys(self.swarm)
        self.port = free_port()
        self.endpoint = loopback_endpoint(self.port)
        self.peer = Proc("peer", ["peer", "--fleet", str(PAPER), "--robot", "R1", "--robot", "R2", "--robot", "R3",
                                  "--swarm", self.swarm, "--listen", self.endpoint, "--lease", "1",
                                  "--status-hz", "4"], tmp / "peer.log")
        self.peer.expect("proxies on swarm")
        self.session = open_session(MeshConfig(listen=(loopback_endpoint(free_port()),), connect=(self.endpoint,),
                                               lease_s=1.0))
        self.ctl = MissionControl(self.session, self.keys, ScaledClock(1.0, epoch=0.0))
        assert self.ctl.wait_for_peers(30, n=3)
        mission = tmp / "watch.toml"
        mission.write_text(WATCH)
        self.ctl.start(load_mission(mission))
        deadline = time.monotonic() + 60
        while not any(h.subtask == "watch" for h in getattr(self.ctl.statuses(1.0).get("R1"), "held", ())):
            assert time.monotonic() < deadline, "R1 never held halwatch/watch"
            time.sleep(0.1)

    def hal_cmd(self, *argv: str, env: dict[str, str] | None = None, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "ubswarm_mesh.cli.main", "hal", "--connect", self.endpoint,
             "--swarm", self.swarm, *argv],
            capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env,
        )

    def close(self) -> None:
        self.peer.stop()
        self.session.close()


@pytest.fixture(scope="module")
def peers(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Peers]:
    p = Peers(tmp_path_factory.mktemp("remote_hal"))
    yield p
    p.close()


def test_ubswarm_hal_reads_a_sensor_of_a_robot_working_on_a_running_mission(peers: Peers) -> None:
    done = peers.hal_cmd("R1", "read", "front_us", "--json")
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["robot"] == "R1" and out["device"] == "front_us" and out["op"] == "read"
    assert 0.0 < out["value"] <= 4.0  # metres; the kinematic ultrasonic reads up to 4 m
    status = peers.ctl.statuses(2.0)["R1"]
    assert [(h.mission, h.subtask) for h in status.held] == [("halwatch", "watch")]  # still working


def test_a_write_to_a_device_the_subtask_uses_is_refused_with_a_clear_error_unless_the_caller_holds_its_lock(
    peers: Peers,
) -> None:
    refused = peers.hal_cmd("R1", "write", "wheels", "0.1,0.0")
    assert refused.returncode == 1
    assert "wheels is in use by sub-task halwatch/watch" in refused.stderr
    assert "lock" in refused.stderr  # says how to get past it
    # the same write from a command run under `ubswarm hal ... lock -- COMMAND` is the holder's
    inner = [sys.executable, "-m", "ubswarm_mesh.cli.main", "hal", "R1", "write", "wheels", "0.0,0.0",
             "--connect", peers.endpoint, "--swarm", peers.swarm]
    held = peers.hal_cmd("R1", "lock", "wheels", "--lease", "5", "--", *inner)
    assert held.returncode == 0, held.stderr
    assert "R1 wheels: write done" in held.stdout
    # and from a script: the lock holder writes, another client is refused naming the holder
    with RemoteHal(peers.session, peers.keys) as a, RemoteHal(peers.session, peers.keys) as b:
        with a.locked("R1", "wheels", lease_s=5.0):
            a.write("R1", "wheels", (0.0, 0.0))
            with pytest.raises(DeviceBusy, match=f"locked by {a.client}") as err:
                b.write("R1", "wheels", (0.2, 0.0))
            assert err.value.holder == a.client
        b.write("R2", "gripper", "close")  # a device no sub-task uses: anyone may write it


def test_bad_robot_device_or_value_exits_2_with_a_message_naming_it(peers: Peers) -> None:
    no_dev = peers.hal_cmd("R2", "read", "sonar9")
    assert no_dev.returncode == 2 and "R2 has no device 'sonar9'" in no_dev.stderr
    bad = peers.hal_cmd("R2", "set", "arm", "speed")
    assert bad.returncode == 2 and "write name=value" in bad.stderr
    no_robot = peers.hal_cmd("R9", "read", "front_us", "--wait", "1")
    assert no_robot.returncode == 2 and "no robot 'R9'" in no_robot.stderr and "R1" in no_robot.stderr
    with RemoteHal(peers.session, peers.keys) as hal, pytest.raises(InvalidHalRequest, match="lease"):
        hal.lock("R2", "arm", 1e9)


def test_a_lock_held_by_a_process_killed_with_kill_9_is_released_when_its_session_goes(peers: Peers) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-m", "ubswarm_mesh.cli.main", "hal", "R1", "lock", "wheel_left", "--lease", "60",
         "--connect", peers.endpoint, "--swarm", peers.swarm, "--", "sleep", "600"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        start_new_session=True,
    )
    try:
        assert holder.stderr is not None
        line = holder.stderr.readline()
        assert "locked R1 wheel_left" in line, line
        with RemoteHal(peers.session, peers.keys) as hal:
            with pytest.raises(DeviceBusy, match="locked by hal-"):
                hal.lock("R1", "wheel_left", 5.0)
            os.killpg(holder.pid, signal.SIGKILL)
            t0 = time.monotonic()
            while True:
                try:
                    hal.lock("R1", "wheel_left", 5.0)
                    break
                except DeviceBusy:
                    assert time.monotonic() - t0 < 30, "the killed holder's lock was never released"
                    time.sleep(0.1)
            assert time.monotonic() - t0 < 30  # its session went, long before its 60 s lease
            hal.unlock("R1", "wheel_left")
    finally:
        if holder.poll() is None:
            os.killpg(holder.pid, signal.SIGKILL)
        holder.wait(timeout=10)


def test_a_strangers_hour_long_lock_without_a_client_token_does_not_wedge_a_robot(peers: Peers) -> None:
    """The report's attack: 3,600 s locks on a working robot's wheels from a session that never declared
    ``client/<cid>``, then gone.  Refused; so is an hour from a client with a token (leases are capped)."""
    stranger = open_session(MeshConfig(listen=(loopback_endpoint(free_port()),), connect=(peers.endpoint,)))
    try:
        no_token = RemoteHal(stranger, peers.keys, client="stranger", token=False)
        for lease in (3600.0, 30.0):
            with pytest.raises(InvalidHalRequest, match=r"no live client token ubswarm/\S+/client/stranger"):
                no_token.lock("R1", "wheels", lease)
        with RemoteHal(stranger, peers.keys) as hal, pytest.raises(InvalidHalRequest, match="at most 60 seconds"):
            hal.lock("R1", "wheels", 3600.0)
    finally:
        stranger.close()
    # R1 goes on with its sub-task: nobody holds its wheels, and a write from a tool is refused as before
    assert [(h.mission, h.subtask) for h in peers.ctl.statuses(2.0)["R1"].held] == [("halwatch", "watch")]
    refused = peers.hal_cmd("R1", "write", "wheels", "0.1,0.0")
    assert refused.returncode == 1 and "in use by sub-task halwatch/watch" in refused.stderr, refused.stderr
    assert "locked by" not in refused.stderr
    with open(peers.peer.log) as f:
        assert "a remote client holds the lock" not in f.read()


def _lan_address() -> str | None:
    """An address of this machine off loopback (the one its default route leaves by), if it has one."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.123", 9))  # no packet is sent: this only picks the route
            ip = s.getsockname()[0]
        except OSError:
            return None
    return None if ip.startswith("127.") else ip


@pytest.mark.parametrize("insecure", [False, True])
def test_in_plain_mode_hal_writes_come_only_from_this_machine_unless_the_robot_runs_insecure(insecure: bool) -> None:
    """A Zenoh query carries no origin a robot could trust (its source info is the asker's to fill in), so
    the robot refuses every write and lock while one of its links leaves loopback: here a link to a
    stranger listening on the machine's LAN address."""
    ip = _lan_address()
    if ip is None:
        pytest.skip("this machine has no address off loopback")
    fleet = load_fleet(PAPER)
    clock = ScaledClock(1.0, epoch=0.0)
    keys = Keys(f"halplain{os.getpid()}{int(insecure)}")
    lan = f"tcp/{ip}:{free_port()}"
    stranger = open_session(MeshConfig(listen=(lan,)))
    robot_session = open_session(MeshConfig(listen=(loopback_endpoint(free_port()),), connect=(lan,)))
    r = fleet.robot("R2")
    proxy = RobotProxy(r, robot_session, KinematicHal(r, clock), clock,
                       ProxyOptions(swarm=keys.swarm, insecure=insecure), fleet=fleet)
    proxy.start()
    try:
        stranger.wait_alive(keys.alive_all, {keys.alive("R2")}, timeout=30)
        assert any(ip in a for a in robot_session.link_addresses())
        with RemoteHal(stranger, keys) as hal:
            assert hal.read("R2", "front_us") > 0  # reads stay open
            if insecure:
                hal.write("R2", "wheels", (0.0, 0.0))
                assert hal.lock("R2", "arm", 5.0) == 5.0
            else:
                for op in (lambda: hal.write("R2", "wheels", (0.1, 0.0)), lambda: hal.lock("R2", "arm", 5.0),
                           lambda: hal.set("R2", "arm", speed=1)):
                    with pytest.raises(InvalidHalRequest, match=r"clear text with a link off this machine.*--secure"):
                        op()
            held = proxy.hal_server.locks.held(time.monotonic())
            assert set(held) == ({"arm"} if insecure else set()), held
        deadline = time.monotonic() + 30  # the client's token went with it: so did its lock
        while proxy.hal_server.locks.held(time.monotonic()):
            assert time.monotonic() < deadline, "the lock outlived its client's token"
            time.sleep(0.05)
    finally:
        proxy.stop()
        robot_session.close()
        stranger.close()


# --------------------------------------------------------------- in-process kinematic proxy
class One:
    def __init__(self) -> None:
        self.fleet = load_fleet(PAPER)
        self.clock = ScaledClock(1.0, epoch=0.0)
        self.keys = Keys(f"hal1p{os.getpid()}")
        self.mesh = open_loopback_mesh(3)
        r = self.fleet.robot("R1")
        self.proxy = RobotProxy(r, self.mesh[0], KinematicHal(r, self.clock), self.clock,
                                ProxyOptions(swarm=self.keys.swarm), fleet=self.fleet)
        self.proxy.start()
        self.mesh[1].wait_alive(self.keys.alive_all, {self.keys.alive("R1")}, timeout=30)

    def close(self) -> None:
        self.proxy.stop()
        self.mesh.close()


@pytest.fixture(scope="module")
def one() -> Iterator[One]:
    o = One()
    yield o
    o.close()


def test_a_read_the_robot_answers_after_its_deadline_is_dropped_and_counted_by_both_sides(one: One) -> None:
    hal_busy = threading.Event()
    release = threading.Event()

    def hold_the_board() -> None:  # the robot's own work keeps its HAL longer than the read may wait
        with one.proxy.hal.lock():
            hal_busy.set()
            release.wait(5)

    before = one.proxy.drops.snapshot().count(reason=DropReason.EXPIRED)
    served_before = one.proxy.interpreter.describe()["hal"]["calls"]
    with RemoteHal(one.mesh[1], one.keys) as hal:
        assert hal.read("R1", "front_us") > 0  # in time: answered
        t = threading.Thread(target=hold_the_board)
        t.start()
        assert hal_busy.wait(5)
        threading.Timer(0.6, release.set).start()
        with pytest.raises(HalTimeoutError, match="missed its 200 ms deadline"):
            hal.read("R1", "front_us", budget_s=0.2)
        t.join(5)
        assert hal.late == 1 and hal.reads == 2
        deadline = time.monotonic() + 10
        while one.proxy.hal_server.late < 1:  # the robot finishes the read, sees it is late, drops it
            assert time.monotonic() < deadline, "the robot never counted its late reply"
            time.sleep(0.02)
        assert one.proxy.drops.snapshot().count(reason=DropReason.EXPIRED) == before + 1
        assert hal.read("R1", "front_us") > 0  # and goes on answering
    # the two answered reads are timed among the robot's services (the dropped one is not), and its
    # status carries that service time
    assert one.proxy.interpreter.describe()["hal"]["calls"] == served_before + 2
    statuses: queue.Queue[Status] = queue.Queue()
    sub = one.mesh[1].subscribe(one.keys.status("R1"), lambda _k, p: statuses.put(codec.decode(p).body))
    try:
        deadline = time.monotonic() + 30
        while True:
            left = deadline - time.monotonic()
            assert left > 0, "no status of R1 carried the remote HAL's service time"
            try:
                st = statuses.get(timeout=left)
            except queue.Empty:
                continue
            if dict(st.services).get("hal", 0.0) > 0.0:
                break
    finally:
        sub.close()


def test_a_reply_reaching_the_client_after_its_deadline_is_dropped_and_counted(one: One) -> None:
    # a robot on a slow link: a real queryable that answers correctly, 0.2 s after the 1 s budget (the
    # client listens for stragglers up to twice the budget, so a loaded machine still hears it)
    keys = one.keys

    def slow(key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        if key.endswith("/probe"):
            return [(key, b"up")]  # the declaration has reached the client's peer
        env = codec.decode(payload or b"")
        time.sleep(1.2)
        body = HalReply("R7", "front_us", HalOp.READ, value=1.0)
        return [(key, codec.encode(codec.envelope(body, "R7", 1, one.clock.now(), kind=Kind.REQUEST_REPLY,
                                                  deadline=env.deadline)))]

    decl = one.mesh[2].queryable(keys.hal_queryable("R7"), slow)
    try:
        deadline = time.monotonic() + 30.0
        while not one.mesh[1].get(keys.hal("R7", "probe"), timeout=1.0):
            assert time.monotonic() < deadline, "the slow robot's queryable never became reachable"
        with RemoteHal(one.mesh[1], keys) as hal:
            with pytest.raises(HalTimeoutError, match="came after its 1000 ms deadline and was dropped"):
                hal.read("R7", "front_us", budget_s=1.0)
            assert hal.late == 1
            assert hal.drops.snapshot().count(reason=DropReason.EXPIRED) == 1
    finally:
        decl.close()


def test_bad_requests_are_dropped_or_answered_with_an_error_and_the_proxy_keeps_serving(one: One) -> None:
    k, s = one.keys, one.mesh[1]
    before = one.proxy.drops.total
    assert s.get(k.hal("R1", "front_us"), b"\xc1garbage", timeout=2.0) == []  # not MessagePack: dropped
    other = HalRequest("R2", "front_us", HalOp.READ, "tool")  # another robot's request on R1's key
    env = codec.envelope(other, "tool", 1, one.clock.now(), kind=Kind.REQUEST_REPLY)
    assert s.get(k.hal("R1", "front_us"), codec.encode(env), timeout=2.0) == []
    assert one.proxy.drops.total == before + 2
    refused = dict(one.proxy.hal_server.refused)
    with RemoteHal(s, k) as hal:
        with pytest.raises(NoSuchDevice, match="R1 has no device 'laser'"):
            hal.read("R1", "laser")
        with pytest.raises(InvalidHalRequest, match="write needs a value"):
            hal.write("R1", "gripper", "")
        assert hal.read("R1", "front_us") > 0
        assert one.proxy.hal_server.refused[HalCode.NO_DEVICE] == refused.get(HalCode.NO_DEVICE, 0) + 1
        assert hal.get("R1", "front_us")["kind"] == "ultrasonic"
        hal.set("R1", "arm", speed=0.5)
        assert hal.get("R1", "arm") == {"kind": "arm", "model": "4-DoF servo arm (MG996R/SG90)", "current_ma": 900.0,
                                        "speed": 0.5}
        assert hal.open("R1", "front_us")["state"] == "ok"
        one.proxy.hal.fail("front_us")  # the sensor breaks; the robot has not noticed yet
        try:
            with pytest.raises(DeviceFailed, match="R1: front_us is failed"):
                hal.open("R1", "front_us")
        finally:
            one.proxy.hal.restore("front_us")
        assert hal.open("R1", "front_us")["state"] == "ok"


# ---------------------------------------------------------------- the simulator's robots
def test_the_simulators_pymunk_robots_answer_the_same_requests_and_a_lock_on_their_drive_stops_the_subtask() -> None:
    from ubswarm_sim.run.driver import SimRun

    m = load_mission(ROOT / "sim" / "scenarios" / "rescue.toml")
    nav = replace(m.subtask("navigate"), duration_s=600.0, location=(5.5, 5.5))  # a long drive
    mission = replace(m, id="simhal", subtasks=(nav,), budget_s=1200.0)
    with SimRun(load_fleet(PAPER), mission, seed=1) as run:
        run.start()
        hal = RemoteHal(run.sessions["tool"], run.keys)
        assert 0.0 < hal.read("R4", "front_ir") <= 1.5
        assert "pins" in hal.get("R3", "cam")  # the fleet file's wiring, as the simulated board reports it
        deadline = time.monotonic() + 60
        while not any(p._jobs for p in run.proxies.values()):
            assert time.monotonic() < deadline, "nobody started navigating"
            run.step()
        for _ in range(3):
            run.step()
        worker = next(rid for rid, p in run.proxies.items() if p._jobs)
        assert hal.read(worker, "wheels") != (0.0, 0.0)  # driving to the sub-task's location
        with pytest.raises(DeviceBusy, match=f"{worker}: wheels is in use by sub-task simhal/navigate"):
            hal.write(worker, "wheels", (0.3, 0.0))
        hal.lock(worker, "wheels", 30.0)
        for _ in range(5):  # the sub-task waits while a client holds its drive's lock
            run.step()
            assert hal.read(worker, "wheels") == (0.0, 0.0)
        hal.write(worker, "wheels", (0.0, 0.5))  # the holder drives
        assert hal.read(worker, "wheels") == (0.0, 0.5)
        hal.unlock(worker, "wheels")
        for _ in range(3):
            run.step()
        assert hal.read(worker, "wheels")[0] > 0.0  # the sub-task drives again
        hal.close()


# ------------------------------------------------------------------- a serial board
def test_a_serial_boards_ranger_reads_remotely_and_its_servo_is_busy_while_it_works(
    boards: Boards, swarm,  # noqa: F811 - the serial fixtures of test_serial_mesh
) -> None:
    boards.start((US, "ultrasonic", 1.0), (SERVO, "servo", None))
    m: Mesh = swarm()
    with RemoteHal(m.mesh[3], m.keys, budget_s=2.0) as hal:
        assert hal.read("S1", "front_us") == pytest.approx(1.0, abs=0.1)
        m.start(SURVEY, "survey")
        m.wait_working("S1", "survey", "range")
        deadline = time.monotonic() + 30
        while "pan" not in dict(m.proxies["S1"]._answers.in_use):  # the loop refreshes what it answers with
            assert time.monotonic() < deadline, "S1's running job never showed in its answers"
            time.sleep(0.02)
        with pytest.raises(DeviceBusy, match="S1: pan is in use by sub-task survey/range"):
            hal.write("S1", "pan", 90)


# ------------------------------------------------------------------------ pure parts
def test_hal_keys_are_built_and_parsed_in_keys_and_refuse_wildcards_and_other_swarms() -> None:
    k = Keys("s1")
    assert k.hal("R1", "front_us") == "ubswarm/s1/robot/R1/hal/front_us"
    assert k.hal_queryable("R1") == "ubswarm/s1/robot/R1/hal/*"
    assert k.parse_hal("ubswarm/s1/robot/R1/hal/front_us") == ("R1", "front_us")
    assert k.parse_hal("ubswarm/s1/robot/R1/hal/*") is None
    assert k.parse_hal("ubswarm/other/robot/R1/hal/front_us") is None
    assert k.parse_hal("ubswarm/s1/robot/R1/status") is None
    assert k.client("hal-1") == "ubswarm/s1/client/hal-1"
    with pytest.raises(ValueError, match="device name"):
        k.hal("R1", "front us")


def test_a_lock_lapses_after_its_lease_unless_renewed_and_ends_with_its_owner() -> None:
    from ubswarm_mesh.mesh.halserver import LockTable

    t = LockTable()
    t.acquire("arm", "a", 5.0, now=100.0)
    with pytest.raises(DeviceBusy, match="locked by a for 2.0 s more"):
        t.acquire("arm", "b", 5.0, now=103.0)
    t.acquire("arm", "a", 5.0, now=104.0)  # renewed: now until 109
    with pytest.raises(DeviceBusy):
        t.acquire("arm", "b", 5.0, now=108.5)
    assert t.acquire("arm", "b", 5.0, now=109.0).owner == "b"  # lapsed: anyone may take it
    assert t.drop_owner("b") == ["arm"] and t.holder("arm", now=109.5) is None
    with pytest.raises(ValueError, match="lease"):
        t.acquire("arm", "a", 0.0, now=110.0)
    with pytest.raises(ValueError, match="at most 60 seconds"):
        t.acquire("arm", "a", 3600.0, now=110.0)


def test_a_running_subtask_uses_the_drive_and_the_classes_it_requires() -> None:
    from ubswarm_mesh.mesh.halserver import devices_in_use

    fleet = load_fleet(PAPER)
    watch = load_mission_text(WATCH).subtask("watch")
    used = devices_in_use(fleet.robot("R1"), [("halwatch", watch)])
    assert set(used) == {"wheels", "wheel_left", "wheel_right", "enc_left", "enc_right", "front_us", "us_left", "us_right"}
    assert set(used.values()) == {"halwatch/watch"}
    assert devices_in_use(fleet.robot("R1"), []) == {}


def load_mission_text(text: str):  # type: ignore[no-untyped-def]
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "m.toml"
        path.write_text(text)
        return load_mission(path)
