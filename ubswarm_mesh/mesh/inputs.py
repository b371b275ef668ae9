"""What a proxy's Zenoh callbacks, workers and HAL hand its loop: typed, immutable inputs.

Callbacks only decode and enqueue one of these; the loop thread takes them off
the queue in order and hands each to the matching coordinator handler (under
the proxy's lock).  :class:`RateLimit` is the one pure rate rule callbacks use
before decoding, fed the time by its caller.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..wire.messages import Bid, Envelope
from .effects import Call

__all__ = ["Input", "Message", "Joined", "Left", "Transport", "Bids", "Confirmed", "Gathered", "DoneProposed",
           "CaughtUp", "HalNews", "RateLimit"]


@dataclass(frozen=True, slots=True)
class Message:
    """A decoded message that belongs on its key; ``late``: a catch-up's answer."""

    key: str
    env: Envelope
    late: bool = False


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
class DoneProposed:
    """This robot's answer accepted another's finish (:func:`.bids.answer_call`)."""

    mission: str
    subtask: str
    call: Call


@dataclass(frozen=True, slots=True)
class CaughtUp:
    mission: str = ""


@dataclass(frozen=True, slots=True)
class HalNews:
    what: str
    detail: Any


Input = Message | Joined | Left | Transport | Bids | Confirmed | Gathered | DoneProposed | CaughtUp | HalNews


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
