"""A user package adds a sub-task type: examples/patrol, pip-installed, named by a mission file.

The package is really installed into the test environment (once per module),
then its ``patrol`` behaviour carries out examples/patrol/patrol.toml in the
lockstep simulator (pymunk world, ground truth read only to check it) and on
``ubswarm peer`` processes, decentralized and centralized with ``ubswarm
supervise``, the patrolling robot's process killed with SIGKILL each time; and
robots whose machine lacks the behaviour's package hand the round over.
"""

from __future__ import annotations

import fcntl
import importlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.mesh.behaviours import factory_for, factory_named
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import (
    Claim,
    ClaimState,
    Event,
    EventType,
    MissionSpec,
    Mode,
    RobotState,
    Round,
)
from ubswarm_sim.run.driver import Fault, SimRun

from .meshproc import ROOT, Swarm

EXAMPLE = ROOT / "examples" / "patrol"
MISSION = EXAMPLE / "patrol.toml"
FLEET = EXAMPLE / "fleet.toml"
REACHABLE = [(1.3, 0.6), (1.3, 1.8)]  # the third waypoint lies behind the arena's obstacle
OBSTACLE_WEST_FACE_X = 1.7  # obstacle centre (2.0, 1.8), 0.6 x 0.4 m
ROBOTS = ["P1", "P2", "P3"]


@pytest.fixture(scope="module")
def patrol_pkg(tmp_path_factory):
    """examples/patrol installed for real (no deps, no build isolation: the venv's setuptools).
    Each pytest worker that runs this module installs it: from a copy of its own (pip builds in
    the source tree, and two workers sharing ``build/`` failed one of them), one worker at a
    time (a lock file beside the venv)."""
    src = tmp_path_factory.mktemp("patrol") / "patrol"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    with open(Path(sys.prefix) / ".patrol-install.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        r = subprocess.run(
            [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index", "--no-compile",
             "--disable-pip-version-check", str(src)],
            capture_output=True, text=True, timeout=300,
        )
    assert r.returncode == 0, r.stderr
    importlib.invalidate_caches()
    return importlib.import_module("ubswarm_patrol")


def _mission_file(tmp_path: Path, behaviour_line: str, extra: str = "") -> Path:
    text = MISSION.read_text().replace('behaviour = "patrol"', behaviour_line) + extra
    p = tmp_path / f"m{len(list(tmp_path.glob('*.toml')))}.toml"
    p.write_text(text)
    return p


def test_the_installed_package_is_an_entry_point_and_a_mission_file_names_it(patrol_pkg) -> None:
    assert factory_named("patrol") is patrol_pkg.patrol  # the entry point of ubswarm.behaviours
    assert factory_named("ubswarm_patrol:patrol") is patrol_pkg.patrol  # the package.module:function form
    m = load_mission(MISSION)
    st = m.subtask("round")
    assert st.behaviour == "patrol" and factory_for(m, st) is patrol_pkg.patrol
    assert st.param("waypoints") == ((1.3, 0.6), (1.3, 1.8), (3.0, 1.8)) and st.param("stop_m") == 0.3
    # a peer receives the behaviour and its parameters with the mission
    wire = codec.decode(codec.encode(codec.envelope(MissionSpec(m), "tool", 1, 0.0))).body
    assert wire.mission == m and wire.mission.subtask("round").behaviour == "patrol"


def test_a_behaviour_that_does_not_resolve_is_refused_at_load(patrol_pkg, tmp_path: Path) -> None:
    bad = _mission_file(tmp_path, 'behaviour = "patorl"')
    with pytest.raises(ConfigError) as e:
        load_mission(bad)
    msg = str(e.value)
    assert msg.startswith(f"{bad}: subtask round > behaviour: unknown behaviour 'patorl'; known: ")
    assert "patrol" in msg and "generic" in msg and "pip install" in msg and "'ubswarm.behaviours'" in msg
    with pytest.raises(ConfigError, match="behaviour 'nopkg_xyz:patrol' cannot be loaded .*is its package installed"):
        load_mission(_mission_file(tmp_path, 'behaviour = "nopkg_xyz:patrol"'))
    with pytest.raises(ConfigError, match=r"\[scenario\] > behaviours > round: sub-task round names its behaviour already"):
        load_mission(_mission_file(tmp_path, 'behaviour = "patrol"', '\nbehaviours = { round = "generic" }\n'))
    with pytest.raises(ConfigError, match="behaviours > nope: no sub-task 'nope'"):
        load_mission(_mission_file(tmp_path, "", '\nbehaviours = { nope = "generic" }\n'))
    # the factory's check(subtask) refuses bad parameters at load too
    wp = '[subtask.params]\nwaypoints = [[1.3, 0.6], [1.3, 1.8], [3.0, 1.8]]'
    assert wp in MISSION.read_text()
    bad_params = tmp_path / "params.toml"
    bad_params.write_text(MISSION.read_text().replace(wp, "[subtask.params]\nwaypoints = [1.3, 0.6]"))
    with pytest.raises(ConfigError, match=r"subtask round > params: behaviour 'patrol': waypoint 1.3 is not \[x, y\]"):
        load_mission(bad_params)
    bad_params.write_text(MISSION.read_text().replace("stop_m = 0.3", "stop = 0.3"))
    with pytest.raises(ConfigError, match="patrol has no parameter 'stop'; use stop_m, tol_m, wait_s, waypoints"):
        load_mission(bad_params)
    # the CLI: one line, exit 2, before it touches the network
    r = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "mission", "start", str(bad)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2, r.stderr
    assert "unknown behaviour 'patorl'; known:" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_the_readme_behaviour_example_runs_a_mission_in_the_simulator(patrol_pkg, tmp_path: Path, monkeypatch) -> None:
    text = (ROOT / "docs" / "behaviours.md").read_text()
    m = re.search(r"<!-- behaviour-example -->\s*```python\n(.*?)```\s*```toml\n(.*?)```\s*```toml\n(.*?)```", text, re.S)
    assert m, "docs/behaviours.md lost its behaviour example"
    code, entry, subtask = m.groups()
    (tmp_path / "mypkg").mkdir()
    (tmp_path / "mypkg" / "__init__.py").write_text("")
    (tmp_path / "mypkg" / "patrol.py").write_text(code)
    monkeypatch.syspath_prepend(str(tmp_path))
    ep = tomllib.loads(entry)["project"]["entry-points"]["ubswarm.behaviours"]
    assert ep == {"patrol": "mypkg.patrol:patrol"}
    head = '[mission]\nid = "readme"\nbudget_s = 60\n'
    named = load_mission(_write(tmp_path / "a.toml", head + subtask))
    assert named.subtask("round").behaviour == "patrol"  # resolves to the installed example's entry point
    assert named.subtask("round").param("waypoints") == ((1.3, 0.6), (1.3, 1.8))
    mine = load_mission(_write(tmp_path / "b.toml", head + subtask.replace('"patrol"', f'"{ep["patrol"]}"')
                               + '[scenario]\nworld = "arena"\n'))
    with SimRun(load_fleet(FLEET), mine, seed=1) as run:
        res = run.run(max_time=20.0)
    assert res.complete  # the snippet's step said done: it had the waypoints


def _write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


# ------------------------------------------------------------------ the simulator


def _sim(mode: str, faults: tuple[Fault, ...] = ()):
    with SimRun(load_fleet(FLEET), load_mission(MISSION), mode=mode, seed=1, faults=faults) as run:
        return run.run(max_time=150.0)


def _walked_the_round(traj) -> None:
    """Came to each reachable waypoint, and stopped short of the obstacle on the way to the last one."""
    for wx, wy in REACHABLE:
        assert min(math.hypot(x - wx, y - wy) for _, x, y, _ in traj) < 0.2, (wx, wy)
    near = [x for _, x, y, _ in traj if 1.5 < y < 2.1]
    assert near and max(near) < OBSTACLE_WEST_FACE_X - 0.2  # never touched its west face


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_the_patrol_completes_in_the_simulator_stopping_short_of_the_obstacle(patrol_pkg, mode: str) -> None:
    res = _sim(mode)
    assert res.complete and res.barrier["timeouts"] == 0
    holders = {h for c in res.claims for h in c["holders"]}
    assert len(holders) == 1
    _walked_the_round(res.trajectories[holders.pop()])


def test_in_the_simulator_a_killed_patroller_is_replaced_and_the_round_completed(patrol_pkg) -> None:
    first = _sim("decentralized")
    holder = first.claims[0]["holders"][0]
    res = _sim("decentralized", (Fault(4.0, holder, "kill"),))
    assert res.complete
    start = next(p for t, *p in res.trajectories[holder] if t == 0.0)
    at_kill = next(p for t, *p in res.trajectories[holder] if t >= 4.0)
    assert math.dist(start[:2], at_kill[:2]) > 0.3  # it was on its way when it died
    done = [c for c in res.claims if c["state"] == "done"]
    assert done and holder not in done[-1]["holders"]
    _walked_the_round(res.trajectories[done[-1]["holders"][0]])


def test_in_the_simulator_when_no_robot_can_load_the_behaviour_each_tries_once_and_the_round_ends_released(
    patrol_pkg,
) -> None:
    """The launcher's check passed, every robot lacks the package: each says so once and hands it on; nobody moves."""
    m = load_mission(MISSION)
    m = replace(m, subtasks=(replace(m.subtask("round"), behaviour="not_installed_here"),))
    with SimRun(load_fleet(FLEET), m, seed=1) as run:
        res = run.run(max_time=40.0)
    assert not res.complete
    errors = [e for e in res.events if e["event"] == "error"]
    assert sorted(e["robot"] for e in errors) == ROBOTS, errors
    assert all("unknown behaviour 'not_installed_here'" in e["detail"] and e["subtask"] == "round" for e in errors)
    assert res.claims[-1]["state"] == "released" and not res.claims[-1]["holders"], res.claims
    assert sum(1 for c in res.claims if c["state"] == "held") == len(ROBOTS)  # one holder after another
    for rid in ROBOTS:
        assert all(x == res.trajectories[rid][0][1] for _, x, _, _ in res.trajectories[rid])


# ------------------------------------------------------------------ ubswarm peer processes

SPEED = 5.0  # one round takes about 5 s of wall time: the kill lands mid-round on a loaded machine
LEASE = 3.0


# a package only P3's machine has: the mission names its behaviour by module (P1 and P2 cannot import it)
ELSEWHERE = "ubswarm_patrol_elsewhere"
ONLY_ON = "P3"


def _with_path(path: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(path), os.environ.get("PYTHONPATH")) if p)}


@pytest.fixture(scope="module")
def peers(patrol_pkg, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("patrol")
    sw = Swarm(tmp, ROBOTS, speed=SPEED, lease=LEASE, swarm=f"pt{tmp.name[-6:].replace('_', '')}", fleet=FLEET,
               extra_ports=3)
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / f"{ELSEWHERE}.py").write_text("from ubswarm_patrol import patrol  # noqa: F401\n")
    sw.env[ONLY_ON] = _with_path(elsewhere)
    sw.elsewhere = elsewhere  # type: ignore[attr-defined]
    try:
        for r in ROBOTS:
            sw.start_robot(r)
        sw.wait_robots(set(ROBOTS))
        yield sw
    finally:
        sw.close()


def _holder(sw: Swarm, mid: str, timeout: float = 60.0) -> str:
    ctl = sw.tool()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c = ctl.claims(mid, timeout=0.5).get((mid, "round"))
        if c is not None and c.state.value == "held" and c.holders:
            return c.holders[0]
        time.sleep(0.05)
    raise AssertionError(f"nobody took {mid}/round")


def _patrolling(sw: Swarm, rid: str, timeout: float = 60.0) -> None:
    """Wait until ``rid`` reports itself 0.3 m away from where it stood (by its odometry)."""
    start = load_fleet(FLEET).robot(rid).pose
    ctl = sw.tool()
    deadline = time.monotonic() + timeout
    st = None
    while time.monotonic() < deadline:
        st = ctl.statuses(timeout=0.5).get(rid)
        if st is not None and math.hypot(st.x - start.x, st.y - start.y) > 0.3:
            return
    logs = "".join(f"\n--- {name} (last lines of {sw.procs[name].log})\n" + "".join(
        sw.procs[name].log.read_text(errors="replace").splitlines(keepends=True)[-25:])
        for name in (rid, "supervisor") if name in sw.procs and sw.procs[name].log.exists())
    raise AssertionError(f"{rid} never set off on its patrol (its last status: {st}){logs}")


def _crash_and_complete(sw: Swarm, mid: str, mode: Mode) -> None:
    """``ubswarm mission start FILE --mode M --wait --json`` while the patrolling robot is killed."""
    for r in ROBOTS:  # the previous run's victim comes back
        if sw.procs[r].proc.poll() is not None:
            sw.start_robot(r)
    sw.wait_robots(set(ROBOTS))
    ctl = sw.tool()
    file = sw.tmp / f"{mid}.toml"  # the example's mission under its own id (fleet found from the cwd)
    file.write_text(MISSION.read_text().replace('id = "patrol"', f'id = "{mid}"'))
    launcher = subprocess.Popen(
        [sys.executable, "-m", "ubswarm_mesh.cli.main", "mission", "start", str(file), "--mode", mode.value,
         "--wait", "--json", "--timeout", "120", "--speed", str(SPEED), *sw.mesh_args(sw.spare[2])],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        victim = _holder(sw, mid)
        _patrolling(sw, victim)
        sw.procs[victim].kill(signal.SIGKILL)
        out, err = launcher.communicate(timeout=150)
    finally:
        launcher.kill()
    assert launcher.returncode == 0, f"{err}\nsummary: {out}"  # 1: the mission did not complete
    summary = json.loads(out)
    assert summary["complete"], summary
    taker = summary["claims"]["round"]["holders"]
    assert taker and victim not in taker
    if mode == Mode.DECENTRALIZED:  # the survivors auctioned it; centralized, the supervisor re-plans
        assert any(e["what"] == "round" and e["reason"] == "crash" for e in summary["timeline"]), summary["timeline"]
    # the taker walked the whole round by its own odometry: it reports itself at the last waypoint
    # (the kinematic body behind `ubswarm peer` has walls at +-5 m and no obstacle in between)
    # (its status after the round: the one a query gets may still be from before the last leg)
    deadline = time.monotonic() + 30.0
    while (st := ctl.statuses(timeout=2.0)[taker[0]]).state == RobotState.NAVIGATING and time.monotonic() < deadline:
        time.sleep(0.2)
    assert math.hypot(st.x - 3.0, st.y - 1.8) < 0.2, st


@pytest.mark.slow
def test_on_peers_robots_lacking_the_behaviours_package_hand_the_round_over_and_bid_for_it_no_more(
    peers: Swarm,
) -> None:
    """The launcher's machine and P3's have the behaviour's package, P1's and P2's not: the nearer robots
    win the round first, each says it cannot run it, hands it over and no longer bids; P3 walks it."""
    sw = peers
    for r in ROBOTS:
        if sw.procs[r].proc.poll() is not None:
            sw.start_robot(r)
    sw.wait_robots(set(ROBOTS))
    mid = "patrol-x"
    file = sw.tmp / f"{mid}.toml"
    file.write_text(MISSION.read_text().replace('id = "patrol"', f'id = "{mid}"')
                    .replace('behaviour = "patrol"', f'behaviour = "{ELSEWHERE}:patrol"'))
    heard: list = []
    sw.tool()
    sub = sw.session.subscribe(sw.keys.all, lambda k, p: heard.append(codec.decode(p).body))
    try:
        launcher = subprocess.run(
            [sys.executable, "-m", "ubswarm_mesh.cli.main", "mission", "start", str(file), "--wait", "--json",
             "--timeout", "120", "--speed", str(SPEED), *sw.mesh_args(sw.spare[2])],
            capture_output=True, text=True, cwd=ROOT, env=_with_path(sw.elsewhere), timeout=180)  # type: ignore[attr-defined]
    finally:
        sub.close()
    assert launcher.returncode == 0, launcher.stderr
    summary = json.loads(launcher.stdout)
    assert summary["complete"], summary
    assert summary["claims"]["round"]["holders"] == [ONLY_ON]
    mine = [b for b in heard if getattr(b, "mission", None) == mid]
    errors = [b for b in mine if isinstance(b, Event) and b.event == EventType.ERROR]
    failed = [e.robot for e in errors]
    assert failed and ONLY_ON not in failed and len(set(failed)) == len(failed), failed  # each said so once
    assert all(f"behaviour '{ELSEWHERE}:patrol' cannot be loaded" in e.detail for e in errors), errors
    rounds = [b for b in mine if isinstance(b, Round) and b.reason == "behaviour_missing"]
    assert sorted(r.caller for r in rounds) == sorted(failed), rounds  # each handed it over
    assert rounds[-1].winner == ONLY_ON
    for r in rounds:  # a robot that could not run it bids for it no more (fitness 0, unavailable)
        gave_up = failed[:failed.index(r.caller) + 1]
        assert not [b.robot for b in r.bids if b.robot in gave_up and (b.available or b.fitness > 0)], r.bids
    claims = [b for b in mine if isinstance(b, Claim) and b.state == ClaimState.HELD]
    for rid in failed:  # held in one epoch only (the plan's or a hand-over's), never again after saying so
        assert len({c.epoch for c in claims if rid in c.holders}) == 1, [(c.epoch, c.holders) for c in claims]
    statuses = sw.tool().statuses(timeout=2.0)
    for rid in failed:  # it never set off
        start = load_fleet(FLEET).robot(rid).pose
        assert math.hypot(statuses[rid].x - start.x, statuses[rid].y - start.y) < 0.05, statuses[rid]


@pytest.mark.slow
def test_on_peers_decentralized_a_killed_patroller_is_taken_over_and_the_round_completed(peers: Swarm) -> None:
    _crash_and_complete(peers, "patrol-d", Mode.DECENTRALIZED)


@pytest.mark.slow
def test_on_peers_centralized_a_killed_patroller_is_taken_over_and_the_round_completed(peers: Swarm) -> None:
    peers.start_supervisor()
    deadline = time.monotonic() + 30
    while "supervisor" not in {k.rsplit("/", 1)[-1] for k in peers.session.alive(peers.keys.alive_all, timeout=1.0)}:
        assert time.monotonic() < deadline, "the supervisor never became alive"
    _crash_and_complete(peers, "patrol-c", Mode.CENTRALIZED)
