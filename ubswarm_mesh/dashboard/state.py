"""What the dashboard knows of a swarm: decoded messages folded into robots, missions, rounds, events.

Pure logic: no Zenoh, no asyncio, no wall clock.  :meth:`SwarmState.apply` takes
one decoded envelope, the key it came on and the receive time (wall seconds,
passed in), and returns the :class:`Change` records the page must see; the
server numbers and fans them out.  :meth:`SwarmState.snapshot` is the whole
state as JSON-ready data (what ``GET /api/state`` returns).

Folding rules:

* a robot is created by the first message that names it (status, utility,
  devices, event, liveliness) and never deleted: whether it went silent (no
  message for ``stale_s``, or its liveliness token gone) is the client's
  fold (:class:`~ubswarm_mesh.client.views.RobotTable`, one rule and one
  default timeout for every tool); a silent robot keeps its last values;
* claims fold by their body (``Claim.mission`` / ``Claim.subtask``), never by
  key segments, in the robots' own order (:func:`~ubswarm_mesh.mesh.claims.supersedes`:
  DONE is final, else the higher epoch, ...).  Every accepted change of holders opens a
  new segment of that sub-task's swimlane; a change of holders after the
  first holder is a hand-over, labelled with the round that made it
  (matched by mission, sub-task and epoch, whichever arrives first);
* times on the swimlanes are mission-clock seconds (the senders' envelope
  ``ts``; a record's hand-over times are relative to its ``started_at`` and
  are converted);
* a :class:`~ubswarm_mesh.wire.messages.Record` marks its mission finished and
  fills in lanes the dashboard did not see live.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from ..client.views import DEFAULT_STALE_S, Robot, RobotTable
from ..mesh.claims import supersedes
from ..mesh.coordinator import ADDED, REMOVED
from ..wire.messages import (
    Claim,
    ClaimState,
    Devices,
    Envelope,
    Event,
    EventType,
    MissionSpec,
    Outcome,
    Progress,
    Record,
    Round,
    Sighting,
    Status,
    Utility,
)

__all__ = ["Change", "SwarmState", "severity_of", "SEVERITIES"]

SEVERITIES = ("info", "warn", "error")
_EVENT_SEVERITY = {
    EventType.ERROR: "error",
    EventType.SENSOR_FAILED: "warn",
    EventType.STUCK: "warn",
    EventType.LOST_CLAIM: "warn",
    EventType.LEFT: "warn",
    EventType.BOARD_LOST: "warn",
}
_COMMON_KINDS = frozenset({"motor", "encoder", "servo", "button"})  # every robot has them: not its type


def severity_of(event: EventType) -> str:
    return _EVENT_SEVERITY.get(event, "info")


@dataclass(frozen=True, slots=True)
class Change:
    """One thing the page must update: ``kind`` is robot, mission, round, event or meta."""

    kind: str
    key: str  # robot id, mission id, round number, event number, "meta"
    data: dict[str, Any]


def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else round(float(x), 4)


@dataclass(slots=True)
class _Robot:
    id: str
    status: dict[str, Any] | None = None
    utilities: dict[str, float] = field(default_factory=dict)  # "mission/subtask" -> utility
    devices: list[dict[str, Any]] = field(default_factory=list)  # last scan
    scan: int = 0
    ts: float | None = None  # the sender's clock on its last status
    silent: bool = False  # as last shown (the table's stale, at the last change)
    injected: dict[str, str] = field(default_factory=dict)  # device -> fault the dashboard sent (cover, fail)
    removed: bool | None = None  # out of service: the robot's own LEFT / JOINED event says so
    remove_sent: bool | None = None  # what the dashboard last asked (remove: True, add: False)
    trail: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=200))

    def kinds(self) -> list[str]:
        return sorted({d["kind"] for d in self.devices})

    def faults(self) -> dict[str, str]:
        """Devices not ok: the last scan's view, overridden by the (more frequent) status."""
        out = {d["name"]: d["state"] for d in self.devices if d["state"] != "ok"}
        for name, state in (self.status or {}).get("devices", []):
            if state == "ok":
                out.pop(name, None)
            else:
                out[name] = state
        return dict(sorted(out.items()))

    def to_json(self, seen: Robot | None, trail: bool) -> dict[str, Any]:
        """``seen``: the robot table's record of it (receive time, liveliness token)."""
        out: dict[str, Any] = {
            "id": self.id,
            "type": "+".join(k for k in self.kinds() if k not in _COMMON_KINDS) or "base",
            "status": self.status,
            "utilities": dict(self.utilities),
            "devices": list(self.devices),
            "scan": self.scan,
            "last_seen": None if seen is None else seen.last_seen,  # receive time, wall seconds
            "ts": self.ts,
            "alive": None if seen is None else seen.alive,  # None until the dashboard learns it
            "silent": self.silent,
            "faults": self.faults(),
            "injected": dict(sorted(self.injected.items())),
            "removed": bool(self.removed),
            "remove_sent": self.remove_sent,
        }
        if trail:
            out["trail"] = [list(p) for p in self.trail]
        return out


@dataclass(slots=True)
class _Mission:
    id: str
    task: str = ""
    mode: str = ""
    started_at: float | None = None
    ended_at: float | None = None
    speed: float = 1.0
    status: str = "running"  # running, done, stopped
    subtasks: list[dict[str, Any]] = field(default_factory=list)
    claims: dict[str, dict[str, Any]] = field(default_factory=dict)
    believed: dict[str, Claim] = field(default_factory=dict)  # sub-task -> the claim shown (ordered by supersedes)
    lanes: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    progress: dict[str, float] = field(default_factory=dict)
    scenario: dict[str, Any] = field(default_factory=dict)
    detections: list[dict[str, Any]] = field(default_factory=list)
    rounds: dict[tuple[str, int], dict[str, Any]] = field(default_factory=dict)  # (sid, epoch) -> round
    utility: list[list[float]] = field(default_factory=list)  # [t, team utility] from a record
    record: bool = False  # a Record was folded in
    robots: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "task": self.task,
            "mode": self.mode,
            "started_at": self.started_at,
            "ended_at": self.ended_at,
            "speed": self.speed,
            "status": self.status,
            "subtasks": self.subtasks,
            "claims": self.claims,
            "lanes": self.lanes,
            "progress": self.progress,
            "scenario": self.scenario,
            "detections": self.detections,
            "utility": self.utility,
            "record": self.record,
            "robots": self.robots,
        }


class SwarmState:
    """The folded view of one swarm.  Not thread-safe: one owner (the server's event loop)."""

    def __init__(
        self,
        swarm: str,
        *,
        stale_s: float = DEFAULT_STALE_S,
        max_events: int = 500,
        max_rounds: int = 200,
        trail_step_m: float = 0.05,
    ) -> None:
        if not stale_s > 0:
            raise ValueError(f"stale_s must be > 0 seconds, got {stale_s!r}")
        if max_events < 1 or max_rounds < 1:
            raise ValueError("max_events and max_rounds must be >= 1")
        self.swarm = swarm
        self.stale_s = float(stale_s)
        self.table = RobotTable(self.stale_s)  # who is silent: the client's fold
        self.trail_step_m = float(trail_step_m)
        self.robots: dict[str, _Robot] = {}
        self.missions: dict[str, _Mission] = {}
        self.rounds: deque[dict[str, Any]] = deque(maxlen=max_rounds)
        self.events: deque[dict[str, Any]] = deque(maxlen=max_events)
        self.messages = 0  # envelopes folded
        self.last_rx: float | None = None  # wall time of the last message
        self.clock: float | None = None  # the swarm's mission clock, from the newest status
        self.operators = 0
        self.drops = 0
        self._round_no = 0
        self._event_no = 0
        self._ended: list[str] = []

    # ------------------------------------------------------------------ folding
    def apply(self, key: str, env: Envelope, now: float) -> list[Change]:
        """Fold one decoded envelope received on ``key`` at wall time ``now``."""
        body = env.body
        self.messages += 1
        was_live = self.live(now)
        self.last_rx = now
        out: list[Change]
        self.table.apply(body, now)  # a robot's own message: it was heard (Status, Devices, Utility, Event)
        if isinstance(body, Status):
            out = self._status(body, env.ts, now)
        elif isinstance(body, Utility):
            r = self._robot(body.robot)
            r.utilities = {f"{v.mission}/{v.subtask}": _num(v.utility) or 0.0 for v in body.values}
            out = [self._robot_change(r, now)]
        elif isinstance(body, Devices):
            r = self._robot(body.robot)
            r.devices = [
                {"name": d.name, "pin": d.pin, "kind": d.kind, "model": d.model, "state": d.state.value,
                 "current_ma": _num(d.current_ma)}
                for d in body.devices
            ]
            r.scan = body.scan
            out = [self._robot_change(r, now)]
        elif isinstance(body, Event):
            out = self._event(body, env.ts, now)
        elif isinstance(body, MissionSpec):
            out = self._spec(body)
        elif isinstance(body, Claim):
            out = self._claim(body, env.ts)
        elif isinstance(body, Round):
            out = self._round(body, env.ts, now)
        elif isinstance(body, Progress):
            out = self._progress(body)
        elif isinstance(body, Record):
            out = self._record(body)
        elif isinstance(body, Sighting):
            out = self._sighting(body)
        else:  # commands, bids, scans: nothing to show
            out = []
        if not was_live:
            out.append(self.meta_change(now))
        return out

    def _robot(self, rid: str) -> _Robot:
        r = self.robots.get(rid)
        if r is None:
            r = self.robots[rid] = _Robot(rid)
        return r

    def _robot_change(self, r: _Robot, now: float | None = None) -> Change:
        """``r`` as the page shows it; with ``now``, its silence as of then; without (a command the
        dashboard sent), as last shown: only the table's receive time and token are read then."""
        seen = self.table.robot(r.id, now if now is not None else 0.0)
        if now is not None and seen is not None:
            r.silent = seen.stale
        return Change("robot", r.id, r.to_json(seen, trail=False))

    def _status(self, s: Status, ts: float, now: float) -> list[Change]:
        r = self._robot(s.robot)
        r.ts = ts
        self.clock = ts if self.clock is None else max(self.clock, ts)
        r.status = {
            "state": s.state.value,
            "x": _num(s.x),
            "y": _num(s.y),
            "theta": _num(s.theta),
            "battery_mah": _num(s.battery_mah),
            "slip": _num(s.slip),
            "mode": s.mode.value,
            "held": [[h.mission, h.subtask, h.epoch] for h in s.held],
            "devices": [[n, st.value] for n, st in s.devices],
            "services": [[n, _num(ms)] for n, ms in s.services],
            "dropped": s.dropped,
            "speed": _num(s.speed),
        }
        if math.isfinite(s.x) and math.isfinite(s.y):
            last = r.trail[-1] if r.trail else None
            if last is None or math.hypot(s.x - last[0], s.y - last[1]) >= self.trail_step_m:
                r.trail.append((round(s.x, 3), round(s.y, 3)))
        return [self._robot_change(r, now)]

    def _log(self, now: float, severity: str, text: str, *, robot: str = "", mission: str = "",
             subtask: str = "", kind: str = "", ts: float | None = None) -> Change:
        self._event_no += 1
        entry = {"n": self._event_no, "wall": now, "ts": ts, "severity": severity, "robot": robot,
                 "mission": mission, "subtask": subtask, "kind": kind, "text": text}
        self.events.append(entry)
        return Change("event", str(self._event_no), entry)

    def log(self, now: float, severity: str, text: str, **kw: Any) -> Change:
        """An entry of the dashboard's own (commands sent, records found) in the event log."""
        if severity not in SEVERITIES:
            raise ValueError(f"severity must be one of {', '.join(SEVERITIES)}, got {severity!r}")
        return self._log(now, severity, text, **kw)

    def _event(self, e: Event, ts: float, now: float) -> list[Change]:
        r = self._robot(e.robot)
        if e.event == EventType.LEFT and e.detail.startswith(REMOVED):
            r.removed = True
        elif e.event == EventType.JOINED and e.detail.startswith(ADDED):
            r.removed = False
        where = "/".join(p for p in (e.mission, e.subtask) if p)
        text = f"{e.robot}: {e.event.value}" + (f" {where}" if where else "") + (f" ({e.detail})" if e.detail else "")
        out = [self._robot_change(r, now), self._log(now, severity_of(e.event), text, robot=e.robot,
                                                  mission=e.mission, subtask=e.subtask, kind=e.event.value, ts=ts)]
        if e.event == EventType.DETECTED and e.mission:
            pos = dict(p.split("=", 1) for p in e.detail.split() if "=" in p)
            try:
                x, y = float(pos["x"]), float(pos["y"])
            except (KeyError, ValueError):
                return out
            m = self._mission(e.mission)
            m.detections.append({"robot": e.robot, "x": x, "y": y, "final": "final" in e.detail.split()})
            del m.detections[:-20]
            out.append(Change("mission", m.id, m.to_json()))
        return out

    def _sighting(self, s: Sighting) -> list[Change]:
        """A robot's typed sighting of its mission's target: a mark on the map (the latest 20)."""
        m = self._mission(s.mission)
        m.detections.append({"robot": s.robot, "x": s.x, "y": s.y, "final": s.final})
        del m.detections[:-20]
        return [Change("mission", m.id, m.to_json())]

    def _mission(self, mid: str) -> _Mission:
        m = self.missions.get(mid)
        if m is None:
            m = self.missions[mid] = _Mission(mid)
        return m

    def started(self, spec: MissionSpec) -> list[Change]:
        """A spec this dashboard has just published, folded at once rather than when its own copy
        comes back over the mesh: a second start in between is refused (the fold is idempotent)."""
        return self._spec(spec)

    def _spec(self, spec: MissionSpec) -> list[Change]:
        mission = spec.mission
        m = self._mission(mission.id)
        if m.record and not spec.stopped:
            if spec.started_at == m.started_at:
                return []  # the finished run announced again (a late copy): its record stays
            m = self.missions[mission.id] = _Mission(mission.id)  # a new run of that mission
        m.task, m.mode, m.speed = mission.task, spec.mode.value, spec.speed
        m.started_at = spec.started_at
        m.robots = list(mission.robots)
        m.subtasks = [
            {"id": s.id, "work": sorted(w.value for w in s.work), "duration_s": s.duration_s,
             "after": list(s.after), "requires": sorted(d.value for d in s.requires), "robots": s.robots,
             "location": None if s.location is None else list(s.location)}
            for s in mission.subtasks
        ]
        m.scenario = {k: _plain(v) for k, v in mission.params}
        for s in mission.subtasks:
            m.lanes.setdefault(s.id, [])
        if spec.stopped and m.status == "running":
            m.status = "stopped"
            self._ended.append(m.id)
        return [Change("mission", m.id, m.to_json())]

    def _claim(self, c: Claim, ts: float) -> list[Change]:
        m = self._mission(c.mission)
        if not supersedes(c, m.believed.get(c.subtask)):  # the robots' own order: DONE is final, then epochs
            return []
        m.believed[c.subtask] = c
        m.claims[c.subtask] = {"holders": list(c.holders), "epoch": c.epoch, "state": c.state.value,
                               "utility": _num(c.utility) or 0.0}
        lane = m.lanes.setdefault(c.subtask, [])
        prev = lane[-1] if lane else None
        if prev is None or prev["holders"] != list(c.holders) or prev["state"] != c.state.value:
            seg = {"ts": ts, "holders": list(c.holders), "epoch": c.epoch, "state": c.state.value,
                   "handover": False, "reason": "", "caller": ""}
            held_before = [s for s in lane if s["holders"]]
            if held_before and c.holders and held_before[-1]["holders"] != list(c.holders):
                seg["handover"] = True
                seg["from"] = held_before[-1]["holders"]
            rnd = m.rounds.get((c.subtask, c.epoch))
            if rnd is not None:
                seg["reason"], seg["caller"] = rnd["reason"], rnd["caller"]
            lane.append(seg)
        if m.status == "running" and m.subtasks and all(
            m.claims.get(s["id"], {}).get("state") == ClaimState.DONE.value for s in m.subtasks
        ):
            m.status = "done"
            m.ended_at = ts
            self._ended.append(m.id)
        return [Change("mission", m.id, m.to_json())]

    def _round(self, rd: Round, ts: float, now: float) -> list[Change]:
        self._round_no += 1
        entry = {
            "n": self._round_no, "ts": ts, "wall": now, "mission": rd.mission, "subtask": rd.subtask,
            "caller": rd.caller, "reason": rd.reason, "winner": rd.winner, "epoch": rd.epoch,
            "timeouts": list(rd.timeouts), "latency_ms": _num(rd.latency_ms),
            "bids": [{"robot": b.robot, "utility": _num(b.utility), "fitness": _num(b.fitness),
                      "available": b.available} for b in rd.bids],
        }
        self.rounds.append(entry)
        m = self._mission(rd.mission)
        m.rounds[(rd.subtask, rd.epoch)] = entry
        out = [Change("round", str(self._round_no), entry)]
        for seg in m.lanes.get(rd.subtask, []):
            if seg["epoch"] == rd.epoch and not seg["reason"]:
                seg["reason"], seg["caller"] = rd.reason, rd.caller
                out.append(Change("mission", m.id, m.to_json()))
                break
        return out

    def _progress(self, p: Progress) -> list[Change]:
        m = self._mission(p.mission)
        m.progress = {s.subtask: _num(s.fraction) or 0.0 for s in p.subtasks}
        if p.complete and m.status == "running":
            m.status = "done"
            self._ended.append(m.id)
        return [Change("mission", m.id, m.to_json())]

    def _record(self, rec: Record) -> list[Change]:
        m = self._mission(rec.mission)
        if m.record:
            return []  # every proxy that saw the end answers with the same outcome
        if m.started_at is not None and m.status == "running" and abs(rec.started_at - m.started_at) > 1e-9:
            return []  # an earlier run's record; this run goes on
        m.record = True
        m.task = m.task or rec.task
        m.mode = rec.mode.value
        m.speed = rec.speed
        m.started_at, m.ended_at = rec.started_at, rec.ended_at
        m.status = "done" if rec.outcome == Outcome.COMPLETE else "stopped"
        if not m.subtasks:
            m.subtasks = [{"id": s, "work": [], "duration_s": None, "after": [], "requires": [],
                           "robots": 1, "location": None} for s in rec.subtasks]
        m.utility = [[u.t, _num(u.utility) or 0.0] for u in rec.utility]
        if not any(m.lanes.get(s) for s in rec.subtasks):
            # the dashboard did not see this run live: draw it from the record
            lanes: dict[str, list[dict[str, Any]]] = {s: [] for s in rec.subtasks}
            for h in sorted(rec.handovers, key=lambda h: (h.t, h.epoch)):
                lane = lanes.setdefault(h.subtask, [])
                held_before = [s for s in lane if s["holders"]]
                seg = {"ts": rec.started_at + h.t, "holders": list(h.holders), "epoch": h.epoch,
                       "state": h.state.value, "handover": bool(held_before and h.holders
                                                                and held_before[-1]["holders"] != list(h.holders)),
                       "reason": h.reason, "caller": h.caller}
                if seg["handover"]:
                    seg["from"] = held_before[-1]["holders"]
                lane.append(seg)
            m.lanes = lanes
        return [Change("mission", m.id, m.to_json())]

    def pop_ended(self) -> list[str]:
        """Missions that ended since the last call (the server then asks for their records)."""
        out, self._ended = self._ended, []
        return out

    def injected(self, rid: str, device: str, action: str) -> list[Change]:
        """The dashboard sent a fault command (cover, fail) or a restore for ``rid``'s ``device``."""
        r = self._robot(rid)
        if action == "restore":
            r.injected.pop(device, None)
        else:
            r.injected[device] = action
        return [self._robot_change(r)]

    def membership_sent(self, rid: str, removed: bool) -> list[Change]:
        """The dashboard asked ``rid`` to leave service (``removed``) or to come back."""
        r = self._robot(rid)
        r.remove_sent = removed
        return [self._robot_change(r)]

    # --------------------------------------------------------------- presence
    def alive(self, rid: str, present: bool, now: float) -> list[Change]:
        """A robot's liveliness token appeared or went."""
        r = self._robot(rid)
        was = r.silent
        self.table.presence(rid, present)
        out = [self._robot_change(r, now)]
        if not present or was:  # gone, or back from silence
            out.append(self._log(now, "info" if present else "warn",
                                 f"{rid}: {'present' if present else 'gone'} (liveliness)", robot=rid,
                                 kind="joined" if present else "left"))
        return out

    def expire(self, now: float) -> list[Change]:
        """Mark robots silent for ``stale_s`` (they keep their last values); the meta change on a flip."""
        out = []
        for rid, seen in self.table.view(now).items():
            r = self._robot(rid)
            if seen.stale != r.silent:
                r.silent = seen.stale
                out.append(Change("robot", rid, r.to_json(seen, trail=False)))
        return out

    def live(self, now: float) -> bool:
        return self.last_rx is not None and now - self.last_rx <= self.stale_s

    def mode(self) -> str:
        modes = {m.mode for m in self.missions.values() if m.status == "running" and m.mode}
        if not modes:
            modes = {r.status["mode"] for r in self.robots.values() if r.status and not r.silent}
        return "/".join(sorted(modes)) or "-"

    def meta(self, now: float) -> dict[str, Any]:
        return {"swarm": self.swarm, "mode": self.mode(), "live": self.live(now), "operators": self.operators,
                "drops": self.drops, "messages": self.messages, "clock": self.clock, "now": now,
                "stale_s": self.stale_s}

    def meta_change(self, now: float) -> Change:
        return Change("meta", "meta", self.meta(now))

    def snapshot(self, now: float) -> dict[str, Any]:
        return {
            "meta": self.meta(now),
            "robots": {rid: r.to_json(self.table.robot(rid, now), trail=True) for rid, r in sorted(self.robots.items())},
            "missions": {mid: m.to_json() for mid, m in sorted(self.missions.items())},
            "rounds": list(self.rounds),
            "events": list(self.events),
        }

    def speeds(self) -> set[float]:
        """Clock speed-ups the robots report (a tool must start missions at the same speed)."""
        return {r.status["speed"] for r in self.robots.values() if r.status and not r.silent}


def _plain(v: object) -> Any:
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    return v

