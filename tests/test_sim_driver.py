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


def run_once(mode: str, seed: int, faults: tuple[Fault, ...] = (), *, local_delivery: bool = True) -> object:
    with SimRun(load_fleet(FLEET), small_mission(), mode=mode, seed=seed, faults=faults,
                local_delivery=local_delivery) as run:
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


def test_in_process_delivery_gives_the_same_run_as_delivery_over_zenoh() -> None:
    fault = (Fault(9.0, "R3", "fail", "cam"), Fault(20.0, "R1", "kill"))
    a = run_once("decentralized", 5, fault)
    b = run_once("decentralized", 5, fault, local_delivery=False)
    assert a.complete and b.complete
    assert a.timeline_key() == b.timeline_key()
    assert a.trajectories == b.trajectories and a.estimates == b.estimates
    assert a.events == b.events and a.team == b.team
    assert a.barrier["delivered"] == b.barrier["delivered"] > 0
    assert a.barrier["timeouts"] == 0 and b.barrier["timeouts"] == 0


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
    mesh[1].declare_token(tok)  # after b's subscription: declarations from b reach a in order
    mesh[0].wait_alive(tok, [tok], timeout=10)  # so b's subscription has reached a
    for i in range(20):
        (a if i % 2 else b).publish(f"ubswarm/_t/{i % 3}", bytes([i]))
    assert barrier.wait()
    assert got == []  # held, not delivered, during the tick
    assert barrier.flush() == 20
    assert [p[0] for _, p in got] == list(range(20))
    assert barrier.stats.timeouts == 0 and barrier.stats.delivered == 20


def test_in_process_deliveries_keep_their_order_and_outside_tools_still_hear_and_speak(loopback_mesh) -> None:  # type: ignore[no-untyped-def]
    import secrets
    import threading
    import time

    mesh = loopback_mesh(3)
    outside = mesh[2]  # a dashboard: not one of the run's sessions
    barrier = DeliveryBarrier(timeout_s=10.0, inbound=("ubswarm/_t/cmd",))
    a, b = barrier.session(mesh[0], "a"), barrier.session(mesh[1], "b")
    got: list[tuple[str, bytes]] = []
    cmds: list[bytes] = []
    b.subscribe("ubswarm/_t/data/*", lambda k, p: got.append((k, p)))
    b.subscribe("ubswarm/_t/cmd", lambda k, p: cmds.append(p))
    assert barrier.local("ubswarm/_t/data/*") and not barrier.local("ubswarm/_t/**")
    heard: list[bytes] = []
    all_heard = threading.Event()

    def hear(_k: str, p: bytes) -> None:
        heard.append(p)
        if len(heard) == 20:
            all_heard.set()

    outside.subscribe("ubswarm/_t/data/*", hear)
    # each session's token after its subscriptions (declarations from one session arrive in order):
    # once every session sees every token, every subscription so far is known everywhere
    toks = [f"ubswarm/_sync{secrets.token_hex(3)}/{i}" for i in range(len(mesh))]
    for s, tok in zip(mesh, toks, strict=True):
        s.declare_token(tok)
    for s in mesh:
        for tok in toks:
            s.wait_alive(tok, [tok], timeout=10)
    for i in range(20):
        (a if i % 2 else b).publish(f"ubswarm/_t/data/{i % 3}", bytes([i]))
    assert barrier.wait()
    assert got == []  # held, not delivered, during the tick
    assert barrier.flush() == 20
    assert [p[0] for _, p in got] == list(range(20))
    assert all_heard.wait(10) and sorted(p[0] for p in heard) == list(range(20))  # still on Zenoh
    outside.publish("ubswarm/_t/cmd", b"stop")  # an outside tool's command reaches the run
    deadline = time.monotonic() + 10
    while barrier.stats.delivered < 21 and time.monotonic() < deadline:  # an unannounced delivery: no wait
        time.sleep(0.01)
    barrier.flush()
    assert cmds == [b"stop"]
