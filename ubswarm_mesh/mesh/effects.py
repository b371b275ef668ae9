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
from enum import IntEnum, StrEnum
from typing import Any

from ..keys import NAME_RE
from ..wire.messages import CallReason  # the one list of call reasons (re-exported for the mesh)

__all__ = [
    "Call",
    "CallReason",
    "Effect",
    "Publish",
    "CallForBids",
    "Confirm",
    "Gather",
    "CatchUp",
    "StartJob",
    "StopJob",
    "Journal",
    "Refusal",
    "Refused",
    "LogLevel",
    "Log",
    "StopWheels",
    "HostCommand",
    "PublishDevices",
    "refusals",
]


@dataclass(frozen=True, slots=True)
class Call:
    """What a call for bids (or a confirmation, or a gathering) says about itself.

    Travels as the get's payload, ``reason|caller|epoch|holders|dead`` in ASCII;
    anything malformed reads as a call with no reason.
    """

    reason: str
    caller: str = ""
    epoch: int = 0  # "done": the epoch being finished
    holders: tuple[str, ...] = ()  # "done": its holders
    dead: frozenset[str] = frozenset()  # "crash": the holders the caller thinks dead

    def encode(self) -> bytes:
        return "|".join((self.reason, self.caller, str(self.epoch), ",".join(self.holders),
                         ",".join(sorted(self.dead)))).encode("ascii")

    @classmethod
    def decode(cls, payload: bytes | None) -> Call:
        if not payload or len(payload) > 4096:
            return cls("")
        try:
            parts = payload.decode("ascii").split("|")
        except UnicodeDecodeError:
            return cls("")
        if len(parts) != 5 or not parts[2].isdigit():
            return cls(parts[0][:32] if len(parts) == 1 else "")
        names = [n for n in (*parts[3].split(","), *parts[4].split(","), parts[1]) if n]
        if any(not NAME_RE.fullmatch(n) for n in names):
            return cls("")
        return cls(parts[0][:32], parts[1], int(parts[2]), tuple(h for h in parts[3].split(",") if h),
                   frozenset(d for d in parts[4].split(",") if d))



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
    call: Call
    expected: frozenset[str]
    timeout_s: float


@dataclass(frozen=True, slots=True)
class Confirm:
    """Ask every live robot whether (mission, sub-task) at ``epoch`` is still ours to finish;
    answer with ``on_confirmed(token, bids)``.  A majority of answers and no veto commit
    the DONE claim, so a holder cut off from the majority never declares done."""

    token: int
    mission: str
    subtask: str
    call: Call  # reason "done", with the epoch and holders being finished
    expected: frozenset[str]
    timeout_s: float


@dataclass(frozen=True, slots=True)
class Gather:
    """Collect every robot's shared utilities for ``mission``; answer with ``on_gathered(token, table)``."""

    token: int
    mission: str
    call: Call  # reason "plan": robots that do not take the caller for the auctioneer do not answer
    expected: frozenset[str]
    timeout_s: float


@dataclass(frozen=True, slots=True)
class CatchUp:
    """Re-read what others know: running missions' specs, every claim, finished records.

    ``mission`` set: only that mission's spec and claims (a claim named a mission
    this robot has not heard of, or a vetoed crash auction).  ``records``: the
    missions whose records to fetch (``None``: every record; a start, when this
    robot knows nothing yet).  A re-read after a join or a heal names the
    missions still running here, the only ones that may have ended elsewhere
    unseen: every proxy asking every other for all its records (up to 64 each)
    after each join made a burst that slowed a crash auction by up to a second.
    ``only``: ask these robots alone (the re-read after first joins: what robots
    there for the first time know); ``None``: every robot.
    """

    mission: str = ""
    records: tuple[str, ...] | None = None
    only: frozenset[str] | None = None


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


class Refusal(StrEnum):
    """Why the coordinator refused an input (the host counts refusals by reason)."""

    STRANGER = "stranger"  # a robot (holder, writer, caller) that is not in the fleet
    MALFORMED = "malformed"  # an epoch out of range, no holder, a holder twice, no such sub-task, a bad argument
    NOT_ALLOWED = "not_allowed"  # a holder the mission or sub-task does not allow
    ENDED = "ended"  # a claim of a mission that ended
    NOT_WRITER = "not_writer"  # written by neither the holder nor the auctioneer (or in this robot's name)
    LAGGING = "lagging"  # cannot be checked against the history known here (a re-read follows)
    SUPERVISOR = "supervisor"  # what the supervisor may not do (decentralized, done, wrong epoch, assign)
    ORIGIN = "origin"  # a spec or command from someone who may not send it
    TARGET = "target"  # a command for another robot
    OUT_OF_SERVICE = "out_of_service"  # an assign to a robot the operator removed
    FULL = "full"  # a bounded table is full (missions, sub-tasks, claims of unknown missions)
    SPEED = "speed"  # a mission running at another clock speed than this robot's
    SIGNATURE = "signature"  # with --secure: a spec without a valid seal of the supervisor or an operator


@dataclass(frozen=True, slots=True)
class Refused:
    """The input was refused and changed nothing: the host drops it and counts it by ``reason``.
    ``report``: also worth an error event (a mistake an operator must fix, not a stray message)."""

    reason: Refusal
    detail: str
    report: bool = False


class LogLevel(IntEnum):
    """The standard logging levels, so the core need not import logging."""

    DEBUG = 10
    INFO = 20
    WARNING = 30
    ERROR = 40


@dataclass(frozen=True, slots=True)
class Log:
    """A line for the host's log (the core does not log): ``fmt % args``, formatted only if logged."""

    level: LogLevel
    fmt: str
    args: tuple[Any, ...] = ()

    @property
    def text(self) -> str:
        return self.fmt % self.args if self.args else self.fmt


@dataclass(frozen=True, slots=True)
class StopWheels:
    """Stand still now (the jobs pause: no quorum, or someone else drives)."""

    reason: str


@dataclass(frozen=True, slots=True)
class HostCommand:
    """An operator's command the host carries out itself: a device fault injected, restored, a
    battery drained (on the HAL), or a kill (the process).  ``args``: the command's arguments."""

    action: Any  # wire.messages.Action
    args: tuple[tuple[str, str], ...] = ()
    origin: str = ""


@dataclass(frozen=True, slots=True)
class PublishDevices:
    """Publish this robot's device inventory (the host scans; the coordinator's ``failed`` marks health)."""


def refusals(effects: list[Effect]) -> list[Refused]:
    """The refusals among ``effects``."""
    return [e for e in effects if isinstance(e, Refused)]


Effect = Publish | CallForBids | Confirm | Gather | CatchUp | StartJob | StopJob | Journal | Refused | Log | StopWheels | HostCommand | PublishDevices
