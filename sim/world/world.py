"""The simulated world: a headless pymunk space with walls, robots, dummies and one RNG.

Top-down 2D, metres, kilograms, seconds, no gravity (the floor's friction is
modelled per body, see :mod:`.robot`).  ``World.step(dt_control)`` advances
the physics in fine sub-steps of ``dt``.  All noise comes from ``World.rng``,
a single seeded :class:`numpy.random.Generator`, so a seed and a sequence of
commands and reads repeat exactly.

Ground truth (poses, walls) is for **metrics only**, through the ``truth_*``
and ``true_*`` methods; sensors (:mod:`.sensors`) see the world through ray
casts and the camera renderer, never through them.

World files (``sim/worlds/*.toml``; see ``arena.toml`` for a commented one)::

    name = "arena"
    bounds = [x0, y0, x1, y1]          # outer walls are built outside these
    wall_thickness = 0.1
    [[walls]]  a = [x, y]  b = [x, y]  doors = [[offset_from_a, width], ...]
    [[obstacles]]  center = [x, y]  size = [w, h]  angle = 0.0
    [[rooms]]  name = "..."  bounds = [x0, y0, x1, y1]
    [[starts]]  pose = [x, y, theta]
    [goal]  center = [x, y]  size = [w, h]
    [dummy]  pose = [x, y, theta]
"""

from __future__ import annotations

import math
import threading
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pymunk

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb.model import Pose

from .robot import CAT_STATIC, Dummy, DummyParams, RobotParams, SimRobot, nearest_in_reach

if TYPE_CHECKING:
    from .camera import Drawable

__all__ = [
    "Point",
    "WallSegment",
    "Box",
    "Room",
    "WorldLayout",
    "load_layout",
    "layout_names",
    "World",
    "COLOURS",
    "HEIGHTS",
]

Point = tuple[float, float]

#: BGR colours of what the camera sees (walls and the stripe use the camera's own).
COLOURS: dict[str, tuple[int, int, int]] = {
    "obstacle": (70, 60, 50),
    "goal": (80, 140, 80),
    "robot": (170, 110, 40),
    "dummy": (60, 70, 150),
}
#: Heights (m) of the prisms the camera sees.
HEIGHTS: dict[str, float] = {"wall": 0.5, "obstacle": 0.4, "robot": 0.12}


@dataclass(frozen=True, slots=True)
class WallSegment:
    """A straight wall: centre line from ``a`` to ``b``, ``thickness`` metres thick."""

    a: Point
    b: Point
    thickness: float


@dataclass(frozen=True, slots=True)
class Box:
    center: Point
    size: Point
    angle: float = 0.0

    def corners(self) -> list[Point]:
        c, s = math.cos(self.angle), math.sin(self.angle)
        hw, hh = 0.5 * self.size[0], 0.5 * self.size[1]
        out = []
        for dx, dy in ((-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh)):
            out.append((self.center[0] + dx * c - dy * s, self.center[1] + dx * s + dy * c))
        return out

    def contains(self, x: float, y: float) -> bool:
        c, s = math.cos(self.angle), math.sin(self.angle)
        dx, dy = x - self.center[0], y - self.center[1]
        lx, ly = dx * c + dy * s, -dx * s + dy * c
        return abs(lx) <= 0.5 * self.size[0] and abs(ly) <= 0.5 * self.size[1]


@dataclass(frozen=True, slots=True)
class Room:
    name: str
    bounds: tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class WorldLayout:
    """Static geometry and placements of a world file (walls already split at doors)."""

    name: str
    bounds: tuple[float, float, float, float]
    walls: tuple[WallSegment, ...] = ()
    obstacles: tuple[Box, ...] = ()
    rooms: tuple[Room, ...] = ()
    starts: tuple[Pose, ...] = ()
    goal: Box | None = None
    dummy: Pose | None = None
    source: str = "<memory>"


# --- loading -------------------------------------------------------------------

def layout_names() -> tuple[str, ...]:
    """Names of the world files shipped with the simulator."""
    folder = resources.files("ubswarm_sim").joinpath("worlds")
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml")))


def load_layout(name_or_path: str | Path) -> WorldLayout:
    """Load a shipped world by name (``"arena"``, ``"building"``) or a TOML file by path."""
    text: str
    source = str(name_or_path)
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read world file ({exc.strerror}); check the path", file=source) from exc
    else:
        res = resources.files("ubswarm_sim").joinpath("worlds", f"{name_or_path}.toml")
        if not res.is_file():
            raise ConfigError(
                f"no world named {name_or_path!r}; use one of {', '.join(layout_names())} or a .toml path",
                file=source,
            )
        text = res.read_text(encoding="utf-8")
        source = f"ubswarm_sim/worlds/{name_or_path}.toml"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML ({exc}); fix the syntax", file=source) from exc
    return _parse_layout(data, source)


def _nums(value: Any, n: int, file: str, entry: str) -> tuple[float, ...]:
    if (
        not isinstance(value, list)
        or len(value) != n
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        or not all(math.isfinite(v) for v in value)
    ):
        raise ConfigError(f"expected a list of {n} numbers, got {value!r}", file=file, entry=entry)
    return tuple(float(v) for v in value)


def _parse_layout(data: Mapping[str, Any], src: str) -> WorldLayout:
    known = {"name", "description", "bounds", "wall_thickness", "walls", "obstacles", "rooms",
             "starts", "goal", "dummy"}
    for key in data:
        if key not in known:
            raise ConfigError(f"unknown key; allowed keys are {', '.join(sorted(known))}", file=src, entry=key)
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError("missing or empty; give the world a name", file=src, entry="name")
    x0, y0, x1, y1 = _nums(data.get("bounds"), 4, src, "bounds")
    if not (x1 > x0 and y1 > y0):
        raise ConfigError("must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0", file=src, entry="bounds")
    thick = data.get("wall_thickness", 0.1)
    if not isinstance(thick, int | float) or not thick > 0:
        raise ConfigError(f"must be a positive number of metres, got {thick!r}", file=src, entry="wall_thickness")
    thick = float(thick)
    h = 0.5 * thick
    # Outer walls sit outside the bounds so the free area is exactly the bounds.
    walls: list[WallSegment] = [
        WallSegment((x0 - thick, y0 - h), (x1 + thick, y0 - h), thick),
        WallSegment((x1 + h, y0 - thick), (x1 + h, y1 + thick), thick),
        WallSegment((x1 + thick, y1 + h), (x0 - thick, y1 + h), thick),
        WallSegment((x0 - h, y1 + thick), (x0 - h, y0 - thick), thick),
    ]
    for i, w in enumerate(_table_list(data, "walls", src)):
        entry = f"walls[{i}]"
        a = _nums(w.get("a"), 2, src, f"{entry}.a")
        b = _nums(w.get("b"), 2, src, f"{entry}.b")
        doors = w.get("doors", [])
        if not isinstance(doors, list):
            raise ConfigError("must be a list of [offset, width] pairs", file=src, entry=f"{entry}.doors")
        cuts = [_nums(d, 2, src, f"{entry}.doors[{j}]") for j, d in enumerate(doors)]
        walls.extend(_split_wall(a, b, cuts, thick, src, entry))
    obstacles = []
    for i, o in enumerate(_table_list(data, "obstacles", src)):
        entry = f"obstacles[{i}]"
        c = _nums(o.get("center"), 2, src, f"{entry}.center")
        s = _nums(o.get("size"), 2, src, f"{entry}.size")
        if not (s[0] > 0 and s[1] > 0):
            raise ConfigError("sizes must be > 0", file=src, entry=f"{entry}.size")
        obstacles.append(Box((c[0], c[1]), (s[0], s[1]), float(o.get("angle", 0.0))))
    rooms = []
    for i, r in enumerate(_table_list(data, "rooms", src)):
        rb = _nums(r.get("bounds"), 4, src, f"rooms[{i}].bounds")
        rooms.append(Room(str(r.get("name", f"room{i}")), (rb[0], rb[1], rb[2], rb[3])))
    starts = []
    for i, s in enumerate(_table_list(data, "starts", src)):
        p = _nums(s.get("pose"), 3, src, f"starts[{i}].pose")
        if not (x0 < p[0] < x1 and y0 < p[1] < y1):
            raise ConfigError("start position is outside the bounds; move it inside", file=src, entry=f"starts[{i}]")
        starts.append(Pose(p[0], p[1], p[2]))
    goal = None
    if "goal" in data:
        g = data["goal"]
        if not isinstance(g, dict):
            raise ConfigError("must be a table with center and size", file=src, entry="goal")
        gc = _nums(g.get("center"), 2, src, "goal.center")
        gs = _nums(g.get("size"), 2, src, "goal.size")
        goal = Box((gc[0], gc[1]), (gs[0], gs[1]), float(g.get("angle", 0.0)))
    dummy = None
    if "dummy" in data:
        d = data["dummy"]
        if not isinstance(d, dict):
            raise ConfigError("must be a table with a pose", file=src, entry="dummy")
        dp = _nums(d.get("pose"), 3, src, "dummy.pose")
        dummy = Pose(dp[0], dp[1], dp[2])
    return WorldLayout(
        name=name,
        bounds=(x0, y0, x1, y1),
        walls=tuple(walls),
        obstacles=tuple(obstacles),
        rooms=tuple(rooms),
        starts=tuple(starts),
        goal=goal,
        dummy=dummy,
        source=src,
    )


def _table_list(data: Mapping[str, Any], key: str, src: str) -> list[dict[str, Any]]:
    value = data.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise ConfigError(f"must be an array of tables ([[{key}]])", file=src, entry=key)
    return value


def _split_wall(
    a: tuple[float, ...], b: tuple[float, ...], doors: list[tuple[float, ...]], thick: float, src: str, entry: str
) -> list[WallSegment]:
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    if length <= 0:
        raise ConfigError("a wall needs two distinct end points", file=src, entry=entry)
    ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length
    spans: list[tuple[float, float]] = []
    pos = 0.0
    for off, width in sorted(doors):
        lo, hi = off - 0.5 * width, off + 0.5 * width
        if width <= 0 or lo < pos or hi > length:
            raise ConfigError(
                f"door at {off} m, {width} m wide, does not fit on a {length:.2f} m wall or overlaps another",
                file=src,
                entry=f"{entry}.doors",
            )
        if lo > pos:
            spans.append((pos, lo))
        pos = hi
    if pos < length:
        spans.append((pos, length))
    return [
        WallSegment((a[0] + ux * s, a[1] + uy * s), (a[0] + ux * e, a[1] + uy * e), thick) for s, e in spans
    ]


# --- the world -----------------------------------------------------------------

class World:
    """A pymunk space, its robots and dummies, the simulated time and the one RNG.

    Not thread-safe by itself: callers from several threads (HALs, the
    stepping driver) hold :attr:`lock`, which every method here takes.
    """

    def __init__(
        self,
        seed: int,
        dt: float = 1.0 / 100.0,
        *,
        layout: WorldLayout | str | Path | None = None,
    ) -> None:
        if not (math.isfinite(dt) and 0 < dt <= 0.1):
            raise ValueError(f"physics dt must be in (0, 0.1] s, got {dt!r}")
        self.seed = seed
        self.dt = float(dt)
        self.rng = np.random.default_rng(seed)
        self.lock = threading.RLock()
        self.time = 0.0
        self.steps = 0  # physics sub-steps taken
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.collision_slop = 0.002  # metres, not pixels
        self.space.iterations = 15
        if isinstance(layout, str | Path):
            layout = load_layout(layout)
        self.layout = layout
        self.robots: dict[str, SimRobot] = {}
        self.dummies: list[Dummy] = []
        self._walls: list[WallSegment] = []
        self._obstacles: list[Box] = []
        self._static_filter = pymunk.ShapeFilter(categories=CAT_STATIC)
        if layout is not None:
            for w in layout.walls:
                self.add_wall(w.a, w.b, w.thickness)
            for o in layout.obstacles:
                self.add_obstacle(o)

    @classmethod
    def from_layout(cls, name_or_path: str | Path, seed: int, dt: float = 1.0 / 100.0) -> World:
        return cls(seed, dt, layout=load_layout(name_or_path))

    # --- building ------------------------------------------------------------------
    def add_wall(self, a: Point, b: Point, thickness: float = 0.1) -> None:
        with self.lock:
            seg = pymunk.Segment(self.space.static_body, a, b, 0.5 * thickness)
            seg.friction = 0.6
            seg.filter = self._static_filter
            self.space.add(seg)
            self._walls.append(WallSegment((float(a[0]), float(a[1])), (float(b[0]), float(b[1])), thickness))

    def add_obstacle(self, box: Box) -> None:
        with self.lock:
            poly = pymunk.Poly(self.space.static_body, box.corners())
            poly.friction = 0.6
            poly.filter = self._static_filter
            self.space.add(poly)
            self._obstacles.append(box)

    def start_pose(self, index: int) -> Pose:
        """The ``index``-th start pose of the layout (cycling), for placing robots."""
        if self.layout is None or not self.layout.starts:
            raise ValueError("this world has no start poses; pass a pose explicitly")
        return self.layout.starts[index % len(self.layout.starts)]

    def add_robot(
        self,
        rid: str,
        pose: Pose | None = None,
        *,
        params: RobotParams | None = None,
        slip: float = 1.0,
    ) -> SimRobot:
        """Add a robot at ``pose`` (default: the next start pose of the layout)."""
        with self.lock:
            if rid in self.robots:
                raise ValueError(f"robot {rid!r} is already in the world")
            if pose is None:
                pose = self.start_pose(len(self.robots))
            robot = SimRobot(self.space, rid, pose, params or RobotParams(), slip=slip, group=len(self.robots) + 1)
            self.robots[rid] = robot
            return robot

    def add_dummy(self, mass_kg: float, pose: Pose | None = None, *, params: DummyParams | None = None) -> Dummy:
        """Add a movable dummy of ``mass_kg`` (default pose: the layout's ``[dummy]``)."""
        with self.lock:
            if pose is None:
                if self.layout is None or self.layout.dummy is None:
                    raise ValueError("this world has no [dummy] pose; pass a pose explicitly")
                pose = self.layout.dummy
            base = params or DummyParams()
            p = DummyParams(mass_kg, base.length_m, base.width_m, base.floor_mu, base.contact_friction)
            dummy = Dummy(self.space, pose, p)
            self.dummies.append(dummy)
            return dummy

    def robot(self, rid: str) -> SimRobot:
        try:
            return self.robots[rid]
        except KeyError:
            raise KeyError(f"no robot {rid!r} in the world; robots are {', '.join(self.robots) or 'none'}") from None

    # --- running -------------------------------------------------------------------
    def step(self, dt_control: float) -> float:
        """Advance ``dt_control`` seconds in physics sub-steps of about ``dt``; return the time."""
        if not (math.isfinite(dt_control) and dt_control > 0):
            raise ValueError(f"dt_control must be a positive number of seconds, got {dt_control!r}")
        with self.lock:
            n = max(1, round(dt_control / self.dt))
            h = dt_control / n
            robots = list(self.robots.values())
            space = self.space
            for _ in range(n):
                for r in robots:
                    r._substep()
                space.step(h)
            self.steps += n
            self.time += dt_control
            for r in robots:
                r._tick(dt_control, h)
            return self.time

    # --- what sensors may use ----------------------------------------------------------
    def ray(self, start: Point, end: Point, query_filter: pymunk.ShapeFilter) -> float | None:
        """Fraction (0..1) along ``start -> end`` of the first shape hit, or None."""
        with self.lock:
            hit = self.space.segment_query_first(start, end, 0.0, query_filter)
            return None if hit is None else float(hit.alpha)

    def grip_target(self, rid: str) -> pymunk.Body | None:
        """The movable body within reach of ``rid``'s gripper, if any."""
        with self.lock:
            return nearest_in_reach(self.robot(rid), [d.body for d in self.dummies])

    def drawables(self) -> tuple[Drawable, ...]:
        """What the camera can see (:class:`ubswarm_sim.world.camera.Drawable` records, world metres).

        Flat things (goal patch, dummy, its white stripe) come in painting
        order; walls, obstacles and robots are prisms with a height.
        """
        from .camera import WALL_GREY, WHITE, Drawable

        with self.lock:
            out: list[Drawable] = []
            if self.layout is not None and self.layout.goal is not None:
                out.append(Drawable.polygon(self.layout.goal.corners(), COLOURS["goal"], tag="goal"))
            for d in self.dummies:
                a, b = d.stripe()
                out.append(Drawable.polygon(d.corners(), COLOURS["dummy"], tag="dummy"))
                out.append(Drawable.segment(a, b, 0.3 * d.params.width_m, WHITE, tag="stripe"))
            for w in self._walls:
                out.append(Drawable.segment(w.a, w.b, w.thickness, WALL_GREY, height=HEIGHTS["wall"], tag="wall"))
            for o in self._obstacles:
                out.append(Drawable.polygon(o.corners(), COLOURS["obstacle"], height=HEIGHTS["obstacle"], tag="obstacle"))
            for r in self.robots.values():
                out.append(
                    Drawable.polygon(r.outline(), COLOURS["robot"], height=HEIGHTS["robot"], tag=f"robot:{r.rid}")
                )
            return tuple(out)

    def in_goal(self, x: float, y: float) -> bool:
        """Whether a point lies in the layout's goal zone (mission geometry, not a sensor)."""
        goal = None if self.layout is None else self.layout.goal
        return goal is not None and goal.contains(x, y)

    # --- ground truth: METRICS ONLY ---------------------------------------------------
    def truth_pose(self, rid: str) -> Pose:
        """True pose of a robot.  For metrics and tests only, never for a robot's own use."""
        with self.lock:
            return self.robot(rid).pose()

    def truth_dummy_pose(self, index: int = 0) -> Pose:
        """True pose of a dummy.  Metrics only."""
        with self.lock:
            return self.dummies[index].pose()

    def true_walls(self) -> tuple[WallSegment, ...]:
        """Every wall segment, doors cut out.  Metrics only."""
        with self.lock:
            return tuple(self._walls)

    def true_obstacles(self) -> tuple[Box, ...]:
        with self.lock:
            return tuple(self._obstacles)

    def truth_wall_distance(self, x: float, y: float, max_distance: float = 10.0) -> float:
        """Distance from a point to the nearest wall or obstacle surface (negative inside).  Metrics only."""
        with self.lock:
            q = self.space.point_query_nearest((x, y), max_distance, pymunk.ShapeFilter(mask=CAT_STATIC))
            return max_distance if q is None else float(q.distance)
