"""Changes to many browsers without letting a slow one stall the mesh.

Pure logic with the time passed in (the server drives it from its event loop):

* :class:`Coalescer` keeps at most one change per key per ``interval``
  (robots: about 10 Hz); a change that comes too soon waits, and a newer one
  for the same key replaces it, so the page always ends on the latest value;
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
    """At most one change per key per ``interval`` seconds; the latest one wins."""

    def __init__(self, interval: float) -> None:
        if not interval >= 0:
            raise ValueError(f"coalescing interval must be >= 0 seconds, got {interval!r}")
        self.interval = float(interval)
        self._last: dict[str, float] = {}
        self._pending: dict[str, Change] = {}

    def offer(self, change: Change, now: float) -> Change | None:
        """The change to send now, or None when it must wait (it is kept, replacing an older one)."""
        last = self._last.get(change.key)
        if last is None or now - last >= self.interval:
            self._last[change.key] = now
            self._pending.pop(change.key, None)
            return change
        self._pending[change.key] = change
        return None

    def due(self, now: float) -> list[Change]:
        """Pending changes whose interval has passed, oldest key first."""
        out = []
        for key in list(self._pending):
            if now - self._last[key] >= self.interval:
                out.append(self._pending.pop(key))
                self._last[key] = now
        return out

    def next_due(self) -> float | None:
        """When the earliest pending change may go (None: nothing pending)."""
        if not self._pending:
            return None
        return min(self._last[k] for k in self._pending) + self.interval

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
