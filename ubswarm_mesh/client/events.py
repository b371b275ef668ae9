"""A subscription as a stream of typed messages: iterate it, hand it a callback, or ``async for`` it.

Samples arrive on zenoh's threads and are decoded there (:mod:`ubswarm_mesh.wire.codec`);
a message that does not decode is dropped, counted and logged (or, when
asked for, delivered as an :class:`Undecodable` instead).  The buffer is bounded: past
``maxsize`` unread messages the oldest is dropped and counted in
:attr:`Events.overflowed`, so a slow reader cannot grow memory without bound.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from typing import Any

from ..wire import codec
from ..wire.guard import DropCounter, DropReason
from ..wire.messages import Body, Envelope

__all__ = ["Message", "Undecodable", "Events"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Message:
    """One decoded sample: the key it came on and its envelope (``body`` is a wire record)."""

    key: str
    envelope: Envelope

    @property
    def body(self) -> Body:
        """The wire record: Status, Claim, Event, Round, Record, ... (see ``ubswarm_mesh.wire.messages``)."""
        return self.envelope.body

    @property
    def origin(self) -> str:
        """Who sent it (a robot id, ``supervisor``, ``tool``)."""
        return self.envelope.origin

    @property
    def seq(self) -> int:
        """The sender's publication number (a gap means a lost message)."""
        return self.envelope.seq

    @property
    def ts(self) -> float:
        """The sender's mission clock when it sent the message."""
        return self.envelope.ts

    @property
    def type(self) -> str:
        """The wire name of the body's type (``status``, ``claim``, ...)."""
        return codec.wire_name(type(self.envelope.body))


@dataclass(frozen=True, slots=True)
class Undecodable:
    """A sample that is not a valid message (only with ``undecodable=True``)."""

    key: str
    error: str


class Events:
    """A live subscription; close it (or use ``with``) to undeclare it.

    * ``for msg in events``: blocks for the next message; ends when closed or
      when ``duration`` seconds have passed since it was opened;
    * ``async for msg in events``: the same, awaiting instead of blocking;
    * ``callback=``: each message is handed to the callback on zenoh's
      thread instead (keep it short); nothing is buffered.
    """

    def __init__(
        self,
        subscribe: Callable[[Callable[[str, bytes], None]], Any],
        keyexpr: str,
        drops: DropCounter,
        *,
        callback: Callable[[Message | Undecodable], Any] | None = None,
        undecodable: bool = False,
        duration: float | None = None,
        maxsize: int = 10_000,
    ) -> None:
        if duration is not None and not duration > 0:
            raise ValueError(f"duration must be > 0 seconds, got {duration!r}")
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize!r}")
        self.keyexpr = keyexpr
        self.overflowed = 0
        self._drops = drops
        self._callback = callback
        self._undecodable = undecodable
        self._deadline = None if duration is None else time.monotonic() + duration
        self._buf: deque[Message | Undecodable] = deque()
        self._maxsize = maxsize
        self._cond = threading.Condition()
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]] = []
        self._closed = False
        self._decl = subscribe(self._on_sample)

    # -- the zenoh side

    def _on_sample(self, key: str, payload: bytes) -> None:
        try:
            item: Message | Undecodable = Message(key, codec.decode(payload))
        except Exception as exc:  # noqa: BLE001 - WireError, or a codec bug: never raised into zenoh
            if not self._undecodable:
                self._drops.drop(key, DropReason.MALFORMED, str(exc))
                return
            item = Undecodable(key, str(exc))  # the reader shows it: not counted, not logged
        if self._callback is not None:
            self._callback(item)
            return
        with self._cond:
            if self._closed:
                return
            if len(self._buf) >= self._maxsize:
                self._buf.popleft()
                self.overflowed += 1
            self._buf.append(item)
            self._cond.notify_all()
            waiters, self._waiters = self._waiters, []
        _wake_all(waiters)

    # -- the reader's side

    def get(self, timeout: float | None = None) -> Message | Undecodable | None:
        """The next message, or None after ``timeout`` seconds (or when closed / past ``duration``)."""
        end = None if timeout is None else time.monotonic() + timeout
        if self._deadline is not None:
            end = self._deadline if end is None else min(end, self._deadline)
        with self._cond:
            while True:
                if self._expired():
                    return None
                if self._buf:
                    return self._buf.popleft()
                left = None if end is None else end - time.monotonic()
                if self._closed or (left is not None and left <= 0):
                    return None
                self._cond.wait(left)

    def __iter__(self) -> Iterator[Message | Undecodable]:
        return self

    def __next__(self) -> Message | Undecodable:
        item = self.get()
        if item is None:
            raise StopIteration
        return item

    def __aiter__(self) -> AsyncIterator[Message | Undecodable]:
        return self

    async def __anext__(self) -> Message | Undecodable:
        loop = asyncio.get_running_loop()
        while True:
            with self._cond:
                if self._expired():
                    raise StopAsyncIteration
                if self._buf:
                    return self._buf.popleft()
                if self._closed:
                    raise StopAsyncIteration
                fut: asyncio.Future[None] = loop.create_future()
                self._waiters.append((loop, fut))
            left = None if self._deadline is None else max(0.0, self._deadline - time.monotonic())
            try:
                await asyncio.wait_for(fut, left)
            except TimeoutError:
                pass
            finally:
                with self._cond:  # not woken (a timeout, a cancelled task): no wake-up for a loop that may be gone
                    self._waiters = [w for w in self._waiters if w[1] is not fut]

    def _expired(self) -> bool:
        return self._deadline is not None and time.monotonic() >= self._deadline

    # -- closing

    @property
    def closed(self) -> bool:
        """True once closed (by ``close()``, ``with`` or the client's close)."""
        return self._closed

    def close(self) -> None:
        """Undeclare the subscription; readers waiting get the end of the stream.  Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
            waiters, self._waiters = self._waiters, []
        _wake_all(waiters)
        try:
            self._decl.close()
        except Exception as exc:  # noqa: BLE001 - the session may be closing
            log.debug("closing the subscription on %s: %s", self.keyexpr, exc)

    def __enter__(self) -> Events:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    async def __aenter__(self) -> Events:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        self.close()


def _wake(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


def _wake_all(waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]]) -> None:
    for loop, fut in waiters:
        try:
            loop.call_soon_threadsafe(_wake, fut)
        except RuntimeError:  # that loop is closed: nobody waits there any more
            pass
