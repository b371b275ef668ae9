"""The lockstep delivery barrier (docs/design.md "Time"): a tick ends when everything sent in it has arrived.

Every participant of a simulated run talks to the mesh through a
:class:`CountingSession`, a thin layer over its real
:class:`~ubswarm_mesh.mesh.session.MeshSession`.  The layer

* counts, at publish time, the deliveries to expect: one per subscription of
  the run whose key expression intersects the key (``zenoh.KeyExpr.intersects``);
  for liveliness, one per watcher matching a token that appears, or that
  vanishes when a session is killed, or that is already there when a watcher
  asks for history;
* counts the deliveries in the subscription callbacks, and **holds** them:
  nothing reaches a participant during the tick it was sent in;
* at :meth:`DeliveryBarrier.wait` blocks (event-based, with a generous
  timeout and a warning if it is exceeded) until delivered == expected;
* at :meth:`DeliveryBarrier.flush` (the start of the next tick) hands the held
  deliveries to their callbacks in a canonical order: by the global
  publication sequence (publishes all happen on the driver thread, in a fixed
  participant order), then by subscription.  So how long a Zenoh message took
  in wall time never changes what a participant sees, nor in which order.

Publications from one session of the run to another take a shorter way
when the barrier is given ``inbound`` key expressions: a subscription whose
key expression intersects none of them (everything but what an outside tool
sends a run: specs and commands) is not declared on Zenoh at all; a
publication is held for it at once, in the same canonical place the Zenoh
delivery would have been held in (the same bytes, the same order), so the
timeline is the same either way and only Zenoh's per-message cost on
loopback is saved.  Every publication still goes out on Zenoh, where it
reaches the subscriptions that intersect ``inbound`` and any outside tool
(a dashboard, Foxglove); with nobody there to hear it, that costs Zenoh a
lookup.  Liveliness, queries and the TLS runs (whose access rules Zenoh
enforces) stay on Zenoh.

Queries (``get``) pass straight through: a call for bids is answered from the
other participants' current state, which the fixed stepping order makes
deterministic.  Only sessions of the run are counted; an outside tool
subscribing to the same keys simply is not waited for.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

from ubswarm_mesh.mesh.session import Declaration, MeshSession, QosLike

__all__ = ["BarrierStats", "DeliveryBarrier", "CountingSession"]

log = logging.getLogger(__name__)


def _intersects(a: str, b: str) -> bool:
    import zenoh  # lazy: only the session layer imports zenoh at module level elsewhere

    return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))


@dataclass(slots=True)
class BarrierStats:
    """What the barrier cost: waits, wall time spent waiting, timeouts, messages."""

    waits: int = 0
    wait_s: float = 0.0
    max_wait_s: float = 0.0
    timeouts: int = 0
    published: int = 0
    expected: int = 0
    delivered: int = 0

    def as_dict(self) -> dict[str, float | int]:
        return {
            "waits": self.waits,
            "wait_s": round(self.wait_s, 4),
            "max_wait_ms": round(self.max_wait_s * 1000.0, 3),
            "timeouts": self.timeouts,
            "published": self.published,
            "expected": self.expected,
            "delivered": self.delivered,
        }


@dataclass(slots=True)
class _Sub:
    id: int
    session: str
    keyexpr: str
    callback: Callable[..., Any]
    liveliness: bool = False
    outstanding: int = 0
    local: bool = False  # held straight from the publisher's call, never declared on Zenoh


@dataclass(slots=True)
class _Token:
    id: int
    session: str
    key: str


@dataclass(slots=True)
class _Held:
    order: tuple[int, int, int]
    callback: Callable[..., Any]
    args: tuple[Any, ...] = field(default=())


class DeliveryBarrier:
    """Shared by every :class:`CountingSession` of one run (see the module docstring)."""

    def __init__(self, timeout_s: float = 10.0, inbound: Collection[str] | None = None) -> None:
        """``inbound``: the key expressions outside tools publish on; None keeps every delivery on
        Zenoh (see the module docstring)."""
        if not timeout_s > 0:
            raise ValueError(f"barrier timeout must be > 0 s, got {timeout_s!r}")
        self.timeout_s = float(timeout_s)
        self.inbound: tuple[str, ...] | None = None if inbound is None else tuple(inbound)
        self.stats = BarrierStats()
        self._cond = threading.Condition()
        self._subs: dict[int, _Sub] = {}
        self._tokens: dict[int, _Token] = {}
        self._ids = itertools.count(1)
        self._pubseq = 0
        self._seq_of: dict[tuple[str, Any], int] = {}
        self._held: list[_Held] = []
        self._pending = 0
        self._late = itertools.count(1 << 40)  # deliveries nobody announced go last
        self._match: dict[tuple[str, str], bool] = {}
        # (key, liveliness, excluded session) -> the subscriptions a message there reaches;
        # forgotten whenever a subscription comes or goes
        self._targets: dict[tuple[str, bool, str | None], list[_Sub]] = {}

    def session(self, inner: MeshSession, name: str) -> CountingSession:
        return CountingSession(inner, self, name)

    # ---------------------------------------------------------------- counting
    def _matches(self, keyexpr: str, key: str) -> bool:
        k = (keyexpr, key)
        hit = self._match.get(k)
        if hit is None:
            hit = self._match[k] = _intersects(keyexpr, key)
        return hit

    def _expect(self, key: str, tag: Any, *, liveliness: bool, exclude: str | None = None) -> None:
        """Under the lock: announce one message on ``key`` to every matching subscription."""
        self._pubseq += 1
        self._seq_of.setdefault((key, tag), self._pubseq)
        subs = self._targets.get((key, liveliness, exclude))
        if subs is None:
            subs = self._targets[(key, liveliness, exclude)] = [
                sub for sub in self._subs.values()
                if sub.liveliness == liveliness and sub.session != exclude and self._matches(sub.keyexpr, key)]
        waited = 0
        for sub in subs:
            if sub.local:
                self._held.append(_Held((self._pubseq, sub.id, len(self._held)), sub.callback, (key, tag)))
                self.stats.delivered += 1
            else:
                sub.outstanding += 1
                waited += 1
        self._pending += waited
        self.stats.expected += len(subs)

    def _deliver(self, sub_id: int, key: str, tag: Any, args: tuple[Any, ...]) -> None:
        """On a zenoh thread: hold one delivery for the next flush."""
        with self._cond:
            sub = self._subs.get(sub_id)
            if sub is None:
                return  # undeclared or killed meanwhile
            seq = self._seq_of.get((key, tag))
            if seq is None:
                seq = next(self._late)
            self._held.append(_Held((seq, sub_id, len(self._held)), sub.callback, args))
            self.stats.delivered += 1
            if sub.outstanding > 0:
                sub.outstanding -= 1
                self._pending -= 1
                if self._pending == 0:
                    self._cond.notify_all()

    def _drop_sub(self, sub_id: int) -> None:
        with self._cond:
            sub = self._subs.pop(sub_id, None)
            self._targets.clear()
            if sub is not None and sub.outstanding:
                self._pending -= sub.outstanding
                if self._pending <= 0:
                    self._pending = 0
                    self._cond.notify_all()

    # ---------------------------------------------------------------- ticking
    def wait(self) -> bool:
        """Block until every announced delivery arrived; False (and a warning) on timeout."""
        t0 = time.perf_counter()
        with self._cond:
            ok = self._cond.wait_for(lambda: self._pending <= 0, self.timeout_s)
            if not ok:
                late = sorted(f"{s.session}:{s.keyexpr} x{s.outstanding}" for s in self._subs.values() if s.outstanding)
                log.warning(
                    "lockstep barrier: %d deliveries still missing after %.1f s (%s); going on without them",
                    self._pending, self.timeout_s, ", ".join(late[:8]),
                )
                for s in self._subs.values():
                    s.outstanding = 0
                self._pending = 0
                self.stats.timeouts += 1
        dt = time.perf_counter() - t0
        self.stats.waits += 1
        self.stats.wait_s += dt
        self.stats.max_wait_s = max(self.stats.max_wait_s, dt)
        return ok

    def flush(self) -> int:
        """Hand every held delivery to its callback, in canonical order; returns how many."""
        with self._cond:
            held, self._held = self._held, []
            self._seq_of.clear()
        held.sort(key=lambda h: h.order)
        for h in held:
            try:
                h.callback(*h.args)
            except Exception:  # a participant's bug must not stop the run
                log.exception("lockstep: a delivery callback raised")
        return len(held)

    # ---------------------------------------------------------------- sessions
    def local(self, keyexpr: str) -> bool:
        """Does a subscription on ``keyexpr`` take the in-process way (hears nothing from outside)?"""
        return self.inbound is not None and not any(_intersects(keyexpr, k) for k in self.inbound)

    def _register(self, session: str, keyexpr: str, callback: Callable[..., Any], *, liveliness: bool,
                  local: bool = False) -> _Sub:
        with self._cond:
            sub = _Sub(next(self._ids), session, keyexpr, callback, liveliness, local=local)
            self._subs[sub.id] = sub
            self._targets.clear()
            return sub

    def _token(self, session: str, key: str) -> int:
        with self._cond:
            tok = _Token(next(self._ids), session, key)
            self._tokens[tok.id] = tok
            self._expect(key, "join", liveliness=True)
            return tok.id

    def _token_gone(self, tok_id: int) -> None:
        with self._cond:
            tok = self._tokens.pop(tok_id, None)
            if tok is not None:
                self._expect(tok.key, "leave", liveliness=True, exclude=tok.session)

    def _history(self, sub: _Sub) -> None:
        with self._cond:
            for tok in self._tokens.values():
                if self._matches(sub.keyexpr, tok.key):
                    self._seq_of.setdefault((tok.key, "join"), 0)
                    sub.outstanding += 1
                    self._pending += 1
                    self.stats.expected += 1

    def _kill(self, session: str) -> None:
        """A session dies: its tokens vanish for the others, its own subscriptions stop counting."""
        with self._cond:
            for tok in [t for t in self._tokens.values() if t.session == session]:
                del self._tokens[tok.id]
                self._expect(tok.key, "leave", liveliness=True, exclude=session)
            for sub in [s for s in self._subs.values() if s.session == session]:
                del self._subs[sub.id]
                self._pending -= sub.outstanding
            self._targets.clear()
            self._held = [h for h in self._held if h.order[1] in self._subs]
            if self._pending <= 0:
                self._pending = 0
                self._cond.notify_all()


class CountingSession:
    """A :class:`MeshSession` whose publications and deliveries the barrier counts and holds."""

    def __init__(self, inner: MeshSession, barrier: DeliveryBarrier, name: str) -> None:
        self.inner = inner
        self.barrier = barrier
        self.name = name

    def __getattr__(self, item: str) -> Any:  # zid, config, peers, alive, wait_alive, ...
        return getattr(self.inner, item)

    def __repr__(self) -> str:
        return f"CountingSession({self.name}, {self.inner!r})"

    @property
    def closed(self) -> bool:
        return self.inner.closed

    def publish(self, key: str, payload: bytes, qos: QosLike | None = None) -> None:
        b = self.barrier
        with b._cond:
            b._expect(key, payload, liveliness=False)
            b.stats.published += 1
        self.inner.publish(key, payload, qos)

    def subscribe(self, keyexpr: str, callback: Callable[[str, bytes], Any]) -> Declaration:
        b = self.barrier
        if b.local(keyexpr):  # (an invalid key expression has raised in local())
            if self.inner.closed:
                self.inner.subscribe(keyexpr, callback)  # the closed session's own error
            sub = b._register(self.name, keyexpr, callback, liveliness=False, local=True)
            return Declaration("subscriber", keyexpr, SimpleNamespace(undeclare=lambda: None),
                               lambda _d: b._drop_sub(sub.id))
        sub = b._register(self.name, keyexpr, callback, liveliness=False)
        decl = self.inner.subscribe(keyexpr, lambda k, p: b._deliver(sub.id, k, p, (k, p)))
        return _Wrapped(decl, lambda: b._drop_sub(sub.id))

    def watch_liveliness(
        self,
        keyexpr: str,
        on_join: Callable[[str], Any],
        on_leave: Callable[[str], Any],
        history: bool = True,
    ) -> Declaration:
        b = self.barrier

        def event(kind: str, key: str) -> None:
            (on_join if kind == "join" else on_leave)(key)

        sub = b._register(self.name, keyexpr, event, liveliness=True)
        if history:
            b._history(sub)
        decl = self.inner.watch_liveliness(
            keyexpr,
            lambda k: b._deliver(sub.id, k, "join", ("join", k)),
            lambda k: b._deliver(sub.id, k, "leave", ("leave", k)),
            history=history,
        )
        return _Wrapped(decl, lambda: b._drop_sub(sub.id))

    def declare_token(self, key: str) -> Declaration:
        tok = self.barrier._token(self.name, key)
        decl = self.inner.declare_token(key)
        return _Wrapped(decl, lambda: self.barrier._token_gone(tok))

    def queryable(self, keyexpr: str, handler: Callable[[str, bytes | None], Iterable[tuple[str, bytes]] | None],
                  *, complete: bool = False) -> Declaration:
        return self.inner.queryable(keyexpr, handler, complete=complete)

    def get(self, selector: str, payload: bytes | None = None, *, timeout: float = 5.0,
            expected: Collection[str] | int | None = None, qos: QosLike | None = None) -> list[tuple[str, bytes]]:
        return self.inner.get(selector, payload, timeout=timeout, expected=expected, qos=qos)

    def kill(self) -> None:
        """Close abruptly, as a crash would: the others see its tokens vanish."""
        self.barrier._kill(self.name)
        self.inner.close()

    def close(self) -> None:
        self.kill()


class _Wrapped(Declaration):
    """The inner declaration, plus the barrier's bookkeeping when it is closed."""

    __slots__ = ("_inner",)

    def __init__(self, inner: Declaration, on_close: Callable[[], None]) -> None:
        super().__init__(inner.what, inner.key, SimpleNamespace(undeclare=inner.close), lambda _d: on_close())
        self._inner = inner

    def undeclare(self) -> None:
        self.close()
