"""Republish a recording with its original timing (scaled), so tools see the run again.

Each message is put on its key (the swarm segment renamed when asked) with the
exact recorded bytes and the QoS of its envelope's category and priority; each
token change declares or undeclares a liveliness token on the replaying
session.  Gets are answered with the latest message replayed on every key that
matches (what ``ubswarm status`` and ``mission status`` ask for), so one-shot
tools see the run's state as of the replayed instant.  Not replayed: queries
and their replies (calls for bids), which no subscriber hears while recording.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack

from ..keys import Keys, check_name, rename_swarm, swarm_of_key
from ..wire.messages import Category, Priority
from ..wire.qos import QosSpec, qos_for
from .format import Recording

__all__ = ["ReplayStats", "Replayer"]

log = logging.getLogger(__name__)


def _qos(payload: bytes) -> QosSpec | None:
    try:
        m = msgpack.unpackb(payload, raw=False)
        return qos_for(Category(m["cat"]), Priority(m["prio"]))
    except Exception:  # noqa: BLE001 - a verbatim foreign message: Zenoh's default QoS
        return None


@dataclass(slots=True)
class ReplayStats:
    published: int = 0
    tokens: int = 0
    max_lag_s: float = 0.0  # how far behind the scaled schedule the replay fell at worst
    t_s: float = 0.0  # recording seconds replayed so far
    span_s: float = 0.0  # the recording's span (known once the file is read)


class Replayer:
    """Replay ``recording`` on ``session`` at ``speed`` x the recorded timing, into ``swarm`` if given."""

    def __init__(self, session: Any, recording: Recording, *, speed: float = 1.0, swarm: str | None = None,
                 answer_queries: bool = True) -> None:
        if not speed > 0:
            raise ValueError(f"--speed must be > 0, got {speed}")
        self.session = session
        self.recording = recording
        self.speed = float(speed)
        self.swarm = None if swarm is None else check_name(swarm, "swarm name")
        self.answer_queries = answer_queries
        self.stats = ReplayStats()
        self._latest: dict[str, bytes] = {}
        self._tokens: dict[str, Any] = {}
        self._queryables: dict[str, Any] = {}

    # ---------------------------------------------------------------- queries
    def _answer(self, query_key: str, _payload: bytes | None) -> list[tuple[str, bytes]]:
        import zenoh

        q = zenoh.KeyExpr(query_key)
        return [(k, v) for k, v in list(self._latest.items()) if q.intersects(zenoh.KeyExpr(k))]

    def _serve(self, key: str) -> None:
        swarm = swarm_of_key(key)
        if swarm is None or swarm in self._queryables:
            return
        self._queryables[swarm] = self.session.queryable(Keys(swarm).all, self._answer)

    # ---------------------------------------------------------------- running
    def run(self, stop: threading.Event | None = None, on_progress: Callable[[ReplayStats], None] | None = None,
            progress_every_s: float = 2.0) -> ReplayStats:
        """Replay every item (or until ``stop`` is set); tokens stay declared until :meth:`close`."""
        stop = stop or threading.Event()
        st = self.stats
        t0: int | None = None
        wall0 = time.monotonic()
        next_progress = wall0 + progress_every_s
        for item in self.recording.items():
            if t0 is None:
                t0, wall0 = item.t_ns, time.monotonic()
            st.t_s = (item.t_ns - t0) / 1e9
            delay = wall0 + st.t_s / self.speed - time.monotonic()
            if delay > 0:
                if stop.wait(delay):
                    break
            else:
                st.max_lag_s = max(st.max_lag_s, -delay)
                if stop.is_set():
                    break
            key = rename_swarm(item.key, self.swarm)
            if item.payload is not None:
                if self.answer_queries:
                    self._serve(key)
                    self._latest[key] = item.payload
                self.session.publish(key, item.payload, _qos(item.payload))
                st.published += 1
            else:
                tok = self._tokens.pop(key, None)
                if tok is not None:
                    tok.close()
                if item.alive:
                    self._tokens[key] = self.session.declare_token(key)
                st.tokens += 1
            if on_progress is not None and time.monotonic() >= next_progress:
                next_progress = time.monotonic() + progress_every_s
                on_progress(st)
        st.span_s = st.t_s
        return st

    @property
    def alive(self) -> list[str]:
        """Keys of the tokens the replay holds now."""
        return sorted(self._tokens)

    def close(self) -> None:
        """Undeclare the tokens and queryables (the robots vanish, as when the recorded ones stopped)."""
        for d in [*self._tokens.values(), *self._queryables.values()]:
            try:
                d.close()
            except Exception as exc:  # noqa: BLE001 - a closed session undeclares everything itself
                log.debug("replay: undeclaring %s: %s", d, exc)
        self._tokens.clear()
        self._queryables.clear()
