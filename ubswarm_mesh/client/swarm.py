"""The swarm from a Python script: robots, missions, commands and a typed stream of what happens.

::

    from ubswarm_mesh import Swarm

    with Swarm() as swarm:                      # the CLI's options: swarm=, connect=, listen=, config=, lease=
        for r in swarm.robots.values():
            print(r.id, r.state, r.battery_mah, r.holdings, "stale" if r.stale else "")
        record = swarm.start("sim/scenarios/rescue.toml", wait=True)
        print(record.outcome, record.ended_at - record.started_at)

Connection options resolve as the CLI's do (:mod:`ubswarm_mesh.mesh.connect`):
argument, environment, json5 file, embedded default.  Queries (robots' first
read, missions, stop) return as soon as every proxy reached has answered,
and wait at most ``timeout`` seconds.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from ..clock import ScaledClock
from ..errors import InvalidNameError, MeshTimeoutError, RequestError
from ..kb.model import Mission
from ..keys import SUPERVISOR_ID, Keys, check_name
from ..mesh.connect import resolve_connection, swarm_name
from ..mesh.control import MissionControl
from ..mesh.session import MeshConfig, MeshSession, open_session
from ..wire.guard import Decoder, DropSnapshot
from ..wire.messages import Action, Command, Devices, DeviceState, MissionSpec, Mode, Record
from .events import Events, Message, Undecodable
from .views import DEFAULT_STALE_S, MissionInfo, Robot, RobotTable, missions_from

__all__ = ["Swarm", "MissionHandle", "FAULTS"]

log = logging.getLogger(__name__)

FAULTS = {"cover": Action.COVER_DEVICE, "fail": Action.FAIL_DEVICE, "restore": Action.RESTORE_DEVICE}
_FAULT_STATE = {"cover": DeviceState.COVERED, "fail": DeviceState.FAILED, "restore": DeviceState.OK}
_MODES = ", ".join(m.value for m in Mode)


def _positive(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise RequestError(f"{what} must be a number of seconds > 0, got {value!r}")
    return float(value)


class MissionHandle:
    """A mission this client announced: wait for its record, follow it, stop it."""

    def __init__(self, swarm: Swarm, spec: MissionSpec, robots: frozenset[str]) -> None:
        self.spec = spec
        self.id = spec.mission.id
        self.robots = robots  # the robots alive when it was announced (empty: nobody answered yet)
        self.summary: dict[str, Any] | None = None  # the last follow()'s, JSON-ready
        self._swarm = swarm

    def __repr__(self) -> str:
        return f"MissionHandle({self.id!r}, {self.spec.mode.value}, speed {self.spec.speed:g})"

    def follow(self, timeout: float = 600.0, *, silence: float = 30.0,
               on_change: Callable[[str], Any] | None = None) -> dict[str, Any]:
        """Watch this run until it ends (or ``timeout``); the timeline summary ``mission start --wait --json`` prints.

        ``on_change`` gets one line per claim, round or event.  Gives up
        (``"answered": False``) when no proxy said anything about it for ``silence`` seconds.
        """
        _positive(timeout, "timeout")
        _positive(silence, "silence")
        self.summary = self._swarm._ctl.follow(self.id, timeout=timeout, silence_s=silence, on_change=on_change,
                                               started_at=self.spec.started_at)
        return self.summary

    def wait(self, timeout: float = 600.0, *, silence: float = 30.0,
             on_change: Callable[[str], Any] | None = None) -> Record:
        """Block until the run ends; its :class:`~ubswarm_mesh.wire.messages.Record` (outcome complete or stopped).

        Raises :class:`~ubswarm_mesh.errors.MeshTimeoutError` when no proxy
        speaks of it for ``silence`` seconds, or it is not over after ``timeout``.
        """
        t0 = time.monotonic()
        s = self.follow(timeout, silence=silence, on_change=on_change)
        if not s["answered"]:
            raise MeshTimeoutError(
                f"no proxy said anything about mission {self.id} for {silence:g} s; are peers running on "
                f"swarm {self._swarm.name!r} at speed {self.spec.speed:g}? (see Swarm.robots, 'ubswarm status')")
        if s["outcome"] == "running" and not s["complete"]:
            raise MeshTimeoutError(f"mission {self.id} did not end within {timeout:g} s")
        left = max(10.0, timeout - (time.monotonic() - t0))
        return self._swarm.record(self.id, timeout=left, started_at=self.spec.started_at)

    def info(self) -> MissionInfo | None:
        """Where it stands now (a query)."""
        return self._swarm.mission(self.id)

    def stop(self) -> None:
        """Stop this mission on every robot (see :meth:`Swarm.stop`)."""
        self._swarm.stop(self.id)


class Swarm:
    """A client of one swarm; a context manager (``close()`` leaves the mesh).

    ``swarm``, ``connect``, ``listen``, ``config`` (a Zenoh json5 file) and
    ``lease`` are the CLI's ``--swarm``, ``--connect``, ``--listen``,
    ``--config`` and ``--lease``, with the same environment variables and
    defaults.  ``speed`` is the mission-clock speed missions are announced at;
    None adopts the running swarm's.  A robot without a message for
    ``stale_s`` seconds (or whose liveliness token went) is stale.
    """

    def __init__(
        self,
        swarm: str | None = None,
        *,
        connect: Iterable[str] | None = None,
        listen: Iterable[str] | None = None,
        config: str | os.PathLike[str] | None = None,
        lease: float | None = None,
        speed: float | None = None,
        timeout: float = 2.0,
        stale_s: float = DEFAULT_STALE_S,
        environ: Mapping[str, str] | None = None,
        mesh: MeshConfig | None = None,
    ) -> None:
        if isinstance(connect, str) or isinstance(listen, str):
            raise RequestError("connect and listen take a list of endpoints, e.g. ['tcp/127.0.0.1:7447'], not one string")
        self.name = swarm_name(swarm, environ)
        self.keys = Keys(self.name)
        self.timeout = _positive(timeout, "timeout")
        if speed is not None:
            _positive(speed, "speed")
        self.mesh = mesh or resolve_connection(connect=connect, listen=listen, config_file=config, lease_s=lease,
                                               environ=environ)
        self._speed = speed
        self._table = RobotTable(_positive(stale_s, "stale_s"))
        self._clock = ScaledClock(speed or 1.0, epoch=0.0)  # epoch 0: every process at one speed reads one clock
        self._session: MeshSession = open_session(self.mesh)
        self._ctl = MissionControl(self._session, self.keys, self._clock)
        self.drops = self._ctl.drops
        self._decoder = Decoder(self.drops)
        self._live: list[Any] | None = None
        self._live_lock = threading.Lock()
        self._streams: weakref.WeakSet[Events] = weakref.WeakSet()

    # -- life

    def __enter__(self) -> Swarm:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Leave the mesh (every stream of this client ends).  Idempotent."""
        try:
            for stream in list(self._streams):
                stream.close()
        finally:
            self._session.close()

    @property
    def closed(self) -> bool:
        """True once the client left the mesh."""
        return self._session.closed

    def __repr__(self) -> str:
        return f"Swarm({self.name!r}, {self.mesh.describe()}{', closed' if self.closed else ''})"

    @property
    def dropped(self) -> DropSnapshot:
        """Messages this client dropped as malformed, by source and reason."""
        return self.drops.snapshot()

    # -- robots

    @property
    def robots(self) -> dict[str, Robot]:
        """Every robot heard of, by id, as of now (each read is current).

        The first read subscribes to statuses, inventories and liveliness and
        asks every live robot for its status; later reads cost nothing.
        """
        with self._live_lock:
            if self._live is None:
                self._start_live()
        return self._table.view(time.time())

    def _start_live(self) -> None:
        def rx(key: str, payload: bytes) -> None:
            env = self._decoder.decode_or_drop(payload, source=key, now=None)
            if env is not None:
                self._table.apply(env.body, time.time())  # type: ignore[arg-type]

        def presence(present: bool) -> Callable[[str], None]:
            def on(key: str) -> None:
                rid = self.keys.alive_id(key)
                if rid is not None and rid != SUPERVISOR_ID:
                    self._table.presence(rid, present)
            return on

        s, k = self._session, self.keys
        self._live = [s.subscribe(k.robots("status"), rx), s.subscribe(k.robots("devices"), rx),
                      s.watch_liveliness(k.alive_all, presence(True), presence(False), history=True)]
        for st in self._ctl.statuses(timeout=self.timeout).values():
            self._table.apply(st, time.time())
        for rid in self.alive():  # the watcher's history may land after the first read: ask once
            self._table.presence(rid, True)

    def alive(self) -> set[str]:
        """Robot ids whose liveliness token is present now (a query)."""
        return self._ctl.robots(timeout=min(self.timeout, 1.0))

    def wait_for_robots(self, n: int = 1, timeout: float = 10.0) -> set[str]:
        """Block until at least ``n`` robots are alive (or ``timeout``); the live ones."""
        deadline = time.monotonic() + _positive(timeout, "timeout")
        while True:
            live = self._ctl.robots(timeout=0.5)
            if len(live) >= n or time.monotonic() >= deadline:
                return live
            time.sleep(0.1)

    # -- missions

    @property
    def missions(self) -> list[MissionInfo]:
        """Running missions (their specs and claims) and finished ones (their records), by id (a query)."""
        t = self.timeout
        return missions_from(self._ctl.specs(t), self._ctl.claims("*", t), self._ctl.records(None, t))

    def mission(self, mid: str) -> MissionInfo | None:
        """One mission, running or finished, or None if no robot knows it (a query)."""
        mid = check_name(mid, "mission id")
        t = self.timeout
        found = missions_from(self._ctl.specs(t), self._ctl.claims(mid, t), self._ctl.records(mid, t), mid)
        return found[0] if found else None

    def record(self, mid: str, timeout: float | None = None, *, started_at: float | None = None) -> Record:
        """The record of a finished mission, waiting up to ``timeout`` for a robot to keep one.

        With ``started_at``, only the record of that run (a mission id can be run again).
        """
        mid = check_name(mid, "mission id")
        deadline = time.monotonic() + _positive(timeout if timeout is not None else self.timeout, "timeout")
        while True:
            rec = self._ctl.records(mid, timeout=self.timeout).get(mid)
            if rec is not None and (started_at is None or abs(rec.started_at - started_at) < 1e-6):
                return rec
            if time.monotonic() >= deadline:
                what = "this run of " if started_at is not None and rec is not None else ""
                raise MeshTimeoutError(f"no robot keeps a record of {what}mission {mid} (is it still running? "
                                       "see Swarm.missions or 'ubswarm mission status')")
            time.sleep(0.1)

    def start(
        self,
        mission: Mission | str | os.PathLike[str],
        mode: Mode | str = Mode.DECENTRALIZED,
        *,
        wait: bool = False,
        timeout: float = 600.0,
        silence: float = 30.0,
        on_change: Callable[[str], Any] | None = None,
        peers_timeout: float = 10.0,
    ) -> MissionHandle | Record:
        """Announce a mission (a file path or a loaded :class:`~ubswarm_mesh.kb.model.Mission`).

        Waits up to ``peers_timeout`` for a robot to be alive (and announces
        anyway if none is: the handle's ``robots`` is then empty), checks that
        the swarm runs at this client's speed, and refuses a mission id that
        is running.  Returns the :class:`MissionHandle`; with ``wait=True``,
        the run's :class:`~ubswarm_mesh.wire.messages.Record` once it ended
        (see :meth:`MissionHandle.wait`).
        """
        m = self._load(mission)
        md = self._mode(mode)
        _positive(timeout, "timeout")
        _positive(silence, "silence")
        robots = frozenset(self.wait_for_robots(1, peers_timeout))
        if robots:
            self._agree_speed()
        spec = self._ctl.specs(self.timeout).get(m.id)
        if spec is not None and not spec.stopped:
            raise RequestError(f"mission {m.id} is running; stop it first ('ubswarm mission stop {m.id}') "
                               "or give the new one another id")
        handle = MissionHandle(self, self._ctl.start(m, md), robots)
        log.info("mission %s announced (%s, speed %g) to %d robot(s)", m.id, md.value, handle.spec.speed, len(robots))
        if wait:
            return handle.wait(timeout, silence=silence, on_change=on_change)
        return handle

    @staticmethod
    def _load(mission: Mission | str | os.PathLike[str]) -> Mission:
        if isinstance(mission, Mission):
            return mission
        if isinstance(mission, str | os.PathLike):
            from ..kb import load_mission

            return load_mission(Path(mission))
        raise RequestError(f"start() takes a mission file path or a Mission, got {type(mission).__name__}")

    @staticmethod
    def _mode(mode: Mode | str) -> Mode:
        try:
            return Mode(mode)
        except ValueError:
            raise RequestError(f"unknown mission mode {mode!r}; use one of {_MODES}") from None

    def _agree_speed(self) -> None:
        speeds = self._ctl.swarm_speeds(self.timeout)
        if self._speed is None:
            found = sorted(set(speeds.values()))
            if len(found) > 1:
                raise RequestError(f"the swarm's robots run at different speeds ({', '.join(f'{x:g}' for x in found)}); "
                                   "restart them at one speed")
            if found:
                self._clock.speed = found[0]
            return
        other = {rid: sp for rid, sp in speeds.items() if abs(sp - self._speed) > 1e-9}
        if other:
            found = sorted(set(other.values()))
            raise RequestError(
                f"the swarm runs at speed {', '.join(f'{x:g}' for x in found)} ({', '.join(sorted(other))}) "
                f"but this mission would start at speed {self._speed:g}; pass --speed {found[0]:g} "
                "(Swarm(speed=...), or leave it unset to adopt the swarm's)")

    def stop(self, mid: str) -> None:
        """Stop a running mission on every robot (RequestError if none knows it)."""
        mid = check_name(mid, "mission id")
        if not self._ctl.stop(mid, timeout=max(self.timeout, 3.0)):
            raise RequestError(f"no proxy knows mission {mid!r}; see 'ubswarm mission status'")

    def forget(self, mid: str) -> int:
        """Delete a finished mission's record on every live robot; how many were asked."""
        mid = check_name(mid, "mission id")
        if mid in self._ctl.specs(self.timeout):
            raise RequestError(f"mission {mid} is still running; stop it first ('ubswarm mission stop {mid}')")
        if mid not in self._ctl.records(mid, self.timeout):
            raise RequestError(f"no robot keeps a record of mission {mid!r}; see 'ubswarm mission status'")
        return self._ctl.forget(mid)

    def restore(self, robot: str) -> int:
        """Take a suspect robot (one that overran a sub-task) back into auctions on every live
        robot; how many were asked."""
        return self._ctl.restore(check_name(robot, "robot id"), self.timeout)

    # -- commands

    def inventory(self, robot: str) -> Devices:
        """A robot's devices now: name, pin, class, model, state, current (a query, answered with a fresh scan).

        On a serial robot the scan re-probes the board's pins.
        """
        rid = check_name(robot, "robot id")
        for key, payload in self._session.get(self.keys.devices(rid), timeout=self.timeout, expected=1):
            env = self._decoder.decode_or_drop(payload, source=key, now=None)
            if env is not None and isinstance(env.body, Devices) and env.body.robot == rid:
                self._table.apply(env.body, time.time())
                return env.body
        raise RequestError(f"robot {rid} did not answer on swarm {self.name!r} within {self.timeout:g} s; "
                           "see Swarm.robots or 'ubswarm status'")

    def fault(self, robot: str, device: str, fault: str = "cover", *, timeout: float = 5.0) -> DeviceState:
        """Inject a device fault on a live robot: ``cover`` (a camera), ``fail``, or ``restore`` it.

        Returns the device's state once the robot's inventory shows it out
        of order (covered, or failed once a sub-task tried it) or ok again
        (MeshTimeoutError after ``timeout``: the serial HAL, for one,
        refuses fault commands).  A robot whose running sub-task reads
        the device then reports the failure, and the sub-task is re-auctioned.
        """
        rid = check_name(robot, "robot id")
        dev = check_name(device, "device name")
        action = FAULTS.get(fault)
        if action is None:
            raise RequestError(f"unknown fault {fault!r}; use one of {', '.join(FAULTS)}")
        if rid not in self.alive():
            raise RequestError(f"robot {rid} is not alive on swarm {self.name!r}; see Swarm.robots or 'ubswarm status'")
        names = [d.name for d in self.inventory(rid).devices]
        if dev not in names:
            raise RequestError(f"robot {rid} has no device {dev!r}; its devices: {', '.join(names) or 'none'}")
        want = _FAULT_STATE[fault]
        self._ctl.command(Command(rid, action, args=(("device", dev),)))
        deadline = time.monotonic() + _positive(timeout, "timeout")
        while True:
            state = next(d.state for d in self.inventory(rid).devices if d.name == dev)
            if (state is DeviceState.OK) == (want is DeviceState.OK):  # a covered device it read is failed to it
                return state
            if time.monotonic() >= deadline:
                raise MeshTimeoutError(f"robot {rid} still reports {dev} {state.value} {timeout:g} s after the "
                                       f"{fault} command; its HAL may not take fault commands (the serial HAL refuses them)")
            time.sleep(0.05)

    # -- events

    def events(
        self,
        keyexpr: str = "**",
        *,
        callback: Callable[[Message | Undecodable], Any] | None = None,
        undecodable: bool = False,
        duration: float | None = None,
        maxsize: int = 10_000,
    ) -> Events:
        """Subscribe to ``keyexpr``: a key expression under ``ubswarm/<swarm>/`` (``robot/*/status``)
        or a whole one (``ubswarm/other/**``).

        Iterate the result (``for msg in ...``, or ``async for``), or pass
        ``callback``.  Each item is a :class:`~ubswarm_mesh.client.events.Message`
        whose ``body`` is a wire record (Status, Claim, Event, ...); with
        ``undecodable=True`` a malformed sample comes as an
        :class:`~ubswarm_mesh.client.events.Undecodable` instead of being
        dropped silently.  Iteration ends after ``duration`` seconds, or when
        closed.
        """
        sel = self.selector(keyexpr)
        stream = Events(lambda rx: self._session.subscribe(sel, rx), sel, self.drops, callback=callback,
                        undecodable=undecodable, duration=duration, maxsize=maxsize)
        self._streams.add(stream)
        return stream

    def selector(self, keyexpr: str) -> str:
        """The full key expression ``events`` subscribes to for ``keyexpr``."""
        try:
            return self.keys.expand(keyexpr)
        except InvalidNameError as exc:
            raise RequestError(str(exc)) from None
