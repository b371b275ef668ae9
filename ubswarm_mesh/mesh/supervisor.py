"""The optional supervisor: Algorithm 1 run centrally over what it sees (centralized mode).

It declares ``alive/supervisor``, follows statuses, devices, events, claims
and liveliness, plans every centralized mission with :func:`..planner.plan`
and sends the assignments as ``assign`` Commands; proxies obey and claim.
When a robot fails (a sensor event, a released claim, a vanished token) it
re-plans the unfinished sub-tasks for the rest of the team.  If the
supervisor dies, proxies fall back to decentralized mode by themselves.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import replace
from typing import Any

from .. import auction as rules
from .. import planner, ruta
from ..clock import Clock
from ..errors import UbswarmError
from ..kb.model import Fleet, Pose, Robot
from ..keys import OPERATOR_IDS, SUPERVISOR_ID, Keys, matches_key, writer_of
from ..security.signing import issuers_for
from ..wire.guard import Decoder, DropCounter, DropReason
from ..wire.messages import (
    Action,
    Bid,
    Claim,
    ClaimState,
    Command,
    Devices,
    DeviceState,
    Event,
    EventType,
    MissionSpec,
    Mode,
    Priority,
    Status,
)
from . import freshness
from .claims import ClaimTable
from .coordinator import ADDED, REMOVED
from .outbox import Outbox

RESYNC_S = 2.0  # wall seconds between the supervisor's re-reads of the missions the robots run

__all__ = ["Supervisor"]

log = logging.getLogger(__name__)


class Supervisor:
    def __init__(self, fleet: Fleet, session: Any, clock: Clock, *, swarm: str = "default", driven: bool = False) -> None:
        self.driven = driven  # a lockstep simulator calls step(); no thread of its own
        self.fleet = fleet
        self.session = session
        self.clock = clock
        self.keys = Keys(swarm)
        self.claims = ClaimTable()
        self.drops = DropCounter(clock=time.monotonic)
        self._decoder = Decoder(self.drops)
        self._q: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._stop = threading.Event()
        self._live: set[str] = set()
        self._status: dict[str, Status] = {}
        self._failed_dev: dict[str, set[str]] = {}
        self._removed: set[str] = set()  # robots the operator took out of service
        self._missions: dict[str, MissionSpec] = {}
        self._dirty: set[str] = set()
        self.outbox = Outbox(session, self.keys, SUPERVISOR_ID, clock)
        self._thread: threading.Thread | None = None
        self.plans: dict[str, planner.Plan] = {}
        self._asked_at = -RESYNC_S  # monotonic time of the last re-read of the robots' specs
        self._relays: list[tuple[MissionSpec, set[str]]] = []  # relayed specs not yet taken, and their relayers
        # with --secure, whose seals make a relayed spec count (a reply's origin is only the replier's word)
        self._issuers = issuers_for(getattr(getattr(session, "config", None), "tls", None))

    def start(self) -> None:
        s, k = self.session, self.keys
        for sel in (k.robots("status"), k.robots("event"), k.robots("devices"), k.spec_all, k.claims()):
            s.subscribe(sel, self._rx)
        s.watch_liveliness(k.alive_all, lambda key: self._presence("join", key),
                           lambda key: self._presence("leave", key), history=True)
        s.declare_token(k.alive(SUPERVISOR_ID))
        if not self.driven:
            self._thread = threading.Thread(target=self._loop, name="supervisor", daemon=True)
            self._thread.start()
            self._resync()  # a mission announced before this supervisor started

    def _resync(self) -> None:
        """Ask the robots for the missions they run (rate-limited, on a thread of its own): a spec
        published before this supervisor started, or in the instant its subscription took to reach
        the mesh, reached the robots only, and nobody publishes it again."""
        now = time.monotonic()
        if self.driven or now - self._asked_at < RESYNC_S:
            return
        self._asked_at = now
        threading.Thread(target=self._ask_specs, name="supervisor-resync", daemon=True).start()

    def _ask_specs(self) -> None:
        try:
            replies = self.session.get(self.keys.spec_all, timeout=1.0)
        except UbswarmError as exc:
            log.warning("supervisor: re-reading the robots' missions: %s", exc)
            return
        for key, payload in replies:
            env = self._decoder.decode_or_drop(payload, source=key, now=None)
            if env is not None and isinstance(env.body, MissionSpec) and matches_key(key, env.body):
                self._q.put(("relayed", (env.origin, env.body)))

    def _relayed(self, origin: str, spec: MissionSpec) -> None:
        """A robot's relay of a running mission: taken once more than the fleet's tolerated liars
        relayed the very same spec (one robot's word alone starts nothing).  With ``--secure`` the
        seal of the supervisor or an operator is the proof, and nothing else counts: one robot can
        answer a query in several robots' names."""
        if origin not in self.fleet.ids or spec.stopped:
            return
        if self._issuers is not None:
            why = self._issuers.check(spec)
            if why is None:
                self._handle(spec)
            else:
                log.warning("supervisor: a relayed spec of %s refused: %s", spec.mission.id, why)
            return
        for known, relayers in self._relays:
            if known == spec:
                relayers.add(origin)
                break
        else:
            self._relays = self._relays[-15:] + [(spec, {origin})]
            relayers = self._relays[-1][1]
        if len(relayers) > self.fleet.tolerated_liars:
            self._relays = [(k, r) for k, r in self._relays if k != spec]
            self._handle(spec)

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=5)

    def _presence(self, what: str, key: str) -> None:
        rid = self.keys.alive_id(key)
        if rid is not None:
            self._q.put((what, rid))

    def _rx(self, key: str, payload: bytes) -> None:
        env = self._decoder.decode_or_drop(payload, source=key, now=self.clock.now())
        if env is None:
            return
        body = env.body
        if not matches_key(key, body):
            self.drops.drop(key, DropReason.UNEXPECTED, f"{type(body).__name__} does not belong on this key")
            return
        ids = set(self.fleet.ids)
        if isinstance(body, Claim) and (writer_of(key) not in ids | {SUPERVISOR_ID} or not set(body.holders) <= ids):
            self.drops.drop(key, DropReason.UNEXPECTED, "a claim written by, or naming, a robot outside the fleet")
            return
        if isinstance(body, Status | Devices | Event) and body.robot not in ids:
            self.drops.drop(key, DropReason.UNEXPECTED, f"{type(body).__name__} of {body.robot}, not a robot of the fleet")
            return
        if isinstance(body, MissionSpec) and env.origin not in OPERATOR_IDS:
            self.drops.drop(key, DropReason.UNEXPECTED, f"mission spec from {env.origin}, not an operator")
            return
        if isinstance(body, Claim | Event):
            why = freshness.foreign_run(body, self._run_nonce)
            if why is not None:
                self.drops.drop(key, DropReason.OTHER_RUN, why)
                return
            body = freshness.strip(body)
        self._q.put(("msg", body))

    def _run_nonce(self, mid: str) -> str | None:
        spec = self._missions.get(mid)  # a dict read, from Zenoh's threads too
        return None if spec is None else spec.run

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            self._q.put(item)
            self.step()

    def step(self) -> None:
        """Handle everything received, then re-plan the missions that need it."""
        while True:
            try:
                kind, item = self._q.get_nowait()
            except queue.Empty:
                break
            try:
                if kind == "msg":
                    self._handle(item)
                elif kind == "relayed":
                    self._relayed(*item)
                elif kind == "join" and item != SUPERVISOR_ID:
                    self._live.add(item)
                    self._dirty.update(m for m in self._missions if not self._complete(m))
                elif kind == "leave" and item in self._live:
                    self._live.discard(item)
                    self._dirty.update(m for m in self._missions if self._holds(item, m))
            except UbswarmError as exc:
                log.error("supervisor: %s", exc)
        for mid in sorted(self._dirty):
            try:
                self._replan(mid)
            except UbswarmError as exc:
                log.error("supervisor: re-planning %s: %s", mid, exc)
        self._dirty.clear()

    def _handle(self, body: Any) -> None:
        if isinstance(body, Status):
            self._status[body.robot] = body
            if body.mode == Mode.CENTRALIZED and not any(not self._complete(m) for m in self._missions):
                self._resync()  # it runs a centralized mission this supervisor never heard of
            bad = {n for n, st in body.devices if st != DeviceState.OK}
            if bad - self._failed_dev.get(body.robot, set()):
                self._failed_dev[body.robot] = bad
        elif isinstance(body, Devices):
            bad = {d.name for d in body.devices if d.state != DeviceState.OK}
            self._failed_dev[body.robot] = bad
        elif isinstance(body, Event):
            if body.event == EventType.HELP and body.mission in self._missions:
                self._help(body.mission, body.subtask, body.robot)
            elif body.event == EventType.SENSOR_FAILED:
                self._failed_dev.setdefault(body.robot, set()).add(body.detail)
                if body.mission in self._missions:
                    self._dirty.add(body.mission)
            elif body.event == EventType.LEFT and body.detail.startswith(REMOVED):
                self._removed.add(body.robot)
            elif body.event == EventType.JOINED and body.detail.startswith(ADDED):
                self._removed.discard(body.robot)
                self._dirty.update(self._missions)
        elif isinstance(body, MissionSpec):
            mid = body.mission.id
            if body.stopped:
                self._missions.pop(mid, None)
                return
            known = self._missions.get(mid)
            if body.mode == Mode.CENTRALIZED and (known is None or known.run != body.run):
                if known is not None:  # a new run of that mission: nothing of the last one counts
                    self.claims.forget(mid)
                self._missions[mid] = body
                self._dirty.add(mid)
        elif isinstance(body, Claim):
            self.claims.apply(body)
            if body.state == ClaimState.RELEASED and body.mission in self._missions:
                self._dirty.add(body.mission)

    def _holds(self, rid: str, mid: str) -> bool:
        return any(rid in c.holders for c in self.claims.mission(mid).values() if c.state == ClaimState.HELD)

    def _complete(self, mid: str) -> bool:
        spec = self._missions[mid]
        return all(s in self.claims.done(mid) for s in spec.mission.ids)

    def _robot_view(self, r: Robot) -> Robot:
        st = self._status.get(r.id)
        bad = self._failed_dev.get(r.id, set())
        devices = tuple(d for d in r.devices if d.name not in bad)
        if st is None:
            return replace(r, devices=devices)
        return replace(r, battery_mah=st.battery_mah, pose=Pose(st.x, st.y, st.theta), devices=devices)

    def _replan(self, mid: str) -> None:
        spec = self._missions.get(mid)
        if spec is None or self._complete(mid):
            return
        mission = spec.mission
        robots = tuple(self._robot_view(r) for r in self.fleet.robots if r.id in self._live and r.id not in self._removed)
        if not robots:
            return
        done = self.claims.done(mid)
        keep: dict[str, tuple[str, ...]] = {}
        for sid, c in self.claims.mission(mid).items():
            # a holder whose device failed releases its claim itself, so HELD means still able
            if c.state == ClaimState.HELD and all(h in self._live for h in c.holders):
                keep[sid] = c.holders
        todo = [s for s in mission.subtasks if s.id not in done and s.id not in keep]
        if not todo:
            return
        t = self.clock.now() - spec.started_at
        sub = replace(
            mission,
            subtasks=tuple(replace(s, after=tuple(a for a in s.after if a not in done and a not in keep)) for s in todo),
        )
        p = planner.plan(Fleet(self.fleet.name, robots), sub, at=max(0.0, t))
        self.plans[mid] = p
        by_sub: dict[str, list[str]] = {}
        utility: dict[str, float] = {}
        for a in p.assignments:
            by_sub.setdefault(a.subtask, []).append(a.robot)
            utility[a.subtask] = max(utility.get(a.subtask, 0.0), a.utility)
        for sid, holders in sorted(by_sub.items()):
            self._assign(mid, sid, tuple(holders), utility[sid])
        log.info("supervisor: planned %s: %s", mid, {s: h for s, h in by_sub.items()})

    def _help(self, mid: str, sid: str, caller: str) -> None:
        """A holder's call for help: add the fittest free robot to the sub-task's holders (the
        rule of the decentralized help auction: :func:`..ruta.fitness` times the priority, among
        live robots holding no unfinished sub-task; nobody fit, nobody added)."""
        spec = self._missions[mid]
        c = self.claims.get(mid, sid)
        if c is None or c.state != ClaimState.HELD or caller not in c.holders:
            return  # stale: the sub-task moved on since the call
        m = spec.mission
        st = m.subtask(sid)
        busy = {h for c2 in self.claims.all() if c2.state == ClaimState.HELD for h in c2.holders}
        t = max(0.0, self.clock.now() - spec.started_at)
        bids = []
        for r in self.fleet.robots:
            if r.id not in self._live or r.id in busy or (m.robots and r.id not in m.robots):
                continue
            f = ruta.fitness(self._robot_view(r), st, m)
            bids.append(Bid(r.id, mid, sid, f * ruta.priority(t, st.announced_at, m.gains.u1), f))
        best = rules.decide(bids)
        if best is None:
            log.info("supervisor: %s asks help on %s/%s; no free robot is fit", caller, mid, sid)
            return
        self._assign(mid, sid, c.holders + (best.robot,), max(c.utility, best.utility))
        log.info("supervisor: %s asks help on %s/%s; adding %s", caller, mid, sid, best.robot)

    def _assign(self, mid: str, sid: str, holders: tuple[str, ...], utility: float) -> None:
        epoch = self.claims.epoch(mid, sid) + 1
        claim = Claim(mid, sid, holders, utility, epoch)
        self.claims.apply(claim)
        # the claim is the supervisor's own (claim/<sid>/supervisor): robots take it from it in a
        # centralized mission, and never repeat an assign as their own claim
        self.outbox.send(freshness.stamp(claim, self._run_nonce), priority=Priority.INTERACTIVE_HIGH)
        for rid in holders:
            cmd = Command(rid, Action.ASSIGN, mid, sid, epoch, (("holders", ",".join(holders)), ("utility", f"{utility:.6g}")))
            self.outbox.send(cmd, priority=Priority.INTERACTIVE_HIGH)
