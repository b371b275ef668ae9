"""Find the rescue dummy's white stripe in a camera frame.

As the paper did: edge detection (``cv2.Canny``) then a probabilistic Hough
transform (``cv2.HoughLinesP``).  Each Hough segment is only a seed; it
becomes a detection when

1. one side of it is much brighter than the other (a white band's edge),
2. the bright region grown from that side (a flood fill at the mid grey
   level) is near-neutral in colour and much brighter than the frame's
   median, and
3. that region, back-projected onto the floor with the known camera
   projection, has the stripe's physical width and a plausible length.

Floor texture (tiles, shading), dark walls and other robots fail one of those
tests.  The stripe centre is the floor-area-weighted centroid of the region;
bearing (rad, positive to the left) and distance (m) are relative to the
camera's foot point.  :func:`detection_world_point` turns that into world
coordinates for a robot pose.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb.model import Pose

from ..world.camera import CameraParams

__all__ = ["Detection", "DetectorParams", "detect_stripe", "detection_world_point"]


@dataclass(frozen=True, slots=True)
class Detection:
    """A stripe seen by the camera."""

    found: bool
    bearing: float  # rad, positive to the left of the camera axis
    distance: float  # m, from the camera's foot point to the stripe centre
    confidence: float  # 0..1
    forward: float  # m, stripe centre ahead of the camera
    left: float  # m, stripe centre to the left
    length: float  # m, visible length measured on the floor
    width: float  # m, measured on the floor
    partial: bool  # the stripe touches the image border (centre less certain)
    pixel: tuple[float, float]  # (u, v) centroid in the image


@dataclass(frozen=True, slots=True)
class DetectorParams:
    """What the stripe looks like and how strict the checks are."""

    stripe_width: float = 0.06  # m
    stripe_length: float = 0.5  # m
    width_range: tuple[float, float] = (0.45, 2.2)  # accepted measured/true width
    min_visible_length: float = 0.15  # m
    min_side_ratio: float = 1.45  # bright side / dark side at the edge
    min_median_ratio: float = 1.4  # region brightness / frame median
    max_saturation: int = 35  # HSV saturation (0..255) of a white region
    canny_low: float = 0.35  # thresholds as fractions of the frame median
    canny_high: float = 0.8
    hough_threshold: int = 8
    min_line_px: int = 5
    max_seeds: int = 16

    def __post_init__(self) -> None:
        if self.stripe_width <= 0 or self.stripe_length <= 0:
            raise ConfigError("stripe_width and stripe_length must be > 0 m", entry="DetectorParams")
        lo, hi = self.width_range
        if not 0 < lo < 1 < hi:
            raise ConfigError("width_range must be (lo < 1 < hi), e.g. (0.45, 2.2)",
                              entry="DetectorParams.width_range")


_LOG = logging.getLogger(__name__)
_KERNEL = np.ones((3, 3), dtype=np.uint8)


@lru_cache(maxsize=8)
def _floor_maps(params: CameraParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: floor forward, left (m) of its centre, the floor area it covers (m^2) and
    its floor footprint steps (H x W x 4: d/du forward, left, d/dv forward, left)."""
    h, w = params.height, params.width
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    fx, fy = params.pixel_to_floor(uu, vv)
    ax, ay = params.pixel_to_floor(uu + 0.5, vv)
    bx, by = params.pixel_to_floor(uu, vv + 0.5)
    area = 4.0 * np.abs((ax - fx) * (by - fy) - (ay - fy) * (bx - fx))
    steps = 2.0 * np.stack([ax - fx, ay - fy, bx - fx, by - fy], axis=2)
    for a in (fx, fy, area, steps):
        a.setflags(write=False)
    return fx, fy, area, steps


def _side_means(gray: np.ndarray, segs: np.ndarray, off: float) -> list[tuple[float, float, np.ndarray]]:
    """For each segment: the mean grey at ``off`` px on its brighter and its darker side (5
    points each, 15 % to 85 % along it) and the seed points of the brighter; (0, 0, no seeds)
    for a degenerate segment.  All segments at once."""
    x1, y1, x2, y2 = (segs[:, k].astype(np.float64) for k in range(4))
    dx, dy = x2 - x1, y2 - y1
    n = np.hypot(dx, dy)
    ok = n >= 1e-6
    safe = np.where(ok, n, 1.0)
    ux, uy = dx / safe, dy / safe
    t = np.linspace(0.15, 0.85, 5)[None, :]
    px = x1[:, None] + t * (n * ux)[:, None]  # (S, 5)
    py = y1[:, None] + t * (n * uy)[:, None]
    h, w = gray.shape
    sides = []
    for sgn in (1.0, -1.0):
        cx = np.clip(np.round(px + sgn * off * -uy[:, None]).astype(int), 0, w - 1)
        cy = np.clip(np.round(py + sgn * off * ux[:, None]).astype(int), 0, h - 1)
        sides.append((gray[cy, cx].mean(axis=1), np.stack([cx, cy], axis=2)))
    (m_plus, c_plus), (m_minus, c_minus) = sides
    none = np.empty((0, 2), dtype=int)
    out = []
    for i, good in enumerate(ok.tolist()):
        if not good:
            out.append((0.0, 0.0, none))
        elif m_plus[i] >= m_minus[i]:
            out.append((float(m_plus[i]), float(m_minus[i]), c_plus[i]))
        else:
            out.append((float(m_minus[i]), float(m_plus[i]), c_minus[i]))
    return out


def detect_stripe(
    frame: np.ndarray,
    params: CameraParams,
    detector: DetectorParams | None = None,
) -> Detection | None:
    """The stripe in ``frame`` (BGR uint8, rendered with ``params``), or ``None``."""
    det = detector or DetectorParams()
    if frame.shape[:2] != (params.height, params.width) or frame.ndim != 3:
        raise ConfigError(
            f"frame is {frame.shape}, expected ({params.height}, {params.width}, 3) for these "
            "CameraParams", entry="detect_stripe",
        )
    gray = cv2.GaussianBlur(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), (3, 3), 0)
    median = max(float(np.median(gray)), 1.0)
    edges = cv2.Canny(gray, det.canny_low * median, det.canny_high * median)
    lines = cv2.HoughLinesP(edges, 1, math.pi / 180, det.hough_threshold,
                            minLineLength=det.min_line_px, maxLineGap=3)
    if lines is None:
        return None
    segs = lines.reshape(-1, 4)
    seeds_by_len: list[tuple[float, float, float, np.ndarray]] = []
    for seg, (bright, dark, seeds) in zip(segs, _side_means(gray, segs, 1.5), strict=True):
        if len(seeds) and bright >= det.min_side_ratio * max(dark, 1.0):
            length = float(np.hypot(seg[2] - seg[0], seg[3] - seg[1]))
            seeds_by_len.append((length, bright, dark, seeds))
    seeds_by_len.sort(key=lambda t: -t[0])

    fx, fy, area, steps = _floor_maps(params)
    sat = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)[:, :, 1]
    claimed = np.zeros(gray.shape, dtype=bool)
    best: Detection | None = None
    for _, bright, dark, seeds in seeds_by_len[: det.max_seeds]:
        if claimed[seeds[:, 1], seeds[:, 0]].any():
            continue  # the other edge of a region already judged
        cand = _judge_region(gray, sat, seeds, (bright + dark) / 2.0, median, fx, fy, area, steps,
                             bright / max(dark, 1.0), det, claimed)
        if cand is not None and (best is None or cand.confidence > best.confidence):
            best = cand
    return best


def _judge_region(
    gray: np.ndarray,
    sat: np.ndarray,
    seeds: np.ndarray,
    level: float,
    median: float,
    fx: np.ndarray,
    fy: np.ndarray,
    area: np.ndarray,
    steps: np.ndarray,
    side_ratio: float,
    det: DetectorParams,
    claimed: np.ndarray,
) -> Detection | None:
    h, w = gray.shape
    bright_mask = (gray >= level).astype(np.uint8)
    seed = next((tuple(s) for s in seeds if bright_mask[s[1], s[0]]), None)
    if seed is None:
        _LOG.debug("stripe candidate rejected: no seed pixel above the mid level")
        return None
    ff = np.zeros((h + 2, w + 2), dtype=np.uint8)
    cv2.floodFill(bright_mask, ff, (int(seed[0]), int(seed[1])), 2, flags=4)
    region = bright_mask == 2
    claimed |= region
    npx = int(region.sum())
    if npx < 4 or npx > 0.25 * h * w:
        _LOG.debug("stripe candidate rejected: region size %d px", npx)
        return None
    # a thin far stripe is blurred into its neighbours: judge its brighter core
    values = gray[region]
    inside = float(np.percentile(values, 80))
    if inside < det.min_median_ratio * median:
        _LOG.debug("stripe candidate rejected: not brighter than the frame median")
        return None
    ring = cv2.dilate(region.astype(np.uint8), _KERNEL, iterations=2).astype(bool) & ~region
    if ring.any() and inside < det.min_side_ratio * max(float(gray[ring].mean()), 1.0):
        _LOG.debug("stripe candidate rejected: not brighter than its surroundings")
        return None
    if float(np.median(sat[region][values >= np.median(values)])) > det.max_saturation:
        _LOG.debug("stripe candidate rejected: coloured, not white")
        return None
    ok = region & np.isfinite(fx)
    if ok.sum() < 4:
        _LOG.debug("stripe candidate rejected: region above the horizon")
        return None
    px, py, pa = fx[ok], fy[ok], area[ok]
    total = float(pa.sum())
    cx, cy = float((px * pa).sum() / total), float((py * pa).sum() / total)
    # principal axis of the floor footprint -> length; area / length -> width
    dx, dy = px - cx, py - cy
    cov = np.array([[np.sum(pa * dx * dx), np.sum(pa * dx * dy)],
                    [np.sum(pa * dx * dy), np.sum(pa * dy * dy)]]) / total
    evals, evecs = np.linalg.eigh(cov)
    along = dx * evecs[0, 1] + dy * evecs[1, 1]
    length = float(np.ptp(along)) + math.sqrt(float(np.median(pa)))
    width = total / max(length, 1e-6)
    # blur and anti-aliasing widen a stripe by about a pixel's footprint across it
    rows, cols = np.nonzero(region)
    st = steps[int(np.median(rows)), int(np.median(cols))]
    nx, ny = evecs[0, 0], evecs[1, 0]
    blur = abs(st[0] * nx + st[1] * ny) + abs(st[2] * nx + st[3] * ny)
    lo, hi = det.width_range
    w_ratio = width / det.stripe_width
    if not lo * det.stripe_width <= width <= hi * det.stripe_width + 1.5 * blur:
        _LOG.debug("stripe candidate rejected: width %.3f m off", width)
        return None
    if length < det.min_visible_length or length > 1.6 * det.stripe_length + 0.1:
        _LOG.debug("stripe candidate rejected: length %.3f m off", length)
        return None
    partial = bool(rows.min() == 0 or cols.min() == 0 or rows.max() == h - 1
                   or cols.max() == w - 1)
    contrast = min(1.0, (side_ratio - 1.0) / 1.0)
    fit = math.exp(-abs(math.log(max(w_ratio, 1e-3))))
    seen = min(1.0, length / det.stripe_length)
    conf = contrast * (0.5 + 0.5 * fit) * (0.5 + 0.5 * seen) * (0.7 if partial else 1.0)
    return Detection(
        found=True,
        bearing=math.atan2(cy, cx),
        distance=math.hypot(cx, cy),
        confidence=float(min(1.0, max(0.0, conf))),
        forward=cx,
        left=cy,
        length=length,
        width=width,
        partial=partial,
        pixel=(float(cols.mean()) + 0.5, float(rows.mean()) + 0.5),
    )


def detection_world_point(
    detection: Detection, pose: Pose | Sequence[float], params: CameraParams
) -> tuple[float, float]:
    """World (x, y) of a detected stripe centre seen from a robot at ``pose``."""
    x, y, th = params.camera_pose(pose)
    c, s = math.cos(th), math.sin(th)
    return (x + c * detection.forward - s * detection.left,
            y + s * detection.forward + c * detection.left)
