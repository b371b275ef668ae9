"""Rendered frames with and without the dummy's white stripe, through the detector."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ubswarm_mesh.errors import ConfigError
from ubswarm_sim.estimation.vision import detect_stripe, detection_world_point
from ubswarm_sim.world.camera import WALL_GREY, WHITE, CameraParams, Drawable, render_view

PARAMS = CameraParams(tile_size=0.3)
ROOM = [((0, 0), (6, 0)), ((6, 0), (6, 5)), ((6, 5), (0, 5)), ((0, 5), (0, 0))]
WALLS = [Drawable.segment(a, b, 0.05, WALL_GREY, height=0.5, tag="wall") for a, b in ROOM]
ROBOT_COLOURS = [(180, 60, 40), (40, 160, 60), (200, 200, 200), (30, 30, 200), (20, 20, 20)]


def dummy(cx: float, cy: float, ang: float, stripe: bool = True) -> list[Drawable]:
    c, s = math.cos(ang), math.sin(ang)

    def tr(px: float, py: float) -> tuple[float, float]:
        return (cx + c * px - s * py, cy + s * px + c * py)

    out = [Drawable.polygon([tr(-0.35, -0.15), tr(0.35, -0.15), tr(0.35, 0.15), tr(-0.35, 0.15)],
                            (60, 90, 150), tag="dummy")]
    if stripe:
        out.append(Drawable.segment(tr(-0.25, 0), tr(0.25, 0), 0.06, WHITE, tag="stripe"))
    return out


def test_projection_round_trip_and_bounds() -> None:
    p = PARAMS
    fx = np.array([p.min_distance + 0.01, 1.0, 2.0, p.max_distance - 0.01])
    fy = np.array([0.0, 0.3, -0.5, 0.2])
    u, v = p.floor_to_pixel(fx, fy)
    assert np.all((u >= 0) & (u <= p.width) & (v >= 0) & (v <= p.height))
    bx, by = p.pixel_to_floor(u, v)
    assert np.allclose(bx, fx) and np.allclose(by, fy)
    _, v_far = p.floor_to_pixel(np.array([p.max_distance]), np.array([0.0]))
    assert v_far[0] == pytest.approx(0.0, abs=1e-6)  # the top row sees max_distance
    with pytest.raises(ConfigError):
        CameraParams(mount_height=2.0, max_distance=0.1)  # would look behind itself


def test_render_draws_what_is_in_view_only() -> None:
    rng = np.random.default_rng(0)
    quiet = CameraParams(pixel_noise=0.0, light_jitter=0.0, shading=0.0)
    red_box = Drawable.polygon([(1.0, -0.2), (1.4, -0.2), (1.4, 0.2), (1.0, 0.2)], (0, 0, 255))
    ahead = render_view([red_box], (0.0, 0.0, 0.0), quiet, rng)
    behind = render_view([red_box], (0.0, 0.0, math.pi), quiet, rng)
    assert ahead.shape == (quiet.height, quiet.width, 3) and ahead.dtype == np.uint8
    is_red = (ahead[:, :, 2] > 200) & (ahead[:, :, 1] < 50)
    assert is_red.sum() > 100
    assert not ((behind[:, :, 2] > 200) & (behind[:, :, 1] < 50)).any()
    assert np.all(behind == behind[0, 0])  # bare floor
    wall = render_view(WALLS, (5.0, 2.5, 0.0), quiet, rng)  # a wall 1 m ahead
    assert wall[:10].mean() < 0.6 * wall[-10:].mean()  # walls appear dark above the floor
    # the rng drives the noise: same seed, same frame
    a = render_view(WALLS, (1, 1, 0.3), PARAMS, np.random.default_rng(4))
    b = render_view(WALLS, (1, 1, 0.3), PARAMS, np.random.default_rng(4))
    assert np.array_equal(a, b)


def positives(rng: np.random.Generator) -> list[tuple[np.ndarray, float, float, tuple[float, float]]]:
    robot = (1.0, 2.5, 0.1)
    cam = PARAMS.camera_pose(robot)
    out = []
    for d in (0.5, 0.8, 1.1, 1.4, 1.7, 2.0):
        for b in np.radians([-16, -6, 4, 14]):
            for a in np.radians([0, 50, 90, 140]):
                ang = cam[2] + b
                centre = (cam[0] + d * math.cos(ang), cam[1] + d * math.sin(ang))
                frame = render_view(WALLS + dummy(*centre, float(a)), robot, PARAMS, rng)
                out.append((frame, float(b), d, centre))
    return out


def negatives(rng: np.random.Generator) -> list[np.ndarray]:
    out = []
    for k in range(96):
        pose = (rng.uniform(0.3, 5.7), rng.uniform(0.3, 4.7), rng.uniform(-math.pi, math.pi))
        if k % 8 == 0:  # face a wall close up
            pose = (5.5, rng.uniform(1, 4), rng.uniform(-0.4, 0.4))
        scene = list(WALLS)
        for _ in range(3):
            col = ROBOT_COLOURS[int(rng.integers(len(ROBOT_COLOURS)))]
            scene.append(Drawable.circle((rng.uniform(0.5, 5.5), rng.uniform(0.5, 4.5)), 0.12,
                                         col, height=0.15, tag="robot"))
        if k % 2:  # the dummy's body without its stripe
            scene += dummy(rng.uniform(1, 5), rng.uniform(1, 4), rng.uniform(0, 3), stripe=False)
        params = PARAMS if k % 3 else CameraParams()  # with and without floor tiles
        out.append((render_view(scene, pose, params, rng), params))
    return out


def test_detector_true_and_false_positive_rates() -> None:
    rng = np.random.default_rng(2016)
    hits, near_hits, near, bearing_err, dist_err, world_err = 0, 0, 0, [], [], []
    robot = (1.0, 2.5, 0.1)
    pos = positives(rng)
    for frame, bearing, dist, centre in pos:
        det = detect_stripe(frame, PARAMS)
        near += dist <= 1.4
        if det is None:
            continue
        hits += 1
        near_hits += dist <= 1.4
        assert det.found and 0.0 <= det.confidence <= 1.0
        if not det.partial:
            bearing_err.append(abs(det.bearing - bearing))
            dist_err.append(abs(det.distance - dist))
            wx, wy = detection_world_point(det, robot, PARAMS)
            world_err.append(math.hypot(wx - centre[0], wy - centre[1]))
    tp, tp_near = hits / len(pos), near_hits / near
    neg = negatives(rng)
    fp = sum(detect_stripe(f, p) is not None for f, p in neg) / len(neg)
    print(f"detector: TP {tp:.3f} of {len(pos)} ({tp_near:.3f} within 1.4 m), FP {fp:.3f} of {len(neg)}, "
          f"bearing err max {math.degrees(max(bearing_err)):.2f} deg, "
          f"distance err max {max(dist_err):.3f} m")
    # a crosswise stripe far away is under a pixel thick: the rate falls with distance
    assert tp_near >= 0.93
    assert tp >= 0.8
    assert fp <= 0.02
    assert len(bearing_err) >= 0.7 * len(pos)
    assert max(bearing_err) < math.radians(4.0)
    assert max(dist_err) < 0.12
    assert float(np.mean(world_err)) < 0.05


def test_detector_under_strong_lighting_changes() -> None:
    params = CameraParams(tile_size=0.3, light_jitter=0.45)  # gain 0.55 .. 1.45
    rng = np.random.default_rng(99)
    robot = (1.0, 2.5, 0.0)
    found = sum(
        detect_stripe(render_view(WALLS + dummy(2.2, 2.5 + 0.3 * math.sin(k), 0.5 * k), robot,
                                  params, rng), params) is not None
        for k in range(20))
    assert found >= 17
    empty = sum(detect_stripe(render_view(WALLS, (1.0 + 0.2 * k, 2.5, 0.3 * k), params, rng),
                              params) is not None for k in range(20))
    assert empty == 0


def test_bad_frame_shape_is_refused() -> None:
    with pytest.raises(ConfigError):
        detect_stripe(np.zeros((10, 10, 3), dtype=np.uint8), PARAMS)
    with pytest.raises(ConfigError):
        Drawable.segment((0, 0), (1, 0), 0.0, WHITE)
    with pytest.raises(ConfigError):
        Drawable.polygon([(0, 0), (1, 0)], WHITE)


def test_pixel_noise_is_independent_normal_noise_of_the_set_sigma() -> None:
    p = CameraParams(light_jitter=0.0, shading=0.0, pixel_noise=6.0)
    rng = np.random.default_rng(7)
    frames = np.stack([render_view([], (0.0, 0.0, 0.0), p, rng).astype(float) for _ in range(8)])
    noise = frames - np.asarray(p.floor_color, dtype=float)  # a bare floor: all that varies is noise
    # (the conversion to 8 bits truncates: half a grey level down on average)
    assert abs(noise.mean() + 0.5) < 0.1 and abs(noise.std() - 6.0) < 0.15
    k = float(((noise - noise.mean()) ** 4).mean() / noise.var() ** 2)
    assert abs(k - 3.0) < 0.2  # normal, not uniform (1.8) nor heavy-tailed
    flat = noise.reshape(8, -1)
    assert abs(np.corrcoef(flat[0], flat[1])[0, 1]) < 0.02  # frame to frame, pixel for pixel (each frame a window of the pool at its own offset)
    assert abs(np.corrcoef(flat[0, :-1], flat[0, 1:])[0, 1]) < 0.02  # and every pixel channel
