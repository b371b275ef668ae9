"""Auction decisions: exactly one deterministic winner; the shared initial allocation."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ubswarm_mesh import ruta
from ubswarm_mesh.auction import decide, decide_many, rank_key, valid
from ubswarm_mesh.kb.model import (
    Device,
    DeviceClass,
    Fleet,
    Mission,
    Pose,
    Robot,
    SubTask,
    WorkType,
)
from ubswarm_mesh.wire.messages import Bid


def bid(rid: str, u: float, f: float, available: bool = True) -> Bid:
    return Bid(rid, "m1", "grip", u, f, available)


def test_decide_ranks_by_utility_then_fitness_then_id() -> None:
    assert decide([bid("R2", 1.0, 5.0), bid("R1", 2.0, 1.0)]).robot == "R1"
    assert decide([bid("R2", 0.0, 5.0), bid("R1", 0.0, 4.0)]).robot == "R2"  # announcement instant
    assert decide([bid("R2", 1.0, 1.0), bid("R1", 1.0, 1.0)]).robot == "R1"


def test_unfit_bids_are_ignored() -> None:
    assert decide([]) is None
    assert decide([bid("R1", 9.0, 9.0, available=False), bid("R2", 0.0, 0.0)]) is None
    assert decide([bid("R1", float("nan"), 1.0), bid("R2", 0.1, 0.2)]).robot == "R2"
    assert decide([bid("R1", 1.0, 0.5), bid("R2", 0.1, 2.0)], min_fitness=1.0).robot == "R2"


def test_decide_many_distinct_robots() -> None:
    bids = [bid("R1", 1.0, 1.0), bid("R1", 3.0, 3.0), bid("R2", 2.0, 2.0), bid("R3", 0.5, 0.5)]
    assert [b.robot for b in decide_many(bids, 2)] == ["R1", "R2"]
    assert decide_many(bids, 2)[0].utility == 3.0  # a robot's better bid counts
    assert len(decide_many(bids, 5)) == 3
    with pytest.raises(ValueError):
        decide_many(bids, 0)


def test_mixed_subtasks_refused() -> None:
    with pytest.raises(ValueError, match="more than one"):
        decide([bid("R1", 1, 1), Bid("R2", "m1", "pull", 1, 1)])


bids_st = st.lists(
    st.builds(bid, st.sampled_from([f"R{k}" for k in range(6)]),
              st.floats(0, 10, allow_nan=False) | st.sampled_from([0.0, 1.0]),
              st.floats(0, 10, allow_nan=False) | st.sampled_from([0.0, 1.0]), st.booleans()),
    max_size=12)


@given(bids=bids_st, data=st.data())
def test_one_winner_with_max_key_permutation_invariant(bids: list[Bid], data: st.DataObject) -> None:
    w = decide(bids)
    ok = [b for b in bids if valid(b)]
    if not ok:
        assert w is None
        return
    assert w is not None and w in ok
    assert all(rank_key(w) <= rank_key(b) for b in ok)
    assert decide(data.draw(st.permutations(bids))) == w
    many = decide_many(bids, 3)
    assert many[0] == w and len({b.robot for b in many}) == len(many) == min(3, len({b.robot for b in ok}))


def fleet_and_mission() -> tuple[Fleet, Mission]:
    def r(rid: str, cam: bool, x: float) -> Robot:
        devs = [Device("wheels", DeviceClass.SERVO, "FS90R", (5,), 200.0)]
        if cam:
            devs.append(Device("cam", DeviceClass.CAMERA, "ov7670", (), 150.0))
        return Robot(rid, "uno", "virtual", 1.0, 2000.0, 2500.0, tuple(devs), Pose(x, 0.0))

    fleet = Fleet("f", (r("R1", True, 0.0), r("R2", True, 8.0), r("R3", False, 1.0)))
    m = Mission("m1", "look", (
        SubTask("look", frozenset({WorkType.SENSING}), 30, location=(0.5, 0),
                requires=frozenset({DeviceClass.CAMERA})),
        SubTask("go", frozenset({WorkType.NAVIGATION}), 30, location=(9, 0))), budget_s=200)
    return fleet, m


def test_the_auction_picks_the_fittest_camera() -> None:
    fleet, m = fleet_and_mission()
    st = m.subtask("look")
    bids = [Bid(r.id, m.id, "look", ruta.utility(r, st, m, 0.0), ruta.fitness(r, st, m)) for r in fleet.robots]
    assert bids[2].fitness == 0.0  # R3 has no camera
    assert decide(bids).robot == "R1"  # nearer
