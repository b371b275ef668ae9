"""What a proxy's Zenoh callbacks, workers and HAL hand its loop: typed, immutable inputs.

Callbacks only decode and enqueue one of these; the loop thread takes them off
the queue in order and hands each to the matching coordinator handler (under
the proxy's lock).  :class:`Inbox` is that queue, bounded by count and by the
bytes of the messages in it; :class:`RateLimit` is the one pure rate rule callbacks
use before decoding, fed the time by its caller.
"""

from __future__ import annotations

import queue
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..wire.messages import Bid, Envelope
from .effects import Call

__all__ = ["Input", "Message", "Joined", "Left", "Transport", "Bids", "Confirmed", "Gathered", "Answered",
           "CaughtUp", "HalNews", "Inbox", "RateLimit"]


@dataclass(frozen=True, slots=True)
class Message:
    """A decoded message that belongs on its key; ``late``: a catch-up's answer."""

    key: str
    env: Envelope
    late: bool = False
    size: int = 0  # its payload's bytes (counted against the inbox's byte bound while it waits)


@dataclass(frozen=True, slots=True)
class Joined:
    rid: str


@dataclass(frozen=True, slots=True)
class Left:
    rid: str


@dataclass(frozen=True, slots=True)
class Transport:
    isolated: bool


@dataclass(frozen=True, slots=True)
class Bids:
    token: int
    bids: tuple[Bid, ...]
    latency_ms: float


@dataclass(frozen=True, slots=True)
class Confirmed:
    token: int
    bids: tuple[Bid, ...]


@dataclass(frozen=True, slots=True)
class Gathered:
    token: int
    table: Mapping[str, Mapping[str, tuple[float, float]]]


@dataclass(frozen=True, slots=True)
class Answered:
    """This robot's answer to a call committed it to something (:func:`.bids.answer_call`)."""

    mission: str
    subtask: str
    call: Call


@dataclass(frozen=True, slots=True)
class CaughtUp:
    mission: str = ""
    answered: frozenset[str] | None = None  # the robots whose claims came back (None: not counted)
    everyone: bool = True  # asked of every robot (else of a few alone: CatchUp.only)


@dataclass(frozen=True, slots=True)
class HalNews:
    what: str
    detail: Any


Input = Message | Joined | Left | Transport | Bids | Confirmed | Gathered | Answered | CaughtUp | HalNews


class Inbox(queue.Queue):  # type: ignore[type-arg]
    """The loop's queue.  :meth:`full_for` says when a message must be dropped instead: once
    ``max_items`` inputs wait, or its bytes would take the waiting messages past
    ``max_bytes`` (a decoded claim holds a few times its payload, and a writer may send
    near-limit ones faster than a loop takes them)."""

    def __init__(self, max_items: int, max_bytes: int) -> None:
        super().__init__()
        self.max_items, self.max_bytes = max_items, max_bytes
        self.bytes = 0  # the waiting messages' payload bytes (changed under the queue's mutex)

    def full_for(self, size: int) -> bool:
        return self.qsize() >= self.max_items or self.bytes + size > self.max_bytes

    def _put(self, item: Any) -> None:
        self.queue.append(item)
        self.bytes += getattr(item, "size", 0)

    def _get(self) -> Any:
        item = self.queue.popleft()
        self.bytes -= getattr(item, "size", 0)
        return item


class RateLimit:
    """A token bucket: at most ``rate_hz`` a second, bursts of ``rate_hz``.  Pure but for its
    own two numbers; the caller passes the time (and serialises calls or accepts a race
    that lets one more through)."""

    __slots__ = ("rate", "budget", "at")

    def __init__(self, rate_hz: float, now: float) -> None:
        self.rate = rate_hz
        self.budget = rate_hz
        self.at = now

    def take(self, now: float) -> bool:
        """One more allowed now?"""
        self.budget = min(self.rate, self.budget + max(0.0, now - self.at) * self.rate)
        self.at = now
        if self.budget >= 1.0:
            self.budget -= 1.0
            return True
        return False
