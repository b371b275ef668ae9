"""When each fleet robot's status last came: one subscriber per session, however many proxies share it.

A proxy keeps, for its coordinator, the time the last status of each fleet robot arrived (no
decoding): when a robot's token goes, that time tells a closed link from a silent cut
(docs/design.md "Dead process or silent cut").  Every robot's status reaches every
subscriber, so a gateway whose ten proxies subscribed each took ten Python callbacks per
status: 80,000 a second for 200 robots at 2 Hz on one machine, more than two cores keep up
with.  The proxies of one session see the very same arrivals, so they share one table and
one subscriber: :func:`share` hands out a :class:`Heard` per proxy, and the last one closed
undeclares the subscriber.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from ..keys import robot_of

__all__ = ["Heard", "share"]


class _Table:
    """The shared part: the arrival times, the subscriber, how many proxies use them."""

    __slots__ = ("at", "users", "decl", "session")

    def __init__(self, session: Any) -> None:
        self.at: dict[str, float] = {}  # written by Zenoh's threads, read by the proxies' loops
        self.users = 0
        self.decl: Any = None
        self.session = session  # held, so that no other session takes its id while the table lives


_TABLES: dict[tuple[int, str, int, frozenset[str]], _Table] = {}
_LOCK = threading.Lock()


class Heard:
    """One proxy's handle on its session's table: ``at`` maps a fleet robot to when its
    last status came (on the clock given to :func:`share`); ``close()`` (idempotent) lets it go."""

    __slots__ = ("at", "_ident", "_closed")

    def __init__(self, at: dict[str, float], ident: tuple[int, str, int, frozenset[str]]) -> None:
        self.at = at
        self._ident = ident
        self._closed = False

    def close(self) -> None:
        with _LOCK:
            if self._closed:
                return
            self._closed = True
            table = _TABLES[self._ident]
            table.users -= 1
            if table.users:
                return
            del _TABLES[self._ident]
        table.decl.close()


def share(session: Any, key: str, fleet: frozenset[str], now: Callable[[], float]) -> Heard:
    """A handle on the arrival times of the statuses on ``key`` (a ``robot/*/status`` selector)
    heard by ``session``, for the robots of ``fleet`` only (a stranger's ids take no room).
    Proxies asking with the same session, key, clock and fleet share one subscriber."""
    ident = (id(session), key, id(getattr(now, "__self__", now)), fleet)
    with _LOCK:
        table = _TABLES.get(ident)
        if table is None:
            table = _Table(session)
            at = table.at

            def heard(k: str, _payload: bytes) -> None:
                rid = robot_of(k)
                if rid in fleet:
                    at[rid] = now()

            table.decl = session.subscribe(key, heard)  # before it is shared: a failure shares nothing
            _TABLES[ident] = table
        table.users += 1
        return Heard(table.at, ident)
