"""A robot proxy: the wiring between one robot's coordinator, the mesh and its HAL.

Decisions live in :class:`.coordinator.Coordinator` (no I/O); this module only
feeds it what arrives (decoded, checked messages; liveliness; transport
changes; job results) and carries out the effects it returns: publishing
through the :class:`.outbox.Outbox`, calls for bids and gatherings on a worker
thread, behaviours stepped through the HAL.

Threads.  Zenoh's callback threads only decode and enqueue, except the bid
queryable, which answers from the coordinator's last immutable
:class:`~.coordinator.Snapshot` without any lock, so a call for bids never
waits for a robot's step or its HAL.  One loop thread per proxy handles the
queue, ticks the coordinator and steps the jobs; one worker thread runs the
gets (calls for bids, gatherings, confirmations), another the catch-ups, and
both post their results back into the queue.  A *driven* proxy (a lockstep simulator) has no threads: the
simulator calls :meth:`step` every tick and gets run inline.

Several proxies may share one session (a gateway): each has its own
liveliness token, outbox (sequence numbers) and keys.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

from ..clock import Clock
from ..errors import BehaviourError, HalError, UbswarmError
from ..hal.base import BATTERY, WHEELS, DeviceInfo, Hal
from ..kb.model import Fleet, Robot
from ..keys import Keys, matches_key, mission_of_claim_or_round, parse_key
from ..limits import MAX_INBOX, MAX_STATUS_HELD, MAX_WAIT_S, UNKNOWN_RATE_HZ
from ..wire.guard import Decoder, DropCounter, DropReason
from ..wire.messages import (
    Action,
    Bid,
    Claim,
    Command,
    DeviceReport,
    Devices,
    DeviceState,
    Envelope,
    Event,
    EventType,
    HalRequest,
    HeldClaim,
    Kind,
    MissionSpec,
    Record,
    RobotState,
    Round,
    Status,
    Utility,
)
from . import effects as fx
from . import inputs
from .behaviours import BehaviourContext, Odometry, RobotMemory, StepFn, behaviour_rng, factory_for
from .bids import answer_call, gather_reply, gathered_table
from .coordinator import SUPERVISOR_ID, Coordinator, Params, Snapshot
from .eventlog import EventLogWriter
from .halserver import HalServer, devices_in_use
from .interpreter import Interpreter
from .outbox import Outbox

__all__ = ["RobotProxy", "ProxyOptions", "SUPERVISOR_ID", "matches_key", "DEFAULT_LEASE_S", "MAX_WAIT_S", "wait_wall_s"]

log = logging.getLogger(__name__)
coord_log = logging.getLogger("ubswarm_mesh.mesh.coordinator")  # what the coordinator says (its Log effects)

DEFAULT_LEASE_S = 10.0  # Zenoh's own default (transport/link/tx/lease)


_TIMER_SLACK_S = 0.001  # a timer's wake-up lands this much past its deadline (float clocks)


def wait_wall_s(clock: Clock, mission_s: float, floor_s: float, cap_s: float = MAX_WAIT_S) -> float:
    """Wall seconds a get may wait for ``mission_s`` of mission time: never below ``floor_s``
    (a loaded machine answers slowly), never above ``cap_s``, the proxy's own bound (a spec
    that names a huge t_out, or a queryable that never answers, must not hold the robot's
    worker: a round's deadline is this robot's, not a peer's)."""
    want = clock.to_wall(mission_s) if mission_s == mission_s else cap_s  # NaN: the cap
    return min(cap_s, max(floor_s, want))


_MEMORIES_KEPT = 16  # behaviour memories of missions no longer running that a proxy keeps


@dataclass(frozen=True, slots=True)
class ProxyOptions:
    swarm: str = "default"
    status_hz: float = 2.0  # wall-clock rate of periodic status
    tick_s: float = 0.05  # wall seconds between behaviour steps
    republish_s: float = 2.0  # wall seconds between re-publications of held claims
    eventlog: str | None = None  # JSON-lines file of claim events, for invariant checks
    # driven: no threads of its own; a lockstep simulator calls step() every tick and
    # every period above is read on the proxy's clock instead of the wall clock
    driven: bool = False
    # floor, in wall seconds, of every window that waits for other peers (the gathering of
    # utilities, a call for bids): at a high --speed, t_out in wall time would otherwise be
    # shorter than a loaded machine takes to answer. Gets end early when everyone answered.
    min_wait_s: float = 1.0
    lease_s: float = DEFAULT_LEASE_S  # the Zenoh lease every peer announces (wall seconds)
    fence_s: float = 1.0  # wall seconds without quorum before a robot abandons its jobs
    # driven runs only: the orphan wait in mission seconds (no lease: a kill is seen at once)
    driven_orphan_wait_s: float = 2.0
    local: tuple[str, ...] = ()  # robots sharing this proxy's session (a gateway's), itself included
    seed: int = 0  # the run's seed: with the robot id it seeds the behaviours' random stream
    max_wait_s: float = MAX_WAIT_S  # wall seconds any get may wait, whatever a mission spec says


@dataclass(slots=True)
class _Job:
    mission: str
    subtask: str
    ctx: BehaviourContext
    step: StepFn
    progress: float = 0.0
    state: RobotState = RobotState.WORKING


@dataclass(frozen=True, slots=True)
class _Answers:
    """What the queryables answer with (read without a lock), rebuilt after a batch when the
    coordinator's version or the jobs moved."""

    snap: Snapshot
    specs: tuple[MissionSpec, ...] = ()
    claims: tuple[Claim, ...] = ()
    records: tuple[Record, ...] = ()
    in_use: tuple[tuple[str, str], ...] = ()  # device -> mission/sub-task of the running jobs
    missions: frozenset[str] = frozenset()  # every mission the coordinator keeps a run of


class RobotProxy:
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
    ) -> None:
        self.robot = robot
        self.rid = robot.id
        self.session = session
        self.hal = hal
        self.clock = clock
        self.opts = o = options or ProxyOptions()
        self.keys = Keys(o.swarm)
        ids = frozenset(fleet.ids if isinstance(fleet, Fleet) else fleet)
        speed = float(getattr(clock, "speed", 1.0))
        self.coord = Coordinator(robot, Params(
            fleet=ids,
            fence_s=o.fence_s * (1.0 if o.driven else speed),
            orphan_wait_s=o.driven_orphan_wait_s if o.driven else (o.lease_s + o.fence_s) * speed,
            republish_s=o.republish_s * speed,
            resync_s=max(0.2, o.min_wait_s) * speed if not o.driven else 1.0,
            request_expiry_s=60.0 if o.driven else 10 * (o.min_wait_s + 1.0) * speed,
        ))
        self.outbox = Outbox(session, self.keys, self.rid, clock)
        self._lock = threading.RLock()
        self._q: queue.Queue[inputs.Input] = queue.Queue()  # network messages bounded by MAX_INBOX
        self._unknown = inputs.RateLimit(UNKNOWN_RATE_HZ, time.monotonic())  # messages of unknown missions decoded
        self._stop = threading.Event()
        self._killed = False
        self._jobs: dict[tuple[str, str], _Job] = {}
        self._memories: dict[str, RobotMemory] = {}  # mission -> what its behaviours keep and heard
        self._mem_lock = threading.Lock()
        self.refusals: Counter[fx.Refusal] = Counter()  # inputs the coordinator refused, by reason
        self.drops = DropCounter(time.monotonic)
        self._decoder = Decoder(self.drops)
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
        self._prompt = False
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
        self._answers = _Answers(self.coord.snapshot())
        self._answers_of: tuple[int, tuple[tuple[str, str], ...]] | None = None  # (coordinator version, jobs) built from
        self.hal_server = HalServer(
            robot, hal, self.keys, drops=self.drops, in_use=lambda: dict(self._answers.in_use),
            encode=lambda reply, deadline: self.outbox.encode(reply, kind=Kind.REQUEST_REPLY, deadline=deadline),
            on_served=lambda ms: self.interpreter.record("hal", ms),
            state_of=lambda dev: str(self.coord.failed.get(dev, DeviceState.OK)),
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
        d.append(s.queryable(k.auction_queryable(self.rid), self._answer_bid))
        d.append(s.queryable(k.spec_all, self._answer_spec))
        d.append(s.queryable(k.claims(), self._answer_claims))
        d.append(s.queryable(k.records, self._answer_records))
        d.append(s.queryable(f"{k.prefix}/robot/{self.rid}/*", self._answer_robot))
        d.append(s.queryable(k.hal_queryable(self.rid), self.hal_server.answer))
        # a remote-HAL client's locks end with its session (its liveliness token)
        d.append(s.watch_liveliness(k.clients_all, lambda key: None,
                                    lambda key: self.hal_server.client_left(key.rsplit("/", 1)[-1]), history=False))
        d.append(s.watch_liveliness(k.alive_all, self._on_join, self._on_leave, history=True))
        # transport events say when this session has lost every connection (cut off)
        d.append(s.watch_transports(lambda ch: self._q.put(inputs.Transport(ch.isolated)), history=True))
        # the HAL's own news (a board's scans, failing devices, loss and return), handled on the loop
        d.append(self.hal.subscribe(lambda what, detail: self._q.put(inputs.HalNews(what, detail))))
        d.append(s.declare_token(k.alive(self.rid)))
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
    # Zenoh's threads: decode, check the key, enqueue; read only immutable values (the answers)
    def _rx(self, key: str, payload: bytes) -> None:
        if self._q.qsize() >= MAX_INBOX:
            self.drops.drop(f"{self.keys.prefix}/** (inbox full)", DropReason.UNEXPECTED, f"{MAX_INBOX} messages wait already")
            return
        if self._unknown_mission(key):
            return
        env = self._decoder.decode_or_drop(payload, source=key, now=self.clock.now())
        if env is None:
            return
        if not matches_key(key, env.body):
            self.drops.drop(key, DropReason.UNEXPECTED, f"{type(env.body).__name__} does not belong on this key")
            return
        if isinstance(env.body, Claim):  # the behaviours hear claims as they arrive, like the team's news
            self._hear(env.body.mission, env.body)
        self._q.put(inputs.Message(key, env))

    def _rx_team(self, key: str, payload: bytes) -> None:
        """A teammate's (or this robot's own) typed news: into its mission's team log, at once, so a
        behaviour stepped (or stopped) after this delivery has heard it."""
        env = self._decoder.decode_or_drop(payload, source=key, now=self.clock.now())
        if env is None:
            return
        if not matches_key(key, env.body):
            self.drops.drop(key, DropReason.UNEXPECTED, f"{type(env.body).__name__} does not belong on this key")
            return
        self._hear(env.body.mission, env.body)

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
                mem = self._memories[mid] = RobotMemory(behaviour_rng(self.opts.seed, self.rid))
                running = self._answers.missions
                for old in [m for m in self._memories if m not in running and m != mid][:-_MEMORIES_KEPT]:
                    del self._memories[old]  # a long-lived peer keeps the latest finished missions only
            return mem

    def _unknown_mission(self, key: str) -> bool:
        """Cheap early rejection, before decoding: claims and rounds of missions this robot does
        not know pass at most UNKNOWN_RATE_HZ a second (a flood of them costs a key split each)."""
        mid = mission_of_claim_or_round(key)
        if mid is None or mid in self._answers.missions:
            return False
        with self._mem_lock:  # the bucket's two numbers, shared by Zenoh's threads
            if self._unknown.take(time.monotonic()):
                return False
        self.drops.drop(f"{self.keys.prefix}/mission/* (unknown missions)", DropReason.UNEXPECTED,
                        f"more than {UNKNOWN_RATE_HZ:g} messages a second of missions this robot does not know")
        return True

    def _on_join(self, key: str) -> None:
        self._q.put(inputs.Joined(key.rsplit("/", 1)[-1]))

    def _on_leave(self, key: str) -> None:
        self._q.put(inputs.Left(key.rsplit("/", 1)[-1]))

    def _wait_s(self, mission_s: float) -> float:
        return wait_wall_s(self.clock, mission_s, self.opts.min_wait_s, self.opts.max_wait_s)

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

    def _drain(self) -> int:
        """Handle everything queued; returns how many items."""
        n = 0
        while True:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                return n
            self._handle(item)
            n += 1

    def _handle(self, item: inputs.Input) -> None:
        """One input, to its coordinator handler (on the loop thread, under the lock)."""
        now = self.clock.now()
        c = self.coord
        try:
            match item:
                case inputs.Message(key, env, late):
                    self._late = late
                    try:
                        self.interpreter.dispatch(env, key)
                    finally:
                        self._late = False
                case inputs.Joined(rid):
                    if rid != SUPERVISOR_ID:
                        self._apply(c.on_join(rid, now))
                case inputs.Left(rid):
                    self._apply(c.supervisor_left(now) if rid == SUPERVISOR_ID else c.on_leave(rid, now))
                case inputs.Transport(isolated):
                    self._apply(c.on_transport(isolated, now, frozenset(self.opts.local)))
                case inputs.Bids(token, bids, latency):
                    self._apply(c.on_bids(token, bids, latency, now))
                case inputs.Confirmed(token, bids):
                    self._apply(c.on_confirmed(token, bids, now))
                case inputs.Gathered(token, table):
                    self._apply(c.on_gathered(token, table, now))
                case inputs.DoneProposed(mid, sid, call):
                    self._apply(c.on_done_proposed(mid, sid, call, now))
                case inputs.CaughtUp(mission):
                    self._apply(c.on_caught_up(now, mission))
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
        self._apply(self.coord.on_spec(env.body, self.clock.now(), late=self._late, origin=env.origin, speed=speed), key)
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

    def _host_command(self, e: fx.HostCommand) -> None:
        """A command the coordinator accepted and the host carries out: HAL faults, a drain, a kill."""
        args = dict(e.args)
        now = self.clock.now()
        if e.action == Action.KILL:
            if self.opts.driven:
                raise UbswarmError("a driven proxy is killed by its driver (the simulator), not by a command")
            log.warning("%s: killed by a command from %s", self.rid, e.origin)
            threading.Thread(target=self.kill, name=f"kill-{self.rid}", daemon=True).start()
            return
        if e.action == Action.DRAIN_BATTERY:
            drain: Callable[[float], None] | None = getattr(self.hal, "drain", None)
            if drain is None:
                raise HalError(f"{self.hal.backend} HAL cannot drain its battery", op="set", device=BATTERY)
            drain(float(args.get("mah", "0") or 0))
            self._apply(self.coord.on_view(self._view(), now))
            return
        dev = args.get("device", "")
        fn = {Action.FAIL_DEVICE: "fail", Action.COVER_DEVICE: "cover", Action.RESTORE_DEVICE: "restore"}[e.action]
        inject: Callable[[str], None] | None = getattr(self.hal, fn, None)
        if inject is None:
            raise HalError(f"{self.hal.backend} HAL cannot {fn} devices", op="set", device=dev)
        inject(dev)
        if e.action == Action.RESTORE_DEVICE:
            self._apply(self.coord.on_devices({dev: DeviceState.OK}, now))

    def call_for_help(self, mid: str, sid: str) -> None:
        with self._lock:
            self._apply(self.coord.call_for_help(mid, sid, self.clock.now()))
        if not self.opts.driven:
            self._run_deferred()

    # -------------------------------------------------------------- effects
    def _apply(self, effects: Iterable[fx.Effect], key: str = "") -> None:
        """Carry out the coordinator's effects (``key``: the input's, for a refusal's drop)."""
        for e in effects:
            if isinstance(e, fx.Publish):
                self._publish(e.body)
            elif isinstance(e, fx.StartJob):
                self._start_job(e)
            elif isinstance(e, fx.StopJob):
                job = self._jobs.pop((e.mission, e.subtask), None)
                if job is not None:
                    job.ctx.stop()
            elif isinstance(e, fx.Journal):
                self._journal(e)
            elif isinstance(e, fx.CallForBids):
                self._deferred.append((self._call_for_bids, (e,)))
            elif isinstance(e, fx.Confirm):
                self._deferred.append((self._confirm, (e,)))
            elif isinstance(e, fx.Gather):
                self._deferred.append((self._gather, (e,)))
            elif isinstance(e, fx.CatchUp):
                self._deferred.append((self._catch_up, (e.mission, e.records)))
            elif isinstance(e, fx.Refused):
                self.refusals[e.reason] += 1
                if e.report:
                    self._report_error(e.detail)
                else:
                    self.drops.drop(key or f"{self.keys.prefix}/**", DropReason.UNEXPECTED, e.detail)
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

    def _publish(self, body: Any) -> None:
        self.outbox.send(body)  # at the codec's priority for its type (one table)

    def _start_job(self, e: fx.StartJob) -> None:
        run = self.coord.runs.get(e.mission)
        if run is None:
            return
        m = run.spec.mission
        st = m.subtask(e.subtask)
        try:
            factory = factory_for(m, st)
        except BehaviourError as exc:  # the launcher's machine has the behaviour's package, this one has not
            log.error("%s: cannot start %s/%s, handing it over: %s", self.rid, e.mission, e.subtask, exc)
            self._apply(self.coord.on_behaviour_missing(e.mission, e.subtask, str(exc), self.clock.now()))
            return
        ctx = BehaviourContext(self.robot, self.hal, self.clock, m, st, self.odometry, self.outbox,
                               self.behaviour_memory(e.mission), e.holders, self.clock.now() - run.spec.started_at)
        self._jobs[(e.mission, e.subtask)] = _Job(e.mission, e.subtask, ctx, factory(ctx))

    def _journal(self, e: fx.Journal) -> None:
        ev = self._events
        if ev is None:
            return
        t = self.clock.now()
        if e.action == "claim":
            ev.claim(t, e.mission, e.subtask, e.epoch, e.holders)
        elif e.action in ("release", "done", "lost"):
            getattr(ev, e.action)(t, e.mission, e.subtask, e.epoch)
        elif e.action == "declared_dead":
            ev.declared_dead(t, e.holders[0])
        elif e.action == "alive":
            ev.alive(t, e.holders[0])

    # --------------------------------------------------------- gets (worker)
    def _call_for_bids(self, e: fx.CallForBids) -> None:
        t0 = time.perf_counter()
        replies = self.session.get(
            self.keys.call_for_bids(e.mission, e.subtask),
            e.call.encode(),
            timeout=self._wait_s(e.timeout_s),
            expected={self.keys.bid(e.mission, e.subtask, r) for r in e.expected},
        )
        latency = (time.perf_counter() - t0) * 1000.0
        bids = []
        for key, payload in replies:
            env = self._decoder.decode_or_drop(payload, source=key, now=None)
            if env is not None and isinstance(env.body, Bid) and matches_key(key, env.body):
                bids.append(env.body)
        self._q.put(inputs.Bids(e.token, tuple(bids), latency))

    def _confirm(self, e: fx.Confirm) -> None:
        replies = self.session.get(
            self.keys.call_for_bids(e.mission, e.subtask),
            e.call.encode(),
            timeout=self._wait_s(e.timeout_s),
            expected={self.keys.bid(e.mission, e.subtask, r) for r in e.expected},
        )
        bids = []
        for key, payload in replies:
            env = self._decoder.decode_or_drop(payload, source=key, now=None)
            if env is not None and isinstance(env.body, Bid) and matches_key(key, env.body):
                bids.append(env.body)
        self._q.put(inputs.Confirmed(e.token, tuple(bids)))

    def _gather(self, e: fx.Gather) -> None:
        replies = self.session.get(
            self.keys.robots("utility"),
            e.call.encode(),
            timeout=self._wait_s(e.timeout_s),
            expected={self.keys.utility(r) for r in e.expected},
        )
        utilities = []
        for key, payload in replies:
            env = self._decoder.decode_or_drop(payload, source=key, now=None)
            if env is not None and isinstance(env.body, Utility) and matches_key(key, env.body):
                utilities.append(env.body)
        self._q.put(inputs.Gathered(e.token, gathered_table(e.mission, utilities)))

    def _catch_up(self, mission: str, records: tuple[str, ...] | None = None) -> None:
        """Fetch running missions' specs, claims and records (all, or of ``records``) from whoever knows them."""
        k = self.keys
        if mission:
            sels = [k.spec(mission), k.claims(mission), k.record(mission)]
        else:
            sels = [k.spec_all, k.claims(), *([k.records] if records is None else [k.record(m) for m in records])]
        try:
            for sel in sels:
                for key, payload in self.session.get(sel, timeout=max(1.0, self.opts.min_wait_s)):
                    env = self._decoder.decode_or_drop(payload, source=key, now=None)
                    if env is not None and matches_key(key, env.body):
                        self._q.put(inputs.Message(key, env, late=True))
        finally:
            self._q.put(inputs.CaughtUp(mission))

    # -------------------------------------------------------------- executing
    def _tick(self) -> None:
        now = self.clock.now()
        c = self.coord
        self._apply(c.tick(now))
        self._apply(c.on_overridden(self.hal_server.overridden() if self._jobs else frozenset(), now))
        if c.stepping:
            self._step_jobs(now)
        speed = float(getattr(self.clock, "speed", 1.0))
        if now - self._last_status >= speed / self.opts.status_hz:
            self._last_status = now
            view = self._view()  # one battery read serves the utilities and the status
            self._apply(c.on_view(view, now))
            self._publish_status(view.battery_mah)

    def _step_jobs(self, now: float) -> None:
        c = self.coord
        for key, job in list(self._jobs.items()):
            run = c.runs.get(job.mission)
            if run is None or key not in self._jobs:
                continue
            claim = c.claims.get(*key)
            job.ctx.holders = claim.holders if claim else job.ctx.holders
            step = job.step(now - run.spec.started_at)
            job.progress = step.progress
            job.state = step.state
            if step.failed:
                self._jobs.pop(key, None)
                job.ctx.stop()
                self._apply(c.on_devices({step.failed: DeviceState.FAILED}, now))
                self._apply(c.on_job_failed(job.mission, job.subtask, step.failed, now))
            elif step.done:
                self._jobs.pop(key, None)
                job.ctx.stop()
                self._apply(c.on_job_done(job.mission, job.subtask, now))
                prog = c.progress(job.mission)
                if prog is not None:
                    self._publish(prog)
            elif step.stuck:
                self._apply(c.on_job_stuck(job.mission, job.subtask, now))

    def _refresh_answers(self) -> None:
        c = self.coord
        built = (c.version, tuple(self._jobs))
        if built == self._answers_of:
            return  # nothing they are made of changed since the last build
        self._answers_of = built
        in_use = devices_in_use(self.robot, ((j.mission, j.ctx.subtask) for j in self._jobs.values()))
        self._answers = _Answers(
            c.snapshot(), tuple(c.known_specs()), tuple(c.answerable_claims()), tuple(c.records[m] for m in sorted(c.records)),
            tuple(in_use.items()), frozenset(c.runs),
        )

    # -------------------------------------------------------------- answering
    def _answer_bid(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        target = self.keys.parse_call_for_bids(key, self.rid)
        if target is None:
            return []
        mid, sid = target
        call = fx.Call.decode(payload)
        t0 = time.perf_counter()
        answer = answer_call(self._answers.snap, mid, sid, call, self.clock.now())
        if answer.accepts_finish:
            self._q.put(inputs.DoneProposed(mid, sid, call))  # remembered on the loop
        reply = [(self.keys.bid(mid, sid, self.rid), self.outbox.encode(answer.bid, kind=Kind.REQUEST_REPLY))]
        self.interpreter.record("auction", (time.perf_counter() - t0) * 1000.0)
        return reply

    # Only what the query's key names: a catch-up of one mission once got every record kept here
    # (up to 64), each refused by Zenoh as an error, from every proxy at once.
    def _answer_spec(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        mid, _ = self.keys.queried(key)
        return [(self.keys.spec(s.mission.id), self.outbox.encode(s, kind=Kind.DOCUMENT)) for s in self._answers.specs
                if mid in (None, s.mission.id)]

    def _answer_claims(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        mid, sid = self.keys.queried(key)
        return [(self.keys.claim(c.mission, c.subtask, self.rid), self.outbox.encode(c)) for c in self._answers.claims
                if mid in (None, c.mission) and sid in (None, c.subtask)]

    def _answer_records(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        mid, _ = self.keys.queried(key)
        return [(self.keys.record(r.mission), self.outbox.encode(r)) for r in self._answers.records
                if mid in (None, r.mission)]

    def _answer_robot(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        """From what the loop last published or built (immutable values): no lock, no HAL call."""
        topic = key.rsplit("/", 1)[-1]
        out: list[tuple[str, bytes]] = []
        if topic in ("status", "*") and self._last_sent[0] is not None:
            out.append((self.keys.status(self.rid), self.outbox.encode(self._last_sent[0])))
        if topic in ("utility", "*"):
            utility = gather_reply(self._answers.snap, fx.Call.decode(payload))
            if utility is not None:
                out.append((self.keys.utility(self.rid), self.outbox.encode(utility)))
        if topic in ("devices", "*") and self._last_sent[1] is not None:
            out.append((self.keys.devices(self.rid), self.outbox.encode(self._last_sent[1])))
        return out

    # --------------------------------------------------------------- the robot
    def _view(self) -> Robot:
        """This robot as it is now: sensed battery and pose (the coordinator drops failed devices)."""
        return replace(self.robot, battery_mah=self._battery(), pose=self.odometry.pose)

    def _battery(self) -> float:
        """Remaining charge as the board reports it; 0 when it cannot be read."""
        try:
            return float(self.hal.read(BATTERY))
        except HalError:
            return 0.0

    def _robot_state(self) -> RobotState:
        s = self.coord.robot_state()
        if s in (RobotState.FAILED, RobotState.AUCTIONING, RobotState.REASONING):
            return s
        if self._jobs and not self.coord.paused:
            return next(iter(self._jobs.values())).state
        return RobotState.IDLE

    def _status(self, battery: float | None = None) -> Status:
        p = self.odometry.pose
        # bounded: a status must always encode (the codec's item limit), whatever the claims say
        held = tuple(HeldClaim(c.mission, c.subtask, c.epoch) for c in self.coord.held()[:MAX_STATUS_HELD])
        devices = tuple((d.name, self.coord.failed.get(d.name, DeviceState.OK)) for d in self.robot.devices)
        return Status(
            self.rid, self._robot_state(), p.x, p.y, p.theta, self._battery() if battery is None else battery,
            self.robot.slip, self.coord.mode(),
            held, devices, self.interpreter.response_times(), self.drops.total + sum(self.coord.evicted.values()),
            getattr(self.clock, "speed", 1.0),
        )

    def _publish_status(self, battery: float | None = None) -> None:
        status = self._status(battery)
        self._last_sent = (status, self._last_sent[1])  # one reference swap: read by the queryable
        self.outbox.send(status, rate_hz=self.opts.status_hz)

    def _scan(self) -> tuple[DeviceInfo, ...]:
        try:
            return self.hal.scan()
        except HalError:
            return ()

    def _on_hal(self, what: str, detail: Any) -> None:
        """What the HAL reported on its own (``Hal.subscribe``): a scan changes the view and is
        published; a failing device or a lost or returning board is also an event."""
        if what == "scan":
            self._take_scan(tuple(detail))
        elif what == "device_error":
            self._event(EventType.SENSOR_FAILED, detail=str(detail))
        elif what in ("board_lost", "board_back"):
            self._event(EventType(what), detail=str(detail)[:500])

    def _take_scan(self, scan: Sequence[DeviceInfo]) -> None:
        """A scan the HAL made: a fleet device that is not ok leaves the view (and one that is ok
        again comes back), utilities follow, and the inventory is published."""
        states = {d.name: DeviceState(d.state) if d.state in DeviceState._value2member_map_ else DeviceState.FAILED
                  for d in scan}
        self._scanned = tuple(scan)
        self._apply(self.coord.on_devices(states, self.clock.now()))

    def _devices(self, scan: Sequence[DeviceInfo] | None = None) -> Devices:
        scan = self._scan() if scan is None else scan
        reports = tuple(
            DeviceReport(
                d.name, d.pin, str(d.kind), d.model,
                self.coord.failed.get(d.name, DeviceState(d.state) if d.state in DeviceState._value2member_map_ else DeviceState.FAILED),
                next((x.current_ma for x in self.robot.devices if x.name == d.name), 0.0),
            )
            for d in scan
        )
        return Devices(self.rid, reports)

    def _publish_devices(self, scan: Sequence[DeviceInfo] | None = None) -> None:
        devices = self._devices(scan)
        self._last_sent = (self._last_sent[0], devices)
        self.outbox.send(devices)

    def _event(self, kind: EventType, mission: str = "", subtask: str = "", detail: str = "") -> None:
        self.outbox.send(Event(self.rid, kind, mission, subtask, detail))

    def _report_error(self, detail: str) -> None:
        log.error("%s: %s", self.rid, detail)
        try:
            self._event(EventType.ERROR, detail=detail[:500])
        except UbswarmError:
            pass
