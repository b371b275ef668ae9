"""The coordinator's state and the values it is made of (no I/O, no clock, no logging)."""

from __future__ import annotations

import functools
import math
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import TYPE_CHECKING, Any

from ...kb.model import Mission, Robot, default_liars
from ...limits import MAX_ACTIVE_MISSIONS, MAX_UNKNOWN_MISSIONS
from ...wire.messages import Claim, DeviceState, MissionSpec, Mode, Record
from ..claims import ClaimTable
from ..effects import Log, LogLevel
from ..records import RunRecord

if TYPE_CHECKING:
    from ...security.signing import SpecIssuers

__all__ = ["Params", "Phase", "State", "REMOVED", "ADDED"]


def _changes(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Marks a call that may change what the snapshot and the answers show: it bumps ``version``."""

    @functools.wraps(fn)
    def call(self: State, *args: Any, **kw: Any) -> Any:
        self.version += 1
        return fn(self, *args, **kw)

    return call


# the detail of the LEFT / JOINED event a robot publishes when the operator removes or adds it
REMOVED = "removed by the operator"
ADDED = "added by the operator"


@dataclass(frozen=True, slots=True)
class Params:
    """Timing (in the coordinator's clock seconds) and membership."""

    fleet: frozenset[str]  # robot ids that count (the fleet file's)
    fence_s: float = 1.0  # after this long without quorum, abandon own jobs
    orphan_wait_s: float = 11.0  # a left holder's work is re-auctioned after this (lease + fence)
    republish_s: float = 4.0  # own held claims are republished this often
    resync_s: float = 1.0  # joins within this window share one re-read of the claims
    request_expiry_s: float = 60.0  # a request whose answer never came back is forgotten after this
    # Dead process or silent cut (docs/design.md): a robot whose token went while the last message
    # heard from it is younger than ``closed_s`` left by a close (its links closed: a dead process);
    # its work is re-auctioned ``closed_wait_s`` after (the holder's pause time plus a margin), not
    # after ``orphan_wait_s``.  The host sets closed_s below the lease by the most a message can lag
    # behind its link; 0 (the default) treats every departure as a silent cut.
    closed_s: float = 0.0
    closed_wait_s: float = 0.0
    # jobs that were not ticked for this long (a frozen process, a stalled host) stand still until
    # the claims are re-read: meanwhile the others may have declared this robot dead; 0: never
    stall_s: float = 0.0
    # Liveness is token and status (docs/design.md "Liveness: token and status"): a robot whose
    # token exists is live only while its status was heard (or its token appeared) within
    # ``silent_s``; a token still there ``ghost_s`` after its robot's last status is reported as a
    # second copy of it (no process keeps its own token a lease past its last message); 0: off
    silent_s: float = 0.0
    ghost_s: float = 0.0
    # lying members tolerated: a relayed spec or claim this robot cannot check needs liars + 1
    # relayers (None: the fleet file's default, kb.model.default_liars)
    liars: int | None = None
    entries: tuple[Robot, ...] = ()  # the fleet file's robots: a bid is capped at what its entry makes possible
    # with --secure: whose signed specs count (the fleet CA and the supervisor's and operators' ids);
    # every spec, put or relayed, must carry a valid seal of theirs.  None (plain mode): origin checks only
    issuers: SpecIssuers | None = None

    def __post_init__(self) -> None:
        if not self.fleet:
            raise ValueError("a coordinator needs the fleet's robot ids (Params.fleet is empty)")
        object.__setattr__(self, "fleet", frozenset(self.fleet))  # set tests on every claim heard
        if self.liars is None:
            object.__setattr__(self, "liars", default_liars(len(self.fleet)))
        if not (isinstance(self.liars, int) and 0 <= self.liars < len(self.fleet)):
            raise ValueError(f"Params.liars must be a whole number from 0 to {len(self.fleet) - 1}, got {self.liars!r}")
        for name in ("fence_s", "orphan_wait_s", "republish_s", "resync_s", "request_expiry_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"Params.{name} must be a positive number of seconds, got {v!r}")
        for name in ("closed_s", "closed_wait_s", "stall_s", "silent_s", "ghost_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"Params.{name} must be zero (off) or a positive number of seconds, got {v!r}")
        if self.closed_s > 0 and not 0 < self.closed_wait_s <= self.orphan_wait_s:
            raise ValueError(
                f"Params.closed_wait_s ({self.closed_wait_s}) must be positive and at most orphan_wait_s "
                f"({self.orphan_wait_s}) when closed_s is set: give it the holder's pause time plus a margin"
            )
        if self.ghost_s and not self.ghost_s > self.silent_s > 0:
            raise ValueError(
                f"Params.ghost_s ({self.ghost_s}) needs silent_s set and must exceed it ({self.silent_s}): "
                "give it the lease plus a margin over the silence bound"
            )
        if self.orphan_wait_s <= self.fence_s:
            raise ValueError(
                f"Params.orphan_wait_s ({self.orphan_wait_s}) must exceed fence_s ({self.fence_s}): "
                "give it the lease plus the fencing delay"
            )

    @property
    def quorum(self) -> int:
        return len(self.fleet) // 2 + 1

    @property
    def done_quorum(self) -> int:
        """Acceptances a finish needs: any two such sets share more than ``liars`` robots, so an
        honest robot is in both (a liar in every majority cannot make two finishes of one
        sub-task each look accepted).  A majority when ``liars`` is 0; 4 of 5 with one liar."""
        return max(self.quorum, -(-(len(self.fleet) + int(self.liars or 0) + 1) // 2))

    def bound(self, rid: str, mission: Mission, subtask: str) -> float:
        """The most utility (or fitness) robot ``rid`` can offer for a sub-task: its fleet entry with a
        full battery, standing at the sub-task (inf without an entry: nothing to bound it by)."""
        return _bound(self.entries, rid, mission, subtask)


@functools.lru_cache(maxsize=4096)
def _bound(entries: tuple[Robot, ...], rid: str, mission: Mission, subtask: str) -> float:
    from ... import ruta
    from ...kb.model import Pose

    entry = next((r for r in entries if r.id == rid), None)
    if entry is None:
        return math.inf
    st = mission.subtask(subtask)
    at = Pose(*st.location) if st.location is not None else entry.pose
    return ruta.fitness(replace(entry, battery_mah=entry.capacity_mah, pose=at), st, mission) * (1 + 1e-6)


class Phase(StrEnum):
    PLANNING = "planning"  # waiting for the initial plan
    RUNNING = "running"
    OBSERVING = "observing"  # this robot takes no part (not in the mission's robots)
    COMPLETE = "complete"
    STOPPED = "stopped"


_ACTIVE = frozenset({Phase.PLANNING, Phase.RUNNING, Phase.OBSERVING})


@dataclass(slots=True)
class _Run:
    spec: MissionSpec
    phase: Phase
    utilities: dict[str, tuple[float, float]] = field(default_factory=dict)  # own: sid -> (u, f)
    record: RunRecord | None = None
    gathering: int = 0  # token of the gather in flight
    last_gather: float = -math.inf
    planning_since: float = 0.0
    last_retry: dict[str, float] = field(default_factory=dict)
    orphan_since: dict[str, float] = field(default_factory=dict)
    # sid -> (the epoch its last crash or overrun call was about, when): a call the bidders veto
    # comes back at once, so the next one for the same claim waits a t_out (a decision moves the epoch)
    called: dict[str, tuple[int, float]] = field(default_factory=dict)
    pools: dict[str, frozenset[str]] = field(default_factory=dict)  # sid -> who may hold it (a memo of the spec)

    def pool(self, sid: str, fleet: frozenset[str]) -> frozenset[str] | None:
        """The robots that may hold sub-task ``sid`` (None: the mission has no such sub-task)."""
        got = self.pools.get(sid)
        if got is None:
            m = self.spec.mission
            try:
                st = m.subtask(sid)
            except KeyError:
                return None  # not kept: a writer inventing ids must not grow the memo
            got = self.pools[sid] = frozenset(st.allowed or m.robots or fleet)
        return got

    @property
    def centralized(self) -> bool:
        return self.spec.mode == Mode.CENTRALIZED

    @property
    def active(self) -> bool:
        return self.phase in _ACTIVE  # checked for every claim a robot hears


@dataclass(frozen=True, slots=True)
class _Auction:
    mission: str
    subtask: str
    reason: str
    exclude: frozenset[str]
    add: bool
    old: Claim | None
    own: bool  # a hand-over of this robot's own sub-task


@dataclass(frozen=True, slots=True)
class _Drop:
    """A claim applied here that took work from holders who did not give it up (a crash or an
    overrun auction), and the claim it replaced: what a dropped holder's return re-checks."""

    new: Claim
    old: Claim
    writer: str  # who wrote ``old`` here
    dropped: frozenset[str]


@dataclass(slots=True)
class _Dispute:
    """A claim re-read because a holder it dropped came back: what the re-read's answers said."""

    drop: _Drop
    held_old: set[str] = field(default_factory=set)  # fleet robots whose last answer relayed the claim replaced
    held_new: set[str] = field(default_factory=set)  # those whose last answer relayed the new one
    answered: set[str] = field(default_factory=set)  # all that answered for the key


def _moved(new: float, old: float) -> bool:
    """Has a fitness changed enough to tell the others (2 %, or eligibility)?"""
    if (new > 0) != (old > 0):
        return True
    return abs(new - old) > 0.02 * max(abs(old), 1e-12)


class State:
    """The fields every part of the coordinator shares.  Not thread-safe: the host serialises calls."""

    def __init__(self, robot: Robot, params: Params) -> None:
        if robot.id not in params.fleet:
            raise ValueError(f"robot {robot.id} is not in the fleet ({', '.join(sorted(params.fleet))})")
        self.rid = robot.id
        self.robot = robot
        self.view = robot
        self.p = params
        self.claims = ClaimTable()
        self.writers: dict[tuple[str, str], str] = {}  # who wrote the current claim
        self.runs: dict[str, _Run] = {}
        self.records: dict[str, Record] = {}
        self.live: set[str] = {robot.id}  # fleet robots live here: token and status (membership)
        self.tokens: set[str] = set()  # fleet robots (not this one) whose liveliness token exists
        self._token_at: dict[str, float] = {}  # fleet robot -> when its token last appeared
        self.ghosts: Counter[str] = Counter()  # fleet robot -> times its token outlived it (a copy held)
        self._ghosted: set[str] = set()  # robots whose present token is reported as a copy
        self.heard: dict[str, float] = {}  # fleet robot -> when the host last heard a message from it
        self.left: dict[str, tuple[float, bool]] = {}  # fleet robot -> (when its token went, by a close?)
        self._last_tick: float | None = None
        self._awake_since = -math.inf  # the end of its own last freeze (a tick after stall_s): the watches restart
        # robots counted silent that were heard again (a false silence): (how many in a row, when the
        # last was); each doubles that robot's silence bound, up to 2**MAX_SILENT_DOUBLINGS, until it
        # has been heard without one for SILENT_FORGET_BOUNDS plain bounds (Membership._extra_silent_s)
        self._false_silences: dict[str, tuple[int, float]] = {}
        # check_live has nothing to do before this (-inf: a sign of life, a token or the live set moved)
        self._live_due = -math.inf
        self.jobs: dict[tuple[str, str], int] = {}  # running: key -> epoch
        self.cut_off = False
        self._inflight: dict[int, _Auction] = {}
        self._handing_over: set[tuple[str, str]] = set()
        self._handover_why: dict[tuple[str, str], str] = {}  # the reason a hand-over's retries give
        self.removed = False  # out of service (the operator's remove): bids for nothing, is given nothing
        # robots seen to overrun a sub-task (held past OVERRUN_FACTOR x its duration, unfinished), and
        # when each became one here: left out of auctions until an operator restores them
        self._suspected_at: dict[str, float] = {}
        self._suspect_of: dict[str, tuple[str, str]] = {}  # the sub-task each suspect overran
        self._held_since: dict[tuple[str, str], tuple[int, str, float]] = {}  # key -> (epoch, first holder, since)
        self._overran: set[tuple[str, str]] = set()  # its own work it overran (it then takes the re-auction)
        self._rewatched: set[tuple[tuple[str, str], str]] = set()  # (key, holder) watches restarted on a return
        self._doubted: dict[tuple[str, str], set[tuple[int, str]]] = {}  # its jobs' claims it re-read for
        self._dropped: dict[tuple[str, str], _Drop] = {}  # current claims that took work from live-less holders
        self._disputes: dict[tuple[str, str], _Dispute] = {}  # claims re-read as a holder they dropped came back
        self.unrunnable: set[str] = set()  # behaviours this machine cannot load: it bids for none of their sub-tasks
        self._reassign = False  # and hands over what it holds
        self._helping: set[tuple[tuple[str, str], tuple[str, ...]]] = set()  # (key, holders) helped
        self._accepted: dict[tuple[str, str], tuple[int, tuple[str, ...]]] = {}  # finishes this robot accepted
        # crash auctions it answered without a veto, until their outcome can have come:
        # key -> (epoch decided from, holders it vouched gone, caller, until)
        self._vouched: dict[tuple[str, str], tuple[int, frozenset[str], str, float]] = {}
        # DONE claims heard, each its writer's own acceptance of a finish: key -> (epoch, holders) -> writers
        # (writer -> whether it said it counted a majority's)
        self._acks: dict[tuple[str, str], dict[tuple[int, tuple[str, ...]], dict[str, bool]]] = {}
        # catch-up answers this robot cannot check, until liars + 1 fleet robots relayed the same one
        self._witnessed: OrderedDict[object, set[str]] = OrderedDict()
        self._finished: dict[tuple[str, str], int] = {}  # finished jobs awaiting confirmation: key -> epoch
        self._confirming: dict[int, tuple[str, str]] = {}
        self._asked_at: dict[int, float] = {}  # token -> when asked (a host that never answers is forgotten)
        self._token = 0
        self._unfresh_since: float | None = None
        self._quorum_since = -math.inf  # since when it has had its quorum without a break
        self._resyncing = False
        self._last_republish = -math.inf
        self._resync_at: float | None = None
        # what the re-read at _resync_at asks: the robots that came meanwhile, or everyone
        self._came_since: set[str] = set()
        self._reread_all = False
        self._asked_spec: dict[str, float] = {}
        self._ended: dict[str, float] = {}
        self._past_runs: OrderedDict[tuple[str, str], None] = OrderedDict()  # (mission, run) replaced by a newer run
        self._unknown: OrderedDict[str, None] = OrderedDict()  # missions with claims, no spec yet
        self._last_unknown_catchup = -math.inf
        self._lag_unknown = ""  # the latest unknown mission a fleet robot's refused claim named
        self._unverified: set[str] = set()  # missions a refused-but-plausible claim said we lag behind on
        self._catching_up: dict[str, float] = {}  # mission -> when its CatchUp went out (until the host answers)
        self._was_paused = False  # the jobs stood still at the last tick (wheels stopped once)
        self.overridden: frozenset[str] = frozenset()  # devices a remote HAL client holds the lock of
        self.failed: dict[str, DeviceState] = {}  # fleet devices known not ok (they leave the view)
        self.evicted: Counter[str] = Counter()  # what bounded tables dropped, by table
        # bumped by every call that may change snapshot(), known_specs(), answerable_claims() or
        # records: a host rebuilds what its queryables answer with only when it moved
        self.version = 0

    @property
    def suspects(self) -> frozenset[str]:
        """The robots this one holds suspect (:meth:`Timers._watch_overrun`)."""
        return frozenset(self._suspected_at)

    def overrun_margin(self, mid: str) -> float:
        """How long after suspecting a holder the auctioneer re-auctions its work: every robot's own
        watch started when it learned the claim or its predecessor's finish, a round trip apart,
        and must have fired too before the bidders and receivers take the overrun."""
        return 2 * self.runs[mid].spec.mission.gains.t_out + self.p.resync_s

    def _say(self, level: LogLevel, fmt: str, *args: Any) -> Log:
        """A log line about this robot (the host logs it)."""
        return Log(level, "%s: " + fmt, (self.rid, *args))

    def _running(self) -> tuple[str, ...]:
        return tuple(sorted(mid for mid, r in self.runs.items() if r.active))

    def _note_asked(self, mid: str, now: float) -> None:
        self._asked_spec[mid] = now
        while len(self._asked_spec) > MAX_ACTIVE_MISSIONS + MAX_UNKNOWN_MISSIONS:
            del self._asked_spec[next(iter(self._asked_spec))]

    def _drop_mission(self, mid: str) -> None:
        """Everything kept about a mission, but its record."""
        self.runs.pop(mid, None)
        self.claims.forget(mid)
        self._overran = {k for k in self._overran if k[0] != mid}
        self._rewatched = {w for w in self._rewatched if w[0][0] != mid}
        for table in (self.writers, self._accepted, self._vouched, self._acks, self._held_since, self._doubted,
                      self._dropped, self._disputes):
            for k in [k for k in table if k[0] == mid]:
                del table[k]
        self._ended.pop(mid, None)
        self._asked_spec.pop(mid, None)
        self._unknown.pop(mid, None)

