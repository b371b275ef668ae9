"""The bad-message guard (docs/design.md "Wire format").

A malformed, unexpected or expired message is dropped, counted per source and
per reason, and logged at most once a second per source; it never crashes a
peer nor changes its state.  :class:`Decoder` is what a subscriber calls on
every sample: it never raises.

Every robot's claims, rounds and specs reach every proxy, and a gateway's proxies share a
process: each large message (:data:`RECENT_MIN_BYTES` to :data:`RECENT_MAX_BYTES`) is decoded once per process.
The envelopes of the last :data:`RECENT_KEPT` such payloads are kept by their exact bytes
(the same bytes always decode to the same immutable envelope, so a hit is the decode's own
answer); only a realtime message's deadline depends on when it is read, and an expired one
is decoded again, to be refused as it would be.  Payloads that do not decode are not kept.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Collection
from dataclasses import dataclass
from enum import StrEnum

from ..errors import DeadlineExpired, WireError
from ..limits import KEPT_MAX_BYTES
from .codec import decode
from .messages import Envelope

__all__ = ["DropReason", "DropSnapshot", "DropCounter", "Decoder", "OVERFLOW_SOURCE"]

log = logging.getLogger(__name__)

# Sources past ``max_sources`` are counted together under this name, so a
# sender inventing new key names cannot grow the table without bound.
OVERFLOW_SOURCE = "<other>"


class DropReason(StrEnum):
    MALFORMED = "malformed"  # not a valid message of this schema
    UNEXPECTED = "unexpected"  # valid, but not a type this subscriber takes
    EXPIRED = "expired"  # realtime, received after its deadline
    REPLAYED = "replayed"  # a publication whose (boot, seq) its writer's stream already passed
    OTHER_RUN = "other_run"  # about a run of its mission that is not the one this peer knows


@dataclass(frozen=True, slots=True)
class DropSnapshot:
    """Counts so far, for status reports; pairs are sorted by name."""

    total: int
    by_reason: tuple[tuple[DropReason, int], ...]
    by_source: tuple[tuple[str, int], ...]

    def count(self, source: str | None = None, reason: DropReason | None = None) -> int:
        if source is None and reason is None:
            return self.total
        if reason is None:
            return dict(self.by_source).get(source or "", 0)
        if source is None:
            return dict(self.by_reason).get(reason, 0)
        raise ValueError("DropSnapshot.count takes a source or a reason, not both")


class _Source:
    __slots__ = ("counts", "last_log", "suppressed")

    def __init__(self) -> None:
        self.counts: dict[DropReason, int] = {}
        self.last_log: float | None = None
        self.suppressed = 0


class DropCounter:
    """Counts dropped messages; thread-safe.

    ``clock`` returns seconds (a :class:`~ubswarm_mesh.clock.Clock`'s ``now``);
    at most one log line per ``interval`` seconds per source, which also says
    how many drops it stayed silent about.
    """

    def __init__(
        self,
        clock: Callable[[], float],
        *,
        interval: float = 1.0,
        logger: logging.Logger | None = None,
        max_sources: int = 1024,
    ) -> None:
        if not interval > 0:
            raise ValueError(f"interval must be > 0 seconds, got {interval!r}")
        if max_sources < 1:
            raise ValueError(f"max_sources must be >= 1, got {max_sources!r}")
        self._clock = clock
        self._interval = float(interval)
        self._log = logger or log
        self._max_sources = max_sources
        self._lock = threading.Lock()
        self._sources: dict[str, _Source] = {}
        self._total = 0

    def drop(self, source: str, reason: DropReason, detail: str = "") -> None:
        """Count one dropped message from ``source``; maybe log it."""
        reason = DropReason(reason)
        now = self._clock()
        with self._lock:
            src = self._sources.get(source)
            if src is None:
                if len(self._sources) >= self._max_sources:
                    source = OVERFLOW_SOURCE
                src = self._sources.setdefault(source, _Source())
            src.counts[reason] = src.counts.get(reason, 0) + 1
            self._total += 1
            if src.last_log is not None and now - src.last_log < self._interval:
                src.suppressed += 1
                return
            src.last_log = now
            suppressed, src.suppressed = src.suppressed, 0
        more = f" (+{suppressed} more dropped since the last report)" if suppressed else ""
        self._log.warning("dropped %s message from %s: %s%s", reason.value, source, detail, more)

    @property
    def total(self) -> int:
        with self._lock:
            return self._total

    def snapshot(self) -> DropSnapshot:
        with self._lock:
            by_reason: dict[DropReason, int] = {}
            by_source = []
            for name, src in self._sources.items():
                by_source.append((name, sum(src.counts.values())))
                for r, n in src.counts.items():
                    by_reason[r] = by_reason.get(r, 0) + n
            return DropSnapshot(
                total=self._total,
                by_reason=tuple(sorted(by_reason.items())),
                by_source=tuple(sorted(by_source)),
            )


RECENT_MIN_BYTES = 512  # claims and up; the small ones (bids, sightings) are mostly seen once per process
RECENT_MAX_BYTES = KEPT_MAX_BYTES  # larger ones are not kept: a writer of near-limit messages must not grow a peer
RECENT_KEPT = 64  # envelopes kept: at most 4 MiB of payloads


class _Recent:
    """The envelopes of the last few large payloads decoded in this process, by their bytes."""

    def __init__(self, kept: int) -> None:
        self._kept = kept
        self._env: OrderedDict[bytes, Envelope] = OrderedDict()
        self._lock = threading.Lock()

    def decode(self, data: bytes | bytearray | memoryview, now: float | None) -> Envelope:
        if not isinstance(data, bytes | bytearray | memoryview) or not RECENT_MIN_BYTES <= len(data) <= RECENT_MAX_BYTES:
            return decode(data, now=now)  # the codec words what is wrong with a non-bytes sample
        key = bytes(data)
        with self._lock:
            env = self._env.get(key)
            if env is not None:
                self._env.move_to_end(key)
        if env is not None and (env.deadline is None or now is None or env.deadline >= now):
            return env
        env = decode(key, now=now)  # raises on what does not decode: nothing kept
        with self._lock:
            self._env[key] = env
            if len(self._env) > self._kept:
                self._env.popitem(last=False)
        return env


_RECENT = _Recent(RECENT_KEPT)


class Decoder:
    """Decode samples for one subscriber, dropping (and counting) what it cannot use.

    ``expect`` limits the body types this subscriber takes (None: any); a valid
    message of another type is dropped as UNEXPECTED.
    """

    def __init__(self, counter: DropCounter, expect: Collection[type] | None = None) -> None:
        self.counter = counter
        self._expect = None if expect is None else frozenset(expect)

    def decode_or_drop(self, data: object, source: str, now: float | None) -> Envelope | None:
        """The envelope, or None when the message was dropped.  Never raises."""
        try:
            env = _RECENT.decode(data, now)  # type: ignore[arg-type]
        except DeadlineExpired as e:
            self.counter.drop(source, DropReason.EXPIRED, str(e))
            return None
        except WireError as e:
            self.counter.drop(source, DropReason.MALFORMED, str(e))
            return None
        except Exception as e:  # a codec bug must not take the peer down: count it, keep the trace
            log.exception("codec failed on a message from %s", source)
            self.counter.drop(source, DropReason.MALFORMED, f"{type(e).__name__}: {e}")
            return None
        if self._expect is not None and type(env.body) not in self._expect:
            self.counter.drop(
                source, DropReason.UNEXPECTED, f"{type(env.body).__name__} from {env.origin}"
            )
            return None
        return env
