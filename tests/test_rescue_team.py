"""Physics decides the team: the pull starts with one robot and grows by calls for help, in both modes.

Grip-and-pull runs of the rescue (the dummy's place known from the mission) on the real mesh:
Zenoh peers on loopback, pymunk bodies behind the VirtualHal.  They pin the shape of the mass
sweep, not its numbers, each claim over at least three seeds: one robot pulls 300 g; 800 g takes
two; 1200 g is too heavy for one or two and moves once a third is added, by the decentralized help
auction and by the supervisor alike; a second puller does not speed a 300 g pull (the wheels'
speed bounds it); the two modes finish within noise of each other.  Thresholds come from the
claim (not pulled: not a tenth of the way) or the physics (no pull outruns its wheels), never
from a measured run.
"""

from __future__ import annotations

import math
import queue
import secrets
import statistics
import time
from dataclasses import replace

import pytest

from ubswarm_mesh import ruta
from ubswarm_mesh.clock import ManualClock
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.kb.model import Mission
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.supervisor import Supervisor
from ubswarm_mesh.wire.guard import Decoder, DropCounter
from ubswarm_mesh.wire.messages import (
    Claim,
    Command,
    Event,
    EventType,
    MissionSpec,
    Mode,
    RobotState,
    Status,
)
from ubswarm_sim.experiments.rescue import behaviours
from ubswarm_sim.experiments.rescue import scenario as rescue
from ubswarm_sim.run import compare as cmp

FLEET = "deploy/fleets/paper.toml"
MISSION = "sim/scenarios/rescue.toml"
SEEDS = (0, 1, 2)  # every shape claim holds on each of these, in both modes where it names them
# modes and seeds for the longer claims: each seed and each mode at least once
MIXED = [("decentralized", 0), ("centralized", 0), ("decentralized", 1), ("centralized", 2)]


def grip_and_pull(team: tuple[str, ...]) -> Mission:
    """Grip and pull only, by ``team``, the pull starting with one robot (the floor dropped)."""
    m = load_mission(MISSION)
    grip = replace(m.subtask("grip"), after=())
    m = replace(m, id="pull", subtasks=(grip, m.subtask("pull")))
    return cmp.team_mission(m, team, floor=1)


def pull_holders(res: object) -> list[list[str]]:
    return [c["holders"] for c in res.claims if c["subtask"] == "pull" and c["state"] == "held"]  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def fleet():  # type: ignore[no-untyped-def]
    return load_fleet(FLEET)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_one_robot_pulls_300_g_alone_in_both_modes(fleet, mode: str, seed: int) -> None:  # type: ignore[no-untyped-def]
    res = rescue.run_rescue(fleet, grip_and_pull(("R5",)), mode=mode, seed=seed, faults=(), dummy_mass_g=300,
                            max_time=200.0)
    assert res.complete and res.extra["success"] and res.extra["dummy_in_goal"], res.extra
    assert pull_holders(res)[-1] == ["R5"]
    assert not [e for e in res.events if e["event"] == "help"]  # it never needed help


@pytest.mark.parametrize("seed", SEEDS)
def test_1200_g_is_not_pulled_by_one_robot(fleet, seed: int) -> None:  # type: ignore[no-untyped-def]
    alone = rescue.run_rescue(fleet, grip_and_pull(("R5",)), mode="decentralized", seed=seed, faults=(),
                              dummy_mass_g=1200, max_time=90.0)
    assert not alone.complete
    assert abs(alone.extra["pulled_m"]) < 0.1 * alone.extra["pull_m"]  # it gripped and stalled
    help_calls = [e for e in alone.events if e["event"] == "help"]
    assert help_calls and help_calls[0]["robot"] == "R5"  # no encoder progress: it called for help


@pytest.mark.parametrize(("mode", "seed"), MIXED)
def test_1200_g_grows_the_pull_from_one_robot_to_three_by_calls_for_help(fleet, mode: str, seed: int) -> None:  # type: ignore[no-untyped-def]
    res = rescue.run_rescue(fleet, grip_and_pull(("R1", "R2", "R5")), mode=mode, seed=seed, faults=(),
                            dummy_mass_g=1200, max_time=400.0)
    assert res.complete and res.extra["success"], res.extra
    holders = pull_holders(res)
    assert len(holders[0]) == 1 and len(holders[-1]) == 3, holders  # started alone, grew to three
    helps = [e for e in res.events if e["event"] == "help" and e["subtask"] == "pull"]
    assert len(helps) >= 2  # each growth answered a puller whose encoders showed no progress
    help_rounds = [r for r in res.rounds if r["subtask"] == "pull" and r["reason"] == "help"]
    if mode == "centralized":  # no auction ran: the supervisor added the robots
        assert not help_rounds
    else:  # the help auction answered
        assert len(help_rounds) >= 2


@pytest.mark.parametrize(("mode", "seed"), MIXED)
def test_800_g_takes_two_pullers_and_a_free_third_is_not_added(fleet, mode: str, seed: int) -> None:  # type: ignore[no-untyped-def]
    """Waiting for a helper to grip is not being stuck: no call for a robot the pull does not need."""
    res = rescue.run_rescue(fleet, grip_and_pull(("R1", "R2", "R5")), mode=mode, seed=seed, faults=(), dummy_mass_g=800,
                            max_time=300.0)
    assert res.complete and res.extra["success"], res.extra
    assert len(pull_holders(res)[-1]) == 2
    assert len([e for e in res.events if e["event"] == "help"]) == 1


def pull_seconds(res: object) -> float:
    """How long the team pulled: from the last grip of the pull (its team ready) to the pull's done."""
    done = next(c["t"] for c in res.claims if c["subtask"] == "pull" and c["state"] == "done")  # type: ignore[attr-defined]
    grips = [e["t"] for e in res.team if e["type"] == "sync" and e["subtask"] == "pull"  # type: ignore[attr-defined]
             and e["kind"] == "gripped" and e["t"] <= done]
    return done - max(grips)


def _t95(n: int) -> float:
    """Student's t at 97.5 % for ``n`` paired samples (n - 1 degrees of freedom)."""
    return {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776}.get(n, 2.571 if n <= 6 else 1.96)


def _ci(d: list[float]) -> tuple[float, float]:
    """Mean of paired differences and the half-width of its 95 % confidence interval."""
    return statistics.fmean(d), _t95(len(d)) * statistics.stdev(d) / math.sqrt(len(d))


def test_a_second_puller_does_not_pull_300_g_faster_than_one(fleet) -> None:  # type: ignore[no-untyped-def]
    """Beyond the need, pullers add nothing: the wheels' speed, not their number, bounds the pull.

    Over three seeds: no pull is faster than its wheels allow (pull_m at the pull's speed), and two
    pullers are not faster than one beyond the seeds' noise (the paired difference's 95 % interval
    reaches zero or above)."""
    m = load_mission(MISSION)
    m = replace(m, id="pull", subtasks=(replace(m.subtask("grip"), after=()), m.subtask("pull")))
    fastest = float(m.param("pull_m", 2.5)) / behaviours.PullBehaviour.SPEED  # type: ignore[arg-type]
    d = []
    for seed in SEEDS:
        one = rescue.run_rescue(fleet, grip_and_pull(("R5",)), mode="decentralized", seed=seed, faults=(),
                                dummy_mass_g=300, max_time=200.0)
        two = rescue.run_rescue(fleet, cmp.team_mission(m, ("R1", "R5")), mode="decentralized", seed=seed, faults=(),
                                dummy_mass_g=300, max_time=300.0)
        assert one.extra["success"] and two.extra["success"], (seed, one.extra, two.extra)
        assert len(pull_holders(one)[-1]) == 1 and len(pull_holders(two)[-1]) == 2
        assert min(pull_seconds(one), pull_seconds(two)) >= fastest, (seed, pull_seconds(one), pull_seconds(two))
        d.append(pull_seconds(two) - pull_seconds(one))
    mean, half = _ci(d)
    assert mean + half >= 0.0, d  # two pullers are not faster than one beyond the noise


@pytest.mark.parametrize("seed", SEEDS)
def test_two_robots_cannot_pull_1200_g(fleet, seed: int) -> None:  # type: ignore[no-untyped-def]
    res = rescue.run_rescue(fleet, grip_and_pull(("R1", "R5")), mode="centralized", seed=seed, faults=(),
                            dummy_mass_g=1200, max_time=150.0)
    assert not res.complete and not res.extra["success"]
    assert abs(res.extra["pulled_m"]) < 0.1 * res.extra["pull_m"]
    assert len(pull_holders(res)[-1]) == 2  # it did grow to both, and both stalled


def test_the_supervisor_answers_help_with_the_fittest_free_robot(loopback_mesh, fleet) -> None:  # type: ignore[no-untyped-def]
    """A real session each for the supervisor and a listener; the supervisor's inputs are put on its
    queue as its subscribers would.  R2 is next to the dummy but holds the grip, R4 has no arm."""
    mesh = loopback_mesh(2)
    swarm = "t" + secrets.token_hex(4)
    sup = Supervisor(fleet, mesh[0], ManualClock(10.0), swarm=swarm, driven=True)
    got: queue.Queue[Command] = queue.Queue()
    dec = Decoder(DropCounter(clock=time.monotonic))
    mesh[1].subscribe(Keys(swarm).robots("cmd"), lambda k, p: got.put(dec.decode_or_drop(p, source=k, now=None).body))
    # the listener's token after its subscription (one session's declarations arrive in order): once the
    # supervisor's session sees it, the commands it publishes reach the listener
    tok = f"ubswarm/_sync{secrets.token_hex(3)}"
    mesh[1].declare_token(tok)
    mesh[0].wait_alive(tok, [tok], timeout=10)
    sup.start()
    m = replace(load_mission(MISSION), robots=("R1", "R2", "R4", "R5"))
    where = {"R1": (1.0, 1.0), "R2": (4.0, 4.0), "R4": (4.1, 3.9), "R5": (4.2, 3.6)}
    for rid, (x, y) in where.items():
        sup._q.put(("join", rid))
        sup._q.put(("msg", Status(rid, RobotState.IDLE, x, y, 0.0, 2000.0, 1.0)))
    sup._q.put(("msg", MissionSpec(m, Mode.CENTRALIZED)))
    sup.step()
    for sid, holders in (("navigate", ("R5",)), ("detect", ("R5",)), ("grip", ("R2",)), ("pull", ("R5",))):
        sup._q.put(("msg", Claim(m.id, sid, holders, 1.0, 50)))
    sup._q.put(("msg", Event("R1", EventType.HELP, m.id, "pull", "no encoder progress")))  # not a holder: stale
    sup.step()
    sup._q.put(("msg", Event("R5", EventType.HELP, m.id, "pull", "no encoder progress")))
    sup.step()
    deadline = time.monotonic() + 30.0
    sent: list[Command] = []
    while len([c for c in sent if c.epoch == 51]) < 2 and time.monotonic() < deadline:
        try:
            sent.append(got.get(timeout=1.0))
        except queue.Empty:
            pass
    grown = [c for c in sent if c.subtask == "pull" and c.epoch == 51]
    assert sorted(c.target for c in grown) == ["R1", "R5"], sent  # the caller keeps it, R1 joins
    assert all(dict(c.args)["holders"] == "R5,R1" for c in grown)
    assert not [c for c in sent if c.epoch > 51]  # the stale call added nobody
    pull = m.subtask("pull")
    views = {r.id: sup._robot_view(r) for r in fleet.robots}
    assert ruta.fitness(views["R2"], pull, m) > ruta.fitness(views["R1"], pull, m) > 0  # R2 fitter, but busy
    assert ruta.fitness(views["R4"], pull, m) == 0
    sup.stop()
