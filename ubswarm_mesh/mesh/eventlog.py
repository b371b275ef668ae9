"""The claims event log, and the invariants a run must keep.

Every proxy appends what it does with claims to its own file, one JSON object
per line::

    {"t": 12.5, "proxy": "R2", "action": "claim", "robot": "R2", "mission": "m1",
     "subtask": "pull", "epoch": 3, "holders": ["R2", "R4"]}

``claim``, ``release``, ``done`` and ``lost`` are about the writer itself
(``robot == proxy``).  A claim names the *whole* holder set of its epoch, so a
multi-robot sub-task has one holder set per epoch, and any change to that set
is a new epoch.  ``declared_dead`` and ``alive`` are what the writer concluded
about another proxy (``robot``); they carry no mission.

Each line is written with one ``write(2)`` on an ``O_APPEND`` descriptor, so a
``kill -9`` loses at most the line in flight, and the reader skips a
truncated last line.

The checkers are pure; they replay a merged log against the injected faults
(:class:`Fault`) and return a :class:`Report` listing every violation:

(a) :func:`check_exclusive`: one holder set at a time: no two different
    holder sets of one epoch, and nobody still holding an older epoch whose
    holder set the newer one dropped;
(b) :func:`check_settled`: a given time after the last fault, every sub-task
    of a live mission has exactly one holder set, all of whose members are
    live and hold it;
(c) :func:`check_not_lost`: at the end, every sub-task is done or held by a
    live proxy;
(d) :func:`check_no_false_death`: nobody was declared dead unless it (or the
    observer) had crashed or was partitioned shortly before.

A crashed proxy holds nothing: a crash fault clears its claims in the replay;
once restarted it must claim again.
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from ..errors import EventLogError, InvalidNameError
from ..faults import Fault, FaultKind  # the one fault type; re-exported for the checkers' callers
from ..keys import check_name

__all__ = [
    "ClaimAction",
    "ClaimEvent",
    "EventLogWriter",
    "read_log",
    "merge_logs",
    "FaultKind",
    "Fault",
    "ViolationKind",
    "Violation",
    "Report",
    "check_exclusive",
    "check_settled",
    "check_not_lost",
    "check_no_false_death",
    "check_all",
]


class ClaimAction(StrEnum):
    CLAIM = "claim"  # the writer holds (mission, subtask) at epoch, with holders
    RELEASE = "release"  # the writer gave it up
    DONE = "done"  # the writer finished it; terminal for the sub-task
    LOST = "lost"  # the writer learned its claim moved on (it no longer holds)
    DECLARED_DEAD = "declared_dead"  # the writer saw ``robot`` leave (liveliness lost)
    ALIVE = "alive"  # the writer saw ``robot`` (back) alive


_OWN_ACTIONS = frozenset(
    {ClaimAction.CLAIM, ClaimAction.RELEASE, ClaimAction.DONE, ClaimAction.LOST}
)
_FIELDS = ("t", "proxy", "action", "robot", "mission", "subtask", "epoch", "holders")


@dataclass(frozen=True, slots=True)
class ClaimEvent:
    """One line of a proxy's log.  ``holders`` is sorted and, for a claim, contains ``robot``."""

    t: float
    proxy: str
    action: ClaimAction
    robot: str
    mission: str = ""
    subtask: str = ""
    epoch: int = 0
    holders: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        try:
            self._validate()
        except InvalidNameError as e:
            raise EventLogError(f"claim event: {e}") from None

    def _validate(self) -> None:
        if type(self.t) not in (int, float) or not math.isfinite(self.t):
            raise EventLogError(f"claim event: t must be a finite number, got {self.t!r}")
        object.__setattr__(self, "t", float(self.t))
        try:
            object.__setattr__(self, "action", ClaimAction(self.action))
        except ValueError:
            raise EventLogError(
                f"claim event: unknown action {self.action!r}; one of "
                + ", ".join(a.value for a in ClaimAction)
            ) from None
        check_name(self.proxy, "proxy id")
        check_name(self.robot, "robot id")
        if type(self.epoch) is not int or self.epoch < 0:
            raise EventLogError(f"claim event: epoch must be an int >= 0, got {self.epoch!r}")
        holders = tuple(sorted(set(check_name(h, "holder id") for h in self.holders)))
        object.__setattr__(self, "holders", holders)
        if self.action in _OWN_ACTIONS:
            if self.robot != self.proxy:
                raise EventLogError(
                    f"claim event: a {self.action.value} is about the writer; "
                    f"robot {self.robot!r} != proxy {self.proxy!r}"
                )
            check_name(self.mission, "mission id")
            check_name(self.subtask, "sub-task id")
        elif self.mission or self.subtask or self.holders:
            raise EventLogError(
                f"claim event: {self.action.value} names a proxy only, not a mission/sub-task/holders"
            )
        if self.action is ClaimAction.CLAIM and self.robot not in holders:
            raise EventLogError(
                f"claim event: claimant {self.robot!r} is not among holders {list(holders)}"
            )

    def to_json(self) -> str:
        return json.dumps(
            {
                "t": self.t,
                "proxy": self.proxy,
                "action": self.action.value,
                "robot": self.robot,
                "mission": self.mission,
                "subtask": self.subtask,
                "epoch": self.epoch,
                "holders": list(self.holders),
            },
            separators=(",", ":"),
        )

    @classmethod
    def from_json(cls, line: str) -> ClaimEvent:
        try:
            d = json.loads(line)
        except ValueError as e:
            raise EventLogError(f"not JSON: {e}") from None
        if type(d) is not dict:
            raise EventLogError(f"expected a JSON object, got {type(d).__name__}")
        extra = sorted(set(d) - set(_FIELDS))
        if extra:
            raise EventLogError(f"unknown field(s) {', '.join(extra)}")
        missing = [k for k in ("t", "proxy", "action", "robot") if k not in d]
        if missing:
            raise EventLogError(f"missing field(s) {', '.join(missing)}")
        holders = d.get("holders", [])
        if type(holders) is not list:
            raise EventLogError(f"holders must be a list, got {type(holders).__name__}")
        return cls(
            t=d["t"],
            proxy=d["proxy"],
            action=d["action"],
            robot=d["robot"],
            mission=d.get("mission", ""),
            subtask=d.get("subtask", ""),
            epoch=d.get("epoch", 0),
            holders=tuple(holders),
        )


class EventLogWriter:
    """Appends one proxy's claim events to ``path`` (thread-safe, one syscall per line)."""

    def __init__(self, path: str | os.PathLike[str], proxy: str) -> None:
        self.path = Path(path)
        self.proxy = check_name(proxy, "proxy id")
        self._lock = threading.Lock()
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def write(self, event: ClaimEvent) -> ClaimEvent:
        data = (event.to_json() + "\n").encode()
        with self._lock:
            if self._fd is None:
                raise EventLogError(f"{self.path}: event log is closed")
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view) :]
        return event

    def _own(
        self,
        action: ClaimAction,
        t: float,
        mission: str,
        subtask: str,
        epoch: int,
        holders: Iterable[str] = (),
    ) -> ClaimEvent:
        return self.write(
            ClaimEvent(t, self.proxy, action, self.proxy, mission, subtask, epoch, tuple(holders))
        )

    def claim(
        self, t: float, mission: str, subtask: str, epoch: int, holders: Iterable[str] | None = None
    ) -> ClaimEvent:
        """The writer holds (mission, subtask) at ``epoch``; ``holders`` defaults to itself alone."""
        return self._own(
            ClaimAction.CLAIM,
            t,
            mission,
            subtask,
            epoch,
            (self.proxy,) if holders is None else holders,
        )

    def release(self, t: float, mission: str, subtask: str, epoch: int) -> ClaimEvent:
        return self._own(ClaimAction.RELEASE, t, mission, subtask, epoch)

    def done(self, t: float, mission: str, subtask: str, epoch: int) -> ClaimEvent:
        return self._own(ClaimAction.DONE, t, mission, subtask, epoch)

    def lost(self, t: float, mission: str, subtask: str, epoch: int) -> ClaimEvent:
        return self._own(ClaimAction.LOST, t, mission, subtask, epoch)

    def declared_dead(self, t: float, robot: str) -> ClaimEvent:
        return self.write(ClaimEvent(t, self.proxy, ClaimAction.DECLARED_DEAD, robot))

    def alive(self, t: float, robot: str) -> ClaimEvent:
        return self.write(ClaimEvent(t, self.proxy, ClaimAction.ALIVE, robot))

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> EventLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_log(path: str | os.PathLike[str]) -> tuple[ClaimEvent, ...]:
    """All events of one file, in file order.  A truncated last line (killed writer) is skipped."""
    raw = Path(path).read_bytes()
    lines = raw.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            out.append(ClaimEvent.from_json(line.decode()))
        except (EventLogError, UnicodeDecodeError) as e:
            raise EventLogError(f"{path}: line {n}: {e}") from None
    if tail.strip():
        try:
            out.append(ClaimEvent.from_json(tail.decode()))
        except (EventLogError, UnicodeDecodeError):
            pass  # the line in flight when the writer died
    return tuple(out)


def merge_logs(paths: Iterable[str | os.PathLike[str]]) -> tuple[ClaimEvent, ...]:
    """Events of several files by time; ties keep the order of ``paths``, then of lines."""
    indexed = [(e.t, i, j, e) for i, p in enumerate(paths) for j, e in enumerate(read_log(p))]
    indexed.sort(key=lambda x: x[:3])
    return tuple(x[3] for x in indexed)


# --------------------------------------------------------------------------- faults and reports


class ViolationKind(StrEnum):
    DOUBLE_HOLD = "double_hold"  # (a)
    UNSETTLED = "unsettled"  # (b)
    LOST = "lost"  # (c)
    FALSE_DEATH = "false_death"  # (d)


@dataclass(frozen=True, slots=True)
class Violation:
    kind: ViolationKind
    t: float
    detail: str
    mission: str = ""
    subtask: str = ""
    epoch: int | None = None
    robots: tuple[str, ...] = ()

    def __str__(self) -> str:
        where = f" {self.mission}/{self.subtask}" if self.mission else ""
        ep = f" epoch {self.epoch}" if self.epoch is not None else ""
        return f"[{self.kind.value}] t={self.t:g}{where}{ep}: {self.detail}"


@dataclass(frozen=True, slots=True)
class Report:
    violations: tuple[Violation, ...] = ()
    checks: tuple[str, ...] = ()  # which checks ran

    @property
    def ok(self) -> bool:
        return not self.violations

    def of(self, kind: ViolationKind) -> tuple[Violation, ...]:
        return tuple(v for v in self.violations if v.kind == kind)

    def __add__(self, other: Report) -> Report:
        return Report(self.violations + other.violations, self.checks + other.checks)

    def __str__(self) -> str:
        head = f"{len(self.violations)} violation(s) in checks {', '.join(self.checks)}"
        return "\n".join([head, *(f"  {v}" for v in self.violations)])


# --------------------------------------------------------------------------- replay

Belief = tuple[int, tuple[str, ...]]  # (epoch, holders)
Task = tuple[str, str]  # (mission, subtask)


class _Liveness:
    """Down intervals per robot, from the injected faults."""

    def __init__(self, faults: Iterable[Fault]) -> None:
        self.crashed: dict[str, list[tuple[float, float]]] = {}
        self.isolated: dict[str, list[tuple[float, float]]] = {}
        open_: dict[tuple[str, str], float] = {}
        for f in sorted(faults, key=lambda f: f.t):
            kind = FaultKind(f.kind)
            if kind in (FaultKind.CRASH, FaultKind.PARTITION):
                open_.setdefault((f.robot, kind.value), f.t)
            elif kind in (FaultKind.RESTART, FaultKind.HEAL):
                start_kind = FaultKind.CRASH if kind is FaultKind.RESTART else FaultKind.PARTITION
                start = open_.pop((f.robot, start_kind.value), None)
                if start is not None:
                    self._add(start_kind, f.robot, start, f.t)
        for (robot, kind), start in open_.items():
            self._add(FaultKind(kind), robot, start, math.inf)

    def _add(self, kind: FaultKind, robot: str, start: float, end: float) -> None:
        table = self.crashed if kind is FaultKind.CRASH else self.isolated
        table.setdefault(robot, []).append((start, end))

    def live(self, robot: str, t: float) -> bool:
        return not any(a <= t < b for a, b in self.crashed.get(robot, ()))

    def isolated_at(self, robot: str, t: float) -> bool:
        return any(a <= t < b for a, b in self.isolated.get(robot, ()))

    def down_within(self, robot: str, t0: float, t1: float) -> bool:
        """Crashed or partitioned at some time in [t0, t1]."""
        spans = [*self.crashed.get(robot, ()), *self.isolated.get(robot, ())]
        return any(a <= t1 and b >= t0 for a, b in spans)


@dataclass
class _State:
    """Who believes they hold what, at the replay's current time."""

    beliefs: dict[Task, dict[str, Belief]] = field(default_factory=dict)
    done: set[Task] = field(default_factory=set)
    last: dict[Task, ClaimEvent] = field(default_factory=dict)


def _replay(
    events: Iterable[ClaimEvent], faults: Iterable[Fault], st: _State, until: float = math.inf
) -> Iterator[tuple[float, Task]]:
    """Apply events (and crash faults, which clear the crashed proxy's claims) in time order.

    Updates ``st`` and yields (time, task changed) after each step.  At equal times an
    event comes before a fault: a line written at the instant of a kill was written.
    """
    steps: list[tuple[float, int, int, ClaimEvent | Fault]] = [
        (e.t, 0, i, e) for i, e in enumerate(events)
    ]
    steps += [(f.t, 1, i, f) for i, f in enumerate(faults) if FaultKind(f.kind) is FaultKind.CRASH]
    steps.sort(key=lambda s: s[:3])
    for t, _, _, item in steps:
        if t > until:
            break
        if isinstance(item, Fault):
            for task, held in st.beliefs.items():
                if held.pop(item.robot, None) is not None:
                    yield t, task
            continue
        e = item
        if e.action not in _OWN_ACTIONS:
            continue
        task = (e.mission, e.subtask)
        st.last[task] = e
        held = st.beliefs.setdefault(task, {})
        if e.action is ClaimAction.CLAIM:
            held[e.robot] = (e.epoch, e.holders)
        elif e.action is ClaimAction.DONE:
            st.done.add(task)
            held.clear()
        else:
            held.pop(e.robot, None)
        yield t, task


def _final(
    events: Iterable[ClaimEvent], faults: Iterable[Fault], until: float = math.inf
) -> _State:
    st = _State()
    for _ in _replay(events, faults, st, until):
        pass
    return st


def _fmt(holders: Iterable[str]) -> str:
    return "{" + ", ".join(holders) + "}"


def _tasks(missions: Mapping[str, Iterable[str]] | None, st: _State) -> list[Task]:
    if missions is None:
        return sorted(set(st.beliefs) | st.done)
    return [(m, s) for m, subs in missions.items() for s in subs]


# --------------------------------------------------------------------------- checks


def check_exclusive(
    events: Iterable[ClaimEvent], faults: Iterable[Fault] = (), *, tolerance: float = 0.0
) -> Report:
    """(a) One holder set at a time: no two conflicting beliefs about a (mission, sub-task).

    Two proxies' beliefs conflict when they are of the same epoch with
    different holder sets, or of different epochs where the proxy holding the
    older one is not a holder of the newer (a co-holder the new epoch kept,
    after a crash or a call for help, is the same team; anyone else still
    holding the old epoch is a second holder set).  A proxy partitioned by a fault is not counted while it is
    cut off (it has no quorum and stands still).  With ``tolerance`` > 0, only
    conflicts longer than that many seconds count (the fencing delay and a
    claim in flight); 0 counts any.
    """
    events = tuple(events)
    faults = tuple(faults)
    live = _Liveness(faults)
    Key = tuple[Task, Belief, Belief]
    open_: dict[Key, float] = {}
    out: list[Violation] = []
    end = max((e.t for e in events), default=0.0)

    def close(key: Key, t: float) -> None:
        start = open_.pop(key)
        (m, s), (e1, h1), (e2, h2) = key
        if tolerance <= 0 or t - start > tolerance:
            same = e1 == e2
            out.append(
                Violation(
                    ViolationKind.DOUBLE_HOLD,
                    start,
                    (f"holder sets {_fmt(h1)} and {_fmt(h2)} both held it" if same else
                     f"{_fmt(h1)} (epoch {e1}) and {_fmt(h2)} (epoch {e2}) both held it")
                    + f" from t={start:g} to t={t:g} ({t - start:g} s)",
                    m,
                    s,
                    e2,
                    tuple(sorted(set(h1) | set(h2))),
                )
            )

    def conflict(a: tuple[str, Belief], b: tuple[str, Belief]) -> bool:
        (r1, (e1, h1)), (r2, (e2, h2)) = sorted((a, b), key=lambda x: x[1])
        return h1 != h2 if e1 == e2 else r1 not in h2

    st = _State()
    for t, task in _replay(events, faults, st):
        held = sorted((r, b) for r, b in st.beliefs.get(task, {}).items() if not live.isolated_at(r, t))
        now_conflicting = {
            (task, *sorted((a[1], b[1])))
            for i, a in enumerate(held) for b in held[i + 1 :] if conflict(a, b)
        }
        for key in [k for k in open_ if k[0] == task and k not in now_conflicting]:
            close(key, t)
        for key in sorted(now_conflicting):
            open_.setdefault(key, t)
    for key in list(open_):
        close(key, end)
    out.sort(key=lambda v: (v.t, v.mission, v.subtask))
    return Report(tuple(out), ("exclusive",))


def check_settled(
    events: Iterable[ClaimEvent],
    faults: Iterable[Fault],
    *,
    bound: float,
    missions: Mapping[str, Iterable[str]] | None = None,
    at: float | None = None,
) -> Report:
    """(b) ``bound`` seconds after the last fault, each sub-task is settled.

    The instant checked is ``at`` when given, else the last fault's time (with
    no faults, the first event's) plus ``bound``.

    Settled: done, or exactly one holder set believed by live proxies, every
    member of which is live and holds it.  A mission all of whose sub-tasks are
    done is over and not checked.  ``missions`` maps mission id -> sub-task ids
    that must be held (default: every sub-task the log mentions).
    """
    events = tuple(events)
    faults = tuple(faults)
    if at is None:
        last_fault = max((f.t for f in faults), default=min((e.t for e in events), default=0.0))
        at = last_fault + bound
    live = _Liveness(faults)
    st = _final(events, faults, until=at)
    tasks = _tasks(missions, st)
    unfinished = {m for m, s in tasks if (m, s) not in st.done}
    out = []
    for task in tasks:
        m, s = task
        if m not in unfinished or task in st.done:
            continue
        believers = {r: b for r, b in st.beliefs.get(task, {}).items() if live.live(r, at)}
        distinct = sorted(set(believers.values()))
        if not distinct:
            out.append(Violation(ViolationKind.UNSETTLED, at, "no live proxy holds it", m, s))
            continue
        if len(distinct) > 1:
            sets = "; ".join(
                f"epoch {e} {_fmt(h)} (by {', '.join(sorted(r for r, b in believers.items() if b == (e, h)))})"
                for e, h in distinct
            )
            out.append(
                Violation(
                    ViolationKind.UNSETTLED,
                    at,
                    f"{len(distinct)} holder sets: {sets}",
                    m,
                    s,
                    robots=tuple(sorted(believers)),
                )
            )
            continue
        epoch, holders = distinct[0]
        dead = [h for h in holders if not live.live(h, at)]
        absent = [h for h in holders if live.live(h, at) and believers.get(h) != (epoch, holders)]
        if dead or absent:
            why = "; ".join(
                [*(f"{h} is down" for h in dead), *(f"{h} does not hold it" for h in absent)]
            )
            out.append(
                Violation(
                    ViolationKind.UNSETTLED,
                    at,
                    f"holder set {_fmt(holders)} incomplete: {why}",
                    m,
                    s,
                    epoch,
                    holders,
                )
            )
    return Report(tuple(out), ("settled",))


def check_not_lost(
    events: Iterable[ClaimEvent],
    faults: Iterable[Fault] = (),
    *,
    missions: Mapping[str, Iterable[str]] | None = None,
) -> Report:
    """(c) At the end of the log every sub-task is done or held by at least one live proxy."""
    events = tuple(events)
    faults = tuple(faults)
    end = max([*(e.t for e in events), *(f.t for f in faults)], default=0.0)
    live = _Liveness(faults)
    st = _final(events, faults)
    out = []
    for task in _tasks(missions, st):
        if task in st.done:
            continue
        if any(live.live(r, end) for r in st.beliefs.get(task, {})):
            continue
        last = st.last.get(task)
        what = (
            f"last seen: {last.action.value} by {last.robot} at t={last.t:g}"
            if last
            else "never claimed"
        )
        out.append(
            Violation(
                ViolationKind.LOST,
                end,
                f"neither done nor held; {what}",
                *task,
                epoch=last.epoch if last else None,
            )
        )
    return Report(tuple(out), ("not_lost",))


def check_no_false_death(
    events: Iterable[ClaimEvent], faults: Iterable[Fault], *, grace: float = 5.0
) -> Report:
    """(d) Every ``declared_dead`` is explained by a crash or partition within ``grace`` s before.

    The subject's own crash/partition explains it, and so does a partition of
    the observer (who then sees everyone leave).  Device faults explain nothing.
    """
    live = _Liveness(faults)
    out = []
    for e in events:
        if e.action is not ClaimAction.DECLARED_DEAD:
            continue
        if live.down_within(e.robot, e.t - grace, e.t) or live.down_within(
            e.proxy, e.t - grace, e.t
        ):
            continue
        out.append(
            Violation(
                ViolationKind.FALSE_DEATH,
                e.t,
                f"{e.proxy} declared {e.robot} dead, but neither crashed nor was partitioned "
                f"in the {grace:g} s before",
                robots=(e.robot,),
            )
        )
    return Report(tuple(out), ("no_false_death",))


def check_all(
    events: Iterable[ClaimEvent],
    faults: Iterable[Fault],
    *,
    bound: float,
    missions: Mapping[str, Iterable[str]] | None = None,
    grace: float = 5.0,
    tolerance: float = 0.0,
) -> Report:
    """All four checks over one merged log."""
    events = tuple(events)
    faults = tuple(faults)
    return (
        check_exclusive(events, faults, tolerance=tolerance)
        + check_settled(events, faults, bound=bound, missions=missions)
        + check_not_lost(events, faults, missions=missions)
        + check_no_false_death(events, faults, grace=grace)
    )
