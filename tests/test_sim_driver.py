"""The lockstep driver: a seeded run repeats exactly; faults, kills and the barrier do what they say.

Real parts only: a real loopback Zenoh mesh (one session per proxy), real
pymunk physics, the real proxies and supervisor in driven mode.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.kb.model import Mission
from ubswarm_sim.run.barrier import DeliveryBarrier
from ubswarm_sim.run.driver import Fault, SimRun

FLEET = "deploy/fleets/paper.toml"
MISSION = "sim/scenarios/rescue.toml"


def small_mission() -> Mission:
    """Three sub-tasks of the rescue file with short times, generic behaviours (navigate, work)."""
    m = load_mission(MISSION)
    nav = replace(m.subtask("navigate"), duration_s=8.0)
    detect = replace(m.subtask("detect"), duration_s=10.0)
    grip = replace(m.subtask("grip"), duration_s=4.0, location=(1.5, 1.5))
    return replace(m, id="small", subtasks=(nav, detect, grip), budget_s=120.0)


def run_once(mode: str, seed: int, faults: tuple[Fault, ...] = ()) -> object:
    with SimRun(load_fleet(FLEET), small_mission(), mode=mode, seed=seed, faults=faults) as run:
        return run.run(max_time=60.0)


def test_centralized_run_repeats_exactly_with_the_same_seed() -> None:
    fault = (Fault(9.0, "R3", "fail", "cam"),)
    a = run_once("centralized", 7, fault)
    b = run_once("centralized", 7, fault)
    assert a.complete and b.complete
    assert a.timeline_key() == b.timeline_key()
    assert a.trajectories == b.trajectories
    assert a.estimates == b.estimates
    assert a.barrier["timeouts"] == 0 and b.barrier["timeouts"] == 0
    # the fault mattered: detect moved from R3 to another robot
    holders = [tuple(c["holders"]) for c in a.claims if c["subtask"] == "detect" and c["state"] == "held"]
    assert holders[0] == ("R3",) and holders[-1] != ("R3",)


def test_decentralized_run_repeats_and_a_different_seed_differs() -> None:
    a = run_once("decentralized", 3)
    b = run_once("decentralized", 3)
    c = run_once("decentralized", 4)
    assert a.complete
    assert a.timeline_key() == b.timeline_key() and a.trajectories == b.trajectories
    assert c.trajectories != a.trajectories  # the seed reaches the sensor noise


def test_killing_a_holder_moves_its_work_to_a_survivor() -> None:
    with SimRun(load_fleet(FLEET), small_mission(), seed=1, faults=(Fault(3.0, "R3", "kill"),)) as run:
        res = run.run(max_time=80.0)
    assert res.complete
    crash = [r for r in res.rounds if r["reason"] == "crash"]
    assert crash and crash[0]["winner"] not in ("", "R3")
    assert not run.alive("R3")
    assert res.barrier["timeouts"] == 0


def test_bad_faults_and_modes_are_refused_with_a_clear_message() -> None:
    fleet, m = load_fleet(FLEET), small_mission()
    with pytest.raises(ValueError, match="no robot 'R9'"):
        SimRun(fleet, m, faults=(Fault(1.0, "R9", "kill"),))
    with pytest.raises(ValueError, match="use one of"):
        Fault(1.0, "R1", "explode", "cam")
    with pytest.raises(ValueError, match="name the device"):
        Fault(1.0, "R1", "cover")
    with pytest.raises(ValueError, match="decentralized"):
        SimRun(fleet, m, mode="both")


def test_barrier_holds_deliveries_until_flushed_in_publication_order(loopback_mesh) -> None:  # type: ignore[no-untyped-def]
    mesh = loopback_mesh(2)
    barrier = DeliveryBarrier(timeout_s=10.0)
    a, b = barrier.session(mesh[0], "a"), barrier.session(mesh[1], "b")
    got: list[tuple[str, bytes]] = []
    b.subscribe("ubswarm/_t/**", lambda k, p: got.append((k, p)))
    import secrets

    tok = f"ubswarm/_sync{secrets.token_hex(3)}"
    mesh[0].declare_token(tok)
    mesh[1].wait_alive(tok, [tok], timeout=10)  # b's subscription has reached a
    for i in range(20):
        (a if i % 2 else b).publish(f"ubswarm/_t/{i % 3}", bytes([i]))
    assert barrier.wait()
    assert got == []  # held, not delivered, during the tick
    assert barrier.flush() == 20
    assert [p[0] for _, p in got] == list(range(20))
    assert barrier.stats.timeouts == 0 and barrier.stats.delivered == 20
