"""Deterministic simulation of many coordinators on a simulated network (one seed, one history).

In the manner of FoundationDB's simulator and TigerBeetle's VOPR: the real
:class:`~ubswarm_mesh.mesh.coordinator.Coordinator` of every robot, driven by
one event queue and one random generator, so a seed is a history and a
failing seed replays exactly.  The network models what the Zenoh mesh gives
the coordinators:

* **publications** reach every robot with a link to the writer and alive,
  after a random delay (reordering), and may be lost (``loss``);
* **gets** (calls for bids, confirmations, gatherings, catch-ups) ask every
  reachable robot; each answers from its coordinator's snapshot when the
  request arrives; the get ends when every expected robot answered or at its
  timeout;
* **liveliness**: a robot sees another leave at once when it was killed (its
  sockets close) or their link was closed (``close``: both ends see it at
  once), and a lease after a link was cut silently or the other froze; it sees
  a join shortly after a link comes up.  What it last heard from the other
  (a status every ``STATUS_S``, the last one before the link went) is fed to
  the coordinator with the departure, which tells a close from a silent cut;
* **jobs** take their sub-task's duration of unpaused work.

Faults (chosen by the seed, :func:`random_schedule`): kill and restart,
freeze and thaw, partitions and heals, links cut one by one, links closed
(:func:`close_faults`), sensor failures, delay spikes.  :mod:`.checker` looks at the world after every step.
"""

from __future__ import annotations

import heapq
import random
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from ..kb.model import Device, DeviceClass, Gains, Mission, Pose, Robot, SubTask, WorkType
from ..mesh import effects as fx
from ..mesh.bids import Snapshot, answer_call, gather_reply, gathered_table
from ..mesh.coordinator import Coordinator, Params
from ..wire.messages import Claim, DeviceState, MissionSpec, Record, Round

__all__ = ["Net", "Fault", "Schedule", "World", "random_schedule", "make_fleet", "make_mission"]

LEASE_S = 2.0
FENCE_S = 0.5
TICK_S = 0.25
STATUS_S = 0.5  # every robot's status period: what the others last heard from it
# a departure heard less than this after the last status is a close (a silent one comes a lease
# after it, less the jitter: 1.6 s); the work of a holder that left so is re-auctioned after
# CLOSED_WAIT_S, above the most two ends' sight of one close differ (delays x10 in a spike: 0.5 s)
CLOSED_S = 0.5 * LEASE_S
CLOSED_WAIT_S = 0.6
STALL_S = 0.5 * LEASE_S  # a robot not ticked this long (frozen) re-reads the claims before working


@dataclass(frozen=True, slots=True)
class Net:
    d_min: float = 0.001
    d_max: float = 0.05
    loss: float = 0.0  # probability that one publication to one robot is lost
    lease_s: float = LEASE_S
    jitter: float = 0.2  # liveliness leases expire within +- this fraction
    leases: tuple[tuple[str, float], ...] = ()  # robots that announce another lease than lease_s

    def lease_of(self, rid: str) -> float:
        """The lease ``rid`` announces: the others notice its silence after it."""
        for r, lease in self.leases:
            if r == rid:
                return lease
        return self.lease_s


@dataclass(frozen=True, slots=True)
class Fault:
    """One fault at time ``t``: kill/restart, freeze (for ``d``), partition (groups, for ``d``),
    cut (one link a-b, for ``d``), close (the links between groups closed, seen by both ends at
    once, for ``d``), sensor (a robot's device class fails), slow (delays x10 for ``d``)."""

    t: float
    kind: str
    robots: tuple[str, ...] = ()
    groups: tuple[tuple[str, ...], ...] = ()
    d: float = 0.0
    device: str = ""

    def describe(self) -> str:
        what = (" | ".join(",".join(g) for g in self.groups) if self.kind in ("partition", "close")
                else ",".join(self.robots))
        extra = f" for {self.d:.2f} s" if self.d else ""
        dev = f" {self.device}" if self.device else ""
        return f"t={self.t:.2f} {self.kind} {what}{dev}{extra}"


@dataclass(frozen=True, slots=True)
class Schedule:
    seed: int
    robots: tuple[Robot, ...]
    mission: Mission
    faults: tuple[Fault, ...]
    net: Net = field(default_factory=Net)
    horizon: float = 90.0

    def without(self, i: int) -> Schedule:
        return replace(self, faults=self.faults[:i] + self.faults[i + 1:])


# ----------------------------------------------------------------- generators
_KINDS = (DeviceClass.CAMERA, DeviceClass.ARM, DeviceClass.ULTRASONIC)


def close_timing(net: Net) -> dict[str, float]:
    """What a proxy's host gives its coordinator to tell a close from a silent cut and to see a
    stall, for ``net``'s leases: a close is told apart below the shortest lease."""
    shortest = min((net.lease_s, *(lease for _, lease in net.leases)))
    return {"closed_s": CLOSED_S * shortest / LEASE_S, "closed_wait_s": CLOSED_WAIT_S, "stall_s": STALL_S}


def make_fleet(rng: random.Random, n: int) -> tuple[Robot, ...]:
    robots = []
    for i in range(n):
        devices = [Device("wheel", DeviceClass.SERVO, "servo", (5,), 100.0)]
        for k, kind in enumerate(_KINDS):
            if rng.random() < 0.6 or i % len(_KINDS) == k:  # every class on some robots
                devices.append(Device(kind.value, kind, kind.value, (6 + k,), 50.0 + 50 * k))
        robots.append(Robot(f"R{i + 1:02d}", "uno", "virtual", 1.0 + rng.random(), 1000.0 + 1500 * rng.random(),
                            2500.0, tuple(devices), Pose(rng.uniform(0, 10), rng.uniform(0, 10))))
    return tuple(robots)


def make_mission(rng: random.Random, n_robots: int) -> Mission:
    m = rng.randint(3, 7)
    subs = []
    for j in range(m):
        kind = rng.choice(_KINDS)
        after = (f"s{rng.randrange(j)}",) if j and rng.random() < 0.4 else ()
        robots = 2 if n_robots >= 6 and rng.random() < 0.2 else 1
        work = frozenset({WorkType.SENSING if kind != DeviceClass.ARM else WorkType.MANIPULATION, WorkType.NAVIGATION})
        subs.append(SubTask(f"s{j}", work, rng.uniform(2.0, 8.0), location=(rng.uniform(0, 10), rng.uniform(0, 10)),
                            after=after, requires=frozenset({kind}), robots=robots))
    return Mission("m", "chaos", tuple(subs), Gains(t_out=1.0), budget_s=600.0)


def random_schedule(seed: int, n: int | None = None) -> Schedule:
    """A seeded schedule: 5-50 robots, one mission, 1-6 faults in the first 20 s."""
    rng = random.Random(seed)
    n = n if n is not None else rng.choice((5, 5, 6, 7, 9, 12, 20, 35, 50))
    robots = make_fleet(rng, n)
    mission = make_mission(rng, n)
    ids = [r.id for r in robots]
    faults: list[Fault] = []
    for _ in range(rng.randint(1, 6)):
        t = rng.uniform(0.0, 20.0)
        kind = rng.choice(("kill", "kill", "freeze", "partition", "partition", "cut", "sensor", "slow", "restart"))
        x = rng.choice(ids)
        if kind == "partition":
            k = rng.randint(1, n - 1)
            side = tuple(sorted(rng.sample(ids, k)))
            faults.append(Fault(t, kind, groups=(side, tuple(i for i in ids if i not in side)), d=rng.uniform(0.5, 12.0)))
        elif kind == "cut":
            cut = tuple(sorted(rng.sample([i for i in ids if i != x], rng.randint(1, max(1, n - 1)))))
            faults.append(Fault(t, kind, robots=(x, *cut), d=rng.uniform(0.5, 12.0)))
        elif kind == "freeze":
            faults.append(Fault(t, kind, robots=(x,), d=rng.uniform(0.2, 6.0)))
        elif kind == "sensor":
            faults.append(Fault(t, kind, robots=(x,), device=rng.choice(_KINDS).value))
        elif kind == "slow":
            faults.append(Fault(t, kind, d=rng.uniform(0.5, 5.0)))
        elif kind == "restart":
            faults.append(Fault(t, "kill", robots=(x,)))
            faults.append(Fault(t + rng.uniform(0.1, 8.0), "restart", robots=(x,)))
        else:
            faults.append(Fault(t, kind, robots=(x,)))
    faults += close_faults(seed, ids)
    net = Net(loss=rng.choice((0.0, 0.0, 0.01, 0.05)))
    return Schedule(seed, robots, mission, tuple(sorted(faults, key=lambda f: f.t)), net)


def close_faults(seed: int, ids: list[str]) -> list[Fault]:
    """Links closed while both ends live (a peer's session closed, a link reset, a router between
    that restarts): half the schedules get one or two, drawn from a generator of their own so
    the other faults of a seed stay as they were.  Most isolate one robot (often a holder: it
    must pause at once, as the others take its work after a pause time); some split the fleet."""
    rng = random.Random(f"close/{seed}")
    out: list[Fault] = []
    for _ in range(rng.choice((0, 0, 1, 2))):
        t = rng.uniform(0.0, 20.0)
        if rng.random() < 0.7:
            side: tuple[str, ...] = (rng.choice(ids),)
        else:
            side = tuple(sorted(rng.sample(ids, rng.randint(1, len(ids) - 1))))
        out.append(Fault(t, "close", groups=(side, tuple(i for i in ids if i not in side)), d=rng.uniform(0.3, 8.0)))
    return out


# ----------------------------------------------------------------- the world
@dataclass(slots=True)
class _Node:
    robot: Robot
    coord: Coordinator
    alive: bool = True
    frozen: bool = False
    frozen_at: float = 0.0
    jobs: dict[tuple[str, str], float] = field(default_factory=dict)  # remaining work seconds
    sees: set[str] = field(default_factory=set)  # whose liveliness this node has seen
    snap: tuple[int, Snapshot] | None = None  # the last snapshot, by coordinator version
    answers: tuple[int, tuple[Any, ...]] | None = None  # the specs and claims a catch-up gets, likewise


class World:
    """Runs one :class:`Schedule`.  ``trace`` lists what happened, for a failing seed's replay."""

    def __init__(self, sched: Schedule, *, trace: bool = False, observer: Callable[[World], None] | None = None,
                 params: Params | None = None) -> None:
        self.s = sched
        self.rng = random.Random(sched.seed ^ 0x5EED)
        self.t = 0.0
        self._q: list[tuple[float, int, str, Any]] = []
        self._n = 0
        self.fleet = frozenset(r.id for r in sched.robots)
        leases = [sched.net.lease_s, *(lease for _, lease in sched.net.leases)]
        # the slow wait covers the longest lease
        self.params = params or Params(self.fleet, fence_s=FENCE_S, orphan_wait_s=max(leases) + FENCE_S,
                                       republish_s=3.0, resync_s=0.5, **close_timing(sched.net),
                                       liars=0)  # an honest fleet's file (liars = 0): a majority finishes
        self._changed: dict[tuple[str, str], float] = {}  # (a, b) -> when a's sight of b last changed
        self.nodes: dict[str, _Node] = {r.id: self._fresh(r) for r in sched.robots}
        self.down: set[frozenset[str]] = set()  # links cut
        self.slow_until = 0.0
        self.trace: list[str] | None = [] if trace else None
        self.observer = observer
        self.done_commits: dict[tuple[str, str], set[int]] = {}
        self.completions = 0
        self.messages = 0
        self.faults_injected = 0
        self.refusals: Counter[fx.Refusal] = Counter()  # inputs a coordinator refused, by reason
        self._side: tuple[Any, set[str]] | None = None

    def _fresh(self, r: Robot) -> _Node:
        return _Node(r, Coordinator(r, self.params))

    def log(self, text: str) -> None:
        if self.trace is not None:
            self.trace.append(f"{self.t:8.3f} {text}")

    def _at(self, t: float, kind: str, item: Any) -> None:
        self._n += 1
        heapq.heappush(self._q, (t, self._n, kind, item))

    def delay(self) -> float:
        d = self.rng.uniform(self.s.net.d_min, self.s.net.d_max)
        return d * 10 if self.t < self.slow_until else d

    # -- connectivity
    def linked(self, a: str, b: str) -> bool:
        return a == b or frozenset((a, b)) not in self.down

    def reachable(self, a: str, b: str) -> bool:
        na, nb = self.nodes[a], self.nodes[b]
        return na.alive and nb.alive and not na.frozen and not nb.frozen and self.linked(a, b)

    def _recheck(self, a: str, b: str, *, at_once: bool = False) -> None:
        """Schedule what node a will conclude about b's liveliness after a change."""
        if a == b or not self.nodes[a].alive:
            return
        self._changed[(a, b)] = self.t
        up = self.reachable(a, b) or (self.nodes[a].frozen and self.nodes[b].alive and self.linked(a, b))
        if up:
            self._at(self.t + self.delay(), "live", (a, b, True))
        else:
            lease = self.s.net.lease_of(b) * (1 + self.rng.uniform(-self.s.net.jitter, self.s.net.jitter))
            self._at(self.t + (self.delay() if at_once else lease), "live", (a, b, at_once))

    def _last_status(self, b: str, before: float) -> float:
        """When the last status ``b`` sent before ``before`` was heard (each robot has its own phase)."""
        phase = (int(b[1:]) * 0.137 % 1.0) * STATUS_S if b[1:].isdigit() else 0.0
        return phase + STATUS_S * ((before - phase) // STATUS_S)

    def _leave(self, a: str, b: str, heard_before: float) -> None:
        """``a`` sees ``b``'s token go: first what it last heard from ``b``, then the departure."""
        node = self.nodes[a]
        node.coord.on_heard(b, self._last_status(b, heard_before))
        self._effects(a, node.coord.on_leave(b, self.t))

    def _touch(self, x: str, *, at_once: bool = False) -> None:
        for y in self.nodes:
            if y != x:
                self._recheck(y, x, at_once=at_once)
                self._recheck(x, y, at_once=at_once)

    # -- effects
    def _effects(self, rid: str, effects: list[Any]) -> None:
        node = self.nodes[rid]
        for e in effects:
            if isinstance(e, fx.Publish):
                self._publish(rid, e.body)
            elif isinstance(e, fx.StartJob):
                st = node.coord.runs[e.mission].spec.mission.subtask(e.subtask)
                node.jobs[(e.mission, e.subtask)] = st.duration_s
                self.log(f"{rid} starts {e.subtask} (epoch {e.epoch}, {','.join(e.holders)})")
            elif isinstance(e, fx.StopJob):
                if node.jobs.pop((e.mission, e.subtask), None) is not None:
                    self.log(f"{rid} stops {e.subtask} ({e.reason})")
            elif isinstance(e, fx.CallForBids | fx.Confirm | fx.Gather):
                self._get(rid, e)
            elif isinstance(e, fx.CatchUp):
                self._catch_up(rid, e.mission, e.records, e.only)
            elif isinstance(e, fx.Refused):
                self.refusals[e.reason] += 1
            elif isinstance(e, fx.Journal) and e.action == "done":
                self.log(f"{rid} declares {e.subtask} done at epoch {e.epoch}")
                self.done_commits.setdefault((e.mission, e.subtask), set()).add(e.epoch)

    def _publish(self, rid: str, body: Any) -> None:
        if isinstance(body, Claim):
            self.log(f"{rid} publishes {body.subtask} {body.state.value} e{body.epoch} {','.join(body.holders) or '-'}")
        if not isinstance(body, Claim | MissionSpec | Round | Record):
            return  # utilities, events, progress: nothing a coordinator consumes
        for other in self.nodes:
            if other != rid and self.reachable(rid, other) and self.rng.random() >= self.s.net.loss:
                self.messages += 1
                self._at(self.t + self.delay(), "msg", (other, rid, body))

    def _get(self, rid: str, e: Any) -> None:
        targets = [o for o in self.nodes if self.reachable(rid, o)]
        box: dict[str, Any] = {"e": e, "rid": rid, "replies": {}, "open": True, "want": set(e.expected)}
        for o in targets:
            d1 = 0.0 if o == rid else self.delay()
            self._at(self.t + d1, "req", (o, box))
        self._at(self.t + e.timeout_s, "getdone", box)

    def _answer(self, o: str, box: dict[str, Any]) -> None:
        node, e = self.nodes[o], box["e"]
        if not (node.alive and not node.frozen and self.linked(o, box["rid"])):
            return
        snap = self._snapshot(node)
        if isinstance(e, fx.Gather):
            reply: Any = gather_reply(snap, e.call)
        else:
            answer = answer_call(snap, e.mission, e.subtask, e.call, self.t)
            reply = answer.bid
            if answer.remember:
                self._effects(o, node.coord.on_answered(e.mission, e.subtask, e.call, self.t))
        if reply is None:
            return
        d = 0.0 if o == box["rid"] else self.delay()
        if o != box["rid"] and self.rng.random() < self.s.net.loss:
            return
        self._at(self.t + d, "rep", (o, box, reply))

    @staticmethod
    def _snapshot(node: _Node) -> Snapshot:
        """The node's snapshot, rebuilt only when its coordinator's version moved (as the proxy does)."""
        if node.snap is None or node.snap[0] != node.coord.version:
            node.snap = (node.coord.version, node.coord.snapshot())
        return node.snap[1]

    @staticmethod
    def _answers(node: _Node) -> tuple[Any, ...]:
        """The node's specs and answerable claims, rebuilt only when its coordinator's version
        moved (as the proxy's :class:`Answers` are)."""
        if node.answers is None or node.answers[0] != node.coord.version:
            node.answers = (node.coord.version, (*node.coord.known_specs(), *node.coord.answerable_claims()))
        return node.answers[1]

    def _answerable(self, box: dict[str, Any], node: Any, kind: str) -> bool:
        """Close ``box``'s get for its asker ``node``: False when the asker cannot take the answer
        (dead: never; frozen: its worker's get returns once it thaws, so the ``kind`` event comes again)."""
        box["open"] = False
        if not node.alive:
            return False
        if node.frozen:
            box["open"] = True
            self._at(self.t + TICK_S, kind, box)
            return False
        return True

    def _finish_get(self, box: dict[str, Any]) -> None:
        rid, e = box["rid"], box["e"]
        node = self.nodes[rid]
        if not box["open"] or not self._answerable(box, node, "getdone"):
            return
        c = node.coord
        if isinstance(e, fx.Gather):
            self._effects(rid, c.on_gathered(e.token, gathered_table(e.mission, box["replies"].values()), self.t))
        elif isinstance(e, fx.Confirm):
            self._effects(rid, c.on_confirmed(e.token, tuple(box["replies"].values()), self.t))
        else:
            self._effects(rid, c.on_bids(e.token, tuple(box["replies"].values()), 1.0, self.t))

    def _catch_up(self, rid: str, mission: str = "", records: tuple[str, ...] | None = None,
                  only: frozenset[str] | None = None) -> None:
        answered = set()  # who relays claims, as the proxy counts them
        for o in self.nodes:
            if o != rid and (only is None or o in only) and self.reachable(rid, o):
                oc = self.nodes[o].coord
                recs = [r for m, r in oc.records.items() if records is None or m in records]
                items: list[Any] = [*self._answers(self.nodes[o]), *recs]
                if rid in oc.withheld_from():  # as the proxy answers a reader it vouched gone
                    items = [b for b in items if not isinstance(b, Claim)]
                if any(isinstance(b, Claim) for b in items):
                    answered.add(o)
                for body in items:
                    self._at(self.t + 2 * self.delay(), "late", (rid, o, body))
        self._at(self.t + 2 * self.s.net.d_max * (10 if self.t < self.slow_until else 1) + 1e-6, "caughtup",
                 (rid, mission, frozenset(answered), only is None))

    def _deliver(self, rid: str, writer: str, body: Any, late: bool) -> None:
        node = self.nodes[rid]
        if not node.alive or node.frozen:
            return
        c = node.coord
        if isinstance(body, MissionSpec):
            self._effects(rid, c.on_spec(body, self.t, late=late))
        elif isinstance(body, Claim):
            self._effects(rid, c.on_claim(body, writer, self.t, late=late))
        elif isinstance(body, Round):
            self._effects(rid, c.on_round(body, self.t))
        elif isinstance(body, Record):
            self._effects(rid, c.on_record(body, self.t))

    # -- faults
    def _fault(self, f: Fault) -> None:
        self.faults_injected += 1
        self.log(f"FAULT {f.describe()}")
        if f.kind == "kill":
            x = f.robots[0]
            if self.nodes[x].alive:
                self.nodes[x].alive = False
                self.nodes[x].jobs.clear()
                self._touch(x, at_once=True)
        elif f.kind == "restart":
            x = f.robots[0]
            if not self.nodes[x].alive:
                self._restart(x)
                self._touch(x)
        elif f.kind == "freeze":
            x = f.robots[0]
            if self.nodes[x].alive and not self.nodes[x].frozen:
                self.nodes[x].frozen = True
                self.nodes[x].frozen_at = self.t
                self._touch(x)
                self._at(self.t + f.d, "thaw", x)
        elif f.kind == "close":
            self._close(f)
        elif f.kind in ("partition", "cut"):
            pairs = ({frozenset((a, b)) for a in f.groups[0] for b in f.groups[1]} if f.kind == "partition"
                     else {frozenset((f.robots[0], b)) for b in f.robots[1:]})
            pairs -= self.down
            if f.kind == "cut":  # links go one after another
                for i, p in enumerate(sorted(pairs, key=sorted)):
                    self._at(self.t + 0.2 * i, "linkdown", p)
                    self._at(self.t + 0.2 * i + f.d, "linkup", p)
            else:
                self.down |= pairs
                for p in sorted(pairs, key=sorted):  # set order varies between processes
                    a, b = sorted(p)
                    self._recheck(a, b)
                    self._recheck(b, a)
                self._at(self.t + f.d, "heal", frozenset(pairs))
        elif f.kind == "sensor":
            x = f.robots[0]
            node = self.nodes[x]
            if node.alive:
                self._effects(x, node.coord.on_devices({f.device: DeviceState.FAILED}, self.t))
                for k in list(node.jobs):
                    st = node.coord.runs[k[0]].spec.mission.subtask(k[1])
                    if DeviceClass(f.device) in st.requires:
                        del node.jobs[k]
                        self._effects(x, node.coord.on_job_failed(*k, f.device, self.t))
        elif f.kind == "slow":
            self.slow_until = max(self.slow_until, self.t + f.d)

    def _close(self, f: Fault) -> None:
        """The links between the two groups close for ``f.d``: both ends see it at once, as when a
        process's sockets close (no lease needed); they come back (seen shortly after) when it ends."""
        pairs = {frozenset((a, b)) for a in f.groups[0] for b in f.groups[1]} - self.down
        self.down |= pairs
        for p in sorted(pairs, key=sorted):
            a, b = sorted(p)
            self._recheck(a, b, at_once=True)
            self._recheck(b, a, at_once=True)
        self._at(self.t + f.d, "heal", frozenset(pairs))

    # -- running
    def _begin(self) -> None:
        """Every robot sees the others and starts; the tool's spec reaches each within 10 ms."""
        spec = MissionSpec(self.s.mission, started_at=0.0)
        for rid, node in sorted(self.nodes.items()):
            node.sees = {o for o in self.nodes}
            for o in self.nodes:
                if o != rid:
                    node.coord.on_join(o, 0.0)
            self._effects(rid, node.coord.start(0.0))
            self._at(self.rng.uniform(0, 0.01), "msg", (rid, "tool", spec))

    def _join(self, a: str, b: str) -> None:
        """``a`` sees ``b``'s token come."""
        self._effects(a, self.nodes[a].coord.on_join(b, self.t))

    def _restart(self, x: str) -> None:
        self.nodes[x] = self._fresh(self.nodes[x].robot)
        self._effects(x, self.nodes[x].coord.start(self.t))

    def run(self, until_complete: bool = True) -> None:
        self._begin()
        for f in self.s.faults:
            self._at(f.t, "fault", f)
        next_tick = 0.0
        while self.t < self.s.horizon:
            if self._q and self._q[0][0] < next_tick:
                t, _, kind, item = heapq.heappop(self._q)
                self.t = max(self.t, t)
                self._event(kind, item)
            else:
                self.t = next_tick
                self._tick(TICK_S)
                next_tick += TICK_S
                if self.observer is not None:
                    self.observer(self)
                if until_complete and self.t > max((f.t + f.d for f in self.s.faults), default=0.0) + 6.0 and self.settled():
                    return

    def _event(self, kind: str, item: Any) -> None:
        if kind == "msg":
            rid, writer, body = item
            self._deliver(rid, writer, body, False)
        elif kind == "late":
            rid, writer, body = item
            self._deliver(rid, writer, body, True)
        elif kind == "req":
            o, box = item
            if box["open"]:
                self._answer(o, box)
        elif kind == "rep":
            o, box, reply = item
            if box["open"]:
                box["replies"][o] = reply
                if box["want"] <= set(box["replies"]):
                    self._finish_get(box)
        elif kind == "getdone":
            self._finish_get(item)
        elif kind == "fault":
            self._fault(item)
        elif kind == "caughtup":
            rid, mission, answered, everyone = item
            node = self.nodes[rid]
            if node.alive and not node.frozen:
                self._effects(rid, node.coord.on_caught_up(self.t, mission, answered, everyone=everyone))
        elif kind == "thaw":
            node = self.nodes[item]
            if node.alive:
                node.frozen = False
                self.log(f"{item} thaws")
                if self.t - node.frozen_at > self.s.net.lease_of(item) * (1 - self.s.net.jitter):
                    # its transports closed meanwhile: it sees everyone leave, then come back
                    for o in sorted(node.sees):
                        self._leave(item, o, node.frozen_at)
                    node.sees.clear()
                self._touch(item)
        elif kind == "heal":
            self.down -= item
            self.log("heal")
            for p in sorted(item, key=sorted):
                a, b = sorted(p)
                self._recheck(a, b)
                self._recheck(b, a)
        elif kind == "linkdown":
            self.down.add(item)
            a, b = sorted(item)
            self._recheck(a, b)
            self._recheck(b, a)
        elif kind == "linkup":
            self.down.discard(item)
            a, b = sorted(item)
            self._recheck(a, b)
            self._recheck(b, a)
        elif kind == "live":
            a, b, at_once = item
            node = self.nodes[a]
            if not node.alive or node.frozen:
                return
            up = self.reachable(a, b)
            changed = self._changed.get((a, b), 0.0)
            if up and b not in node.sees:
                node.sees.add(b)
                self._join(a, b)
            elif (not up and b in node.sees
                  and (at_once or self.t - changed >= self.s.net.lease_of(b) * (1 - self.s.net.jitter) - 1e-9)):
                # a silent loss is seen a lease after the link last went (not after an earlier flap)
                node.sees.discard(b)
                self._leave(a, b, changed)

    def _tick(self, dt: float) -> None:
        for rid, node in self.nodes.items():
            if not node.alive or node.frozen:
                continue
            if not node.coord.paused:
                for k in list(node.jobs):
                    node.jobs[k] -= dt
                    if node.jobs[k] <= 0 and k in node.jobs:
                        del node.jobs[k]
                        self.completions += 1
                        self.log(f"{rid} finishes {k[1]}")
                        self._effects(rid, node.coord.on_job_done(*k, self.t))
            # every coordinator every tick: asking each for its next deadline costs as much as the
            # ticks it saves (the hosted proxies of chaos/hosted.py tick only when due)
            self._effects(rid, node.coord.tick(self.t))

    # -- what the checker reads
    def majority_side(self) -> set[str]:
        """The largest group of live robots that all reach each other (greedy), if a majority."""
        key = (frozenset(self.down), tuple(n.alive and not n.frozen for n in self.nodes.values()))
        if self._side is not None and self._side[0] == key:
            return self._side[1]
        side = self._majority_side()
        self._side = (key, side)
        return side

    def _majority_side(self) -> set[str]:
        live = sorted(r for r, n in self.nodes.items() if n.alive and not n.frozen)
        if not self.down:
            return set(live) if len(live) >= self.params.quorum else set()
        best: set[str] = set()
        for r in live:
            group = {x for x in live if self.reachable(r, x)}
            group = {x for x in group if all(self.reachable(x, y) for y in group)}
            if len(group) > len(best):
                best = group
        return best if len(best) >= self.params.quorum else set()

    def settled(self) -> bool:
        side = self.majority_side()
        if not side:
            return False
        mid = self.s.mission.id
        for r in side:
            c = self.nodes[r].coord
            if mid not in c.records:
                return False
        return True
