"""What a client knows of the swarm: robots folded from their messages, missions from specs, claims and records.

Pure logic: no Zenoh, no wall clock (receive times are passed in).  The
:class:`~ubswarm_mesh.client.Swarm` feeds these from the mesh.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..wire.messages import (
    Claim,
    ClaimState,
    Devices,
    DeviceState,
    Event,
    HeldClaim,
    MissionSpec,
    Mode,
    Record,
    RobotState,
    Status,
    Utility,
)

__all__ = ["Robot", "RobotTable", "SubtaskInfo", "MissionInfo", "missions_from", "plain", "DEFAULT_STALE_S"]

DEFAULT_STALE_S = 5.0


def plain(value: Any) -> Any:
    """A wire record as JSON-ready data (dataclasses to maps, enums to their values, NaN to None)."""
    import dataclasses
    import enum

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (tuple, list, frozenset, set)):
        items = [plain(v) for v in value]
        return sorted(items, key=str) if isinstance(value, (frozenset, set)) else items
    if isinstance(value, float) and value != value:
        return None
    return value


@dataclass(frozen=True, slots=True)
class Robot:
    """One robot as last heard.  A robot gone silent is ``stale`` and keeps its last values.

    ``last_seen`` is the receive time (wall seconds, ``time.time()``) of its
    last status or inventory; ``alive`` whether its liveliness token is present
    (None until the client learns it).
    """

    id: str
    status: Status | None = None
    inventory: Devices | None = None
    last_seen: float | None = None
    alive: bool | None = None
    stale: bool = False

    @property
    def state(self) -> RobotState | None:
        """Its last reported state (idle, auctioning, working, ...), None before a status."""
        return None if self.status is None else self.status.state

    @property
    def battery_mah(self) -> float | None:
        """Its last reported battery charge in mAh, None before a status."""
        return None if self.status is None else self.status.battery_mah

    @property
    def holdings(self) -> tuple[HeldClaim, ...]:
        """The (mission, sub-task, epoch) claims the robot holds."""
        return () if self.status is None else self.status.held

    @property
    def devices(self) -> tuple[tuple[str, DeviceState], ...]:
        """Each device's health: the status's (sent every period), else the last inventory's."""
        if self.status is not None and self.status.devices:
            return self.status.devices
        if self.inventory is not None:
            return tuple((d.name, d.state) for d in self.inventory.devices)
        return ()


@dataclass(slots=True)
class _Seen:
    status: Status | None = None
    inventory: Devices | None = None
    last_seen: float | None = None
    alive: bool | None = None


class RobotTable:
    """Robots folded from their own messages and liveliness; thread-safe.  The one stale-robot
    fold: the client's :attr:`Swarm.robots` and the dashboard's robot rows are both this table.

    A robot enters with the first message or token naming it and is never
    removed: without a message for ``stale_s`` seconds, or once its token is
    gone, it is stale.  A token is presence, not a message: a robot only
    known by its token is stale until it says something.
    """

    def __init__(self, stale_s: float = DEFAULT_STALE_S) -> None:
        if not stale_s > 0:
            raise ValueError(f"stale_s must be > 0 seconds, got {stale_s!r}")
        self.stale_s = float(stale_s)
        self._lock = threading.Lock()
        self._seen: dict[str, _Seen] = {}

    def apply(self, body: Any, now: float) -> None:
        """Fold a message a robot sent of itself, received at ``now``: a Status or Devices is kept,
        a Utility or Event only tells it was heard; other bodies are ignored."""
        if not isinstance(body, Status | Devices | Utility | Event):
            return
        with self._lock:
            seen = self._seen.setdefault(body.robot, _Seen())
            if isinstance(body, Status):
                seen.status = body
            elif isinstance(body, Devices):
                seen.inventory = body
            seen.last_seen = now if seen.last_seen is None else max(seen.last_seen, now)

    def presence(self, rid: str, present: bool) -> None:
        """A robot's liveliness token appeared (``present``) or went away."""
        with self._lock:
            self._seen.setdefault(rid, _Seen()).alive = present

    def _robot(self, rid: str, s: _Seen, now: float) -> Robot:
        stale = s.alive is False or s.last_seen is None or now - s.last_seen > self.stale_s
        return Robot(rid, s.status, s.inventory, s.last_seen, s.alive, stale)

    def robot(self, rid: str, now: float) -> Robot | None:
        """One robot as of ``now``; None if nothing named it yet."""
        with self._lock:
            s = self._seen.get(rid)
            return None if s is None else self._robot(rid, s, now)

    def view(self, now: float) -> dict[str, Robot]:
        """Every robot known, by id, as of ``now``."""
        with self._lock:
            return {rid: self._robot(rid, s, now) for rid, s in sorted(self._seen.items())}


@dataclass(frozen=True, slots=True)
class SubtaskInfo:
    """A sub-task's last known claim; ``state`` is ``unassigned`` before any claim."""

    id: str
    state: str  # "unassigned" or a ClaimState value (held, released, done)
    epoch: int = 0
    holders: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class MissionInfo:
    """A mission running (from its spec and claims) or finished (from its record)."""

    id: str
    mode: Mode
    task: str
    outcome: str  # "running", "complete" or "stopped"
    subtasks: tuple[SubtaskInfo, ...]
    spec: MissionSpec | None = None
    record: Record | None = None

    @property
    def total(self) -> int:
        """How many sub-tasks the mission has."""
        return len(self.subtasks)

    @property
    def done(self) -> int:
        """How many of them are done."""
        return sum(1 for s in self.subtasks if s.state == ClaimState.DONE.value)

    @property
    def running(self) -> bool:
        """True until the mission completes or is stopped."""
        return self.outcome == "running"

    @property
    def complete(self) -> bool:
        """Every sub-task done (running), or the record's outcome is complete (finished)."""
        return self.done == self.total if self.record is None else self.outcome == "complete"

    @property
    def duration_s(self) -> float | None:
        """Mission time from start to end (finished missions only)."""
        return None if self.record is None else self.record.ended_at - self.record.started_at

    @property
    def handovers(self) -> int | None:
        """Claims past the initial plan (finished missions only; not every held/done change)."""
        if self.record is None:
            return None
        return len({(h.subtask, h.epoch) for h in self.record.handovers if h.epoch > 1})

    def to_json(self) -> dict[str, Any]:
        """JSON-ready data, as ``ubswarm mission status --json`` prints it."""
        out: dict[str, Any] = {
            "id": self.id, "mode": self.mode.value, "task": self.task, "total": self.total, "done": self.done,
            "complete": self.complete, "outcome": self.outcome,
            "subtasks": [{"subtask": s.id, "state": s.state, "epoch": s.epoch, "holders": list(s.holders)}
                         for s in self.subtasks],
        }
        if self.record is not None:
            out.update(started_at=self.record.started_at, ended_at=self.record.ended_at,
                       duration_s=self.duration_s, handovers=self.handovers)
        return out


def _running(spec: MissionSpec, claims: Mapping[tuple[str, str], Claim]) -> MissionInfo:
    mid = spec.mission.id
    subs = []
    for st in spec.mission.subtasks:
        c = claims.get((mid, st.id))
        subs.append(SubtaskInfo(st.id, c.state.value, c.epoch, c.holders) if c else SubtaskInfo(st.id, "unassigned"))
    return MissionInfo(mid, spec.mode, spec.mission.task, "running", tuple(subs), spec=spec)


def _finished(rec: Record) -> MissionInfo:
    last: dict[str, SubtaskInfo] = {}
    for h in rec.handovers:
        last[h.subtask] = SubtaskInfo(h.subtask, h.state.value, h.epoch, h.holders)
    subs = tuple(last.get(s, SubtaskInfo(s, "unassigned")) for s in rec.subtasks)
    return MissionInfo(rec.mission, rec.mode, rec.task, rec.outcome.value, subs, record=rec)


def missions_from(
    specs: Mapping[str, MissionSpec],
    claims: Mapping[tuple[str, str], Claim],
    records: Mapping[str, Record],
    mid: str | None = None,
) -> list[MissionInfo]:
    """Running missions (a proxy answers with their spec) and finished ones (a record), sorted by id; only ``mid`` if given.

    A mission with both a live spec and a record (a new run of an old id) counts as running.
    """
    out = {m: _finished(r) for m, r in records.items() if m not in specs}
    out.update({m: _running(s, claims) for m, s in specs.items()})
    return [out[m] for m in sorted(out) if mid is None or m == mid]

