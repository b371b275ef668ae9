"""Message category x priority -> Zenoh QoS, as plain data (docs/design.md "Wire format").

We let Zenoh do the QoS work (its priority queues, express batching,
congestion control and reliability) instead of re-implementing it.

===========  =======================  =======  ==========  ========
category     Zenoh priority           express  congestion  reliable
===========  =======================  =======  ==========  ========
simple       the message's            no       block       yes
realtime     the message's, raised    yes      drop        yes
             to at least
             INTERACTIVE_HIGH (2)
stream       the message's            no       drop        no
===========  =======================  =======  ==========  ========

Why:

* **simple** carries the low-rate state changes the allocation is built on:
  commands, claims, events, bids, rounds, mission specs.  Losing one can stall
  or split a mission, and they are small and rare, so the publisher *blocks*
  under congestion rather than drop them, reliably.
* **realtime** is only worth anything before its deadline, and the receiver
  drops it after that anyway, so blocking the sender (often a control loop)
  would be pure loss: it is sent *express* (no batching delay) at a high
  priority and *dropped* under congestion.  Its priority is raised to at least
  INTERACTIVE_HIGH so that it overtakes data; REAL_TIME (1) stays for messages
  raised to it explicitly.
* **stream** samples (status, telemetry) are superseded by the next one at the
  stream's rate: they may be dropped under congestion and sent best-effort,
  batched with other traffic.

A message's raised priority (``Priority`` mirrors Zenoh's 1..7) is kept as the
Zenoh priority in every category; realtime only raises it further.

This module never imports zenoh at import time; :func:`zenoh_put_options` and
:func:`zenoh_publisher_options` import it when called.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from .messages import Category, Envelope, Priority

__all__ = [
    "QosSpec",
    "REALTIME_FLOOR",
    "qos_for",
    "qos_for_envelope",
    "zenoh_put_options",
    "zenoh_publisher_options",
]

Congestion = Literal["drop", "block"]

REALTIME_FLOOR = Priority.INTERACTIVE_HIGH


@dataclass(frozen=True, slots=True)
class QosSpec:
    """Zenoh QoS as plain data: priority 1 (highest) .. 7, express, congestion, reliability."""

    priority: int
    express: bool
    congestion: Congestion
    reliable: bool

    def __post_init__(self) -> None:
        if type(self.priority) is not int or not 1 <= self.priority <= 7:
            raise ValueError(
                f"QoS priority must be an int 1..7 (1 is highest), got {self.priority!r}"
            )
        if self.congestion not in ("drop", "block"):
            raise ValueError(f"QoS congestion must be 'drop' or 'block', got {self.congestion!r}")


def qos_for(category: Category, priority: Priority) -> QosSpec:
    """The QoS a message of ``category`` sent at ``priority`` travels with (see module table)."""
    p = int(Priority(priority))
    match Category(category):
        case Category.SIMPLE:
            return QosSpec(priority=p, express=False, congestion="block", reliable=True)
        case Category.REALTIME:
            return QosSpec(
                priority=min(p, int(REALTIME_FLOOR)), express=True, congestion="drop", reliable=True
            )
        case Category.STREAM:
            return QosSpec(priority=p, express=False, congestion="drop", reliable=False)
    raise AssertionError(f"unhandled category {category!r}")  # pragma: no cover


def qos_for_envelope(env: Envelope) -> QosSpec:
    return qos_for(env.category, env.priority)


def zenoh_put_options(spec: QosSpec) -> dict[str, Any]:
    """Keyword arguments for ``Session.put``, ``Session.get`` and ``Query.reply``.

    Those calls take no reliability (only publishers do): use
    :func:`zenoh_publisher_options` for a declared publisher.
    """
    import zenoh  # lazy: this module stays importable and pure without zenoh loaded

    return {
        "priority": getattr(zenoh.Priority, Priority(spec.priority).name),  # names match Zenoh's
        "express": spec.express,
        "congestion_control": (
            zenoh.CongestionControl.BLOCK
            if spec.congestion == "block"
            else zenoh.CongestionControl.DROP
        ),
    }


def zenoh_publisher_options(spec: QosSpec) -> dict[str, Any]:
    """Keyword arguments for ``Session.declare_publisher`` (adds reliability)."""
    import zenoh

    opts = zenoh_put_options(spec)
    opts["reliability"] = (
        zenoh.Reliability.RELIABLE if spec.reliable else zenoh.Reliability.BEST_EFFORT
    )
    return opts
