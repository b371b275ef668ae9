"""A small forward-and-down-looking pinhole camera over a flat floor.

The world is flat (z = 0 is the floor) and holds :class:`Drawable` records:
polygons, thick segments and circles in world metres with a BGR colour and a
height.  Height 0 lies on the floor (the dummy's white stripe, a rug); a
positive height is a prism (a wall, another robot).  :func:`render_view`
paints what a camera mounted on a robot at ``pose`` sees: floor colour and
optional tile grout lines, the drawables (painter's order, far to near), then
smooth shading, a random lighting gain and gradient, and pixel noise, all
drawn from the ``rng`` given (the noise as one offset into a fixed pool, see
``_lighting``).

Frames (robot frame): X forward, Y left, Z up.  The camera sits ``mount_x``
ahead of the robot centre at ``mount_height`` and is pitched down so that the
top image row looks at the floor exactly ``max_distance`` ahead: floor farther
than that is outside the image, and the image is a perspective view of the
floor region in front of the robot.  :meth:`CameraParams.pixel_to_floor` and
:meth:`CameraParams.floor_to_pixel` are that projection, used by the detector.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb.model import Pose

__all__ = [
    "BGR",
    "Drawable",
    "CameraParams",
    "render_view",
    "pose_tuple",
    "WHITE",
    "WALL_GREY",
    "FLOOR_BGR",
]

BGR = tuple[int, int, int]
WHITE: BGR = (245, 245, 245)
WALL_GREY: BGR = (45, 45, 50)
FLOOR_BGR: BGR = (105, 120, 135)

_SHIFT = 4  # fixed-point bits for sub-pixel cv2 drawing
_SCALE = float(1 << _SHIFT)
_NEAR = 0.02  # metres: near clipping plane (camera depth)


def pose_tuple(pose: Pose | Sequence[float]) -> tuple[float, float, float]:
    """``(x, y, theta)`` from a :class:`Pose` or any 3-sequence."""
    if isinstance(pose, Pose):
        return (pose.x, pose.y, pose.theta)
    x, y, t = pose
    return (float(x), float(y), float(t))


@dataclass(frozen=True, slots=True)
class Drawable:
    """One thing in the camera's world; build with the class methods.

    ``points`` is the outline in world metres (a polygon, the two ends of a
    segment, or the centre of a circle); ``tag`` is free text (``"stripe"``,
    ``"wall"``, ``"robot:R2"``) that the renderer ignores.
    """

    shape: Literal["polygon", "segment", "circle"]
    points: tuple[tuple[float, float], ...]
    color: BGR
    height: float = 0.0
    width: float = 0.0  # segments only
    radius: float = 0.0  # circles only
    tag: str = ""

    @classmethod
    def polygon(
        cls, points: Iterable[Sequence[float]], color: BGR, *, height: float = 0.0, tag: str = ""
    ) -> Drawable:
        pts = tuple((float(p[0]), float(p[1])) for p in points)
        if len(pts) < 3:
            raise ConfigError("a polygon needs at least 3 points", entry="Drawable.polygon")
        return cls("polygon", pts, _color(color), _height(height), tag=tag)

    @classmethod
    def segment(
        cls,
        a: Sequence[float],
        b: Sequence[float],
        width: float,
        color: BGR,
        *,
        height: float = 0.0,
        tag: str = "",
    ) -> Drawable:
        if not width > 0:
            raise ConfigError(f"segment width must be > 0 m, got {width}", entry="Drawable.segment")
        pts = ((float(a[0]), float(a[1])), (float(b[0]), float(b[1])))
        return cls("segment", pts, _color(color), _height(height), width=float(width), tag=tag)

    @classmethod
    def circle(
        cls, center: Sequence[float], radius: float, color: BGR, *, height: float = 0.0, tag: str = ""
    ) -> Drawable:
        if not radius > 0:
            raise ConfigError(f"circle radius must be > 0 m, got {radius}", entry="Drawable.circle")
        pts = ((float(center[0]), float(center[1])),)
        return cls("circle", pts, _color(color), _height(height), radius=float(radius), tag=tag)

    def outline(self) -> np.ndarray:
        """The footprint as an (N, 2) polygon in world metres."""
        if self.shape == "polygon":
            return np.asarray(self.points, dtype=np.float64)
        if self.shape == "segment":
            (ax, ay), (bx, by) = self.points
            d = np.array([bx - ax, by - ay])
            n = float(np.hypot(*d))
            if n == 0.0:
                d = np.array([1.0, 0.0])
            else:
                d /= n
            off = np.array([-d[1], d[0]]) * (self.width / 2.0)
            a, b = np.array([ax, ay]), np.array([bx, by])
            return np.array([a + off, b + off, b - off, a - off])
        (cx, cy) = self.points[0]
        k = np.linspace(0.0, 2 * math.pi, 20, endpoint=False)
        return np.stack([cx + self.radius * np.cos(k), cy + self.radius * np.sin(k)], axis=1)


def _color(c: Sequence[int]) -> BGR:
    if len(c) != 3 or not all(0 <= int(v) <= 255 for v in c):
        raise ConfigError(f"colour must be 3 BGR values in 0..255, got {tuple(c)}", entry="Drawable")
    return (int(c[0]), int(c[1]), int(c[2]))


def _height(h: float) -> float:
    if h < 0:
        raise ConfigError(f"height must be >= 0 m, got {h}", entry="Drawable")
    return float(h)


@dataclass(frozen=True, slots=True)
class CameraParams:
    """Resolution, optics, mounting and noise of the robot camera."""

    width: int = 160
    height: int = 120
    hfov: float = math.radians(60.0)  # horizontal field of view, rad
    mount_height: float = 0.25  # m above the floor
    mount_x: float = 0.08  # m ahead of the robot centre
    max_distance: float = 2.5  # m: floor distance seen by the top image row
    floor_color: BGR = FLOOR_BGR
    tile_size: float = 0.0  # m; 0 = no grout lines
    tile_color: BGR = (80, 88, 96)
    pixel_noise: float = 5.0  # std of per-pixel noise, grey levels
    light_jitter: float = 0.25  # global gain drawn in [1 - j, 1 + j]; gradient up to j/2
    shading: float = 0.08  # amplitude of smooth low-frequency floor shading
    _derived: tuple[float, float, float] = field(init=False, repr=False, compare=False)
    _rot: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise ConfigError(
                f"camera resolution {self.width}x{self.height} too small; use at least 16x16",
                entry="CameraParams",
            )
        if not 0.0 < self.hfov < math.radians(170):
            raise ConfigError("hfov must be in (0, 170) degrees, in radians", entry="CameraParams.hfov")
        if self.mount_height <= 0 or self.max_distance <= 0:
            raise ConfigError(
                "mount_height and max_distance must be > 0 m", entry="CameraParams"
            )
        f = (self.width / 2.0) / math.tan(self.hfov / 2.0)
        vfov = 2.0 * math.atan((self.height / 2.0) / f)
        pitch = math.atan2(self.mount_height, self.max_distance) + vfov / 2.0
        if pitch + vfov / 2.0 >= math.radians(89.0):
            raise ConfigError(
                "camera would look behind itself: raise max_distance, lower mount_height "
                "or narrow the field of view",
                entry="CameraParams",
            )
        object.__setattr__(self, "_derived", (f, vfov, pitch))
        s, c = math.sin(pitch), math.cos(pitch)
        # rows: optical x (right), y (down), z (forward) in the camera-horizontal frame
        rot = np.array([[0.0, -1.0, 0.0], [-s, 0.0, -c], [c, 0.0, -s]])
        rot.setflags(write=False)
        object.__setattr__(self, "_rot", rot)

    @property
    def focal_px(self) -> float:
        return self._derived[0]

    @property
    def vfov(self) -> float:
        return self._derived[1]

    @property
    def pitch(self) -> float:
        """Downward tilt of the optical axis, rad."""
        return self._derived[2]

    @property
    def min_distance(self) -> float:
        """Floor distance (from the camera) seen by the bottom image row."""
        return self.mount_height / math.tan(self.pitch + self.vfov / 2.0)

    # --- projection ------------------------------------------------------
    def to_camera(self, pts_cam_origin: np.ndarray) -> np.ndarray:
        """(N, 3) points relative to the camera centre (camera-horizontal frame)
        -> (N, 3) optical coordinates (x right, y down, z along the axis)."""
        return pts_cam_origin @ self._rot.T

    def floor_to_pixel(self, fx: np.ndarray, fy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Floor points (metres, camera-horizontal frame: forward, left) -> (u, v)
        continuous pixel coordinates (pixel ``j`` spans ``[j, j + 1)``)."""
        fx = np.asarray(fx, dtype=np.float64)
        fy = np.asarray(fy, dtype=np.float64)
        rel = np.stack([fx.ravel(), fy.ravel(), np.full(fx.size, -self.mount_height)], axis=1)
        oc = self.to_camera(rel)
        z = np.where(oc[:, 2] > 1e-9, oc[:, 2], np.nan)
        u = self.width / 2.0 + self.focal_px * oc[:, 0] / z
        v = self.height / 2.0 + self.focal_px * oc[:, 1] / z
        return u.reshape(fx.shape), v.reshape(fx.shape)

    def pixel_to_floor(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous pixel coordinates -> floor point (forward, left) in metres
        relative to the camera's foot point; NaN above the horizon."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        xn = (u - self.width / 2.0) / self.focal_px
        yn = (v - self.height / 2.0) / self.focal_px
        r = self._rot  # columns of r.T are the optical axes in the horizontal frame
        dx = xn * r[0, 0] + yn * r[1, 0] + r[2, 0]
        dy = xn * r[0, 1] + yn * r[1, 1] + r[2, 1]
        dz = xn * r[0, 2] + yn * r[1, 2] + r[2, 2]
        t = np.where(dz < -1e-9, -self.mount_height / np.where(dz < -1e-9, dz, -1.0), np.nan)
        return t * dx, t * dy

    def camera_pose(self, pose: Pose | Sequence[float]) -> tuple[float, float, float]:
        """World (x, y, heading) of the camera's foot point for a robot pose."""
        x, y, th = pose_tuple(pose)
        return (x + self.mount_x * math.cos(th), y + self.mount_x * math.sin(th), th)


# --- rendering -------------------------------------------------------------
def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of an (N, 3) optical-frame polygon to z >= near."""
    if poly[:, 2].min() >= _NEAR:
        return poly  # wholly in front
    pts = poly.tolist()  # a handful of points: plain floats beat small arrays
    out: list[list[float]] = []
    n = len(pts)
    for i in range(n):
        a, b = pts[i], pts[(i + 1) % n]
        ina, inb = a[2] >= _NEAR, b[2] >= _NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (_NEAR - a[2]) / (b[2] - a[2])
            out.append([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])])
    return np.asarray(out) if out else np.empty((0, 3))


def _project(params: CameraParams, oc: np.ndarray) -> np.ndarray:
    u = params.width / 2.0 + params.focal_px * oc[:, 0] / oc[:, 2] - 0.5
    v = params.height / 2.0 + params.focal_px * oc[:, 1] / oc[:, 2] - 0.5
    return np.stack([u, v], axis=1)


def _fill(img: np.ndarray, params: CameraParams, face_oc: np.ndarray, color: BGR) -> None:
    clipped = _clip_near(face_oc)
    if len(clipped) < 3:
        return
    uv = _project(params, clipped)
    lim = 8.0 * (params.width + params.height)  # keep fixed-point coordinates in range
    (umin, vmin), (umax, vmax) = uv.min(axis=0).tolist(), uv.max(axis=0).tolist()
    if umax < -1 or umin > params.width or vmax < -1 or vmin > params.height:
        return
    uv = np.clip(uv, -lim, lim)
    pts = np.round(uv * _SCALE).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(img, [pts], color, lineType=cv2.LINE_AA, shift=_SHIFT)


def _fill_all(img: np.ndarray, params: CameraParams, verts: np.ndarray, lens: Sequence[int],
              colors: Sequence[BGR]) -> None:
    """:func:`_fill` of every face in order (face ``i``: the next ``lens[i]`` rows of the
    optical-frame ``verts``), the faces wholly in front of the near plane projected and
    bounded in one pass (most faces need no clipping)."""
    if not lens:
        return
    starts = np.cumsum([0, *lens[:-1]])
    lim = 8.0 * (params.width + params.height)
    with np.errstate(divide="ignore", invalid="ignore"):  # points behind the camera: their faces go to _fill
        uv = _project(params, verts)
        pts = np.round(np.clip(uv, -lim, lim) * _SCALE).astype(np.int32)
    front = (np.minimum.reduceat(verts[:, 2], starts) >= _NEAR).tolist()
    behind = (np.maximum.reduceat(verts[:, 2], starts) < _NEAR).tolist()  # what _fill would clip away
    umin, vmin = np.minimum.reduceat(uv, starts).T.tolist()
    umax, vmax = np.maximum.reduceat(uv, starts).T.tolist()
    for i, a in enumerate(starts.tolist()):
        if behind[i]:
            continue
        if not front[i]:
            _fill(img, params, verts[a:a + lens[i]], colors[i])
        elif not (umax[i] < -1 or umin[i] > params.width or vmax[i] < -1 or vmin[i] > params.height):
            cv2.fillPoly(img, [pts[a:a + lens[i]].reshape(-1, 1, 2)], colors[i], lineType=cv2.LINE_AA, shift=_SHIFT)


def _scene(params: CameraParams, items: Sequence[tuple[np.ndarray, float, BGR]]
           ) -> tuple[np.ndarray, list[int], list[BGR]]:
    """The faces of ``items`` (footprint relative to the camera, height, colour) in painting
    order, as :func:`_fill_all` takes them: a flat footprint is one face; a prism its sides,
    far first, then its top when the camera looks down on it.  One pass over all vertices."""
    h0 = -params.mount_height
    n_of = [len(rel) for rel, _, _ in items]
    rel = np.concatenate([r for r, _, _ in items])
    start = np.cumsum([0, *n_of[:-1]])
    nxt_idx = np.arange(len(rel)) + 1  # edge k runs from vertex k to the next of its footprint
    ends = start + np.asarray(n_of) - 1
    nxt_idx[ends] = start
    nxt = rel[nxt_idx]
    height = np.repeat([hgt for _, hgt, _ in items], n_of)
    low, high = np.full(len(rel), h0), h0 + height
    quads = np.stack([np.column_stack([rel, low]), np.column_stack([nxt, low]), np.column_stack([nxt, high]),
                      np.column_stack([rel, high])], axis=1)  # (N, 4, 3): the side above each edge
    mid = (rel + nxt) / 2.0
    far = -np.hypot(mid[:, 0], mid[:, 1])
    oc_quads = params.to_camera(quads.reshape(-1, 3)).reshape(-1, 4, 3)
    oc_tops = params.to_camera(np.column_stack([rel, high]))
    parts: list[np.ndarray] = []
    lens: list[int] = []
    colors: list[BGR] = []
    for (_, hgt, color), a, n in zip(items, start.tolist(), n_of, strict=True):
        if hgt > 0.0:
            order = a + np.argsort(far[a:a + n], kind="stable")
            parts.append(oc_quads[order].reshape(-1, 3))
            lens += [4] * n
            colors += [color] * n
        if hgt <= 0.0 or hgt < params.mount_height:  # a flat footprint; a prism's top, seen from above
            parts.append(oc_tops[a:a + n])
            lens.append(n)
            colors.append(color)
    return np.concatenate(parts), lens, colors


def _world_to_rel(params: CameraParams, cam: tuple[float, float, float], xy: np.ndarray) -> np.ndarray:
    """World (N, 2) -> (N, 2) forward/left offsets from the camera foot point."""
    cx, cy, th = cam
    c, s = math.cos(th), math.sin(th)
    dx, dy = xy[:, 0] - cx, xy[:, 1] - cy
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)


def _grout(img: np.ndarray, params: CameraParams, cam: tuple[float, float, float]) -> None:
    s = params.tile_size
    reach = params.max_distance + 0.5
    cx, cy, _ = cam
    kx = np.arange(math.floor((cx - reach) / s), math.ceil((cx + reach) / s) + 1) * s
    ky = np.arange(math.floor((cy - reach) / s), math.ceil((cy + reach) / s) + 1) * s
    a = np.concatenate([np.column_stack([kx, np.full(kx.size, cy - reach)]),
                        np.column_stack([np.full(ky.size, cx - reach), ky])])
    b = np.concatenate([np.column_stack([kx, np.full(kx.size, cy + reach)]),
                        np.column_stack([np.full(ky.size, cx + reach), ky])])
    h0 = np.full(len(a), -params.mount_height)
    oa = params.to_camera(np.column_stack([_world_to_rel(params, cam, a), h0]))
    ob = params.to_camera(np.column_stack([_world_to_rel(params, cam, b), h0]))
    za, zb = oa[:, 2:3], ob[:, 2:3]
    keep = ((za >= _NEAR) | (zb >= _NEAR)).ravel()
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip((_NEAR - za) / (zb - za), 0.0, 1.0)
    cut = oa + t * (ob - oa)
    oa = np.where(za < _NEAR, cut, oa)
    ob = np.where(zb < _NEAR, cut, ob)
    pa = np.round(np.clip(_project(params, oa[keep]), -1e4, 1e4) * _SCALE).astype(np.int32)
    pb = np.round(np.clip(_project(params, ob[keep]), -1e4, 1e4) * _SCALE).astype(np.int32)
    for p1, p2 in zip(pa.tolist(), pb.tolist(), strict=True):
        cv2.line(img, p1, p2, params.tile_color, 1, cv2.LINE_AA, _SHIFT)


def render_view(
    drawables: Iterable[Drawable],
    pose: Pose | Sequence[float],
    params: CameraParams,
    rng: np.random.Generator,
) -> np.ndarray:
    """The frame (H x W x 3 uint8, BGR) the camera of a robot at ``pose`` sees."""
    w, h = params.width, params.height
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = params.floor_color
    cam = params.camera_pose(pose)
    if params.tile_size > 0:
        _grout(img, params, cam)

    reach = params.max_distance + 0.5
    ds = list(drawables)
    if ds:
        outlines = [d.outline() for d in ds]
        n_of = [len(o) for o in outlines]
        start = np.cumsum([0, *n_of[:-1]])
        rel = _world_to_rel(params, cam, np.concatenate(outlines))
        ahead = np.maximum.reduceat(rel[:, 0], start).tolist()
        behind = np.minimum.reduceat(rel[:, 0], start).tolist()
        nearest = np.minimum.reduceat(np.hypot(rel[:, 0], rel[:, 1]), start).tolist()
        items: list[tuple[int, float, np.ndarray, float, BGR]] = []
        for i, d in enumerate(ds):
            if ahead[i] < 0.0 or behind[i] > reach:
                continue
            a = int(start[i])
            # flat things first in the order given (a stripe over a body), then prisms far to near
            key = (0, float(i)) if d.height <= 0 else (1, -nearest[i])
            items.append((*key, rel[a:a + n_of[i]], d.height, d.color))
        items.sort(key=lambda t: (t[0], t[1]))
        if items:
            _fill_all(img, params, *_scene(params, [(r, hgt, c) for _, _, r, hgt, c in items]))

    return _lighting(img, params, rng)


# Pixel noise is a window, at an offset drawn per frame, of a fixed pool of unit normals twice
# a frame's size: one draw a frame instead of one a pixel (numpy's normal draws were half a
# frame's cost).  Every pixel's noise is still N(0, pixel_noise), uncorrelated with its
# neighbours' and, pixel for pixel, with other frames' (each frame's window starts elsewhere).
_NOISE_SEED = 0x5EED
_noise_pools: dict[int, np.ndarray] = {}


def _noise_pool(n: int) -> np.ndarray:
    pool = _noise_pools.get(n)
    if pool is None:
        pool = _noise_pools[n] = np.random.default_rng(_NOISE_SEED).standard_normal(2 * n, dtype=np.float32)
    return pool


def _lighting(img: np.ndarray, params: CameraParams, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape[:2]
    j = params.light_jitter
    gain = np.float32(rng.uniform(1.0 - j, 1.0 + j))
    gx, gy = rng.uniform(-j / 2.0, j / 2.0, size=2).astype(np.float32)
    ramp_x = np.linspace(-0.5, 0.5, w, dtype=np.float32)
    ramp_y = np.linspace(-0.5, 0.5, h, dtype=np.float32)
    field_ = gain * (np.float32(1.0) + gx * ramp_x[None, :] + gy * ramp_y[:, None])
    if params.shading > 0:
        coarse = rng.standard_normal(size=(4, 5), dtype=np.float32) * np.float32(params.shading)
        field_ *= 1.0 + cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    out = np.multiply(img, field_[:, :, None], dtype=np.float32)
    if params.pixel_noise > 0:
        n = out.size
        off = int(rng.integers(0, n))
        flat = out.reshape(-1)  # a view: out is contiguous
        flat += _noise_pool(n)[off:off + n] * np.float32(params.pixel_noise)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8)
