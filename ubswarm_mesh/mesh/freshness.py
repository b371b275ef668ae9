"""Freshness: nothing from another run counts, and no publication counts twice (pure, no I/O).

Two rules, applied where messages come in (docs/threat-model.md "Freshness"):

* **Runs.**  ``mission start`` draws a nonce (:func:`new_run_id`) that the spec carries
  (``MissionSpec.run``); every message about that mission (``RUN_SCOPED`` bodies, and each
  value of a Utility) carries it too.  A message whose run is not the one this peer knows
  for its mission is dropped (``DropReason.OTHER_RUN``): the DONE claims of an earlier run
  of ``rescue``, replayed byte for byte, finish nothing in the next.  Inside a peer,
  messages are run-free (:func:`strip`); the run is put on at the edge (:func:`stamp`).
* **Streams.**  Each writer's outbox draws a boot id when it starts (:func:`new_boot_id`)
  and numbers its publications 1, 2, 3, ...  A subscriber keeps, per (key, origin, boot),
  the highest sequence it took and which of the :data:`WINDOW` before it it saw
  (:class:`Streams`): a publication seen already, or older than the window, is a replay
  (``DropReason.REPLAYED``, counted per writer).  The window, not a strict "greater than",
  because a writer's messages of different priorities may overtake each other.  Replies to
  queries (catch-ups, bids, gatherings) are answers to one asker, not publications: they
  carry the answerer's last sequence and are not checked here (their run still is), so a
  late joiner re-reading the claims is never refused by this rule.
"""

from __future__ import annotations

import dataclasses
import os
from collections import Counter, OrderedDict
from collections.abc import Callable
from typing import Any

from ..wire.messages import RUN_SCOPED, MissionSpec, Utility

__all__ = ["WINDOW", "MAX_STREAMS", "new_run_id", "new_boot_id", "run_of", "foreign_run", "stamp", "strip", "Streams"]

WINDOW = 1024  # publications of one stream that may arrive late, out of order, and still count
MAX_STREAMS = 4096  # streams remembered (least recently heard evicted first)

RunOf = Callable[[str], "str | None"]  # mission -> the nonce of the run this peer knows (None: no run known)


def new_run_id() -> str:
    """A run's nonce: 64 random bits, in hex."""
    return os.urandom(8).hex()  # what secrets.token_hex(8) does, without loading hashlib/OpenSSL via hmac


def new_boot_id() -> int:
    """A writer stream's id: 62 random bits, never 0 (0 is an unnumbered, older writer)."""
    return (int.from_bytes(os.urandom(8), "big") >> 2) | 1


def run_of(body: Any) -> tuple[str, str] | None:
    """(mission, run) of a run-scoped body; None for any other (a Utility is checked per value)."""
    if isinstance(body, RUN_SCOPED) and body.mission:
        return body.mission, body.run
    return None


def foreign_run(body: Any, known: RunOf) -> str | None:
    """Why ``body`` is about another run than the one this peer knows (None: it is not). A mission
    with no known run passes (its spec has not come yet: the spec's arrival sorts them out)."""
    if isinstance(body, MissionSpec):
        return None  # a spec *is* its run; the coordinator decides what a new one means
    if isinstance(body, Utility):
        for v in body.values:
            run = known(v.mission)
            if run is not None and v.run != run:
                return f"utility of {body.robot} for run {v.run or '-'} of {v.mission}, not run {run or '-'}"
        return None
    mr = run_of(body)
    if mr is None:
        return None
    run = known(mr[0])
    if run is None or mr[1] == run:
        return None
    return f"{type(body).__name__} of run {mr[1] or '-'} of {mr[0]}, not run {run or '-'} (another run, or a replay)"


def strip(body: Any) -> Any:
    """``body`` without its run (what a peer keeps inside: one run per mission at a time)."""
    if isinstance(body, Utility):
        if any(v.run for v in body.values):
            return dataclasses.replace(body, values=tuple(dataclasses.replace(v, run="") for v in body.values))
        return body
    if isinstance(body, RUN_SCOPED) and body.run:
        return dataclasses.replace(body, run="")
    return body


def stamp(body: Any, known: RunOf) -> Any:
    """``body`` with the run this peer knows for its mission (unchanged when it knows none, or
    the body names no mission)."""
    if isinstance(body, Utility):
        runs = [known(v.mission) for v in body.values]
        if any(r for r in runs):
            return dataclasses.replace(body, values=tuple(
                v if r is None else dataclasses.replace(v, run=r) for v, r in zip(body.values, runs, strict=True)))
        return body
    if isinstance(body, RUN_SCOPED) and body.mission:
        run = known(body.mission)
        if run is not None and body.run != run:
            return dataclasses.replace(body, run=run)
    return body


class _Stream:
    __slots__ = ("high", "seen")

    def __init__(self, seq: int) -> None:
        self.high = seq
        self.seen = 1  # bit i: high - i was taken


class Streams:
    """Per (key, origin, boot): the publications taken so far (a sliding window). Not thread-safe.

    Keyed by the key as well as the origin, so a writer that forges another's origin on keys
    it may write poisons only those keys' streams, never the other's own keys."""

    def __init__(self, window: int = WINDOW, max_streams: int = MAX_STREAMS, *,
                 numbered: frozenset[str] = frozenset()) -> None:
        """``numbered``: origins whose every publication carries a boot (the fleet's robots, the
        supervisor): an unnumbered one in their name is refused, not waved through."""
        if window < 1 or max_streams < 1:
            raise ValueError(f"Streams needs window >= 1 and max_streams >= 1, got {window}, {max_streams}")
        self.numbered = numbered
        self.window = window
        self.max_streams = max_streams
        self._streams: OrderedDict[tuple[str, str, int], _Stream] = OrderedDict()
        self.replayed: Counter[str] = Counter()  # origin -> publications refused as replays
        self.evicted = 0

    def admit(self, key: str, origin: str, boot: int, seq: int) -> str | None:
        """None when (boot, seq) is new on ``key`` from ``origin`` (and it is now taken), else why not.
        Boot 0 (an older writer that numbers nothing) passes, but not in a ``numbered`` origin's name."""
        if boot == 0:
            if origin in self.numbered:
                self.replayed[origin] += 1
                return f"a publication of {origin} without its boot id (its proxy numbers every one): a replay or a forgery"
            return None
        sk = (key, origin, boot)
        st = self._streams.get(sk)
        if st is None:
            self._streams[sk] = _Stream(seq)
            while len(self._streams) > self.max_streams:
                self._streams.popitem(last=False)
                self.evicted += 1
            return None
        self._streams.move_to_end(sk)
        if seq > st.high:
            shift = seq - st.high
            st.seen = ((st.seen << shift) | 1) & ((1 << self.window) - 1) if shift < self.window else 1
            st.high = seq
            return None
        back = st.high - seq
        if back >= self.window:
            self.replayed[origin] += 1
            return f"seq {seq} of {origin} (boot {boot:x}) is {back} behind its latest on this key: too old, a replay"
        if st.seen >> back & 1:
            self.replayed[origin] += 1
            return f"seq {seq} of {origin} (boot {boot:x}) was taken already: a replay"
        st.seen |= 1 << back
        return None
