"""The mapping experiment: sensing pieces on a real virtual robot, the base station on a
real mesh, and both of the paper's experiments end to end (marked slow)."""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ubswarm_mesh.clock import ManualClock
from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb import load_fleet_for, load_mission
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.behaviours import factory_for
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import RangeReading, RobotState, Scan, Status
from ubswarm_mesh.wire.qos import qos_for
from ubswarm_sim.estimation.ekf import OdometryParams, PoseEKF, RangeSensor
from ubswarm_sim.estimation.mapper import Mapper
from ubswarm_sim.experiments.mapping.basestation import BaseStation, insert_beam
from ubswarm_sim.experiments.mapping.explore import (
    ConeMap,
    GridWalls,
    MappingConfig,
    _fuse,
    distance_field,
    explore,
    read_range,
)
from ubswarm_sim.experiments.mapping.scenario import run_mapping, with_explore
from ubswarm_sim.world.hal import VirtualHal
from ubswarm_sim.world.world import World

ROOT = Path(__file__).resolve().parents[1]


def mission(name: str):
    return load_mission(ROOT / "sim" / "scenarios" / f"{name}.toml")


# --------------------------------------------------------------------------- pieces


def test_scenario_config_and_behaviours_from_the_mission_files() -> None:
    m1, m2 = mission("mapping-exp1"), mission("mapping-exp2")
    c1, c2 = MappingConfig.from_mission(m1), MappingConfig.from_mission(m2)
    assert (c1.fuse, c2.fuse) == ("ultrasonic", "average")
    assert c1.building_m == (8.0, 6.0) and c1.zero_retries == 5
    assert c1.region((2.0, 1.5)) == (0.0, 0.0, 4.0, 3.0)
    for m in (m1, m2):
        for st in m.subtasks:
            assert factory_for(m, st) is explore
    bad = replace(m1, params=tuple(sorted({**dict(m1.params), "fuse": "median"}.items())))
    with pytest.raises(ConfigError, match="fuse"):
        MappingConfig.from_mission(bad)
    plain = replace(m1, params=())
    assert all(factory_for(with_explore(plain), st) is explore for st in m1.subtasks)


def test_zero_readings_are_retried_counted_and_never_returned() -> None:
    m = mission("mapping-exp1")
    robot = load_fleet_for(m).robot("M1")  # top_us is a URM V3.2
    world = World.from_layout("building", seed=3)
    hal = VirtualHal(world, robot)
    hal.open()
    hal.set_attributes("top_us", zero_rate=0.5)
    zeros, got = 0, []
    for _ in range(200):
        r, z = read_range(hal, "top_us", retries=5)
        zeros += z
        if r is not None:
            got.append(r)
    assert zeros > 50  # about one read in two was 0 and was repeated
    assert got and min(got) > 0.0
    assert len(got) >= 190  # six zeros in a row are rare
    hal.set_attributes("top_us", zero_rate=1.0)
    assert read_range(hal, "top_us", retries=3) == (None, 4)


def test_fusing_overlapping_beams_weights_by_variance_and_keeps_disagreements() -> None:
    top = RangeSensor("top_us", 0.0, 0.0, math.pi / 2, max_range=5.0, sigma=0.01, sigma_rel=0.0)
    side = RangeSensor("sonar_left", 0.0, 0.08, math.pi / 2, max_range=6.45, sigma=0.03, sigma_rel=0.0)
    # the sonar sits 8 cm nearer the wall: its 0.92 m is the top sensor's 1.00 m
    fused = _fuse([(top, 1.02, math.radians(7.5)), (side, 0.92, math.radians(15))])
    assert len(fused) == 1
    s, r, cone = fused[0]
    assert s.name == "top_us+sonar_left" and cone == pytest.approx(math.radians(7.5))
    assert r == pytest.approx((1.02 / 0.01**2 + 1.00 / 0.03**2) / (1 / 0.01**2 + 1 / 0.03**2))
    assert s.sigma < 0.01
    apart = _fuse([(top, 2.0, math.radians(7.5)), (side, 0.5, math.radians(15))])
    assert [b[1] for b in apart] == [2.0, 0.5]
    ahead = replace(top, angle=0.0)
    assert len(_fuse([(ahead, 1.0, 0.1), (side, 1.0, 0.26)])) == 2  # different directions


def test_a_wide_beam_frees_its_cone_and_draws_no_wall() -> None:
    m = Mapper((0.0, 0.0, 4.0, 4.0), 0.05)
    sonar = RangeSensor("sonar", max_range=6.45, min_range=0.15)
    for _ in range(3):
        assert insert_beam(m, (0.5, 2.0, 0.0), sonar, 2.0, math.radians(15))
    assert not m.occupied_mask().any()
    assert m.free_mask().sum() > 3 * int(1.5 / 0.05)
    us = RangeSensor("us", max_range=5.0, min_range=0.04)
    assert insert_beam(m, (0.5, 2.0, 0.0), us, 2.0, math.radians(7.5))
    assert len(m.wall_points()) == 1
    assert not insert_beam(m, (0.5, 2.0, 0.0), us, 0.0, math.radians(7.5))  # the URM's zero


def test_cone_map_reads_the_nearest_echo_across_the_cone() -> None:
    m = Mapper((0.0, 0.0, 4.0, 4.0), 0.05)
    us = RangeSensor("us", max_range=5.0)
    for k in range(-20, 21):  # a wall along x = 3
        insert_beam(m, (1.0, 2.0 + 0.05 * k, 0.0), us, 2.0)
    ray = ConeMap(m)
    assert ray.ray_cast(1.0, 2.0, 0.0, 5.0) == pytest.approx(2.0, abs=0.05)
    slanted = ray.ray_cast(1.0, 2.0, math.radians(20), 5.0)
    assert slanted == pytest.approx(2.0 / math.cos(math.radians(20)), abs=0.06)
    assert ConeMap(m, math.radians(25)).ray_cast(1.0, 2.0, math.radians(20), 5.0) < slanted - 0.05
    assert math.isinf(ray.ray_cast(1.0, 2.0, math.pi, 5.0))


class _Echoes:
    """A robot's working map built by hand: the grid plus the echoes it keeps (as
    RobotMapping does), each with the std of the pose it was seen from."""

    def __init__(self) -> None:
        self.map = Mapper((0.0, 0.0, 6.0, 4.0), 0.05)
        self.xy = np.zeros((*self.map.shape, 2))
        self.sigma = np.full(self.map.shape, np.inf)

    def see(self, origin: tuple[float, float], point: tuple[float, float], sigma: float = 0.02) -> None:
        """Three readings of ``point`` from ``origin`` (three make its beam's cells free)."""
        dx, dy = point[0] - origin[0], point[1] - origin[1]
        for _ in range(3):
            self.map.insert_ray(origin[0], origin[1], math.atan2(dy, dx), math.hypot(dx, dy), 5.0)
        row, col = (int(v) for v in self.map.cell_of(*point))
        self.xy[row, col] = point
        self.sigma[row, col] = min(self.sigma[row, col], sigma)

    def walls(self, half_cone: float = 0.0) -> GridWalls:
        return GridWalls(self.map, self.xy, self.sigma, self.map.free_mask(), half_cone=half_cone)


def test_grid_walls_match_a_reading_to_the_straight_wall_its_echoes_form() -> None:
    e = _Echoes()
    for y in np.arange(1.5, 2.55, 0.05):  # the wall x = 3.02, seen from (1, 2)
        e.see((1.0, 2.0), (3.02, float(y)), sigma=0.03)
    wall = e.walls().local(1.0, 2.0, 0.05, 2.0, 5.0)
    assert wall is not None
    assert wall.normal == pytest.approx((-1.0, 0.0), abs=1e-6)
    assert wall.point[0] == pytest.approx(3.02)  # the echoes' place, not the cells' centres
    assert wall.shared_sigma == pytest.approx(0.03) and wall.sigma < 0.005
    # and a robot 10 cm off localises against it, no further than the wall is known
    us = RangeSensor("us", max_range=5.0)
    f = PoseEKF(OdometryParams(64, 0.033, 0.14), (1.1, 2.0, 0.0), cov0=(0.1**2, 0.1**2, 0.02**2))
    res = f.update_range(us, 2.02, e.walls())
    assert res.accepted, res
    assert f.pose.x < 1.03 and f.cov[0, 0] >= 0.03**2
    assert e.walls().local(1.0, 2.0, 0.05, 1.5, 5.0) is None  # nothing kept within 30 cm of its end


def test_grid_walls_range_a_wall_seen_from_both_sides_on_the_face_the_beam_meets() -> None:
    e = _Echoes()
    for y in np.arange(1.5, 2.55, 0.05):  # a 10 cm wall round x = 3, both faces mapped
        e.see((1.0, 2.0), (2.95, float(y)))
        e.see((5.0, 2.0), (3.05, float(y)))
    west = e.walls().local(1.0, 2.0, 0.0, 1.95, 5.0)
    east = e.walls().local(5.0, 2.0, math.pi, 1.95, 5.0)
    assert west is not None and east is not None
    assert west.point[0] == pytest.approx(2.95) and west.normal[0] == pytest.approx(-1.0)
    assert east.point[0] == pytest.approx(3.05) and east.normal[0] == pytest.approx(1.0)


def test_grid_walls_match_no_corner_no_unseen_side_and_no_wall_a_sonar_meets_edge_on() -> None:
    e = _Echoes()
    for k in range(8):  # a corner: x = 3 going north from y = 2, y = 2 going west from x = 3
        e.see((1.5, 3.0), (3.0, 2.0 + 0.04 * k))
        e.see((1.5, 3.0), (3.0 - 0.04 * k, 2.0))
    assert e.walls().local(1.5, 3.0, math.atan2(-1.0, 1.5), math.hypot(1.5, 1.0), 5.0) is None
    bare = _Echoes()
    for y in np.arange(1.5, 2.55, 0.05):  # echoes kept but nothing seen free in front of them
        row, col = (int(v) for v in bare.map.cell_of(3.0, float(y)))
        bare.xy[row, col], bare.sigma[row, col] = (3.0, float(y)), 0.02
    assert bare.walls().local(1.0, 2.0, 0.0, 2.0, 5.0) is None
    straight = _Echoes()
    for y in np.arange(1.0, 3.05, 0.05):
        straight.see((1.0, 2.0), (3.0, float(y)))
    cone = math.radians(15)
    assert straight.walls(cone).local(1.0, 2.0, math.radians(10), 2.0, 6.0) is not None
    assert straight.walls(cone).local(1.0, 2.0, math.radians(25), 2.2, 6.0) is None


def test_distance_field_goes_round_a_wall_and_not_through_it() -> None:
    passable = np.ones((20, 20), bool)
    passable[0:15, 10] = False
    d = distance_field(passable, (2, 2))
    assert d[2, 2] == 0 and d[2, 5] == 3
    assert d[2, 12] > 10  # round the end of the wall at row 15
    passable[15:, 10] = False
    assert distance_field(passable, (2, 2))[2, 12] == -1


def test_base_station_maps_scans_from_the_mesh_and_refuses_zeros(loopback_mesh) -> None:
    mesh = loopback_mesh(2)
    clock = ManualClock()
    keys = Keys("maptest")
    base = BaseStation(mesh.sessions[1], "maptest", (0.0, 0.0, 4.0, 4.0), clock)
    base.start()
    arrived = threading.Event()
    mesh.sessions[1].subscribe(keys.robots("scan"), lambda k, p: arrived.set())
    # declarations of one session arrive in order: once its later token is seen,
    # its subscriptions are known and best-effort scans are not sent into the void
    sync = f"{keys.prefix}/_sync"
    mesh.sessions[1].declare_token(sync)  # the session keeps it until closed
    mesh.sessions[0].wait_alive(sync, {sync}, timeout=30.0)
    readings = (
        RangeReading("top_us", 2.0, 5.0),
        RangeReading("top_us", 0.0, 5.0, angle=0.5),  # the URM's zero: a robot that forgot to retry
        RangeReading("sonar_left", 1.0, 6.45, y=0.08, angle=math.pi / 2, half_cone=math.radians(15)),
    )
    scan = Scan("M1", 0.0, 1.0, 1.0, 0.0, (1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4), readings, zeros=7)
    s0 = mesh.sessions[0]
    env = codec.envelope(scan, "M1", 1, 0.0, rate_hz=10.0)
    s0.publish(keys.scan("M1"), codec.encode(env), qos_for(env.category, env.priority))
    wrong = codec.envelope(scan, "M1", 2, 0.0, rate_hz=10.0)  # M1's scan on M2's key
    s0.publish(keys.scan("M2"), codec.encode(wrong), qos_for(wrong.category, wrong.priority))
    status = codec.envelope(Status("M1", RobotState.IDLE, 0.0, 0.0, 0.0, 1.0, 1.0), "M1", 3, 0.0)  # not a scan
    s0.publish(keys.scan("M1"), codec.encode(status), qos_for(status.category, status.priority))
    ok = codec.envelope(replace(scan, t=0.1), "M1", 4, 0.1, rate_hz=10.0)
    s0.publish(keys.scan("M1"), codec.encode(ok), qos_for(ok.category, ok.priority))
    assert arrived.wait(10.0)
    until = time.monotonic() + 10.0  # generous: the four samples arrive in milliseconds
    while base.seen + base.drops.total < 4 and time.monotonic() < until:
        time.sleep(0.01)
    base.step()
    assert base.received == 2 and base.drops.total == 2
    assert base.inserted == 4 and base.refused == 2 and base.shortest == 1.0
    assert len(base.mapper.wall_points()) == 1  # only the narrow beam's echo is a wall
    assert base.robot_zeros == {"M1": 7}
    assert base.trajectories()["M1"].shape == (2, 3)
    base.stop()


# --------------------------------------------------------------------------- whole experiments


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    out = {}
    for name in ("mapping-exp1", "mapping-exp2"):
        m = mission(name)
        out[name] = run_mapping(load_fleet_for(m), m, seed=1, out_dir=tmp_path_factory.mktemp(name))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mapping-exp1", "mapping-exp2"])
def test_a_mapping_run_on_the_mesh_builds_a_good_map(runs: dict[str, dict], name: str) -> None:
    s = runs[name]
    assert s["complete"], s["held"]
    assert set(s["held"]) == {st.id for st in mission(name).subtasks}
    assert s["scans_received"] >= s["scans_sent"] - len(s["robots"])  # all but the last tick's
    series = json.loads((Path(s["out_dir"]) / "run.json").read_text())["series"]
    cov = series["coverage"]
    assert cov[0] < 0.2 and cov[len(cov) // 4] < cov[len(cov) // 2] < cov[-1]
    assert s["coverage"] >= 0.9 and s["time_to_90_s"] is not None
    assert s["wall_points"] > 500
    assert s["wall_error_mean_m"] < 0.06  # measured 1.4 cm
    assert s["wall_error_max_m"] < 0.6  # measured 12-18 cm: ghosts of robots and door jambs
    assert (Path(s["out_dir"]) / "map.png").stat().st_size > 10_000


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mapping-exp1", "mapping-exp2"])
def test_on_seeds_1_to_3_the_ekf_uses_ranges_and_beats_odometry_averaged_over_robots(
    runs: dict[str, dict], name: str
) -> None:
    # every robot corrects with over 50 range readings (not just dead reckoning); the lockstep
    # simulation is chaotic, a seed is one set of paths: so three of them
    m = mission(name)
    for s in [runs[name]] + [run_mapping(load_fleet_for(m), m, seed=seed) for seed in (2, 3)]:
        pose = s["pose_error"]
        assert all(p["range_updates_accepted"] > 50 for p in pose.values()), (s["seed"], pose)
        ekf = np.mean([p["ekf_mean_m"] for p in pose.values()])
        odo = np.mean([p["odometry_mean_m"] for p in pose.values()])
        assert ekf < odo, (s["seed"], pose)


@pytest.mark.slow
def test_side_sonars_map_at_least_as_well(runs: dict[str, dict]) -> None:
    one, two = runs["mapping-exp1"], runs["mapping-exp2"]
    faster = two["time_to_90_s"] <= one["time_to_90_s"]
    finer = two["wall_error_mean_m"] <= one["wall_error_mean_m"]
    assert faster or finer, (one, two)


@pytest.mark.slow
def test_zero_reading_fault_never_reaches_the_map(tmp_path: Path) -> None:
    m = mission("mapping-exp1")

    def flaky(hals) -> None:
        hals["M1"].set_attributes("top_us", zero_rate=0.4)

    s = run_mapping(load_fleet_for(m), m, seed=2, max_time=25.0, tweak=flaky)
    assert s["zero_readings"]["M1"] > 100
    assert s["readings_refused_at_base"] == 0
    assert s["shortest_mapped_range_m"] > 0.0
    assert s["wall_points"] > 50


@pytest.mark.slow
def test_demo_mapping_prints_json_and_writes_its_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ubswarm_mesh.cli.main import main

    rc = main(["demo", "mapping", "--mission", "mapping-exp1", "--max-time", "20", "--json", "--out", str(tmp_path)])
    captured = capsys.readouterr()
    s = json.loads(captured.out)
    assert rc == 1  # 20 s is too short for 90 % coverage, and the exit code says so
    assert s["mission"] == "mapping-exp1" and s["sim_time_s"] == pytest.approx(20.0, abs=0.2)
    assert 0.05 < s["coverage"] < 0.9
    assert "coverage" in captured.err
    assert {p.name for p in tmp_path.iterdir()} == {"map.png", "run.json"}
    assert main(["demo", "mapping", "--mass", "300"]) == 2
