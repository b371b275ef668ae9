"""The statuses of one gateway leave together: one frame per link for all its robots, not one each.

Every robot's status reaches every process of the swarm (docs/design.md "Dead process or silent
cut": the last-heard times).  Zenoh batches the messages a link has queued, but a message put on an
idle link leaves at once, in a frame of its own; the receiving process then pays a read, a frame's
decoding and a wake-up of its threads for each robot.  Measured on loopback with 20 processes of 10
robots at 2 Hz: 1.12 cores when each robot put its status at a phase of its own, 0.27 cores when a
process put its ten back to back (docs/benchmarks-perf.md "Status trains").

So the proxies of one session share a :class:`StatusTrain`:

* their status instants fall on one grid (:meth:`StatusTrain.slot`), whose phase is drawn from the
  session's id so that different processes do not all send at the same instant;
* each proxy hands its encoded status to :meth:`StatusTrain.put`; the put that completes the set (one
  status per member) sends all of them back to back, on that proxy's thread;
* a member that is late (busy, or stopping) costs the others at most ``hold_s`` of wall time: the
  train's thread sends whatever waits that long.

A status is stamped when it was built (``at``), not when the train sent it, so a receiver never
takes it for newer than it is; the hold only makes it arrive later, by less than a status period.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import zlib
from typing import Any

__all__ = ["StatusTrain", "DEFAULT_HOLD_S"]

log = logging.getLogger(__name__)

DEFAULT_HOLD_S = 0.02  # the longest a status waits for its gateway's others (wall seconds)


class _Member:
    __slots__ = ("_train", "_closed")

    def __init__(self, train: StatusTrain) -> None:
        self._train = train
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._train._leave()


class StatusTrain:
    """Statuses of the proxies sharing ``session`` (a MeshSession, or anything with ``publish``),
    sent together once every member has given its own, or after ``hold_s`` at the latest."""

    def __init__(self, session: Any, *, hold_s: float = DEFAULT_HOLD_S) -> None:
        if not hold_s > 0:
            raise ValueError(f"a status train's hold must be > 0 s, got {hold_s!r}")
        self.session = session
        self.hold_s = float(hold_s)
        zid = str(getattr(session, "zid", "") or id(session))
        self.phase = (zlib.crc32(zid.encode()) % 1000) / 1000.0  # where in a period this process sends
        self._cv = threading.Condition()
        self._send_lock = threading.Lock()
        self._pending: list[tuple[str, bytes, Any]] = []
        self._first_at = math.inf  # monotonic time the oldest pending status was given
        self._members = 0
        self._closed = False
        self.sent = 0  # statuses sent, and in how many trains (how well they were gathered)
        self.trains = 0
        self._thread = threading.Thread(target=self._run, name="status-train", daemon=True)
        self._thread.start()

    def join(self) -> _Member:
        """One more proxy sends its statuses here; ``close()`` on the handle takes it out."""
        with self._cv:
            self._members += 1
        return _Member(self)

    def _leave(self) -> None:
        with self._cv:
            self._members -= 1
            full = bool(self._pending) and len(self._pending) >= self._members
        if full:
            self._flush()

    def slot(self, now: float, period: float) -> float:
        """The grid instant at or before ``now`` for statuses every ``period`` (the members' clock):
        a proxy that sends at ``now`` next sends at ``slot(now, period) + period``."""
        offset = self.phase * period
        return offset + math.floor((now - offset) / period) * period

    def put(self, key: str, payload: bytes, qos: Any) -> None:
        """Send ``payload`` on ``key`` with the others' (see the module's rules)."""
        with self._cv:
            self._pending.append((key, payload, qos))
            if len(self._pending) == 1:
                self._first_at = time.monotonic()
                self._cv.notify()
            full = self._closed or len(self._pending) >= self._members
        if full:
            self._flush()

    def _take(self) -> list[tuple[str, bytes, Any]]:
        batch, self._pending, self._first_at = self._pending, [], math.inf
        if batch:
            self.trains += 1
            self.sent += len(batch)
        return batch

    def _flush(self) -> None:
        """Put what waits, back to back.  One flush at a time, each taking what waits when it
        starts, so a robot's statuses leave in the order it gave them."""
        with self._send_lock:
            with self._cv:
                batch = self._take()
            for key, payload, qos in batch:  # outside the condition: a put may wait on its link
                try:
                    self.session.publish(key, payload, qos)
                except Exception as exc:  # noqa: BLE001 - a closing session; the next status replaces it
                    log.debug("a status train's put on %s: %s", key, exc)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closed and not self._pending:
                    self._cv.wait()
                if self._closed:
                    return
                wait = self._first_at + self.hold_s - time.monotonic()
                if wait > 0:
                    self._cv.wait(wait)
                    continue  # sent meanwhile, or closed, or its time has come: look again
            self._flush()

    def close(self) -> None:
        """Send what waits and stop the thread (statuses given later are sent at once)."""
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._flush()
        self._thread.join(timeout=5)
