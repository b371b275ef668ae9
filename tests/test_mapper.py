"""The base-station occupancy grid against a known room with a pillar."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ubswarm_mesh.errors import ConfigError
from ubswarm_sim.estimation.ekf import OdometryParams, PoseEKF, RangeMap, RangeSensor, SegmentMap
from ubswarm_sim.estimation.mapper import Mapper, point_segment_distance, time_to_coverage

ROOM = [(0.0, 0.0), (6.0, 0.0), (6.0, 4.0), (0.0, 4.0)]
PILLAR = [(2.8, 1.6), (3.4, 1.6), (3.4, 2.2), (2.8, 2.2)]
WALLS = [(ROOM[i], ROOM[(i + 1) % 4]) for i in range(4)] + [
    (PILLAR[i], PILLAR[(i + 1) % 4]) for i in range(4)]
SCANNER = RangeSensor("ultrasonic", x=0.05, max_range=4.0, sigma=0.02, sigma_rel=0.0)
# robots start in different corners and drive rectangles around the pillar
PATHS = {
    "R1": [(0.6, 0.6), (5.4, 0.6), (5.4, 3.4)],
    "R2": [(5.4, 3.4), (0.6, 3.4), (0.6, 0.6)],
    "R3": [(0.6, 3.4), (2.4, 2.7), (4.0, 2.7), (4.5, 1.0)],
}


def path_poses(waypoints: list[tuple[float, float]], step: float) -> list[tuple[float, float]]:
    pts: list[tuple[float, float]] = []
    for (ax, ay), (bx, by) in zip(waypoints, waypoints[1:], strict=False):
        n = max(1, int(math.hypot(bx - ax, by - ay) / step))
        pts += [(ax + (bx - ax) * k / n, ay + (by - ay) * k / n) for k in range(n)]
    return pts


def free_truth(m: Mapper) -> np.ndarray:
    inner = m.mask_from_polygon(ROOM)
    return inner & ~m.mask_from_polygon(PILLAR)


def build(seed: int = 3) -> tuple[Mapper, list[float]]:
    """Exact poses, noisy ranges from a scanner sweeping 360 degrees at each stop."""
    rng = np.random.default_rng(seed)
    truth_map = SegmentMap(WALLS)
    m = Mapper((-0.5, -0.5, 6.5, 4.5), 0.05)
    truth = free_truth(m)
    covs = []
    tracks = {rid: path_poses(wp, 0.4) for rid, wp in PATHS.items()}
    for k in range(max(len(t) for t in tracks.values())):
        for rid, track in tracks.items():
            if k >= len(track):
                continue
            x, y = track[k]
            for heading in np.linspace(-math.pi, math.pi, 72, endpoint=False):
                pose = (x, y, float(heading))
                r = truth_map.ray_cast(*SCANNER.ray(pose), SCANNER.max_range)
                if r == math.inf:
                    r = SCANNER.max_range
                else:
                    r += rng.normal(0.0, SCANNER.sigma)
                    if rng.uniform() < 0.05:
                        r = 0.0  # the paper's faulty zero reading
                m.insert_reading(pose, SCANNER, r, robot=rid)
        covs.append(m.record(float(k), truth))
    return m, covs


@pytest.fixture(scope="module")
def built() -> tuple[Mapper, list[float]]:
    return build()


def test_wall_points_lie_on_the_true_walls(built: tuple[Mapper, list[float]]) -> None:
    m, _ = built
    err = m.wall_error(WALLS)
    assert err.points > 300
    assert err.mean < 0.04, err
    assert err.max < 0.15, err
    # and the walls are all there: most of the true wall length has a wall point nearby
    samples = np.concatenate([np.linspace(a, b, 40) for a, b in WALLS])
    near = point_segment_distance(samples, [((p[0], p[1]), (p[0], p[1])) for p in m.wall_points()])
    assert float((near < 0.08).mean()) > 0.85


def test_coverage_grows_and_reaches_ninety_percent(built: tuple[Mapper, list[float]]) -> None:
    m, covs = built
    assert covs[0] < 0.6 < covs[-1]
    assert covs[-1] > 0.9
    # noisy echoes may turn a few free cells near walls back; the trend is up
    assert all(b >= a - 0.01 for a, b in zip(covs, covs[1:], strict=False))
    t90 = m.time_to(0.9)
    assert t90 is not None and 0 < t90 <= m.history[-1][0]
    assert m.beams.keys() == set(PATHS)


def test_grid_ray_cast_matches_the_room(built: tuple[Mapper, list[float]]) -> None:
    m, _ = built
    truth = SegmentMap(WALLS)
    rng = np.random.default_rng(11)
    errs = []
    for _ in range(100):
        x, y, a = rng.uniform(0.5, 5.5), rng.uniform(0.5, 3.5), rng.uniform(-math.pi, math.pi)
        if 2.7 < x < 3.5 and 1.5 < y < 2.3:
            continue
        exp = truth.ray_cast(x, y, a, 4.0)
        got = m.ray_cast(x, y, a, 4.0)
        if math.isfinite(exp) and exp < 3.8:
            errs.append(abs(got - exp))
    assert len(errs) > 50
    assert float(np.median(errs)) < 0.06
    assert float(np.mean(np.asarray(errs) < 0.15)) > 0.9


def test_max_range_frees_only_and_zero_is_ignored() -> None:
    m = Mapper((0, 0, 5, 5), 0.1)
    for _ in range(3):  # no echo, seen three times
        assert m.insert_ray(0.5, 0.5, 0.0, 3.0, max_range=3.0)
    assert not m.occupied_mask().any()
    assert m.free_mask().sum() >= 25
    before = m.log_odds
    assert not m.insert_reading((1, 1, 0), SCANNER, 0.0)
    assert not m.insert_ray(1, 1, 0, math.nan, 3.0)
    assert np.array_equal(before, m.log_odds)
    assert m.insert_ray(0.5, 2.55, 0.0, 2.0, max_range=3.0)
    for _ in range(3):
        m.insert_ray(0.5, 2.55, 0.0, 2.0, max_range=3.0)
    pts = m.wall_points()
    assert len(pts) == 1 and pts[0] == pytest.approx((2.55, 2.55))


def test_render_png(built: tuple[Mapper, list[float]], tmp_path: Path) -> None:
    m, _ = built
    out = m.render_png(tmp_path / "map.png", WALLS, title="3 robots",
                       trajectories={rid: wp for rid, wp in PATHS.items()})
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 20_000
    import matplotlib.image as mpimg

    img = mpimg.imread(out)
    assert img.shape[0] > 300 and img.shape[1] > 500
    red = (img[:, :, 0] > 0.8) & (img[:, :, 1] < 0.3) & (img[:, :, 2] < 0.3)
    assert red.sum() > 200  # the true walls are drawn


def test_time_to_coverage_and_errors() -> None:
    assert time_to_coverage([(0, 0.1), (5, 0.85), (9, 0.91), (12, 0.95)]) == 9.0
    assert time_to_coverage([(0, 0.1)], 0.9) is None
    with pytest.raises(ConfigError):
        Mapper((0, 0, 0, 1))
    with pytest.raises(ConfigError):
        Mapper((0, 0, 1, 1), resolution=0)
    with pytest.raises(ConfigError):
        Mapper((0, 0, 1, 1)).coverage(np.zeros((2, 2), dtype=bool))


def test_ekf_localises_against_the_grid(built: tuple[Mapper, list[float]]) -> None:
    m, _ = built
    assert isinstance(m, RangeMap)
    odo = OdometryParams(ticks_per_rev=360, wheel_radius=0.035, wheel_base=0.15)
    truth = (4.2, 1.2, 0.4)
    sensors = [RangeSensor(f"s{k}", angle=a, max_range=4.0, sigma=0.03)
               for k, a in enumerate((0.0, math.pi / 2, -math.pi / 2, math.pi))]
    walls = SegmentMap(WALLS)
    f = PoseEKF(odo, (4.35, 1.05, 0.45), cov0=(0.2**2, 0.2**2, 0.1**2))
    rng = np.random.default_rng(5)
    for _ in range(30):
        for s in sensors:
            r = walls.ray_cast(*s.ray(truth), s.max_range)
            if math.isfinite(r):
                f.update_range(s, r + rng.normal(0, 0.02), m)
    p = f.pose
    assert math.hypot(p.x - truth[0], p.y - truth[1]) < 0.06
    assert f.accepted > 40
