"""The run's observer: claims, rounds, events and utilities as the mesh carried them.

A :class:`Recorder` sits on the run's ``tool`` session next to the mission
control (the robots' team news too: typed sightings and syncs); the driver's :class:`~ubswarm_sim.run.driver.RunResult` is made from
what it saw.  Times come from the publishers' envelope stamps (mission clock).
"""

from __future__ import annotations

import time
from typing import Any

from ubswarm_mesh.kb.model import Mission
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.claims import ClaimTable
from ubswarm_mesh.wire.guard import Decoder, DropCounter
from ubswarm_mesh.wire.messages import Claim, ClaimState, Event, Round, Sighting, Sync, Utility

__all__ = ["Recorder"]


class Recorder:
    """The run's observer on the ``tool`` session: claims, rounds, events, utilities.

    Times come from the publishers' envelope stamps (mission clock), so the
    record is the same whatever the wall-clock latency.
    """

    def __init__(self, session: Any, keys: Keys, mission: Mission) -> None:
        self.keys = keys
        self.mission = mission
        self.started_at = 0.0
        self.table = ClaimTable()
        self.claims: list[dict[str, Any]] = []
        self.rounds: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.team: list[dict[str, Any]] = []  # the robots' typed news to each other (sightings, syncs)
        self.utilities: list[dict[str, Any]] = []
        self.utility_of: dict[tuple[str, str], float] = {}  # (robot, sub-task) -> latest known utility
        self.completed_at: float | None = None
        self.drops = DropCounter(time.monotonic)
        self._decoder = Decoder(self.drops)
        mid = mission.id
        for sel in (keys.claims(mid), keys.rounds(mid), keys.robots("event"), keys.robots("utility"),
                    keys.robots("team")):
            session.subscribe(sel, self._rx)

    @property
    def complete(self) -> bool:
        return self.completed_at is not None

    def _rx(self, key: str, payload: bytes) -> None:
        env = self._decoder.decode_or_drop(payload, source=key, now=None)
        if env is None:
            return
        body, t = env.body, env.ts - self.started_at
        mid = self.mission.id
        if isinstance(body, Claim) and body.mission == mid:
            if not self.table.apply(body):
                return
            self.claims.append({"t": t, "subtask": body.subtask, "state": body.state.value, "epoch": body.epoch,
                                "holders": list(body.holders), "utility": body.utility, "by": env.origin})
            if self.completed_at is None and all(s in self.table.done(mid) for s in self.mission.ids):
                self.completed_at = t
            self._utility_point(t)
        elif isinstance(body, Round) and body.mission == mid:
            for b in body.bids:
                self.utility_of[(b.robot, b.subtask)] = b.utility
            self.rounds.append({
                "t": t, "subtask": body.subtask, "reason": body.reason, "caller": body.caller,
                "winner": body.winner, "epoch": body.epoch, "latency_ms": round(body.latency_ms, 3),
                "bids": [{"robot": b.robot, "utility": b.utility, "available": b.available}
                         for b in sorted(body.bids, key=lambda b: b.robot)],
                "timeouts": list(body.timeouts),
            })
        elif isinstance(body, Event) and body.mission in ("", mid) and body.event.value != "joined":
            self.events.append({"t": t, "robot": body.robot, "event": body.event.value,
                                "subtask": body.subtask, "detail": body.detail})
        elif isinstance(body, Sighting) and body.mission == mid:
            self.team.append({"t": t, "robot": body.robot, "type": "sighting", "subtask": body.subtask,
                              "x": body.x, "y": body.y, "basis": body.basis.value, "confidence": body.confidence})
        elif isinstance(body, Sync) and body.mission == mid:
            self.team.append({"t": t, "robot": body.robot, "type": "sync", "subtask": body.subtask,
                              "kind": body.kind.value, "slot": body.slot, "x": body.x, "y": body.y})
        elif isinstance(body, Utility):
            for v in body.values:
                if v.mission == mid:
                    self.utility_of[(body.robot, v.subtask)] = v.utility

    def holdings(self) -> dict[str, list[str]]:
        """Robot -> sub-tasks it holds now (HELD claims)."""
        out: dict[str, list[str]] = {}
        for sid, c in sorted(self.table.mission(self.mission.id).items()):
            if c.state == ClaimState.HELD:
                for h in c.holders:
                    out.setdefault(h, []).append(sid)
        return out

    def _utility_point(self, t: float) -> None:
        per: dict[str, float] = {}
        for sid, c in self.table.mission(self.mission.id).items():
            if c.state != ClaimState.HELD:
                continue
            for h in c.holders:
                per[h] = per.get(h, 0.0) + self.utility_of.get((h, sid), c.utility)
        self.utilities.append({"t": t, "team": sum(per.values()), "robots": dict(sorted(per.items()))})
