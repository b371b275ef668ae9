"""The Foxglove channels live: a Foxglove WebSocket server (foxglove-sdk) fed from the mesh.

:class:`FoxgloveServer` is the SDK's server on its own context, bound to
loopback unless told otherwise; it advertises one channel per topic of
:data:`~.translate.TOPICS` as the first message for it arrives.  :class:`MeshFeed`
subscribes a session to a swarm's messages and liveliness tokens, stamps and
queues them (Zenoh's threads only enqueue) and translates them on its own
thread; every :data:`REFRESH_S` it logs every known robot (and the arena, when
known) again, so a viewer that connects late sees the whole swarm at once.
:class:`SimFoxglove` serves a simulation this process drives (``demo
--foxglove``): one more peer of its mesh, plus the arena and the simulator's
true poses on their ``/sim/truth/*`` channels, paced so a person can watch.

The SDK's server has no authentication hook (no token or Host check on a new
connection): anyone who reaches the port sees the swarm.  It is only ever bound
to 127.0.0.1 unless the operator asks for another address.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from ..clock import Pacer
from .translate import TOPICS, Out, Translator, schema_of

__all__ = ["DEFAULT_PORT", "REFRESH_S", "FoxgloveServer", "MeshFeed", "SimFoxglove"]

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765  # Foxglove's own default for a WebSocket connection
REFRESH_S = 1.0  # how often every known robot (and the arena) is logged again for late viewers
_STOP = object()


class FoxgloveServer:
    """The SDK's WebSocket server with one channel per Foxglove topic (see the module docstring)."""

    def __init__(self, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT, name: str = "ubswarm") -> None:
        import foxglove

        self._fg = foxglove
        self.context = foxglove.Context()
        self.host = host
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self.port = self.server.port
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.sent = 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def advertise(self, topics: list[str]) -> None:
        """Advertise these channels now (a viewer can subscribe before their first message)."""
        with self._lock:
            for t in topics:
                self._channel(t)

    def put(self, outs: list[Out]) -> None:
        """Log each message on its topic's channel (advertised on first use if not before)."""
        with self._lock:
            for o in outs:
                self._channel(o.topic).log(o.data, log_time=o.t_ns)
                self.sent += 1

    def _channel(self, topic: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            name, enc, data = schema_of(topic)
            ch = self._channels[topic] = self._fg.Channel(
                topic, schema=self._fg.Schema(name=name, encoding=enc, data=data),
                message_encoding=TOPICS[topic].encoding, context=self.context,
                metadata={"ubswarm": "foxglove", "source": TOPICS[topic].source})
        return ch

    def close(self) -> None:
        with self._lock:
            for ch in self._channels.values():
                ch.close()
            self._channels.clear()
        self.server.stop()


class MeshFeed:
    """Translate what ``session`` hears on ``keyexpr`` (and its liveliness tokens) into ``server``."""

    def __init__(self, session: Any, server: FoxgloveServer, keyexpr: str, *,
                 now_ns: Callable[[], int] | None = None, layout: Any = None, max_queue: int = 100_000) -> None:
        from ..recording.recorder import wall_ns

        self.session, self.server, self.keyexpr = session, server, keyexpr
        self.now_ns = now_ns or wall_ns()
        self.layout = layout
        self.max_queue = max_queue
        self.translator = Translator()
        self.dropped = 0  # items refused because the translator fell max_queue behind
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._decls: list[Any] = []
        self._thread: threading.Thread | None = None

    def start(self, *, simulator: bool = False) -> MeshFeed:
        """Advertise the channels this feed fills (the simulator's too when ``simulator``), then subscribe."""
        self.server.advertise([t for t, v in TOPICS.items() if v.source == "mesh"
                               or (v.source == "layout" and self.layout is not None)
                               or (v.source == "simulator" and simulator)])
        self._thread = threading.Thread(target=self._drain, name="ubswarm-foxglove", daemon=True)
        self._thread.start()
        put, size, now, cap = self._q.put, self._q.qsize, self.now_ns, self.max_queue

        def on_sample(k: str, p: bytes) -> None:
            if size() < cap:
                put((now(), k, p))
            else:
                self.dropped += 1

        self._decls.append(self.session.subscribe(self.keyexpr, on_sample))
        self._decls.append(self.session.watch_liveliness(
            self.keyexpr, lambda k: put((now(), k, True)), lambda k: put((now(), k, False)), history=True))
        return self

    def truth(self, robots: dict[str, tuple[float, float, float]], dummies: list[tuple[float, float, float]]) -> None:
        """The simulator's true poses (a simulation this process drives), translated on the feed's thread."""
        self._q.put((self.now_ns(), "", (robots, dummies)))

    def _drain(self) -> None:
        tr, get = self.translator, self._q.get
        next_refresh = 0.0
        while True:
            try:
                item = get(timeout=REFRESH_S / 4)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            try:
                if item is not None:
                    t, key, x = item
                    if x.__class__ is bytes:
                        self.server.put(tr.sample(key, x, t))
                    elif x.__class__ is bool:
                        self.server.put(tr.token(key, x, t))
                    else:
                        self.server.put(tr.truth(t, *x))
                if time.monotonic() >= next_refresh:
                    next_refresh = time.monotonic() + REFRESH_S
                    t = self.now_ns()
                    self.server.put(tr.refresh(t) + (tr.arena(self.layout, t) if self.layout is not None else []))
            except Exception:  # noqa: BLE001 - one bad item must not end the feed
                log.exception("foxglove: translating %s failed; going on", item[1] if item else "a refresh")

    def close(self) -> None:
        for d in self._decls:
            try:
                d.close()
            except Exception as exc:  # noqa: BLE001 - a closed session undeclares everything itself
                log.debug("foxglove: undeclaring %s: %s", d, exc)
        self._decls.clear()
        if self._thread is not None:
            self._q.put(_STOP)
            self._thread.join(timeout=10)
            self._thread = None


class SimFoxglove:
    """``demo --foxglove``: a Foxglove server on a running simulation (:meth:`attach`, ``until`` each tick).

    Joins the run's loopback mesh as a peer the lockstep barrier does not count,
    adds the arena and, every :data:`TRUTH_EVERY_S` mission seconds, the
    simulator's true poses; :meth:`until` paces the run to ``pace`` times real
    time (0: no pacing, e.g. when the dashboard already paces it)."""

    TRUTH_EVERY_S = 0.5

    def __init__(self, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT, pace: float = 10.0) -> None:
        if not pace >= 0:
            raise ValueError(f"pace must be >= 0 (0: as fast as it can), got {pace!r}")
        self.host, self.port, self.pace = host, port, float(pace)
        self.server: FoxgloveServer | None = None
        self.feed: MeshFeed | None = None
        self.session: Any = None
        self._next_truth = 0.0
        self._pacer = Pacer(self.pace)

    @property
    def url(self) -> str:
        assert self.server is not None
        return self.server.url

    def attach(self, run: Any) -> SimFoxglove:
        from ..errors import MeshError
        from ..mesh.session import MeshConfig, open_session

        endpoints = tuple(dict.fromkeys(ep for s in run.sessions.values() for ep in s.config.listen))
        if not endpoints:
            raise MeshError("the simulation's peers listen on no endpoint; cannot join its mesh")
        self.server = FoxgloveServer(host=self.host, port=self.port, name=f"ubswarm {run.keys.swarm}")
        self.session = open_session(MeshConfig(mode="peer", connect=endpoints, multicast_scouting=False,
                                               scouting_delay_s=0.0))
        self.feed = MeshFeed(self.session, self.server, run.keys.all, layout=run.world.layout).start(simulator=True)
        return self

    def until(self, run: Any) -> bool:
        """Called by the driver every tick: the true poses now and then, pacing; True once the mission is done."""
        if self.feed is not None and run.now >= self._next_truth - 1e-9:
            self._next_truth = run.now + self.TRUTH_EVERY_S
            w = run.world
            robots = {rid: (p.x, p.y, p.theta) for rid in run.hals if run.alive(rid) for p in (w.truth_pose(rid),)}
            dummies = [(p.x, p.y, p.theta) for i in range(len(w.dummies)) for p in (w.truth_dummy_pose(i),)]
            self.feed.truth(robots, dummies)
        self._pacer.wait(run.now)
        return bool(run.complete)

    def linger(self, seconds: float | None) -> None:
        """Keep serving after the run: ``seconds``, or until Ctrl-C when None."""
        deadline = None if seconds is None else time.monotonic() + seconds
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2 if deadline is None else min(0.2, max(0.0, deadline - time.monotonic())))

    def close(self) -> None:
        if self.feed is not None:
            self.feed.close()
            self.feed = None
        if self.server is not None:
            self.server.close()
            self.server = None
        if self.session is not None:
            try:
                self.session.close()
            except Exception as exc:  # noqa: BLE001 - closing down
                log.debug("closing the foxglove session: %s", exc)
            self.session = None

    def __enter__(self) -> SimFoxglove:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
