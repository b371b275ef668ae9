"""What the coordinator asks its host to do: effects, as plain immutable values.

The coordinator (:mod:`.coordinator`) never does I/O.  Each handler returns a
list of effects; the proxy (:mod:`.proxy`) carries them out on Zenoh and the
HAL, and the deterministic simulator (:mod:`ubswarm_mesh.chaos`) carries them
out on a simulated network.  Results that take time (the replies to a call for
bids, a gathering of utilities) come back to the coordinator as handler calls
carrying the effect's ``token``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = [
    "Effect",
    "Publish",
    "CallForBids",
    "Gather",
    "CatchUp",
    "StartJob",
    "StopJob",
    "Journal",
]


@dataclass(frozen=True, slots=True)
class Publish:
    """Publish a wire body (claim, round, event, utility, progress, record) on its key."""

    body: Any


@dataclass(frozen=True, slots=True)
class CallForBids:
    """Ask every live robot for a bid on (mission, sub-task); answer with ``on_bids(token, ...)``.

    ``expected``: the robots whose bids end the call early; ``timeout_s`` is
    the mission's t_out in clock seconds (the host may floor it in wall time).
    """

    token: int
    mission: str
    subtask: str
    reason: str
    expected: frozenset[str]
    timeout_s: float
    dead: frozenset[str] = frozenset()  # a crash auction: the holders the caller thinks dead


@dataclass(frozen=True, slots=True)
class Gather:
    """Collect every robot's shared utilities for ``mission``; answer with ``on_gathered(token, table)``."""

    token: int
    mission: str
    expected: frozenset[str]
    timeout_s: float


@dataclass(frozen=True, slots=True)
class CatchUp:
    """Re-read what others know: running missions' specs, every claim, finished records.

    ``mission`` set: only that mission's spec is needed (a claim or bid named a
    mission this robot has not heard of).
    """

    mission: str = ""


@dataclass(frozen=True, slots=True)
class StartJob:
    """Start carrying out a held sub-task through the HAL (a behaviour)."""

    mission: str
    subtask: str
    epoch: int
    holders: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class StopJob:
    """Stop the job on (mission, sub-task), if one runs."""

    mission: str
    subtask: str
    reason: str = ""


@dataclass(frozen=True, slots=True)
class Journal:
    """One line of the claims event log (:mod:`.eventlog`): claim, release, done, lost,
    declared_dead, alive."""

    action: str
    mission: str = ""
    subtask: str = ""
    epoch: int = 0
    holders: tuple[str, ...] = ()


Effect = Publish | CallForBids | Gather | CatchUp | StartJob | StopJob | Journal
