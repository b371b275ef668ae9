"""A robot proxy: the I/O host of one robot's coordinator on the mesh and its HAL.

Every protocol decision is :class:`.coordinator.Coordinator`'s (no I/O); the proxy
feeds it typed inputs (:mod:`.inputs`: decoded messages that belong on their key,
liveliness, transport changes, the results of gets, the HAL's news) and carries out
the effects it returns (:mod:`.effects`): publishing through the :class:`.outbox.Outbox`,
gets on workers, jobs stepped and wheels stopped through the HAL, refusals counted.

Threads.  Zenoh's callback threads only decode, check the key and enqueue; they and
the queryables (:mod:`.exchange`) read only immutable values the loop last built
(:class:`.exchange.Answers`: the coordinator's snapshot, its specs, claims, records,
the last status; the devices from a fresh scan), never the coordinator, and take no lock but small
ones of their own (the unknown-mission rate limit, the behaviour memories, the HAL).  One loop
thread per proxy takes the queue under the proxy's lock, hands each input to the
coordinator and steps: on an input, at the coordinator's next deadline, at the next
status, and every ``tick_s`` while jobs run.  One worker runs the gets (calls for bids,
gatherings, confirmations), another the catch-ups; both post inputs to the queue.  A
*driven* proxy (a lockstep simulator) has no threads: the simulator calls :meth:`step`.
Several proxies may share one session (a gateway): each has its own token, outbox, keys.
"""

from __future__ import annotations

import functools
import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Any

from ..clock import Clock
from ..errors import HalError, UbswarmError
from ..hal.base import WHEELS, DeviceInfo, Hal
from ..kb.model import Fleet, Robot
from ..keys import Keys, last_segment, matches_key, parse_key
from ..limits import MAX_INBOX, MAX_INBOX_BYTES, MAX_WAIT_S, UNKNOWN_RATE_HZ
from ..wire.guard import Decoder, DropCounter, DropReason
from ..wire.messages import (
    Bid,
    Claim,
    Command,
    Devices,
    DeviceState,
    Envelope,
    EventType,
    HalRequest,
    Kind,
    MissionSpec,
    Record,
    RobotState,
    Round,
    Status,
)
from . import effects as fx
from . import freshness, heard, inputs
from .behaviours import Odometry, RobotMemory, behaviour_rng
from .coordinator import SUPERVISOR_ID, Coordinator
from .eventlog import EventLogWriter
from .exchange import Answers, Exchange, wait_wall_s
from .halserver import HalServer
from .interpreter import Interpreter
from .options import DEFAULT_LEASE_S, ProxyOptions, coordinator_params
from .outbox import Outbox
from .robotio import Job, RobotIO
from .train import StatusTrain

__all__ = ["RobotProxy", "ProxyOptions", "SUPERVISOR_ID", "matches_key", "DEFAULT_LEASE_S", "MAX_WAIT_S", "wait_wall_s"]

log = logging.getLogger(__name__)
coord_log = logging.getLogger("ubswarm_mesh.mesh.coordinator")  # what the coordinator says (its Log effects)

_TIMER_SLACK_S = 0.001  # a timer's wake-up lands this much past its deadline (float clocks)
_MEMORIES_KEPT = 16  # behaviour memories of missions no longer running that a proxy keeps


class RobotProxy(Exchange, RobotIO):
    """One robot on the mesh."""

    def __init__(
        self,
        robot: Robot,
        session: Any,  # mesh.session.MeshSession (possibly shared by a gateway)
        hal: Hal,
        clock: Clock,
        options: ProxyOptions | None = None,
        *,
        fleet: Fleet | Sequence[str],
        train: StatusTrain | None = None,
    ) -> None:
        """``train``: the statuses' train of the gateway whose session this proxy shares (:mod:`.train`)."""
        self.robot = robot
        self.rid = robot.id
        self.session = session
        self.hal = hal
        self.clock = clock
        self.opts = o = options or ProxyOptions()
        self.keys = Keys(o.swarm)
        ids = frozenset(fleet.ids if isinstance(fleet, Fleet) else fleet)
        speed = float(getattr(clock, "speed", 1.0))
        self._fleet_ids = ids
        self._heard: dict[str, float] = {}  # fleet robot -> when its last status came (:mod:`.heard`; Zenoh's threads write)
        self.coord = Coordinator(robot, coordinator_params(o, fleet, ids, speed, session))
        # its messages about a mission carry the run the coordinator knows (a dict read: any thread)
        self.outbox = Outbox(session, self.keys, self.rid, clock, run_of=self.coord.run_nonce)
        self._lock = threading.RLock()
        self._q = inputs.Inbox(MAX_INBOX, MAX_INBOX_BYTES)  # network messages bounded by count and bytes
        # the wall time of rate limits: a simulated clock gives its own (a seeded run must not depend on the machine)
        self._mono: Callable[[], float] = getattr(clock, "monotonic", time.monotonic)
        self._unknown = inputs.RateLimit(UNKNOWN_RATE_HZ, self._mono())  # messages of unknown missions decoded
        self._stop = threading.Event()
        self._killed = False
        self._jobs: dict[tuple[str, str], Job] = {}
        self._memories: dict[str, RobotMemory] = {}  # mission -> what its behaviours keep and heard
        self._mem_lock = threading.Lock()
        self.refusals: Counter[fx.Refusal] = Counter()  # inputs the coordinator refused, by reason
        self.drops = DropCounter(self._mono)
        self._decoder = Decoder(self.drops)
        self._streams = freshness.Streams(numbered=ids | {SUPERVISOR_ID})  # publications taken, per (key, origin, boot): replays are dropped
        self._streams_lock = threading.Lock()  # shared by Zenoh's threads
        self._pool = None if o.driven else ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"gets-{self.rid}")
        # catch-ups (three gets that wait for every queryable, up to a second each, after every join)
        # on a worker of their own: behind one, a crash auction's call waited up to 0.7 s (bench failover)
        self._catchups = None if o.driven else ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"catchup-{self.rid}")
        self._deferred: list[tuple[Callable[..., None], tuple[Any, ...]]] = []
        self._scanned: tuple[DeviceInfo, ...] | None = None
        self._stepped_at = -math.inf  # monotonic time of the loop's last step
        self._last_sent: tuple[Status | None, Devices | None] = (None, None)  # what the robot queryable answers
        self._thread: threading.Thread | None = None
        self._last_status = -1e18
        self._train = train
        self._prompt = False
        self._tick_due: tuple[int, float] | None = None
        self._decls: list[Any] = []
        self._late = False  # the message being handled came from a catch-up query
        self._events = EventLogWriter(o.eventlog, self.rid) if o.eventlog else None
        self.interpreter = Interpreter(self.rid, on_error=self._report_error)
        self.interpreter.register("command", Command, self._on_command)
        self.interpreter.register("mission", MissionSpec, self._on_spec)
        self.interpreter.register("claims", Claim, self._on_claim)
        self.interpreter.register("rounds", Round, self._on_round)
        self.interpreter.register("records", Record, self._on_record)
        self.interpreter.register("auction", Bid, None, request_reply=True)
        self.interpreter.register("hal", HalRequest, None, request_reply=True)
        if not hal.is_open:
            hal.open()
        ticks = hal.get_attributes(WHEELS)
        self.odometry = Odometry(
            robot.pose,
            float(ticks.get("ticks_per_rev", 360)),
            float(ticks.get("wheel_radius_m", 0.03)),
            float(ticks.get("wheel_base_m", 0.15)),
        )
        self.coord.on_view(self._view(), clock.now())
        self._answers = Answers(self.coord.snapshot())
        self._answers_of: tuple[int, tuple[tuple[str, str], ...]] | None = None  # (coordinator version, jobs) built from
        self.hal_server = HalServer(
            robot, hal, self.keys, drops=self.drops, in_use=lambda: dict(self._answers.in_use),
            encode=lambda reply, deadline: self.outbox.encode(reply, kind=Kind.REQUEST_REPLY, deadline=deadline),
            on_served=lambda ms: self.interpreter.record("hal", ms),
            state_of=lambda dev: dict(self._answers.failed).get(dev, str(DeviceState.OK)),
            client_alive=lambda cid: bool(self.session.alive(self.keys.client(cid), timeout=1.0)),
            writes_from=self._hal_writes_refused,
        )

    # ------------------------------------------------------------------ life
    def start(self) -> None:
        s, k = self.session, self.keys
        d = self._decls
        d.append(s.subscribe(k.spec_all, self._rx))
        d.append(s.subscribe(k.claims(), self._rx))
        d.append(s.subscribe(k.rounds(), self._rx))
        d.append(s.subscribe(k.cmd(self.rid), self._rx))
        d.append(s.subscribe(k.robots("team"), self._rx_team))
        d.append(h := heard.share(s, k.robots("status"), self._fleet_ids, self.clock.now))  # close or cut?
        self._heard = h.at
        d.append(s.queryable(k.auction_queryable(self.rid), self._answer_bid))
        d.append(s.queryable(k.spec_all, self._answer_spec))
        d.append(s.queryable(k.claims(), self._answer_claims))
        d.append(s.queryable(k.records, self._answer_records))
        d.append(s.queryable(k.relays_of(self.rid), self._answer_relay))
        d.append(s.queryable(k.robot_any(self.rid), self._answer_robot))
        d.append(s.queryable(k.hal_queryable(self.rid), self.hal_server.answer))
        # a remote-HAL client's locks end with its session (its liveliness token)
        d.append(s.watch_liveliness(k.clients_all, lambda key: self.hal_server.client_joined(last_segment(key)),
                                    lambda key: self.hal_server.client_left(last_segment(key)), history=True))
        d.append(s.watch_liveliness(k.alive_all, self._on_join, self._on_leave, history=True))
        # transport events say when this session has lost every connection (cut off)
        d.append(s.watch_transports(lambda ch: self._q.put(inputs.Transport(ch.isolated)), history=True))
        # the HAL's own news (a board's scans, failing devices, loss and return), handled on the loop
        d.append(self.hal.subscribe(lambda what, detail: self._q.put(inputs.HalNews(what, detail))))
        d.append(s.declare_token(k.alive(self.rid)))
        if self._train is not None:
            d.append(self._train.join())
        with self._lock:
            self._take_scan(self._scan())
            self._apply(self.coord.start(self.clock.now()))
        if not self.opts.driven:
            self._thread = threading.Thread(target=self._loop, name=f"proxy-{self.rid}", daemon=True)
            self._thread.start()
        else:
            self._run_deferred()

    def kill(self) -> None:
        """Crash on purpose (fault injection): stop at once, say nothing (no LEFT event)."""
        self._killed = True
        self.stop()

    def stop(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for pool in (self._pool, self._catchups):
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        for job in list(self._jobs.values()):
            job.ctx.stop()
        try:
            if not self._killed:
                self._event(EventType.LEFT)
        except UbswarmError:
            pass
        for decl in reversed(self._decls):  # a shared session outlives this proxy
            try:
                decl.close()
            except Exception as exc:  # noqa: BLE001 - the session may be closing
                log.debug("%s: closing %r: %s", self.rid, decl, exc)
        if self._events:
            self._events.close()

    # ----------------------------------------------------------- read access
    @property
    def state(self) -> RobotState:
        return self._robot_state()

    @property
    def claims(self):  # type: ignore[no-untyped-def]
        """The coordinator's claim table (read it under no lock only from tests and tools)."""
        return self.coord.claims

    @property
    def _runs(self) -> dict[str, Any]:
        return self.coord.runs

    # ------------------------------------------------------------ receiving

    def _hear(self, mid: str, body: Any) -> None:
        mem = self._memories.get(mid)
        if mem is None and mid in self._answers.missions:
            mem = self.behaviour_memory(mid)
        if mem is not None:
            mem.team.append(body)

    def behaviour_memory(self, mid: str) -> RobotMemory:
        """What this robot's behaviours keep and heard during mission ``mid`` (made on first use)."""
        with self._mem_lock:
            mem = self._memories.get(mid)
            if mem is None:
                mem = self._memories[mid] = RobotMemory(functools.partial(behaviour_rng, self.opts.seed, self.rid))
                running = self._answers.missions
                for old in [m for m in self._memories if m not in running and m != mid][:-_MEMORIES_KEPT]:
                    del self._memories[old]  # a long-lived peer keeps the latest finished missions only
            return mem

    def _run_deferred(self) -> None:
        with self._lock:
            todo, self._deferred = self._deferred, []
        for fn, args in todo:
            pool = self._catchups if fn == self._catch_up else self._pool
            if pool is not None:
                pool.submit(self._guarded, fn, *args)
            else:
                self._guarded(fn, *args)

    def _guarded(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except UbswarmError as exc:
            self._report_error(f"{type(exc).__name__}: {exc}")
        except Exception:  # a bug in one get must not kill the worker
            log.exception("%s: unexpected error in %s", self.rid, getattr(fn, "__name__", fn))
            self._report_error("internal error (see its log)")

    def step(self) -> None:
        """Handle everything received, tick the coordinator, step the jobs, publish; then run the gets.

        A driven proxy's simulator calls this once per tick; otherwise the proxy's
        own thread does, every ``tick_s`` wall seconds.
        """
        with self._lock:
            self._drain()
            self._guarded(self._tick)
            self._refresh_answers()
        self._run_deferred()
        if self.opts.driven:
            with self._lock:  # inline gets posted their results: handle them in this tick
                self._drain()
                self._refresh_answers()
            self._run_deferred()

    def pump(self) -> None:
        """Handle what is queued now, as the loop does on an input (a driven proxy's simulator calls
        this when it delivers something, and :meth:`step` at its ticks)."""
        with self._lock:
            self._drain()
            self._refresh_answers()
        self._run_deferred()

    def _drain(self) -> int:
        """Handle what is queued; returns how many items.  A live proxy handles at most what was
        queued when it began, and then ticks: under inputs that outpace its loop (a mesh of 200
        whose tokens flapped) a drain until the queue is empty did not return, so the proxy
        neither ticked nor sent a status, and its silence fed the flapping.  (A driven proxy's
        simulator sets what is queued: it takes all, as its seeded timelines always have.)"""
        n = 0
        limit = math.inf if self.opts.driven else self._q.qsize()
        while n < limit:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                return n
            self._handle(item)
            n += 1
        return n

    def _handle(self, item: inputs.Input) -> None:
        """One input, to its coordinator handler (on the loop thread, under the lock)."""
        now = self.clock.now()
        c = self.coord
        try:
            match item:
                case inputs.Message(key, env, late):
                    why = freshness.foreign_run(env.body, c.run_nonce)
                    if why is not None:
                        self.drops.drop(key, DropReason.OTHER_RUN, why)
                        return
                    body = env.body
                    mr = freshness.run_of(body)
                    if mr is not None and c.run_nonce(mr[0]) is not None:
                        env = replace(env, body=freshness.strip(body))  # inside, one run per mission: run-free
                    self._late = late
                    try:
                        self.interpreter.dispatch(env, key)
                    finally:
                        self._late = False
                case inputs.Joined(rid):
                    if rid != SUPERVISOR_ID:
                        self._apply(c.on_join(rid, now))
                case inputs.Left(rid):
                    heard = self._heard.get(rid)
                    if heard is not None:
                        c.on_heard(rid, heard)
                    self._apply(c.supervisor_left(now) if rid == SUPERVISOR_ID else c.on_leave(rid, now))
                case inputs.Transport(isolated):
                    self._apply(c.on_transport(isolated, now, frozenset(self.opts.local)))
                case inputs.Bids(token, bids, latency):
                    self._apply(c.on_bids(token, bids, latency, now))
                case inputs.Confirmed(token, bids):
                    self._apply(c.on_confirmed(token, bids, now))
                case inputs.Gathered(token, table):
                    self._apply(c.on_gathered(token, table, now))
                case inputs.Answered(mid, sid, call):
                    self._apply(c.on_answered(mid, sid, call, now))
                case inputs.CaughtUp(mission, answered, everyone):
                    self._apply(c.on_caught_up(now, mission, answered, everyone=everyone))
                case inputs.HalNews(what, detail):
                    self._on_hal(what, detail)
        except UbswarmError as exc:
            self._report_error(f"{type(exc).__name__}: {exc}")
        except Exception:  # a bug in one handler must not kill the robot's loop
            log.exception("%s: unexpected error handling %s", self.rid, type(item).__name__)
            self._report_error("internal error in the proxy loop (see its log)")

    def _loop(self) -> None:
        """Step on an input, at the coordinator's next deadline, at the next status, and every
        ``tick_s`` while jobs run (they move): never on a period that finds nothing to do."""
        while not self._stop.is_set():
            wake = self._wake_at()
            try:
                item = self._q.get(timeout=max(0.0, wake - time.monotonic()))
                with self._lock:
                    self._handle(item)
                    self._refresh_answers()
                self._run_deferred()
                # a message steps at the deadline it sets; everything else (and specs, commands) at once
                self._prompt = self._prompt or not isinstance(item, inputs.Message)
            except queue.Empty:
                pass
            if self._prompt or time.monotonic() >= wake:
                self._prompt = False
                self._stepped_at = time.monotonic()
                self.step()

    def _wake_at(self) -> float:
        """Monotonic time of the next thing to do without an input: the coordinator's next timer
        (an orphan's wait ends, a fence, a retry, a republication), the next status, the jobs' step."""
        with self._lock:
            now = self.clock.now()
            at = self.coord.next_deadline(now)
            status_at = self._last_status + float(getattr(self.clock, "speed", 1.0)) / self.opts.status_hz
            jobs = bool(self._jobs)
        t = time.monotonic()
        wake = min(math.inf if at is None else at, status_at)
        wall = t + max(0.0, self.clock.to_wall(wake - now)) + _TIMER_SLACK_S
        return min(wall, self._stepped_at + self.opts.tick_s) if jobs else wall

    # ------------------------------------------------------------- handlers

    def _on_spec(self, env: Envelope, key: str) -> None:
        assert isinstance(env.body, MissionSpec)
        speed = None if self.opts.driven else float(getattr(self.clock, "speed", 1.0))
        # refused specs count under one source: a flood of mission ids is one log line a second
        self._apply(self.coord.on_spec(env.body, self.clock.now(), late=self._late, origin=env.origin, speed=speed),
                    self.keys.spec_all)
        self._prompt = True

    def _on_claim(self, env: Envelope, key: str) -> None:
        assert isinstance(env.body, Claim)
        writer = parse_key(key).writer or env.origin
        self._apply(self.coord.on_claim(env.body, writer, self.clock.now(), late=self._late), key)

    def _on_round(self, env: Envelope, key: str) -> None:
        assert isinstance(env.body, Round)
        self._apply(self.coord.on_round(env.body, self.clock.now()), key)

    def _on_record(self, env: Envelope, key: str) -> None:
        assert isinstance(env.body, Record)
        self._apply(self.coord.on_record(env.body, self.clock.now()), key)

    def _on_command(self, env: Envelope, key: str) -> None:
        assert isinstance(env.body, Command)
        self._apply(self.coord.on_command(env.body, self.clock.now(), env.origin), key)
        self._prompt = True

    def call_for_help(self, mid: str, sid: str) -> None:
        with self._lock:
            self._apply(self.coord.call_for_help(mid, sid, self.clock.now()))
        if not self.opts.driven:
            self._run_deferred()

    # -------------------------------------------------------------- effects
    def _apply(self, effects: Iterable[fx.Effect], key: str = "") -> None:
        """Carry out the coordinator's effects (``key``: the input's, for a refusal's drop)."""
        for e in effects:
            if isinstance(e, fx.Publish):  # the outbox puts it on its mission's run, at its type's priority
                self.outbox.send(e.body)
            elif isinstance(e, fx.StartJob):
                self._start_job(e)
            elif isinstance(e, fx.StopJob):
                job = self._jobs.pop((e.mission, e.subtask), None)
                if job is not None:
                    job.ctx.stop()
            elif isinstance(e, fx.Journal):
                self._journal(e)
            elif isinstance(e, fx.CallForBids | fx.Confirm):
                self._deferred.append((self._call_for_bids, (e,)))
            elif isinstance(e, fx.Gather):
                self._deferred.append((self._gather, (e,)))
            elif isinstance(e, fx.CatchUp):
                self._deferred.append((self._catch_up, (e.mission, e.records, e.only)))
            elif isinstance(e, fx.Refused):
                self.refusals[e.reason] += 1
                if e.report:
                    self._report_error(e.detail)
                else:
                    self.drops.drop(key or self.keys.all, DropReason.UNEXPECTED, e.detail)
            elif isinstance(e, fx.Log):
                if coord_log.isEnabledFor(e.level):
                    coord_log.log(e.level, e.fmt, *e.args)
            elif isinstance(e, fx.StopWheels):
                try:
                    self.hal.write(WHEELS, (0.0, 0.0))
                except HalError:
                    pass
            elif isinstance(e, fx.PublishDevices):
                scan, self._scanned = self._scanned, None  # the scan that changed them, else a new one
                self._publish_devices(scan)
            elif isinstance(e, fx.HostCommand):
                self._host_command(e)

    # -------------------------------------------------------------- executing
    def _tick(self) -> None:
        now = self.clock.now()
        c = self.coord
        c.on_heard_from(self._heard)  # the statuses heard since (Zenoh's threads write)
        due = self._tick_due  # driven: (version, next deadline) after the last tick
        if due is None or c.version != due[0] or now >= due[1]:
            # a driven proxy ticks its coordinator only on a change or at a deadline of its timers
            self._apply(c.tick(now))
            if self.opts.driven:
                at = c.next_deadline(now)
                self._tick_due = (c.version, math.inf if at is None else at)
        overridden = self.hal_server.overridden() if self._jobs else frozenset()
        if overridden != c.overridden:  # the same set again changes nothing (and would bump the version)
            self._apply(c.on_overridden(overridden, now))
        if c.stalled(now, self.clock.now()):
            return  # frozen within this tick: no step, no status from before; the next tick re-reads
        if c.stepping:
            self._step_jobs(now)
        speed = float(getattr(self.clock, "speed", 1.0))
        period = speed / self.opts.status_hz
        if now - self._last_status >= period:
            self._last_status = now if self._train is None else self._train.slot(now, period)
            view = self._view()  # one battery read serves the utilities and the status
            self._apply(c.on_view(view, now))
            self._publish_status(view.battery_mah, at=now)

