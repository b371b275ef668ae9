"""The rescue on the real mesh: the camera fault is survived in both modes; mass needs enough pullers.

Every proxy is its own Zenoh peer on loopback, the robots are pymunk bodies
behind the VirtualHal, and the behaviours see only what the HAL reports.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_sim.experiments.rescue import behaviours
from ubswarm_sim.experiments.rescue import scenario as rescue

FLEET = "deploy/fleets/paper.toml"
MISSION = "sim/scenarios/rescue.toml"


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_rescue_with_the_camera_fault_succeeds(mode: str) -> None:
    res = rescue.run_rescue(load_fleet(FLEET), load_mission(MISSION), mode=mode, seed=0)
    assert res.complete and res.extra["success"], res.extra
    assert res.extra["pulled_m"] >= 2.5 and res.extra["dummy_in_goal"]
    assert res.faults and res.faults[0]["t"] == pytest.approx(100.0, abs=0.11)
    # the covered camera was recognised from its dark frames, and detect moved on
    failed = [e for e in res.events if e["event"] == "sensor_failed"]
    assert failed and failed[0]["robot"] == "R3" and failed[0]["detail"] == "cam"
    assert 100.0 <= failed[0]["t"] <= 105.0
    detect = [c for c in res.claims if c["subtask"] == "detect" and c["state"] == "held"]
    assert detect[0]["holders"] == ["R3"] and detect[-1]["holders"] == ["R5"]
    if mode == "decentralized":  # by auction: R3 called for bids, R5 won
        rounds = [r for r in res.rounds if r["subtask"] == "detect" and r["reason"] == "sensor_failed"]
        assert rounds and rounds[0]["caller"] == "R3" and rounds[0]["winner"] == "R5"
    else:  # the supervisor re-planned: no auction, R5 assigned by the supervisor, which wrote the claim
        assert not res.rounds
        assert detect[-1]["by"] == "supervisor" and detect[-1]["epoch"] > detect[0]["epoch"]
    # the dummy was found by its own camera, close to where it lies
    assert res.extra["detection_error_m"] is not None and res.extra["detection_error_m"] < 0.3
    # every robot ends nearer the truth than the staging distance it grips from (further off, it
    # would miss the body): a bound from the approach's geometry, not from a measured run
    assert res.extra["pose_error_m"] is not None and res.extra["pose_error_m"] < behaviours.STAGE_M, res.extra


@pytest.mark.slow
def test_centralized_without_fault_both_pullers_grip_sync_and_pull() -> None:
    """Seed 0 used to fail: R5 gripped at its side slot close to the goal end and R2, the other
    puller, crept at the end slot into R5 (and the estimate's error) for ever, never syncing.
    (How many pull this seed is not the point: the team may grow when two lock; the number the
    mass needs is tested over seeds in test_rescue_team.)"""
    res = rescue.run_rescue(load_fleet(FLEET), load_mission(MISSION), mode="centralized", seed=0, faults=())
    assert res.complete and res.extra["success"], res.extra
    pull = [c for c in res.claims if c["subtask"] == "pull" and c["state"] == "held"]
    holders = set(pull[-1]["holders"])
    assert len(holders) >= 2 and {"R2", "R5"} <= holders  # the mission's two pullers among them
    gripped = [e for e in res.team if e["type"] == "sync" and e["kind"] == "gripped"]
    assert {e["robot"] for e in gripped} == holders  # every puller gripped and said so before the pull
    slots = {e["robot"]: e["slot"] for e in gripped}
    assert len(set(slots.values())) == len(slots) and min(slots.values()) >= 0  # at different slots
    assert [e for e in res.events if e["event"] == "subtask_done" and e["subtask"] == "pull"]


def test_a_robot_done_with_its_part_steps_off_the_dummys_way_to_the_goal() -> None:
    link = SimpleNamespace(goal=(1.7, 4.0), arena=(6.0, 6.0), odo=SimpleNamespace(x=3.2, y=3.9))
    spot = behaviours._clear_point(link, (4.2, 4.0))  # type: ignore[arg-type]
    assert spot is not None
    assert abs(spot[1] - 4.0) > behaviours.CORRIDOR_M and 1.7 <= spot[0] <= 3.4  # beside the way, on its side
    assert spot[1] < 4.0
    link.odo = SimpleNamespace(x=3.2, y=4.0 - behaviours.CORRIDOR_M - 0.05)
    assert behaviours._clear_point(link, (4.2, 4.0)) is None  # already clear  # type: ignore[arg-type]
    link.odo = SimpleNamespace(x=5.5, y=4.0)
    assert behaviours._clear_point(link, (4.2, 4.0)) is None  # beyond the pullers, not in the way  # type: ignore[arg-type]


def test_a_missed_slot_moves_on_to_one_no_teammate_holds() -> None:
    link = SimpleNamespace(rid="R2", slots={"R5": 1})
    ap = behaviours._Approach(0)
    assert ap._free_slot(link, 1) == 2  # type: ignore[arg-type]
    for _ in range(behaviours.SLOT_TRIES):
        ap._missed(link, 10.0, "test")  # type: ignore[arg-type]
    assert ap.slot == 2 and ap.phase == "back" and ap.attempts == behaviours.SLOT_TRIES
    link.slots = {"R5": 0, "R1": 2, "R2": 1}  # its own record does not block it
    assert ap._free_slot(link, 1) == 1  # type: ignore[arg-type]


def test_rescue_mission_fault_and_behaviours_come_from_the_mission_file() -> None:
    m = load_mission(MISSION)
    f = rescue.mission_fault(m)
    assert f is not None and (f.t, f.robot, f.kind, f.device) == (100.0, "R3", "cover", "cam")
    named = dict(rescue.with_behaviours(m).param("behaviours"))  # type: ignore[arg-type]
    assert named == {"navigate": "rescue.search", "detect": "rescue.detect", "grip": "rescue.grip",
                     "pull": "rescue.pull"}


@pytest.mark.parametrize(("team", "seed", "was"), [
    (("R2", "R3", "R5"), 7, "the team turned about the body and the pull ended 2.40 m out"),
    (("R2", "R3", "R5"), 6, "a helper drove on into an obstacle, its odometry went 1 m off, it never gripped"),
], ids=["seed7-pull-ended-short", "seed6-never-gripped"])
def test_seed_sweep_runs_that_once_failed_pull_the_dummy_the_whole_way(team: tuple[str, ...], seed: int,
                                                                        was: str) -> None:
    from ubswarm_sim.run.compare import team_mission

    res = rescue.run_rescue(load_fleet(FLEET), team_mission(load_mission(MISSION), team), mode="decentralized",
                            seed=seed, faults=())
    assert res.complete and res.extra["success"], (was, res.extra)  # success: pulled pull_m, or in the goal


@pytest.mark.slow
@pytest.mark.parametrize(("team", "mode", "seed", "was"), [
    (("R1", "R2", "R3", "R5"), "centralized", 11,
     "the searching R3 pushed the idle R5 1.5 m; an idle robot read no encoders, R5 never gripped"),
    (("R1", "R2", "R3", "R4", "R5"), "centralized", 11, "the same push of the idle R5"),
    (("R1", "R2", "R3", "R5"), "decentralized", 11,
     "the helper R2 turned in place against what wedged it, for ever; the pull waited for its grip"),
    (("R1", "R2", "R3", "R4", "R5"), "decentralized", 11, "the same wedged turn of R2"),
    (("R1", "R2", "R3", "R5"), "decentralized", 14, "the same wedged turn of R2"),
    (("R1", "R2", "R3", "R5"), "decentralized", 12,
     "detect's estimate was 0.65 m off; R5 crept through it slot after slot, gripped at 357 s, out of budget"),
], ids=["seed11-cen-idle-pushed", "seed11-cen5-idle-pushed", "seed11-dec-wedged-turn", "seed11-dec5-wedged-turn",
        "seed14-dec-wedged-turn", "seed12-dec-estimate-refuted"])
def test_seeds_10_to_19_runs_that_once_failed_pull_the_dummy_home(team: tuple[str, ...], mode: str, seed: int,
                                                                 was: str) -> None:
    """The pull starting with one robot (the sweep's floor 1), 800 g, no fault."""
    from ubswarm_sim.run.compare import team_mission

    res = rescue.run_rescue(load_fleet(FLEET), team_mission(load_mission(MISSION), team, floor=1), mode=mode,
                            seed=seed, faults=())
    assert res.complete and res.extra["success"] and res.extra["dummy_in_goal"], (was, res.extra)


@pytest.mark.slow
def test_seed_22_of_the_400_sweep_five_robots_decentralized_pulls_the_dummy_its_whole_distance() -> None:
    """R5 gripped with its own pose 0.86 m off, and its grip's report sent the helpers R2 and R1 to
    slots round the wrong point, where they crept through nothing until the budget ran out (the pull
    moved the body 0.11 m).  Now a helper whose jaws go through a teammate's grip report scans for
    the body.  (The pull still ends outside the goal zone: the team's estimates are that far off.)"""
    from ubswarm_sim.run.compare import team_mission

    res = rescue.run_rescue(load_fleet(FLEET), team_mission(load_mission(MISSION), ("R1", "R2", "R3", "R4", "R5"), floor=1),
                            mode="decentralized", seed=22, faults=())
    assert res.complete and res.extra["success"], res.extra


class _WedgedHal:
    """Wheels that take commands and go nowhere (the robot is wedged), a gripper that stays open."""

    def __init__(self) -> None:
        self.wheels: list[tuple[float, float]] = []

    def write(self, dev: str, value: object) -> None:
        if dev == "wheels":
            self.wheels.append(value)  # type: ignore[arg-type]

    def read(self, dev: str) -> object:
        return False


def test_an_approach_whose_turn_is_blocked_misses_and_backs_off_instead_of_turning_for_ever() -> None:
    """Seeds 11 and 14: a helper aiming at the body turned against what wedged it until the run's end."""
    hal = _WedgedHal()
    ctx = SimpleNamespace(notes={}, hal=hal, robot=SimpleNamespace(speed_mps=0.2))
    link = SimpleNamespace(rid="R2", slots={"R5": 0}, goal=(1.7, 4.0), odo=SimpleNamespace(x=4.3, y=3.35, theta=2.0),
                           estimate=lambda: (4.2, 4.0), front_range=lambda: 0.5)
    ap = behaviours._Approach(1)
    ap.placed, ap.phase, ap.face = True, "aim", 1.4
    t, phases = 100.0, []
    while t < 100.0 + 3 * behaviours.STALL_S:
        ap.step(ctx, link, t, "gripper")  # type: ignore[arg-type]
        phases.append(ap.phase)
        t += 0.1
        if ap.phase == "back":
            break
    assert any(abs(w) >= 0.3 for _v, w in hal.wheels)  # it did try to turn
    assert "back" in phases and ap.attempts == 1  # then counted a miss and backed off
    first_back = phases.index("back")
    assert 0.1 * first_back >= behaviours.STALL_S - 0.2  # not before the stall window


def test_jaws_that_crept_through_the_estimate_refute_it() -> None:
    """Seed 12: the team's estimate was 0.65 m off and R5's jaws went through it; the body would have
    stopped them half its width short of its middle."""
    width = 0.15
    assert behaviours.estimate_refuted(0.03, width)
    assert not behaviours.estimate_refuted(0.5 * width, width)  # at the face: a near miss, not a refutation
    assert not behaviours.estimate_refuted(0.3, width)
    assert not behaviours.estimate_refuted(math.inf, width)  # never crept


def test_the_scans_of_an_approach_are_bounded() -> None:
    done = 0
    while behaviours.scans_left(done):  # each scan is one turn in place, bounded in time
        done += 1
        assert done <= 100
    assert done == behaviours.MAX_SCANS


def test_only_a_robot_that_never_gripped_the_body_scans_for_it() -> None:
    """Seed 2 at 300 g: two pullers let go to grip elsewhere and crept through the pullers' estimate;
    scanning there, each took the other (or the third puller) for the body.  A helper that never
    gripped it scans, also when a teammate holds it (seed 22 of the 400-run sweep)."""
    width = 0.15
    assert behaviours.scan_for_body(0.02, width, 0, gripped_before=False)
    assert not behaviours.scan_for_body(0.02, width, 0, gripped_before=True)
    assert not behaviours.scan_for_body(0.2, width, 0, gripped_before=False)  # not refuted
    assert not behaviours.scan_for_body(0.02, width, behaviours.MAX_SCANS, gripped_before=False)


def _scan(origin: tuple[float, float], faces: dict[float, float], plan_r: float = 1.6,
          steps: int = 72) -> list[tuple[float, float, float, float, float]]:
    """A turn in place at ``origin``: every beam reads the plan's wall at ``plan_r``, except those
    within 9 degrees of a heading of ``faces`` (heading -> range of what stands there)."""
    out = []
    for k in range(steps):
        a = -math.pi + 2 * math.pi * k / steps
        r = next((rr for h, rr in faces.items() if abs(behaviours._wrap(a - h)) < math.radians(9)), plan_r)
        out.append((origin[0], origin[1], a, r, plan_r))
    return out


def test_a_scan_takes_the_nearest_echo_the_plan_does_not_explain_for_the_body() -> None:
    depth = 0.075
    south = _scan((4.0, 4.6), {-math.pi / 2: 0.55})
    x, y = behaviours.body_from_scan(south, [], depth)  # type: ignore[misc]
    assert x == pytest.approx(4.0, abs=0.02) and y == pytest.approx(4.6 - 0.55 - depth, abs=0.02)
    # a teammate standing where it said is not the body, however near
    both = _scan((4.0, 4.6), {-math.pi / 2: 0.55, 0.0: 0.3})
    x, y = behaviours.body_from_scan(both, [(4.35, 4.6)], depth)  # type: ignore[misc]
    assert y < 4.1
    assert behaviours.body_from_scan(both, [], depth)[0] > 4.2  # type: ignore[index]  # unknown: the nearest
    # only the plan's walls, or an echo beyond SCAN_NEAR_M: nothing found, the estimate stays
    assert behaviours.body_from_scan(_scan((4.0, 4.6), {}), [], depth) is None
    assert behaviours.body_from_scan(_scan((4.0, 4.6), {1.0: behaviours.SCAN_NEAR_M + 0.1}), [], depth) is None
    # a wall nearer than the far one: read as the plan says, it is no body
    assert behaviours.body_from_scan(_scan((4.0, 4.6), {}, plan_r=0.5), [], depth) is None


def test_a_pull_waits_for_a_helper_that_has_not_gripped_a_bounded_time() -> None:
    wait = behaviours.pull_waits_for
    holders, w = ("R5", "R2"), 60.0
    assert wait(holders, {"R5"}, 0.0, w, pulled_before=True) == {"R2"}
    assert wait(holders, {"R5"}, 59.9, w, pulled_before=True) == {"R2"}
    assert wait(holders, {"R5"}, 60.0, w, pulled_before=True) == frozenset()  # a helper on its way: wait_s
    assert wait(holders, {"R5"}, 60.0, w, pulled_before=False) == {"R2"}  # the team's first grips: longer
    assert wait(holders, {"R5"}, 120.0, w, pulled_before=False) == frozenset()
    assert wait(holders, {"R5", "R2"}, 0.0, w, pulled_before=False) == frozenset()  # all gripped: pull
    assert wait(("R5", "R2", "R1"), {"R5", "R1", "R3"}, 5.0, w, pulled_before=True) == {"R2"}
    for waited in (0.0, 1.0, 10.0, 100.0, 1000.0):  # bounded: never waits past twice wait_s
        assert not wait(holders, set(), waited, w, pulled_before=False) or waited < 2 * w


@pytest.mark.slow
@pytest.mark.timeout(1200)  # six whole missions
def test_at_300_g_the_two_modes_finish_within_noise_of_each_other_over_seeds() -> None:
    """The paper's shape: decentralized costs no more than the seeds' own spread.  Paired by seed
    over seeds 0-2 (seed 0 once made decentralized 259 s slower: one tick's shift of the random
    draws, then dead reckoning lost the body), the difference's 95 % interval (Student's t)
    reaches zero.  Each mode also pulls every seed home."""
    from ubswarm_sim.run.compare import mode_differences

    fleet, mission = load_fleet(FLEET), load_mission(MISSION)
    records = []
    for seed in (0, 1, 2):
        for mode in ("centralized", "decentralized"):
            r = rescue.run_rescue(fleet, mission, mode=mode, seed=seed, faults=(), dummy_mass_g=300)
            assert r.complete and r.extra["success"], (seed, mode, r.extra)
            records.append({"team": "all", "fault": "none", "mass_g": 300, "mode": mode, "seed": seed,
                            "success": True, "completion_time_s": r.completed_at})
    (d,) = mode_differences(records)
    assert d["pairs"] == 3
    assert abs(d["diff_mean_s"]) <= d["diff_ci95_s"], d  # within the noise of the seeds


def test_a_stuck_team_regrips_last_gripper_first_then_the_one_before_it() -> None:
    """The rule ends: each puller lets go at most ``most`` times, then it is never asked again."""
    nxt = behaviours.next_to_regrip
    order, holders = ["R5", "R2", "R1"], ("R5", "R2", "R1")
    assert nxt(order, holders, {}, 2) == "R1"
    assert nxt(order, holders, {"R1": 1}, 2) == "R1"
    assert nxt(order, holders, {"R1": 2}, 2) == "R2"  # R1 tried its share: the lock may be R2's
    assert nxt(order, holders, {"R1": 2, "R2": 2}, 2) == "R5"
    assert nxt(order, holders, {"R1": 2, "R2": 2, "R5": 2}, 2) is None
    assert nxt(["R3", *order], holders, {}, 2) == "R1"  # who gripped but does not pull is not asked
    assert nxt(["R5", "R2", "R1", "R3"], holders, {}, 2) == "R1"
    assert nxt(order, ("R5", "R2"), {}, 2) == "R2"  # R1 has not gripped again: the lock is the others'
    # played out: whoever it names lets go once more; the rule names nobody after len(holders) * most turns
    counts: dict[str, int] = {}
    for _turn in range(len(holders) * 2):
        who = nxt(order, holders, counts, 2)
        assert who is not None
        counts[who] = counts.get(who, 0) + 1
    assert nxt(order, holders, counts, 2) is None
