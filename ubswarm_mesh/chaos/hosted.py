"""The production host in the deterministic simulation: every robot a driven
:class:`~ubswarm_mesh.mesh.proxy.RobotProxy` on a simulated Zenoh session.

:class:`.sim.World` models the network (delays, loss, links, liveliness, faults)
and drives the coordinators through a small host of its own, fast enough for
10,000 schedules.  :class:`HostedWorld` keeps that network and those faults and
swaps only Zenoh and the clock: each robot is the proxy a robot process runs
(driven: no threads of its own), over a :class:`SimSession` whose publications,
subscriptions, queryables, gets and liveliness tokens ride the world's event
queue, on the world's clock, with a :class:`~ubswarm_mesh.hal.kinematic.KinematicHal`
body.  So encoding, decoding, key checks, stream freshness, the outbox, the
queryables' answers and the gets' parsing run under the same seeds and faults
as the coordinators, and :mod:`.checker` judges them the same way.

What differs from a real mesh, on purpose: a robot's work is the :func:`work`
behaviour (its sub-task's duration of unpaused steps, reading the devices it
requires, so a failed one fails it); a sensor fault is the board reporting a
scan with the device failed; transport events are not modelled (as in
:class:`.sim.World`, a cut-off robot learns it from the tokens that go).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import zenoh

from ..errors import DeviceFailed, UbswarmError
from ..hal.base import DeviceInfo, HalListener, Subscription
from ..hal.kinematic import KinematicHal
from ..kb.model import Robot
from ..keys import Keys
from ..mesh import effects as fx
from ..mesh.behaviours import BehaviourContext, Step, StepFn
from ..mesh.outbox import Outbox
from ..mesh.proxy import ProxyOptions, RobotProxy
from ..wire import codec
from ..wire.messages import MissionSpec, RobotState
from .sim import STATUS_S, TICK_S, Schedule, World

__all__ = ["HostedWorld", "SimSession", "SimClock", "WORK", "work"]

WORK = "ubswarm_mesh.chaos.hosted:work"  # the behaviour every hosted sub-task runs (by module path: nothing registered)


class SimClock:
    """The world's time, as the proxy's clock (and its rate limits' wall time)."""

    speed = 1.0

    def __init__(self, world: World) -> None:
        self._w = world

    def now(self) -> float:
        return self._w.t

    monotonic = now

    def to_wall(self, seconds: float) -> float:
        return seconds

    def sleep(self, seconds: float) -> None:
        raise UbswarmError("a simulated clock moves with its world's events; nothing sleeps on it")


@dataclass(slots=True)
class _Decl:
    items: list[Any]
    item: Any

    def close(self) -> None:
        if self.item in self.items:
            self.items.remove(self.item)


_INTERSECTS: dict[tuple[str, str], bool] = {}


def intersects(a: str, b: str) -> bool:
    """Zenoh's own key-expression intersection (cached: the sim asks about the same few keys)."""
    hit = _INTERSECTS.get((a, b))
    if hit is None:
        hit = _INTERSECTS[(a, b)] = zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))
    return hit


class SimSession:
    """What a proxy uses of :class:`~ubswarm_mesh.mesh.session.MeshSession`, on a :class:`HostedWorld`."""

    config = None  # plain mode

    def __init__(self, world: HostedWorld, rid: str) -> None:
        self.world = world
        self.rid = rid
        self.subs: list[tuple[str, Callable[[str, bytes], Any]]] = []
        self.queryables: list[tuple[str, Callable[[str, bytes | None], Any]]] = []
        self.watchers: list[tuple[str, Callable[[str], Any], Callable[[str], Any]]] = []
        self._routes: dict[str, tuple[Callable[[str, bytes], Any], ...]] = {}

    def publish(self, key: str, payload: bytes, qos: Any = None) -> None:
        self.world.route(self.rid, key, payload)

    def subscribe(self, keyexpr: str, callback: Callable[[str, bytes], Any]) -> _Decl:
        self._routes.clear()
        self.subs.append((keyexpr, callback))
        return _Decl(self.subs, self.subs[-1])

    def routes(self, key: str) -> tuple[Callable[[str, bytes], Any], ...]:
        """The callbacks a publication on ``key`` reaches here."""
        if len(self._routes) > 4096:
            self._routes.clear()
        out = self._routes.get(key)
        if out is None:
            out = self._routes[key] = tuple(cb for ke, cb in self.subs if intersects(ke, key))
        return out

    def queryable(self, keyexpr: str, handler: Callable[[str, bytes | None], Any], *, complete: bool = False) -> _Decl:
        self.queryables.append((keyexpr, handler))
        return _Decl(self.queryables, self.queryables[-1])

    def get_later(self, selector: str, payload: bytes | None, timeout: float, expected: set[str] | None,
                  then: Callable[[list[tuple[str, bytes]]], None]) -> None:
        self.world.get(self.rid, selector, payload, timeout, expected, then)

    def get(self, *args: Any, **kw: Any) -> list[tuple[str, bytes]]:
        raise UbswarmError("a simulated session answers gets in its world's time (get_later)")

    def declare_token(self, key: str) -> _Decl:
        return _Decl([], None)

    def watch_liveliness(self, keyexpr: str, on_join: Callable[[str], Any], on_leave: Callable[[str], Any],
                         history: bool = True) -> _Decl:
        self.watchers.append((keyexpr, on_join, on_leave))
        if history:
            node = self.world.nodes.get(self.rid)
            for other in sorted(node.sees if node is not None else ()):
                key = self.world.keys.alive(other)
                if intersects(keyexpr, key):
                    on_join(key)
        return _Decl(self.watchers, self.watchers[-1])

    def watch_transports(self, on_change: Callable[[Any], Any], history: bool = True) -> _Decl:
        return _Decl([], None)

    def alive(self, keyexpr: str, timeout: float = 5.0) -> set[str]:
        return set()

    def link_addresses(self) -> list[str]:
        return []


class SimHal(KinematicHal):
    """A kinematic body whose failed device is reported at once, as a board's scan reports it."""

    def __init__(self, robot: Robot, clock: SimClock) -> None:
        super().__init__(robot, clock)
        self._listeners: list[HalListener] = []

    def subscribe(self, listener: HalListener) -> Subscription:
        self._listeners.append(listener)
        return Subscription(lambda: self._listeners.remove(listener))

    def fail(self, device: str) -> None:
        super().fail(device)
        scan: tuple[DeviceInfo, ...] = self.scan()
        for listener in list(self._listeners):
            listener("scan", scan)


def work(ctx: BehaviourContext) -> StepFn:
    """The sub-task's duration of unpaused steps (a gap longer than a tick, a pause, counts one tick),
    reading the devices it requires each step: a failed one fails the job."""
    need = sorted(d.name for d in ctx.robot.devices if d.kind in ctx.subtask.requires)
    total = ctx.subtask.duration_s
    state = {"left": total, "last": None}

    def step(now: float) -> Step:
        for dev in need:
            try:
                ctx.hal.read(dev)
            except DeviceFailed:
                return Step(0.0, RobotState.WORKING, failed=dev)
        last = state["last"]
        if last is not None:
            state["left"] -= min(now - last, TICK_S)
        state["last"] = now
        if state["left"] <= 1e-9:
            return Step(1.0, RobotState.WORKING, done=True)
        return Step(1.0 - state["left"] / total, RobotState.WORKING)

    return step


class _HostedProxy(RobotProxy):
    """The production proxy; the world only watches what it journals (its finishes), for the checker."""

    world: HostedWorld

    def _journal(self, e: fx.Journal) -> None:
        super()._journal(e)
        if e.action == "done":
            self.world.log(f"{self.rid} declares {e.subtask} done at epoch {e.epoch}")
            self.world.done_commits.setdefault((e.mission, e.subtask), set()).add(e.epoch)

    def _start_job(self, e: fx.StartJob) -> None:
        super()._start_job(e)
        self.world.log(f"{self.rid} starts {e.subtask} (epoch {e.epoch}, {','.join(e.holders)})")


@dataclass(slots=True)
class _Host:
    """One robot of a :class:`HostedWorld`: its session and proxy, and what the world models of it."""

    robot: Robot
    session: SimSession
    proxy: RobotProxy
    alive: bool = True
    frozen: bool = False
    frozen_at: float = 0.0
    sees: set[str] = field(default_factory=set)

    @property
    def coord(self) -> Any:
        return self.proxy.coord

    @property
    def jobs(self) -> dict[tuple[str, str], Any]:
        return self.proxy._jobs


class HostedWorld(World):
    """:class:`.sim.World`'s network and faults, each robot the production proxy on a :class:`SimSession`."""

    def __init__(self, sched: Schedule, **kw: Any) -> None:
        self.keys = Keys("chaos")
        self.clock = SimClock(self)
        self._boots = 0
        # every sub-task runs the work behaviour (the mission the tool publishes says so)
        mission = replace(sched.mission, subtasks=tuple(replace(st, behaviour=WORK) for st in sched.mission.subtasks))
        super().__init__(replace(sched, mission=mission), **kw)
        self.tool = Outbox(SimSession(self, "tool"), self.keys, "tool", self.clock, boot=0x7001)

    def _fresh(self, r: Robot) -> Any:
        self._boots += 1
        opts = ProxyOptions(swarm="chaos", status_hz=1.0 / STATUS_S, driven=True, min_wait_s=0.0, params=self.params,
                            seed=self.s.seed)
        proxy = _HostedProxy(r, SimSession(self, r.id), SimHal(r, self.clock), self.clock, opts, fleet=sorted(self.fleet))
        proxy.world = self
        proxy.outbox.boot = self._boots  # deterministic stream ids (a restart is a new one)
        return _Host(r, proxy.session, proxy)

    # -- the simulated Zenoh
    def route(self, writer: str, key: str, payload: bytes) -> None:
        """A publication from ``writer``: to every robot it reaches (itself at once, as Zenoh delivers locally)."""
        if writer in self.nodes:
            src = self.nodes[writer]
            if not src.alive or src.frozen:
                return
        for other, node in self.nodes.items():
            if other == writer:
                if node.session.routes(key):
                    self._at(self.t, "hmsg", (other, key, payload))
            elif ((writer == "tool" or self.reachable(writer, other)) and node.session.routes(key)
                  and self.rng.random() >= self.s.net.loss):
                self.messages += 1
                self._at(self.t + self.delay(), "hmsg", (other, key, payload))

    def get(self, asker: str, selector: str, payload: bytes | None, timeout: float, expected: set[str] | None,
            then: Callable[[list[tuple[str, bytes]]], None]) -> None:
        box: dict[str, Any] = {"asker": asker, "sel": selector, "payload": payload, "replies": {}, "open": True,
                               "want": set(expected) if expected is not None else None, "then": then, "pending": set(),
                               "proxy": self.nodes[asker].proxy}
        for o, node in self.nodes.items():
            if (o == asker or self.reachable(asker, o)) and any(intersects(ke, selector) for ke, _ in node.session.queryables):
                box["pending"].add(o)
                self._at(self.t if o == asker else self.t + self.delay(), "hreq", (o, box))
        self._at(self.t + timeout, "hgetdone", box)
        if not box["pending"]:
            self._at(self.t, "hgetdone", box)

    def _request(self, o: str, box: dict[str, Any]) -> None:
        node = self.nodes[o]
        if not box["open"] or not node.alive or node.frozen or not self.linked(o, box["asker"]):
            return  # never answers: the get waits for what it expects, or its timeout
        replies: list[tuple[str, bytes]] = []
        for ke, handler in list(node.session.queryables):
            if intersects(ke, box["sel"]):
                replies.extend(handler(box["sel"], box["payload"]) or ())
        node.proxy.pump()  # an answer may have queued something (a finish it accepted)
        d = 0.0 if o == box["asker"] else self.delay()
        for key, data in replies:
            if o == box["asker"] or self.rng.random() >= self.s.net.loss:
                self._at(self.t + d, "hrep", (box, key, data))
        self._at(self.t + d, "hfin", (box, o))

    def _finish(self, box: dict[str, Any]) -> None:
        if not box["open"]:
            return
        node = self.nodes[box["asker"]]
        if node.proxy is not box["proxy"]:
            return  # its asker was killed meanwhile (and maybe restarted)
        if not self._answerable(box, node, "hgetdone"):
            return
        box["then"](list(box["replies"].items()))
        node.proxy.pump()

    # -- the host's side of World's events
    def _leave(self, a: str, b: str, heard_before: float) -> None:
        self._liveliness(a, b, joined=False)

    def _liveliness(self, a: str, b: str, *, joined: bool) -> None:
        node = self.nodes[a]
        key = self.keys.alive(b)
        for ke, on_join, on_leave in list(node.session.watchers):
            if intersects(ke, key):
                (on_join if joined else on_leave)(key)
        node.proxy.pump()

    def _event(self, kind: str, item: Any) -> None:
        if kind == "hmsg":
            rid, key, payload = item
            node = self.nodes[rid]
            if node.alive and not node.frozen:
                for cb in node.session.routes(key):
                    cb(key, payload)
                node.proxy.pump()
        elif kind == "hreq":
            self._request(*item)
        elif kind == "hrep":
            box, key, data = item
            if box["open"]:
                box["replies"][key] = data
                if box["want"] is not None and box["want"] <= set(box["replies"]):
                    self._finish(box)
        elif kind == "hfin":
            box, o = item
            box["pending"].discard(o)
            if not box["pending"] and box["want"] is None:
                self._finish(box)
        elif kind == "hgetdone":
            self._finish(item)
        else:
            super()._event(kind, item)

    def _effects(self, rid: str, effects: list[Any]) -> None:
        raise AssertionError("a hosted robot's proxy carries out its own effects")

    def _fault(self, f: Any) -> None:
        x = f.robots[0] if f.robots else ""
        if f.kind == "sensor":
            self.faults_injected += 1
            self.log(f"FAULT {f.describe()}")
            node = self.nodes[x]
            if node.alive and any(d.name == f.device for d in node.robot.devices):
                node.proxy.hal.fail(f.device)  # the board reports it (queued while frozen)
                if not node.frozen:
                    node.proxy.pump()
            return
        if f.kind == "kill" and self.nodes[x].alive:
            self.nodes[x].proxy.kill()  # its sockets close: nothing more from it
        super()._fault(f)

    def _begin(self) -> None:
        for rid, node in sorted(self.nodes.items()):
            node.sees = set(self.nodes) - {rid}
        for _, node in sorted(self.nodes.items()):
            node.proxy.start()  # its liveliness watch's history: everyone
        payload = codec.encode(self.tool.envelope(MissionSpec(self.s.mission, started_at=0.0)))
        for rid in sorted(self.nodes):  # one publication, reaching each robot within 10 ms
            self._at(self.rng.uniform(0, 0.01), "hmsg", (rid, self.keys.spec(self.s.mission.id), payload))

    def _join(self, a: str, b: str) -> None:
        self._liveliness(a, b, joined=True)

    def _restart(self, x: str) -> None:
        self.nodes[x] = self._fresh(self.nodes[x].robot)
        self.nodes[x].proxy.start()

    def run(self, until_complete: bool = True) -> None:
        try:
            super().run(until_complete)
        finally:
            for node in self.nodes.values():
                if node.alive:
                    node.proxy.kill()  # its declarations go (the status table shared per session too)

    def _tick(self, dt: float) -> None:
        for node in self.nodes.values():
            if node.alive and not node.frozen:
                node.proxy.step()

