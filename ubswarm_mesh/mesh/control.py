"""What tools do to missions over the mesh: start, stop, query, follow.

The engine under :class:`ubswarm_mesh.Swarm` (and so ``ubswarm mission``,
``status``), the simulator's driver, the dashboard and the tests; a thin layer
over a session: it publishes specs and reads claims, progress, rounds and events.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable
from typing import Any

from ..clock import Clock
from ..kb.model import Mission
from ..keys import SUPERVISOR_ID, Keys, writer_of
from ..security.signing import issuers_for
from ..wire.guard import Decoder, DropCounter, DropReason
from ..wire.messages import (
    Action,
    Claim,
    ClaimState,
    Command,
    Event,
    MissionSpec,
    Mode,
    Progress,
    Record,
    Round,
    Status,
)
from . import freshness
from .freshness import new_run_id
from .outbox import Outbox

__all__ = ["MissionControl", "TOOL_ID"]

log = logging.getLogger(__name__)

TOOL_ID = "tool"


class MissionControl:
    def __init__(self, session: Any, keys: Keys, clock: Clock, origin: str = TOOL_ID) -> None:
        self.session = session
        self.keys = keys
        self.clock = clock
        self.origin = origin
        self.drops = DropCounter(time.monotonic)
        self._decoder = Decoder(self.drops)
        self.outbox = Outbox(session, keys, origin, clock)
        # with --secure the outbox seals every spec sent (as the supervisor or an operator), and
        # only specs with a valid seal are read back
        self.issuers = issuers_for(getattr(getattr(session, "config", None), "tls", None))

    def command(self, cmd: Command) -> None:
        """Send a Command to its target robot."""
        self.outbox.send(cmd)

    def _decode(self, key: str, payload: bytes) -> Any:
        env = self._decoder.decode_or_drop(payload, source=key, now=None)
        return None if env is None else env.body

    def robots(self, timeout: float = 1.0) -> set[str]:
        """Robot ids whose liveliness token is present (the supervisor excluded)."""
        alive = {self.keys.alive_id(k) for k in self.session.alive(self.keys.alive_all, timeout=timeout)}
        return alive - {None, SUPERVISOR_ID}  # type: ignore[return-value]

    def wait_for_peers(self, timeout: float, n: int = 1) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if len(self.robots(timeout=0.5)) >= n:
                return True
            time.sleep(0.1)
        return False

    def swarm_speeds(self, timeout: float = 2.0) -> dict[str, float]:
        """Each live robot's clock speed, from its status."""
        return {rid: st.speed for rid, st in self.statuses(timeout).items()}

    def start(self, mission: Mission, mode: Mode = Mode.DECENTRALIZED) -> MissionSpec:
        spec = MissionSpec(mission, mode, self.clock.now(), getattr(self.clock, "speed", 1.0), run=new_run_id())
        spec = self.outbox.sealed(spec)  # what is sent (sealing is deterministic)
        self.outbox.send(spec)
        return spec

    def stop(self, mid: str, timeout: float = 2.0) -> bool:
        specs = self.specs(timeout)
        spec = specs.get(mid)
        if spec is None:
            return False
        self.outbox.send(MissionSpec(spec.mission, spec.mode, spec.started_at, spec.speed, stopped=True, run=spec.run))
        return True

    def specs(self, timeout: float = 2.0) -> dict[str, MissionSpec]:
        out: dict[str, MissionSpec] = {}
        for key, payload in self.session.get(self.keys.spec_all, timeout=timeout):
            body = self._decode(key, payload)
            if isinstance(body, MissionSpec):
                why = None if self.issuers is None else self.issuers.check(body)
                if why is not None:  # a robot's catch-up answer it made up: not the mission the swarm runs
                    self.drops.drop(self.keys.spec_all, DropReason.UNEXPECTED, f"mission spec {body.mission.id}: {why}")
                    continue
                out[body.mission.id] = body
        return out

    def records(self, mid: str | None = None, timeout: float = 2.0) -> dict[str, Record]:
        """Finished or stopped missions' records, from every proxy that kept one."""
        out: dict[str, Record] = {}
        sel = self.keys.record(mid) if mid else self.keys.records
        for key, payload in self.session.get(sel, timeout=timeout):
            body = self._decode(key, payload)
            if isinstance(body, Record):
                cur = out.get(body.mission)
                if cur is None or body.ended_at > cur.ended_at:
                    out[body.mission] = body
        return out

    def forget(self, mid: str, timeout: float = 2.0) -> int:
        """Delete a finished mission's record on every live robot; returns how many were asked."""
        robots = self.robots(timeout=min(timeout, 1.0))
        for rid in sorted(robots):
            self.command(Command(rid, Action.FORGET, mid))
        return len(robots)

    def restore(self, rid: str, timeout: float = 2.0) -> int:
        """Clear suspect ``rid`` on every live robot (it bids again); returns how many were asked."""
        robots = self.robots(timeout=min(timeout, 1.0))
        for r in sorted(robots):
            self.command(Command(r, Action.RESTORE, args=(("robot", rid),)))
        return len(robots)

    def claims(self, mid: str = "*", timeout: float = 2.0) -> dict[tuple[str, str], Claim]:
        from .claims import ClaimTable

        table = ClaimTable()
        for key, payload in self.session.get(self.keys.claims(mid), timeout=timeout):
            body = self._decode(key, payload)
            if isinstance(body, Claim):
                table.apply(body)
        return {(c.mission, c.subtask): c for c in table.all()}

    def statuses(self, timeout: float = 2.0) -> dict[str, Status]:
        out: dict[str, Status] = {}
        expected = {self.keys.status(r) for r in self.robots(timeout=min(timeout, 1.0))}
        for key, payload in self.session.get(self.keys.robots("status"), timeout=timeout, expected=expected or None):
            body = self._decode(key, payload)
            if isinstance(body, Status):
                out[body.robot] = body
        return out

    def follow(
        self,
        mid: str,
        *,
        timeout: float,
        on_change: Callable[[str], None] | None = None,
        until: Callable[[dict[str, Any]], bool] | None = None,
        silence_s: float | None = None,
        started_at: float | None = None,
    ) -> dict[str, Any]:
        """Watch claims, rounds, events and progress of ``mid`` until it completes (or ``until``).

        A mission that already ended returns at once from its record.  With
        ``silence_s``, gives up (``"answered": False``) when no proxy has said
        anything about the mission (spec, claim, round) for that many wall seconds.
        With ``started_at`` (the spec's), only that run counts: a record of an
        earlier run of the same mission id is not its end.
        """

        def this_run(rec: Record | None) -> bool:
            return (rec is not None and (started_at is None or abs(rec.started_at - started_at) < 1e-6)
                    and (spec is None or rec.run == spec.run))

        q: queue.Queue[tuple[str, Any]] = queue.Queue()

        def rx(key: str, payload: bytes) -> None:
            body = self._decode(key, payload)
            if body is not None:
                q.put((key, body))

        subs = [
            self.session.subscribe(self.keys.claims(mid), rx),
            self.session.subscribe(self.keys.rounds(mid), rx),
            self.session.subscribe(self.keys.progress(mid), rx),
            self.session.subscribe(self.keys.robots("event"), rx),
            self.session.subscribe(self.keys.record(mid), rx),
        ]
        from .claims import ClaimTable

        table = ClaimTable()
        claims = self.claims(mid, timeout=1.0).values()
        spec = self.specs(timeout=1.0).get(mid)  # after the claims (a stop has had the time to be heard)
        for c in claims:
            if spec is None or c.run == spec.run:
                table.apply(c)
        total = len(spec.mission.subtasks) if spec else None
        timeline: list[dict[str, Any]] = []
        t0 = time.monotonic()
        start_mission = spec.started_at if spec else (self.clock.now() if started_at is None else started_at)
        state: dict[str, Any] = {"complete": False}
        heard = time.monotonic() if (spec is not None or table.mission(mid)) else None
        answered = heard is not None
        record = None if spec is not None else self.records(mid, timeout=1.0).get(mid)
        if not this_run(record):
            record = None
        if record is not None:
            state = {"complete": record.outcome.value == "complete"}
            answered = True
        try:
            while record is None and time.monotonic() - t0 < timeout:
                if silence_s is not None and time.monotonic() - (heard or t0) > silence_s:
                    break
                try:
                    key, body = q.get(timeout=0.2)
                except queue.Empty:
                    continue
                if spec is not None and freshness.foreign_run(body, {mid: spec.run}.get):
                    continue  # about another run of this mission (an earlier one's, or a replay)
                if isinstance(body, Record) and body.mission == mid and this_run(body):
                    record = body
                    state = {"complete": body.outcome.value == "complete"}
                    answered = True
                    break
                if isinstance(body, Claim | Round) and body.mission == mid:
                    heard = time.monotonic()
                    answered = True
                if spec is None:
                    spec = self.specs(timeout=1.0).get(mid)
                    total = len(spec.mission.subtasks) if spec else None
                    if spec:
                        start_mission = spec.started_at
                t_m = self.clock.now() - start_mission
                entry: dict[str, Any] | None = None
                if isinstance(body, Claim) and body.state == ClaimState.DONE and writer_of(key) not in body.holders:
                    continue  # done only from a holder (an auctioneer's adoption ends with a record)
                if isinstance(body, Claim) and body.mission == mid and table.apply(body):
                    entry = {"t": t_m, "what": "claim", "subtask": body.subtask, "state": body.state.value,
                             "epoch": body.epoch, "holders": list(body.holders)}
                    line = f"[{t_m:7.1f}s] {body.subtask:<10} {body.state.value:<8} epoch {body.epoch} -> {','.join(body.holders) or '-'}"
                elif isinstance(body, Round) and body.mission == mid:
                    entry = {"t": t_m, "what": "round", "subtask": body.subtask, "reason": body.reason,
                             "winner": body.winner, "caller": body.caller, "bids": len(body.bids),
                             "latency_ms": body.latency_ms, "epoch": body.epoch}
                    line = (f"[{t_m:7.1f}s] auction {body.subtask} ({body.reason}, by {body.caller}): "
                            f"{len(body.bids)} bids in {body.latency_ms:.1f} ms -> {body.winner or 'no winner'}")
                elif isinstance(body, Event) and (body.mission in ("", mid)) and body.event.value not in ("joined",):
                    entry = {"t": t_m, "what": "event", "robot": body.robot, "event": body.event.value,
                             "subtask": body.subtask, "detail": body.detail}
                    line = f"[{t_m:7.1f}s] {body.robot}: {body.event.value} {body.subtask} {body.detail}".rstrip()
                elif isinstance(body, Progress):
                    continue
                else:
                    continue
                timeline.append(entry)
                if on_change:
                    on_change(line)
                done = table.done(mid)
                state = {"complete": total is not None and len(done) >= total}
                if state["complete"]:
                    # the robots' own record says so, not only claims anyone could have put
                    rec = self.records(mid, timeout=1.0).get(mid)
                    if rec is not None and this_run(rec):
                        record = rec
                        state = {"complete": rec.outcome.value == "complete"}
                        break
                    state = {"complete": False}
                if until and until({"timeline": timeline, "table": table}):
                    break
        finally:
            for s in subs:
                try:
                    s.close()
                except Exception:  # noqa: BLE001 - the session may be closing
                    pass
        claims = table.mission(mid)
        if record is not None and not claims:
            for h in record.handovers:
                table.apply(Claim(mid, h.subtask, h.holders, 0.0, h.epoch, h.state))
            claims = table.mission(mid)
        return {
            "mission": mid,
            "answered": answered,
            "outcome": record.outcome.value if record is not None else ("complete" if state["complete"] else "running"),
            "complete": bool(state["complete"]),
            "wall_s": time.monotonic() - t0,
            "mission_s": self.clock.now() - start_mission,
            "timeline": timeline,
            "claims": {s: {"holders": list(c.holders), "epoch": c.epoch, "state": c.state.value} for s, c in sorted(claims.items())},
        }
