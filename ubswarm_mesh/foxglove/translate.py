"""Mesh messages into Foxglove's well-known schemas: the one place that decides what Foxglove shows.

:class:`Translator` is pure (no Zenoh, no file, no clock): it takes what the mesh
carried (a sample's key and bytes, a liveliness change) with its time and returns
:class:`Out` records (topic, schema, encoded bytes, time).  The recorder writes
them into the MCAP beside the raw channels (:mod:`.record`), the live server
logs them to its WebSocket clients (:mod:`.live`).

Topics (:data:`TOPICS`):

* ``/robots`` (``foxglove.SceneUpdate``): each robot a box at its **estimated**
  pose (what it publishes in its status), coloured by state, with its id and
  state as a label; grey once its liveliness token vanished.
* ``/tf`` (``foxglove.FrameTransform``): ``world`` -> ``<rid>``, the estimated pose.
* ``/ranges`` (``foxglove.SceneUpdate``): a robot's range readings (its scans)
  as lines from the sensor to the echo.
* ``/sightings`` (``foxglove.SceneUpdate``): where robots saw the target (the dummy).
* ``/arena`` (``foxglove.SceneUpdate``): walls, obstacles and the goal zone,
  when the run knows its layout (:meth:`Translator.arena`).
* ``/log`` (``foxglove.Log``): events, auction rounds and every change of a
  sub-task's claim (state, epoch, holders) as log lines.
* ``/events``, ``/claims``, ``/rounds`` (JSON): those messages as recorded on
  the raw channels (envelope and body), with the same JSON Schemas.
* ``/battery``, ``/utilities`` (JSON): every robot's battery (mAh) and its
  utility per sub-task, one map per message, for the Plot panel.
* ``/sim/truth/tf`` and ``/sim/truth/scene``: the simulator's **true** poses of
  the robots (frames ``<rid>/true``) and of the dummy; only a simulated run has
  them (:meth:`Translator.truth`), and nothing a robot senses comes from them.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack

from ..keys import Keys, swarm_of_key
from ..wire import codec
from ..wire.jsonschema import schema_bytes
from ..wire.messages import (
    Claim,
    Event,
    EventType,
    RobotState,
    Round,
    Scan,
    Sighting,
    Status,
    Utility,
)

__all__ = ["FRAME", "TOPICS", "JSON_SCHEMAS", "Out", "Topic", "Translator", "schema_of"]

log = logging.getLogger(__name__)

FRAME = "world"  # the fixed frame every pose is in (the arena's x, y in metres, z up)


@dataclass(frozen=True, slots=True)
class Topic:
    """A Foxglove channel: its schema name and how its messages are encoded."""

    schema: str  # "foxglove.SceneUpdate", ... or a JSON schema's name
    encoding: str  # "protobuf" (Foxglove's well-known schemas) or "json"
    source: str = "mesh"  # "mesh": made from what the robots published; "simulator": the simulator's truth


_SCENE, _TF, _LOG = "foxglove.SceneUpdate", "foxglove.FrameTransform", "foxglove.Log"
TOPICS: dict[str, Topic] = {
    "/robots": Topic(_SCENE, "protobuf"),
    "/tf": Topic(_TF, "protobuf"),
    "/ranges": Topic(_SCENE, "protobuf"),
    "/sightings": Topic(_SCENE, "protobuf"),
    "/arena": Topic(_SCENE, "protobuf", "layout"),
    "/log": Topic(_LOG, "protobuf"),
    "/events": Topic("ubswarm.event", "json"),
    "/claims": Topic("ubswarm.claim", "json"),
    "/rounds": Topic("ubswarm.round", "json"),
    "/battery": Topic("ubswarm.foxglove.battery", "json"),
    "/utilities": Topic("ubswarm.foxglove.utilities", "json"),
    "/sim/truth/tf": Topic(_TF, "protobuf", "simulator"),
    "/sim/truth/scene": Topic(_SCENE, "protobuf", "simulator"),
}

_DRAFT = "https://json-schema.org/draft/2020-12/schema"
JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "ubswarm.foxglove.battery": {
        "$schema": _DRAFT, "title": "every robot's battery as last reported (mAh), by robot id",
        "type": "object", "additionalProperties": {"type": "number"},
    },
    "ubswarm.foxglove.utilities": {
        "$schema": _DRAFT, "title": "every robot's utility (eq. 6) per sub-task as last reported, by robot id",
        "type": "object",
        "additionalProperties": {"type": "object", "additionalProperties": {"type": "number"}},
    },
}


def schema_of(topic: str) -> tuple[str, str, bytes]:
    """(schema name, schema encoding, schema data) of one of :data:`TOPICS`, as MCAP and the live server carry it."""
    t = TOPICS[topic]
    if t.encoding == "protobuf":
        s = getattr(_fg(), t.schema.split(".", 1)[1]).get_schema()
        return s.name, s.encoding, bytes(s.data)
    if t.schema in JSON_SCHEMAS:
        return t.schema, "jsonschema", json.dumps(JSON_SCHEMAS[t.schema], separators=(",", ":")).encode()
    return t.schema, "jsonschema", schema_bytes(t.schema.split(".", 1)[1])


def _fg() -> Any:
    import foxglove.messages as m  # a compiled extension: imported on first use

    return m


@dataclass(frozen=True, slots=True)
class Out:
    """One message for a Foxglove channel: ``topic`` of :data:`TOPICS`, ``data`` in its encoding, at ``t_ns``."""

    topic: str
    data: bytes
    t_ns: int


# colour by state (r, g, b): calm for waiting, warm for coordinating, green at work, red failed
STATE_COLOURS: dict[str, tuple[float, float, float]] = {
    RobotState.IDLE.value: (0.55, 0.6, 0.68),
    RobotState.REASONING.value: (0.95, 0.8, 0.2),
    RobotState.AUCTIONING.value: (0.95, 0.55, 0.15),
    RobotState.NAVIGATING.value: (0.2, 0.5, 0.95),
    RobotState.WORKING.value: (0.15, 0.75, 0.3),
    RobotState.FAILED.value: (0.9, 0.15, 0.15),
    "gone": (0.25, 0.25, 0.25),
}
ROBOT_SIZE = (0.2, 0.16, 0.12)  # m: a box of the paper's robots' footprint
_WARN = {EventType.SENSOR_FAILED, EventType.STUCK, EventType.LOST_CLAIM, EventType.BOARD_LOST, EventType.HELP}


@dataclass(slots=True)
class _Robot:
    state: str = RobotState.IDLE.value
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    battery: float = 0.0
    held: str = ""
    alive: bool = True
    known: bool = False  # a status was heard


@dataclass(slots=True)
class TranslatorStats:
    samples: int = 0  # samples fed
    skipped: int = 0  # not a ubswarm message this translator could decode (counted, not shown)
    out: int = 0  # Foxglove messages made
    by_topic: dict[str, int] = field(default_factory=dict)


class Translator:
    """Mesh traffic in, Foxglove messages out (see the module docstring).  Not thread-safe: one caller."""

    def __init__(self) -> None:
        self._robots: dict[str, _Robot] = {}
        self._utilities: dict[str, dict[str, float]] = {}
        self._claims: dict[tuple[str, str], tuple[str, int, tuple[str, ...]]] = {}  # last logged, per sub-task
        self.stats = TranslatorStats()

    # ------------------------------------------------------------------ inputs
    def sample(self, key: str, payload: bytes, t_ns: int) -> list[Out]:
        """One sample put on ``key``; anything that is not a valid ubswarm message gives nothing (counted)."""
        self.stats.samples += 1
        try:
            env = codec.decode(payload)
        except Exception as exc:  # noqa: BLE001 - WireError and msgpack's own: a foreign or damaged sample
            self.stats.skipped += 1
            log.debug("foxglove: skipping an undecodable sample on %s: %s", key, exc)
            return []
        body = env.body
        if isinstance(body, Status):
            return self._count(self._status(body, t_ns))
        if isinstance(body, Utility):
            self._utilities[body.robot] = {v.subtask: float(v.utility) for v in body.values if math.isfinite(v.utility)}
            return self._count([Out("/utilities", _json(self._utilities), t_ns)])
        if isinstance(body, Event):
            return self._count(self._event(body, env.origin, payload, t_ns))
        if isinstance(body, Claim):
            return self._count(self._claim(body, env.origin, payload, t_ns))
        if isinstance(body, Round):
            return self._count(self._round(body, payload, t_ns))
        if isinstance(body, Scan):
            return self._count(self._scan(body, t_ns))
        if isinstance(body, Sighting):
            return self._count(self._sighting(body, t_ns))
        return []

    def token(self, key: str, alive: bool, t_ns: int) -> list[Out]:
        """A robot's liveliness token (``.../alive/<rid>``) appeared or vanished."""
        swarm = swarm_of_key(key)
        rid = None if swarm is None else Keys(swarm).alive_id(key)
        if rid is None:
            return []
        r = self._robots.setdefault(rid, _Robot())
        r.alive = bool(alive)
        out = [Out("/log", self._log(t_ns, 2 if alive else 3, rid, f"{rid} {'joined the mesh' if alive else 'left the mesh'}"), t_ns)]
        if r.known:
            out.append(Out("/robots", self._robots_update(t_ns, [rid]), t_ns))
        return self._count(out)

    def arena(self, layout: Any, t_ns: int) -> list[Out]:
        """The arena of a run whose layout is known: walls, obstacles, goal zone (duck-typed: a world
        layout's ``walls`` with ``a``, ``b``, ``thickness``; ``obstacles`` and ``goal`` with ``center``,
        ``size``, ``angle``)."""
        m = _fg()
        ents = []
        for i, w in enumerate(getattr(layout, "walls", ()) or ()):
            (ax, ay), (bx, by) = w.a, w.b
            length = math.hypot(bx - ax, by - ay)
            ents.append(self._box_entity(t_ns, f"wall/{i}", ((ax + bx) / 2, (ay + by) / 2, 0.25),
                                         math.atan2(by - ay, bx - ax), (length + w.thickness, w.thickness, 0.5),
                                         (0.5, 0.5, 0.55, 1.0)))
        for i, o in enumerate(getattr(layout, "obstacles", ()) or ()):
            ents.append(self._box_entity(t_ns, f"obstacle/{i}", (o.center[0], o.center[1], 0.2), o.angle,
                                         (o.size[0], o.size[1], 0.4), (0.45, 0.35, 0.3, 1.0)))
        goal = getattr(layout, "goal", None)
        if goal is not None:
            ents.append(self._box_entity(t_ns, "goal", (goal.center[0], goal.center[1], 0.005), goal.angle,
                                         (goal.size[0], goal.size[1], 0.01), (0.2, 0.8, 0.3, 0.35),
                                         label="goal zone"))
        if not ents:
            return []
        return self._count([Out("/arena", m.SceneUpdate(entities=ents).encode(), t_ns)])

    def truth(self, t_ns: int, robots: Mapping[str, tuple[float, float, float]],
              dummies: Sequence[tuple[float, float, float]] = ()) -> list[Out]:
        """The simulator's true poses (x, y, theta) of the robots and dummies, on the ``/sim/truth/*``
        topics only: a run's ground truth, labelled as such, never fed back to the robots."""
        m = _fg()
        out = [Out("/sim/truth/tf", self._tf(t_ns, f"{rid}/true", pose), t_ns) for rid, pose in sorted(robots.items())]
        ents = [self._box_entity(t_ns, f"{rid}/true", (p[0], p[1], ROBOT_SIZE[2] / 2), p[2], ROBOT_SIZE,
                                 (1.0, 1.0, 1.0, 0.25), label=None) for rid, p in sorted(robots.items())]
        for i, p in enumerate(dummies):
            name = "dummy" if i == 0 else f"dummy{i}"
            ents.append(self._box_entity(t_ns, name, (p[0], p[1], 0.05), p[2], (0.3, 0.15, 0.1),
                                         (0.85, 0.3, 0.75, 1.0), label=f"{name} (true)"))
        out.append(Out("/sim/truth/scene", m.SceneUpdate(entities=ents).encode(), t_ns))
        return self._count(out)

    def refresh(self, t_ns: int) -> list[Out]:
        """Every robot known so far again (for a viewer that joined late)."""
        rids = [rid for rid, r in self._robots.items() if r.known]
        return self._count([Out("/robots", self._robots_update(t_ns, rids), t_ns)]) if rids else []

    # ------------------------------------------------------------------ per message
    def _status(self, st: Status, t_ns: int) -> list[Out]:
        r = self._robots.setdefault(st.robot, _Robot())
        r.state, r.pose, r.battery, r.known = st.state.value, (st.x, st.y, st.theta), float(st.battery_mah), True
        r.held = ",".join(h.subtask for h in st.held)
        batteries = {rid: x.battery for rid, x in sorted(self._robots.items()) if x.known and math.isfinite(x.battery)}
        return [Out("/robots", self._robots_update(t_ns, [st.robot]), t_ns),
                Out("/tf", self._tf(t_ns, st.robot, r.pose), t_ns),
                Out("/battery", _json(batteries), t_ns)]

    def _event(self, ev: Event, origin: str, payload: bytes, t_ns: int) -> list[Out]:
        what = f" {ev.mission}/{ev.subtask}" if ev.subtask else ""
        text = f"{ev.robot}: {ev.event.value}{what}{f' ({ev.detail})' if ev.detail else ''}"
        level = 4 if ev.event is EventType.ERROR else 3 if ev.event in _WARN else 2
        return [Out("/log", self._log(t_ns, level, origin, text), t_ns), *_raw_json("/events", payload, t_ns)]

    def _claim(self, c: Claim, origin: str, payload: bytes, t_ns: int) -> list[Out]:
        """Every claim on /claims; on /log only a change of a sub-task's holding (every writer republishes it)."""
        now = (c.state.value, c.epoch, c.holders)
        if self._claims.get((c.mission, c.subtask)) == now:
            return _raw_json("/claims", payload, t_ns)
        self._claims[(c.mission, c.subtask)] = now
        text = (f"claim {c.mission}/{c.subtask}: {c.state.value} epoch {c.epoch} by {','.join(c.holders) or '-'} "
                f"(utility {c.utility:.3g})")
        return [Out("/log", self._log(t_ns, 2, origin, text), t_ns), *_raw_json("/claims", payload, t_ns)]

    def _round(self, rd: Round, payload: bytes, t_ns: int) -> list[Out]:
        text = (f"round {rd.mission}/{rd.subtask} ({rd.reason}, by {rd.caller}): {len(rd.bids)} bids in "
                f"{rd.latency_ms:.1f} ms -> {rd.winner or 'no winner'}")
        return [Out("/log", self._log(t_ns, 2, rd.caller, text), t_ns), *_raw_json("/rounds", payload, t_ns)]

    def _scan(self, sc: Scan, t_ns: int) -> list[Out]:
        m = _fg()
        c, s = math.cos(sc.theta), math.sin(sc.theta)
        pts = []
        for rd in sc.readings:
            mx, my = sc.x + rd.x * c - rd.y * s, sc.y + rd.x * s + rd.y * c
            d = min(rd.range_m, rd.max_range_m)
            a = sc.theta + rd.angle
            pts += [m.Point3(x=mx, y=my, z=0.08), m.Point3(x=mx + d * math.cos(a), y=my + d * math.sin(a), z=0.08)]
        line = m.LinePrimitive(type=m.LinePrimitiveLineType.LineList, thickness=0.01, points=pts,
                               color=m.Color(r=1.0, g=0.4, b=0.1, a=0.9))
        ent = m.SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME, id=f"{sc.robot}/ranges", lines=[line])
        return [Out("/ranges", m.SceneUpdate(entities=[ent]).encode(), t_ns)]

    def _sighting(self, sg: Sighting, t_ns: int) -> list[Out]:
        m = _fg()
        ent = self._box_entity(t_ns, f"{sg.subtask}/{sg.robot}", (sg.x, sg.y, 0.05), 0.0, (0.12, 0.12, 0.1),
                               (0.85, 0.3, 0.75, 0.6), label=f"target seen by {sg.robot} ({sg.basis.value})")
        return [Out("/sightings", m.SceneUpdate(entities=[ent]).encode(), t_ns)]

    # ------------------------------------------------------------------ building blocks
    def _count(self, outs: list[Out]) -> list[Out]:
        st = self.stats
        st.out += len(outs)
        for o in outs:
            st.by_topic[o.topic] = st.by_topic.get(o.topic, 0) + 1
        return outs

    def _robots_update(self, t_ns: int, rids: Iterable[str]) -> bytes:
        m = _fg()
        ents = []
        for rid in rids:
            r = self._robots[rid]
            state = r.state if r.alive else "gone"
            x, y, th = r.pose
            rgb = STATE_COLOURS.get(state, (0.6, 0.6, 0.6))
            label = f"{rid} {state}" + (f" [{r.held}]" if r.held else "")
            ents.append(self._box_entity(t_ns, rid, (x, y, ROBOT_SIZE[2] / 2), th, ROBOT_SIZE, (*rgb, 1.0), label=label,
                                         metadata={"state": state, "battery_mah": f"{r.battery:.0f}", "held": r.held}))
        return m.SceneUpdate(entities=ents).encode()

    def _box_entity(self, t_ns: int, eid: str, xyz: tuple[float, float, float], yaw: float,
                    size: tuple[float, float, float], rgba: tuple[float, float, float, float], *,
                    label: str | None = None, metadata: Mapping[str, str] | None = None) -> Any:
        m = _fg()
        cube = m.CubePrimitive(pose=_pose(xyz, yaw), size=m.Vector3(x=size[0], y=size[1], z=size[2]),
                               color=m.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))
        texts = []
        if label:
            texts.append(m.TextPrimitive(pose=_pose((xyz[0], xyz[1], xyz[2] + size[2] / 2 + 0.12), 0.0), billboard=True,
                                         font_size=14.0, scale_invariant=True, color=m.Color(r=1.0, g=1.0, b=1.0, a=1.0),
                                         text=label))
        meta = [m.KeyValuePair(key=k, value=v) for k, v in (metadata or {}).items()]
        return m.SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME, id=eid, cubes=[cube], texts=texts, metadata=meta)

    def _tf(self, t_ns: int, child: str, pose: tuple[float, float, float]) -> bytes:
        m = _fg()
        x, y, th = pose
        return m.FrameTransform(timestamp=_stamp(t_ns), parent_frame_id=FRAME, child_frame_id=child,
                                translation=m.Vector3(x=x, y=y, z=0.0), rotation=_quat(th)).encode()

    def _log(self, t_ns: int, level: int, name: str, text: str) -> bytes:
        """A foxglove.Log line; ``level`` 1 debug, 2 info, 3 warning, 4 error."""
        m = _fg()
        lv = (m.LogLevel.Debug, m.LogLevel.Info, m.LogLevel.Warning, m.LogLevel.Error)[max(1, min(level, 4)) - 1]
        return m.Log(timestamp=_stamp(t_ns), level=lv, message=text, name=name).encode()


def _stamp(t_ns: int) -> Any:
    return _fg().Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def _quat(yaw: float) -> Any:
    return _fg().Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _pose(xyz: tuple[float, float, float], yaw: float) -> Any:
    m = _fg()
    return m.Pose(position=m.Vector3(x=xyz[0], y=xyz[1], z=xyz[2]), orientation=_quat(yaw))


_ENC = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


def _json(obj: Any) -> bytes:
    return _ENC(obj).encode()


def _raw_json(topic: str, payload: bytes, t_ns: int) -> list[Out]:
    """The message as the raw channels record it (its MessagePack map as JSON), or nothing when JSON
    cannot carry it (a foreign encoder's NaN or bytes: the raw channel keeps it verbatim)."""
    try:
        return [Out(topic, _ENC(msgpack.unpackb(payload, raw=False)).encode(), t_ns)]
    except (ValueError, TypeError):
        return []
