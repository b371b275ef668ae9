"""The Python client (ubswarm_mesh.Swarm), its examples and the README's "Script the swarm" snippets,
against one live virtual swarm: two `ubswarm peer` processes (R1-R4 in one, R5 in the other;
kinematic robots at speed 100) on free loopback ports, never the default ones.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import os
import re
import subprocess
import sys
import threading
import time

import pytest

from ubswarm_mesh import Swarm
from ubswarm_mesh.cli.common import add_mesh_args, mesh_config
from ubswarm_mesh.client import Message, MissionHandle
from ubswarm_mesh.errors import ConfigError, InvalidNameError, RequestError, UbswarmError
from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.mesh.connect import RENDEZVOUS, TOOL_LISTEN
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
from ubswarm_mesh.wire.messages import ClaimState, DeviceState, Outcome, RobotState, Status

from .meshproc import PAPER, RESCUE, ROOT, Proc

pytestmark = pytest.mark.slow

SWARM = "client"
SPEED = 100
ROBOTS = {"R1", "R2", "R3", "R4", "R5"}


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The swarm's processes and the environment a script connects with."""
    tmp = tmp_path_factory.mktemp("client")
    p1, p5 = free_port(), free_port()
    ep1, ep5 = loopback_endpoint(p1), loopback_endpoint(p5)
    common = ["--fleet", str(PAPER), "--speed", str(SPEED), "--swarm", SWARM, "--lease", "1"]
    main = Proc("R1-R4", ["peer", *common, "--robot", "R1", "--robot", "R2", "--robot", "R3", "--robot", "R4",
                          "--listen", ep1, "--connect", ep5], tmp / "main.log")
    r5 = Proc("R5", ["peer", *common, "--robot", "R5", "--listen", ep5, "--connect", ep1], tmp / "r5.log")
    try:
        main.expect("4 proxies on swarm", timeout=90)
        r5.expect("1 proxies on swarm", timeout=90)
        env = dict(os.environ, UBSWARM_SWARM=SWARM, UBSWARM_CONNECT=f"{ep1},{ep5}", PYTHONUNBUFFERED="1")
        with Swarm(SWARM, connect=[ep1, ep5]) as swarm:
            swarm.wait_for_robots(5, timeout=60)
        yield {"env": env, "connect": [ep1, ep5], "procs": {"main": main, "R5": r5}}
    finally:
        main.stop()
        r5.stop()


@pytest.fixture(scope="module")
def swarm(live):
    with Swarm(SWARM, connect=live["connect"]) as s:
        yield s


def script(live, *argv: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                          env=live["env"])


def test_connection_options_resolve_on_the_clis_one_path(tmp_path, monkeypatch) -> None:
    sub = argparse.ArgumentParser()
    add_mesh_args(sub)
    conf = tmp_path / "z.json5"
    conf.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:0"]}, transport: {link: {tx: {lease: 1500}}}}')
    ep = loopback_endpoint(free_port())
    monkeypatch.setenv("UBSWARM_SWARM", "fromenv")
    monkeypatch.setenv("UBSWARM_CONNECT", ep)
    with Swarm() as s:  # the environment, as the CLI reads it
        assert s.name == "fromenv" and s.mesh == mesh_config(sub.parse_args([]))
        assert s.mesh.connect == (ep,) and s.mesh.listen == TOOL_LISTEN
    monkeypatch.delenv("UBSWARM_CONNECT")
    monkeypatch.delenv("UBSWARM_SWARM")
    with Swarm(config=conf) as s:  # a json5 file: its lease, nothing added
        assert s.name == "default" and s.mesh == mesh_config(sub.parse_args(["--config", str(conf)]))
        assert s.mesh.lease_s == 1.5 and s.mesh.connect == ()
    with Swarm("argname", connect=[ep], lease=2) as s:  # arguments win over the environment
        assert s.name == "argname" and s.mesh.connect == (ep,) and s.mesh.lease_s == 2
    with Swarm(environ={}) as s:  # nothing set: the embedded default's rendezvous ports
        assert len(s.mesh.connect) == RENDEZVOUS and s.mesh.connect[0] == "tcp/127.0.0.1:7447"


def test_robots_live_view_has_state_battery_devices_and_holdings(swarm) -> None:
    robots = swarm.robots
    assert set(robots) == ROBOTS
    now = time.time()
    for r in robots.values():
        assert isinstance(r.status, Status) and r.state in set(RobotState)
        assert r.battery_mah > 0 and r.alive is True and not r.stale and now - r.last_seen < 5
        assert r.devices and all(isinstance(st, DeviceState) for _, st in r.devices)
        assert r.holdings == ()
    assert "cam" in dict(robots["R3"].devices)
    first = robots["R1"].last_seen
    deadline = time.monotonic() + 30
    while swarm.robots["R1"].last_seen == first:  # the view follows the statuses
        assert time.monotonic() < deadline, "R1's status never refreshed the view"
        time.sleep(0.1)


def test_events_come_typed_by_iterator_callback_and_async(swarm) -> None:
    with swarm.events("robot/*/status", duration=30) as it:
        msg = next(iter(it))
    assert isinstance(msg, Message) and isinstance(msg.body, Status)
    assert msg.key == f"ubswarm/{SWARM}/robot/{msg.body.robot}/status" and msg.origin == msg.body.robot
    assert msg.type == "status" and msg.seq >= 1

    got: list[Message] = []
    done = threading.Event()

    def on(m) -> None:
        got.append(m)
        done.set()

    with swarm.events(f"ubswarm/{SWARM}/robot/R2/status", callback=on):  # a whole key expression
        assert done.wait(30)
    assert isinstance(got[0].body, Status) and got[0].body.robot == "R2"

    async def first_two() -> list[Message]:
        out = []
        async with swarm.events("robot/R4/status", duration=30) as stream:
            async for m in stream:
                out.append(m)
                if len(out) == 2:
                    break
        return out

    two = asyncio.run(first_two())
    assert [m.body.robot for m in two] == ["R4", "R4"] and two[1].seq > two[0].seq

    async def for_a_second() -> int:
        return len([m async for m in swarm.events("robot/*/status", duration=1.0)])

    t0 = time.monotonic()
    with swarm.events("**", duration=1.0) as short:  # duration ends the iteration while messages flow
        assert len(list(short)) >= 1
    assert asyncio.run(for_a_second()) >= 1
    assert time.monotonic() - t0 < 10


@pytest.mark.parametrize(
    "call, error, words",
    [
        (lambda s: s.start("no/such/mission.toml"), ConfigError, "no/such/mission.toml"),
        (lambda s: s.start(RESCUE, mode="sideways"), RequestError, "decentralized, centralized"),
        (lambda s: s.start(42), RequestError, "mission file path or a Mission"),
        (lambda s: s.stop("nosuch"), RequestError, "no proxy knows mission 'nosuch'"),
        (lambda s: s.stop("a/b"), InvalidNameError, "mission id"),
        (lambda s: s.fault("R1", "cam", "melt"), RequestError, "cover, fail, restore"),
        (lambda s: s.fault("R9", "cam"), RequestError, "robot R9 is not alive"),
        (lambda s: s.fault("R1", "laser"), RequestError, "robot R1 has no device 'laser'; its devices: "),
        (lambda s: s.events("robot//status"), RequestError, "empty segments"),
        (lambda s: s.record("nosuch", timeout=0.5), UbswarmError, "no robot keeps a record of mission nosuch"),
        (lambda s: Swarm(SWARM, speed=0), RequestError, "speed"),
        (lambda s: Swarm("bad*name"), InvalidNameError, "swarm name"),
    ],
)
def test_bad_input_raises_the_error_hierarchy_naming_the_fix(swarm, call, error, words) -> None:
    with pytest.raises(error, match=re.escape(words)) as info:
        call(swarm)
    assert isinstance(info.value, UbswarmError)


def test_status_logger_example_logs_every_robot(live) -> None:
    r = script(live, "examples/status_logger.py", "--count", "2", "--period", "0.2")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert {line.split()[1] for line in lines} == ROBOTS and 5 <= len(lines) <= 10  # two logs of five robots
    assert all(re.fullmatch(r"\d\d:\d\d:\d\d R\d \w+ \d+ mAh holds \S+", line) for line in lines), lines


def test_fault_injector_and_mission_launcher_examples_hand_over_and_print_the_record(live, swarm) -> None:
    inj = subprocess.Popen([sys.executable, "examples/fault_injector.py", "detect", "cam", "--timeout", "120"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=live["env"])
    try:
        assert inj.stderr is not None
        for line in inj.stderr:  # subscribed: the mission may start
            if "waiting for a holder" in line:
                break
        else:
            pytest.fail(f"the fault injector ended before subscribing (exit {inj.wait(timeout=10)})")
        r = script(live, "examples/launch_mission.py", str(RESCUE), timeout=240)
        out, err = inj.communicate(timeout=60)
    finally:
        inj.kill()
    assert inj.returncode == 0, out + err
    covered, handed = out.splitlines()
    victim = re.match(r"cover (R\d)/cam \(holds detect at epoch 1\)", covered).group(1)
    m = re.fullmatch(r"detect handed over to (R\d) at epoch (\d+)", handed)
    assert m and m.group(1) != victim and int(m.group(2)) > 1
    assert r.returncode == 0, r.stderr
    head, *rows = r.stdout.splitlines()
    assert re.fullmatch(r"mission rescue: complete in [\d.]+ s mission time \(decentralized\)", head)
    assert any(re.search(rf"detect +done +epoch {m.group(2)} -> {m.group(1)}", row) for row in rows), rows
    # the record, as swarm.missions has it
    (info,) = [i for i in swarm.missions if i.id == "rescue"]
    assert info.outcome == "complete" and info.complete and not info.running and info.done == info.total == 4
    assert info.record is not None and info.handovers >= 1 and info.duration_s > 0
    assert swarm.mission("rescue").to_json()["subtasks"] == info.to_json()["subtasks"]
    assert swarm.fault(victim, "cam", "restore") is DeviceState.OK
    assert {d.name: d.state for d in swarm.inventory(victim).devices}["cam"] is DeviceState.OK


def readme_snippets() -> dict[str, str]:
    text = (ROOT / "docs" / "scripting.md").read_text()
    found = dict(re.findall(r"<!-- script-example: (\w+) -->\s*```python\n(.*?)```", text, re.S))
    assert set(found) == {"robots", "mission", "fault", "events"}, "docs/scripting.md lost a Script-the-swarm snippet"
    return found


def test_readme_script_the_swarm_snippets_run(live, tmp_path) -> None:
    snippets = readme_snippets()
    assert all(len(code.strip().splitlines()) <= 5 for code in snippets.values())  # five-line versions
    outs = {}
    for name in ("robots", "mission", "fault", "events"):
        path = tmp_path / f"{name}.py"
        path.write_text(snippets[name])
        r = script(live, str(path), timeout=240)
        assert r.returncode == 0, (name, r.stderr)
        outs[name] = r.stdout.splitlines()
    assert {line.split()[0] for line in outs["robots"]} == ROBOTS
    assert re.fullmatch(r"complete [\d.]+ s mission time", outs["mission"][0])
    assert outs["fault"] == ["R3 cam: covered"]
    assert len(outs["events"]) >= 2 and all(re.fullmatch(r"R\d \w+", line) for line in outs["events"])
    with Swarm(SWARM, connect=live["connect"]) as s:
        s.fault("R3", "cam", "restore")  # the snippet covered it


def test_a_started_mission_object_can_be_stopped_and_its_record_says_so(swarm) -> None:
    mission = dataclasses.replace(load_mission(RESCUE), id="short")
    handle = swarm.start(mission, mode="decentralized")
    assert isinstance(handle, MissionHandle) and handle.robots == ROBOTS
    assert handle.spec.speed == SPEED  # adopted the swarm's speed
    with pytest.raises(RequestError, match="mission short is running"):
        swarm.start(mission)
    with swarm.events("mission/short/claim/**", duration=60) as claims:
        assert any(m.body.state is ClaimState.HELD for m in claims)  # it runs: someone holds a sub-task
        info = handle.info()
        assert info is not None and info.running and info.spec.started_at == handle.spec.started_at
        assert "short" in [m.id for m in swarm.missions if m.running]
        handle.stop()
    record = handle.wait(timeout=60)
    assert record.outcome is Outcome.STOPPED and record.mission == "short"
    assert record.started_at == handle.spec.started_at


def test_a_robot_gone_silent_is_stale_and_keeps_its_last_values(live, swarm) -> None:
    before = swarm.robots["R5"]
    assert not before.stale
    live["procs"]["R5"].kill()
    deadline = time.monotonic() + 30
    while not swarm.robots["R5"].stale:
        assert time.monotonic() < deadline, "R5 never went stale"
        time.sleep(0.1)
    after = swarm.robots["R5"]
    assert after.alive is False and after.status is not None and after.status.robot == "R5"
    assert after.battery_mah == pytest.approx(before.battery_mah, rel=0.2) and after.devices
    assert not any(r.stale for rid, r in swarm.robots.items() if rid != "R5")
