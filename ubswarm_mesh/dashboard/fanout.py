"""Changes to many browsers without letting a slow one stall the mesh.

Pure logic with the time passed in (the server drives it from its event loop):

* :class:`Coalescer` holds each key to about one change per ``interval``
  (robots: about 10 Hz) with a small burst; a change over the cap waits, and
  a newer one for the same key replaces it, so the page always ends on the
  latest value;
* :class:`ClientQueue` is one browser's bounded queue: when it is full the
  oldest message is dropped, counted, and the client is told to reload the
  snapshot (``resync``) instead of applying a stream with holes;
* :class:`Fanout` numbers messages (the SSE ids, strictly increasing),
  serialises each once, and hands it to every client queue.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from .state import Change

__all__ = ["Message", "Coalescer", "ClientQueue", "Fanout", "COALESCED_KINDS"]

COALESCED_KINDS = frozenset({"robot"})


@dataclass(frozen=True, slots=True)
class Message:
    id: int
    kind: str
    key: str
    payload: str  # the change's data as JSON, made once for every client


class Coalescer:
    """At most about one change per key per ``interval`` seconds; a held change is replaced by newer ones.

    A token bucket per key: one token every ``interval``, at most ``burst``
    kept.  A change goes at once while its key has a token, else it waits
    (the newest one for that key wins) until a token comes.  A source at the
    same rate as the cap (a robot at 10 Hz) therefore passes with no delay
    despite its jitter, and any faster one is held to the cap on average.
    (A plain minimum gap would lock onto the source's phase and delay every
    change by up to a whole interval.)
    """

    def __init__(self, interval: float, burst: float = 2.0) -> None:
        if not interval >= 0:
            raise ValueError(f"coalescing interval must be >= 0 seconds, got {interval!r}")
        if not burst >= 1:
            raise ValueError(f"burst must be >= 1 change, got {burst!r}")
        self.interval = float(interval)
        self.burst = float(burst)
        self._bucket: dict[str, tuple[float, float]] = {}  # key -> (tokens, at)
        self._pending: dict[str, Change] = {}

    def _tokens(self, key: str, now: float) -> float:
        tokens, at = self._bucket.get(key, (self.burst, now))
        if self.interval == 0:
            return self.burst
        return min(self.burst, tokens + max(0.0, now - at) / self.interval)

    def offer(self, change: Change, now: float) -> Change | None:
        """The change to send now, or None when it must wait (it is kept, replacing an older one)."""
        tokens = self._tokens(change.key, now)
        if tokens >= 1.0:
            self._bucket[change.key] = (tokens - 1.0, now)
            self._pending.pop(change.key, None)  # this newer change goes instead
            return change
        self._bucket[change.key] = (tokens, now)
        self._pending[change.key] = change
        return None

    def due(self, now: float) -> list[Change]:
        """Pending changes whose key has a token again, in the order they were first held."""
        out = []
        for key in list(self._pending):
            tokens = self._tokens(key, now)
            if tokens >= 1.0 - 1e-9:
                out.append(self._pending.pop(key))
                self._bucket[key] = (max(0.0, tokens - 1.0), now)
        return out

    def next_due(self) -> float | None:
        """When the earliest pending change may go (None: nothing pending)."""
        if not self._pending:
            return None
        return min(at + max(0.0, 1.0 - tokens) * self.interval
                   for tokens, at in (self._bucket[k] for k in self._pending))

    @property
    def pending(self) -> int:
        return len(self._pending)


class ClientQueue:
    """One client's bounded queue; full means the oldest message is dropped and a resync is due."""

    def __init__(self, maxlen: int, wake: Callable[[], None] | None = None) -> None:
        if maxlen < 1:
            raise ValueError(f"a client queue needs maxlen >= 1, got {maxlen!r}")
        self._q: deque[Message] = deque()
        self.maxlen = maxlen
        self.dropped = 0
        self.resync = False
        self._wake = wake

    def put(self, msg: Message) -> None:
        if len(self._q) >= self.maxlen:
            self._q.popleft()
            self.dropped += 1
            self.resync = True
        self._q.append(msg)
        if self._wake is not None:
            self._wake()

    def wake(self) -> None:
        if self._wake is not None:
            self._wake()

    def take(self) -> tuple[bool, list[Message]]:
        """(resync needed, every queued message); clears both."""
        resync, self.resync = self.resync, False
        out = list(self._q)
        self._q.clear()
        return resync, out

    def __len__(self) -> int:
        return len(self._q)


class Fanout:
    """Numbers, serialises and distributes changes; robots coalesced by :class:`Coalescer`."""

    def __init__(self, coalesce_s: float = 0.1) -> None:
        self.seq = 0
        self.clients: set[ClientQueue] = set()
        self.coalescer = Coalescer(coalesce_s)
        self.sent = 0

    def submit(self, change: Change, now: float) -> Message | None:
        """Send ``change`` now, or keep it for :meth:`flush` if its key was sent too recently."""
        if change.kind in COALESCED_KINDS:
            ready = self.coalescer.offer(change, now)
            if ready is None:
                return None
            change = ready
        return self._publish(change)

    def flush(self, now: float) -> list[Message]:
        return [self._publish(c) for c in self.coalescer.due(now)]

    def _publish(self, change: Change) -> Message:
        self.seq += 1
        msg = Message(self.seq, change.kind, change.key, json.dumps(change.data, separators=(",", ":")))
        for c in self.clients:
            c.put(msg)
        self.sent += 1
        return msg
