"""Record what a session hears into a :class:`~.format.RecordingWriter`.

A subscriber and a liveliness subscriber on one key expression hand every
sample and token change, stamped with its receive time, to a queue; one writer
thread turns them into the file.  The subscription callbacks only stamp and
enqueue, so Zenoh's threads are never held by the file.  The recorder only
listens: it asks no queries and publishes nothing, so recording a swarm does
not change it.

The queue is bounded (``max_queue`` items): when the writer falls that far
behind, what arrives is refused and counted (:attr:`MeshRecorder.dropped`,
:attr:`MeshRecorder.dropped_tokens`) instead of growing in memory.  The bound
is checked without a lock, so Zenoh threads delivering at the same instant may
each add one item past it.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from ..errors import RecordingError
from .format import RecordingWriter

__all__ = ["MeshRecorder", "wall_ns", "MAX_QUEUE"]

log = logging.getLogger(__name__)

_STOP = object()
_FLUSH_S = 1.0  # how often finished chunks are pushed to the OS
MAX_QUEUE = 100_000  # items waiting for the writer: ~25 MB of a swarm's messages (~250 B each, queued)


def wall_ns() -> Callable[[], int]:
    """A receive clock in ns since the Unix epoch that never goes backwards (wall time at the start, then monotonic)."""
    base = time.time_ns() - time.monotonic_ns()
    return lambda: base + time.monotonic_ns()


class MeshRecorder:
    """Record ``keyexpr`` (messages and liveliness tokens) from ``session`` into ``writer``.

    ``now_ns`` stamps each item as it arrives (default :func:`wall_ns`; a simulated
    run passes its mission clock).  At most ``max_queue`` items wait for the writer;
    beyond that, messages and token changes are dropped and counted.  ``start()``
    subscribes, ``stop()`` unsubscribes, writes what is queued and closes the file.
    """

    def __init__(self, session: Any, writer: RecordingWriter, keyexpr: str, *,
                 now_ns: Callable[[], int] | None = None, tokens: bool = True, max_queue: int = MAX_QUEUE) -> None:
        if not (isinstance(max_queue, int) and not isinstance(max_queue, bool) and max_queue >= 1):
            raise ValueError(f"max_queue must be a whole number of items >= 1, got {max_queue!r}")
        self.session = session
        self.writer = writer
        self.keyexpr = keyexpr
        self.now_ns = now_ns or wall_ns()
        self.tokens = tokens
        self.max_queue = max_queue
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._decls: list[Any] = []
        self._thread: threading.Thread | None = None
        self._drop_lock = threading.Lock()
        self.error: BaseException | None = None  # what stopped the writer thread, if anything
        self.max_backlog = 0
        self.dropped = 0  # messages refused because the queue was full
        self.dropped_tokens = 0  # token changes refused because the queue was full

    @property
    def stats(self):  # type: ignore[no-untyped-def]
        return self.writer.stats

    @property
    def backlog(self) -> int:
        """Items received but not yet written."""
        return self._q.qsize()

    def start(self) -> MeshRecorder:
        if self._thread is not None:
            return self
        self._thread = threading.Thread(target=self._drain, name="ubswarm-recorder", daemon=True)
        self._thread.start()
        put, size, now, cap, drop = self._q.put, self._q.qsize, self.now_ns, self.max_queue, self._drop

        def on_sample(k: str, p: bytes) -> None:
            if size() < cap:
                put((now(), k, p))
            else:
                drop(k, token=False)

        def on_token(k: str, alive: bool) -> None:
            if size() < cap:
                put((now(), k, alive))
            else:
                drop(k, token=True)

        self._decls.append(self.session.subscribe(self.keyexpr, on_sample))
        if self.tokens:
            self._decls.append(self.session.watch_liveliness(
                self.keyexpr, lambda k: on_token(k, True), lambda k: on_token(k, False), history=True))
        return self

    def _drop(self, key: str, *, token: bool) -> None:
        with self._drop_lock:
            if token:
                self.dropped_tokens += 1
            else:
                self.dropped += 1
            first = self.dropped + self.dropped_tokens == 1
        if first:
            log.warning("recorder: the writer is %d items behind (max_queue); dropping what arrives (first: %s) "
                        "and counting it", self.max_queue, key)

    def _drain(self) -> None:
        w, get = self.writer, self._q.get
        next_flush = time.monotonic() + _FLUSH_S
        try:
            while True:
                try:
                    item = get(timeout=_FLUSH_S)
                except queue.Empty:  # quiet: push the chunks already ended to the OS
                    w.flush()
                    continue
                if item is _STOP:
                    break
                t, key, x = item
                if x.__class__ is bytes:
                    w.sample(key, x, t)
                else:
                    w.token(key, x, t)
                if time.monotonic() >= next_flush:
                    n = self._q.qsize()
                    if n > self.max_backlog:
                        self.max_backlog = n
                    w.flush()
                    next_flush = time.monotonic() + _FLUSH_S
        except BaseException as exc:  # noqa: BLE001 - reported by stop(); the subscriptions queue up to the bound
            log.error("recorder: writing %s failed: %s", self.keyexpr, exc)
            self.error = exc

    def stop(self) -> None:
        """Unsubscribe, write everything received so far, close the file.  Raises RecordingError if writing failed."""
        for d in self._decls:
            try:
                d.close()
            except Exception as exc:  # noqa: BLE001 - a closed session undeclares everything itself
                log.debug("recorder: undeclaring %s: %s", d, exc)
        self._decls.clear()
        if self._thread is not None:
            self._q.put(_STOP)
            self._thread.join()
            self._thread = None
        try:
            self.writer.close()
        except Exception as exc:  # noqa: BLE001 - translated once, here
            if self.error is None:
                self.error = exc
        if self.error is not None:
            raise RecordingError(f"the recording failed: {type(self.error).__name__}: {self.error}") from self.error
