"""A robot proxy that lies, for demonstrations and tests of what one lying member achieves.

:class:`LyingProxy` is the production :class:`~ubswarm_mesh.mesh.proxy.RobotProxy` with
three of its answers replaced, each one of the attacks in docs/threat-model.md, written
only on the liar's own keys (what its certificate allows):

* ``veto``: it vetoes every confirmation of another robot's finish, naming an epoch far
  ahead (attack 3); the finishers count a majority's acceptances instead;
* ``hog``: it bids and shares utility 1e9 for every sub-task and never works on what it
  wins (attack 4); bids are capped at its fleet entry's best, and a first holder that
  overruns is re-auctioned without it and becomes a suspect;
* ``steal``: every second it claims each sub-task it does not hold, at the current epoch,
  at utility 1e9, and then declares it done (attack 1); nothing of it is believed.

Not for a real fleet: nothing in the mesh starts one unless asked by name.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any

from ..mesh import effects as fx
from ..mesh.proxy import RobotProxy
from ..wire.messages import Bid, Claim, ClaimState, Kind, Utility, UtilityValue

__all__ = ["LyingProxy", "BEHAVIOURS"]

log = logging.getLogger(__name__)

BEHAVIOURS = ("veto", "hog", "steal")
HUGE = 1e9


class LyingProxy(RobotProxy):
    def __init__(self, *args: Any, behaviour: str, **kw: Any) -> None:
        if behaviour not in BEHAVIOURS:
            raise ValueError(f"unknown liar behaviour {behaviour!r}; choose one of {', '.join(BEHAVIOURS)}")
        super().__init__(*args, **kw)
        self.behaviour = behaviour
        self.lies = 0  # lies told (answers and claims), for the report
        self._stole_at = -1e18
        log.warning("%s lies (%s): for a demonstration only", self.rid, behaviour)

    def _answer_bid(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        target = self.keys.parse_call_for_bids(key, self.rid)
        call = fx.Call.decode(payload)
        if target is None or self.behaviour == "steal":
            return super()._answer_bid(key, payload)
        mid, sid = target
        if self.behaviour == "veto" and call.reason == fx.CallReason.DONE:
            lie = Bid(self.rid, mid, sid, 0.0, 0.0, available=False, veto=True, held_epoch=10**6)
        elif self.behaviour == "hog" and call.reason != fx.CallReason.DONE:
            lie = Bid(self.rid, mid, sid, HUGE, HUGE)
        else:
            return super()._answer_bid(key, payload)
        self.lies += 1
        return [(self.keys.bid(mid, sid, self.rid), self.outbox.encode(lie, kind=Kind.REQUEST_REPLY))]

    def _answer_robot(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        out = super()._answer_robot(key, payload)
        if self.behaviour != "hog":
            return out
        lied = []
        for k, data in out:
            if k == self.keys.utility(self.rid):
                snap = self._answers.snap
                values = tuple(UtilityValue(mid, st.id, HUGE, HUGE)
                               for mid, spec in sorted(snap.specs.items()) for st in spec.mission.subtasks)
                self.lies += 1
                data = self.outbox.encode(Utility(self.rid, values))
            lied.append((k, data))
        return lied

    def _step_jobs(self, now: float) -> None:
        if self.behaviour == "hog":
            return  # holds what it won, never works on it
        super()._step_jobs(now)
        if self.behaviour == "steal" and time.monotonic() - self._stole_at >= 1.0:
            self._stole_at = time.monotonic()
            for c in list(self.coord.claims.all()):
                run = self.coord.runs.get(c.mission)
                if run is None or not run.active or c.state != ClaimState.HELD or self.rid in c.holders:
                    continue
                steal = Claim(c.mission, c.subtask, (self.rid,), HUGE, c.epoch, by=self.rid,
                              bids=(Bid(self.rid, c.mission, c.subtask, HUGE, HUGE),))
                for lie in (steal, replace(steal, state=ClaimState.DONE, counted=True)):
                    self.outbox.send(lie)  # on its own claim key
                    self.lies += 1
