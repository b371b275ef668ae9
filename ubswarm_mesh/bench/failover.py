"""``ubswarm bench failover``: how fast the mesh hands work over, against the raw transport.

One run, N robot proxies (default 20, up to 200) on a loopback mesh, and these
figures, each with its target (issue 3, item 7):

1. **raw query round trip** among N peers (:func:`..bench.roundtrip.query_roundtrip`:
   N sessions, a get from one answered by the N-1 others), measured while the
   swarm below is up, so both see the same background load: the baseline;
2. **sensor-failure takeover**: the observer covers the holder's camera
   (a ``COVER_DEVICE`` Command on ``robot/<rid>/cmd``); the holder finds the
   failure, calls for bids, and the fittest bidder's claim reaches the
   observer.  p50/p99 over R rounds, and p99 / raw p99 (target 3x at N=20);
   split into detection (command -> the holder's ``sensor_failed`` event) and
   the auction's own get (``Round.latency_ms``);
3. **crash takeover**: ``kill -9`` of the holder's process -> the new claim
   (target 250 ms: its links close, so the others wait only a pause time,
   docs/design.md "Dead process or silent cut"); and, reported apart,
   ``SIGSTOP`` of the holder (a silent cut on one host) -> the new claim
   (target lease + fencing delay + 50 ms), then ``SIGCONT``: the thawed
   holder's statuses must never say it works on the re-auctioned sub-task;
4. **status fan-out**: every proxy publishes its status at 10 Hz for T
   seconds; the observer subscribes to ``ubswarm/<swarm>/**`` and counts, per
   robot, the envelope sequence numbers that never arrived (target 0 at N=50);
5. **peak memory** (``VmHWM``, and ``VmRSS`` at the end, from
   ``/proc/<pid>/status``) of a one-proxy ``ubswarm peer`` process and of a
   gateway process hosting 10 proxies (targets 80 and 150 MiB here, 60 and 100 in
   ``bench soak``; at N=200, 10 MiB a robot in a gateway).

Process layout.  Where it matters, proxies are separate processes: each
*holder* (the robots whose camera fails or which are killed) is its own
``ubswarm peer --robot <id>`` process, so a crash is a real ``kill -9`` of
one robot and its failure path runs in a process of its own, as on a robot.
The other N-H robots (the bidders) live in gateway processes of up to 10
proxies each (``Gateway``, the proxies of one process sharing its Zenoh session,
docs/design.md "Runtime picture"): 50 Python processes would not fit a 2-core
machine (about 35 MiB and a Python interpreter's start-up each), and the
bidders' side of an auction is only a queryable answering under the
proxy's lock.  Every session listens on its own free loopback port and
connects to every one already listening (processes start one after the
other), multicast scouting off.  With ``--router`` every process is instead a Zenoh client of one
``ubswarm router`` on loopback (one link each; the router fans out), the raw round trip still a peer
mesh.  The bench process is the observer (commands, mission specs, and a subscriber on the
whole swarm that timestamps claims, events, rounds and statuses).

The fleet and mission are generated: N virtual robots (Arduino Uno, two
wheel servos, two encoders and a camera ``cam``), the holders with the
fullest batteries so that the decentralized plan gives them the work; each
round is a fresh mission with one sensing sub-task that needs the camera
and lasts far longer than the round, ``allowed`` to that round's holder and
the gateway robots, so the initial plan gives it to the holder and the
hand-over goes to the fittest bidder.  After each round the mission is
stopped and the camera restored (crash rounds start a new holder process).

Faults are injected at a random phase of the proxies' 50 ms tick, once every
proxy has made its initial plan (a crash while the auctioneer is still
planning is another case: its orphan is never re-auctioned, see issue 3).

The latest figures, and what each run found, are in docs/benchmarks-perf.md and
docs/benchmarks.md.

Notes: a ``kill -9`` closes the process's sockets at once, so on loopback
the survivors see its liveliness token vanish well before the lease runs
out (the lease bounds a *silent* peer: a frozen process or a cut cable).
Timings are wall-clock on a shared machine: rerun before reading much into
a single run.

``--hosts H`` (needs root and iproute2; exit 2 without them): after all of
the above, the sensor and crash rounds again with the same processes dealt
over H hosts in network namespaces, and both sets of take-over figures side
by side (:mod:`.failover_hosts`).
"""

from __future__ import annotations

import argparse
import logging
import os
import random
import secrets
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from ..clock import ScaledClock
from ..errors import MeshError, MeshTimeoutError
from ..kb.model import Mission
from ..keys import last_segment, robot_of
from ..mesh.control import TOOL_ID
from ..mesh.outbox import Outbox
from ..mesh.proxy import ProxyOptions

__all__ = [
    "Layout",
    "plan_layout",
    "fleet_toml",
    "MISSION_TOML",
    "round_mission",
    "latency_stats",
    "seq_losses",
    "read_memory",
    "Figure",
    "FailoverReport",
    "bench_failover",
    "gateway_main",
    "failover_of_args",
]

MAX_PEERS = 200
SESSION_PER_PEER_UP_TO = 50  # the raw round trip: one session per peer up to this N, else one per process
ROBOT_MIB = 10.0  # RSS per robot in a gateway of 10, target at N = 200
RATIO_AT = (20, 200)  # the sizes the take-over ratio target is set for
DEVICE = "cam"
SUBTASK = "watch"
RATIO_TARGET = 3.0  # takeover p99 / raw round-trip p99, at N = 20
CRASH_SLACK_MS = 50.0  # a SIGSTOP (silent cut) takeover within lease + fence + this
KILL_TARGET_MS = 250.0  # a kill -9 (its links close) is taken over within this
FENCE_S = ProxyOptions().fence_s
ONE_PROXY_MIB = 80.0
GATEWAY_MIB = 150.0
GATEWAY_SIZE = 10  # proxies in the gateway whose memory is the target
TLS_RATIO_TARGET = 1.2  # --secure: takeover p50 on mutual TLS + ACL / plain, at N = 20
TICK_S = ProxyOptions().tick_s  # the proxies' loop period: faults are injected at a random phase of it

MISSION_TOML = """\
# One sensing sub-task that needs the camera and outlasts any bench round.
[mission]
id = "failover"
task = "failover bench"
budget_s = 7200

[mission.gains]
t_out = 2.0

[[subtask]]
id = "watch"
work = ["sensing"]
duration_s = 3600
rate_sens_ma = 120
requires = ["camera"]
"""


# ------------------------------------------------------------------ pure parts
@dataclass(frozen=True, slots=True)
class Layout:
    """Which robot runs where: holders one per process, the rest in gateways."""

    holders: tuple[str, ...]
    gateways: tuple[tuple[str, ...], ...]

    @property
    def ids(self) -> tuple[str, ...]:
        return self.holders + tuple(r for g in self.gateways for r in g)

    @property
    def bidders(self) -> tuple[str, ...]:
        return tuple(r for g in self.gateways for r in g)


def plan_layout(peers: int, holders: int = 3, per_gateway: int = GATEWAY_SIZE) -> Layout:
    if not 3 <= peers <= MAX_PEERS:
        raise ValueError(f"--peers must be 3..{MAX_PEERS} (a holder and two bidders at least), got {peers}")
    if per_gateway < 1:
        raise ValueError(f"--per-gateway must be >= 1, got {per_gateway}")
    h = max(1, min(holders, peers - 2))
    rest = [f"g{i:02d}" for i in range(peers - h)]
    return Layout(tuple(f"h{i:02d}" for i in range(h)),
                  tuple(tuple(rest[i:i + per_gateway]) for i in range(0, len(rest), per_gateway)))


def fleet_toml(layout: Layout, name: str = "failover", *, gateways: bool = False) -> str:
    """A fleet file: every robot a virtual Uno with wheels, encoders and a camera.

    Holders get the fullest batteries (so the plan gives them the work), bidders
    a little less each (so the fittest bidder is well defined).  ``gateways``:
    one ``[[gateway]]`` ``gw<i>`` per gateway process (its certificate, ``--secure``).
    """
    lines = ["# Generated by ubswarm bench failover.", "[fleet]", f'name = "{name}"', ""]
    if gateways:
        for i, g in enumerate(layout.gateways):
            lines += ["[[gateway]]", f'id = "gw{i}"', "robots = [" + ", ".join(f'"{r}"' for r in g) + "]", ""]
    battery = {r: 2500.0 - 5.0 * i for i, r in enumerate(layout.holders)}
    battery.update({r: 2400.0 - 5.0 * i for i, r in enumerate(layout.bidders)})
    devices = (("wheel_left", "servo", 5, 150), ("wheel_right", "servo", 6, 150),
               ("enc_left", "encoder", 2, 10), ("enc_right", "encoder", 3, 10))
    for i, rid in enumerate(layout.ids):
        lines += ["[[robot]]", f'id = "{rid}"', 'board = "uno"', 'url = "virtual"', "slip = 1.1",
                  f"battery_mah = {battery[rid]:.1f}", "capacity_mah = 2500",
                  f"pose = [{0.5 + (i % 10) * 0.5:.1f}, {0.5 + (i // 10) * 0.5:.1f}, 0.0]", ""]
        for dname, kind, pin, ma in devices:
            lines += ["[[robot.device]]", f'name = "{dname}"', f'kind = "{kind}"', f"pins = [{pin}]",
                      f"current_ma = {ma}", ""]
        lines += ["[[robot.device]]", f'name = "{DEVICE}"', 'kind = "camera"', "pins = []",
                  "current_ma = 120", ""]
    return "\n".join(lines)


def round_mission(base: Mission, mid: str, holder: str, layout: Layout) -> Mission:
    """The base mission under a fresh id, its sub-tasks allowed to ``holder`` and the bidders."""
    allowed = (holder, *layout.bidders)
    return replace(base, id=mid, subtasks=tuple(replace(s, allowed=allowed) for s in base.subtasks))


def latency_stats(samples_ms: Sequence[float]) -> dict[str, float | int]:
    """n, min, p50, p99, max, mean of millisecond samples (p99 interpolated, inclusive)."""
    if not samples_ms:
        return {"n": 0}
    ms = sorted(samples_ms)
    p99 = statistics.quantiles(ms, n=100, method="inclusive")[98] if len(ms) > 1 else ms[0]
    return {"n": len(ms), "min_ms": round(ms[0], 3), "p50_ms": round(statistics.median(ms), 3),
            "p99_ms": round(p99, 3), "max_ms": round(ms[-1], 3), "mean_ms": round(statistics.fmean(ms), 3)}


def seq_losses(seqs: Mapping[str, Collection[int]]) -> dict[str, int]:
    """Per origin, the sequence numbers between its first and last seen that never arrived."""
    out = {}
    for origin, s in seqs.items():
        got = set(s)
        out[origin] = (max(got) - min(got) + 1 - len(got)) if got else 0
    return out


def read_memory(pid: int) -> dict[str, float]:
    """Peak and current resident memory of a live process, in MiB (Linux ``/proc``)."""
    out: dict[str, float] = {}
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                name, _, rest = line.partition(":")
                if name in ("VmHWM", "VmRSS"):
                    out[name] = round(int(rest.split()[0]) / 1024.0, 2)
                elif name == "Threads":
                    out[name] = float(rest.split()[0])
    except OSError as exc:
        raise MeshError(f"cannot read the memory of process {pid}: {exc} (this bench needs Linux /proc)") from exc
    return out


def read_shares(pid: int) -> dict[str, float]:
    """What of a live process's resident memory is its own, in MiB (Linux ``smaps_rollup``):
    ``private`` (pages only it maps: its heaps, Python's objects, Zenoh's buffers), ``shared``
    (pages other processes map too: the libraries' code, resident or not as the kernel
    pleases) and ``pss`` (the private pages plus its share of the shared ones)."""
    fields = {"Pss": "pss", "Private_Clean": "private", "Private_Dirty": "private",
              "Shared_Clean": "shared", "Shared_Dirty": "shared"}
    out = {"pss": 0.0, "private": 0.0, "shared": 0.0}
    try:
        with open(f"/proc/{pid}/smaps_rollup", encoding="ascii") as f:
            for line in f:
                name, _, rest = line.partition(":")
                if name in fields:
                    out[fields[name]] += int(rest.split()[0]) / 1024.0
    except OSError as exc:
        raise MeshError(f"cannot read the memory map of process {pid}: {exc} (this bench needs Linux /proc)") from exc
    return {k: round(v, 2) for k, v in out.items()}


@dataclass(frozen=True, slots=True)
class Figure:
    name: str
    value: float | None
    unit: str
    target: str
    ok: bool | None  # None: no target at this size
    note: str = ""


@dataclass(frozen=True, slots=True)
class FailoverReport:
    peers: int
    layout: dict[str, Any]
    lease_s: float
    status_hz: float
    raw: dict[str, Any]
    sensor: dict[str, Any]
    crash: dict[str, Any]
    fanout: dict[str, Any]
    memory: dict[str, Any]
    figures: tuple[Figure, ...]
    wall_s: float
    notes: tuple[str, ...] = ()
    tls: dict[str, Any] | None = None  # --secure: the same rounds on mutual TLS under the ACL

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["figures"] = [asdict(f) for f in self.figures]
        d["ok"] = all(f.ok is not False for f in self.figures)
        return d

    def table(self) -> str:
        head = ("figure", "value", "target", "")
        rows = [head] + [
            (f.name, "-" if f.value is None else f"{f.value:g} {f.unit}", f.target,
             {True: "pass", False: "FAIL", None: "-"}[f.ok])
            for f in self.figures]
        widths = [max(len(r[k]) for r in rows) for k in range(4)]
        out = [f"ubswarm bench failover: {self.peers} peers ({len(self.layout['holders'])} holder processes, "
               f"{len(self.layout['gateways'])} gateway processes of {'/'.join(str(len(g)) for g in self.layout['gateways'])}), "
               f"lease {self.lease_s:g} s, status {self.status_hz:g} Hz, {self.wall_s:.0f} s"]
        out += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
        out += [f"  {f.name}: {f.note}" for f in self.figures if f.note]
        out += list(self.notes)
        return "\n".join(out)


def _figures(peers: int, raw: Mapping[str, Any], sensor: Mapping[str, Any], crash: Mapping[str, Any],
             fanout: Mapping[str, Any], memory: Mapping[str, Any], lease_s: float, status_hz: float) -> tuple[Figure, ...]:
    figs = [Figure("raw round trip median", raw.get("median_ms"), "ms", "baseline", None,
                   f"{raw.get('replies_per_get')} replies per get over {raw.get('sessions', peers)} sessions"),
            Figure("raw round trip p99", raw.get("p99_ms"), "ms", "baseline", None,
                   f"{raw.get('rounds')} gets, max {raw.get('max_ms')} ms")]
    tot = sensor.get("total", {})
    figs.append(Figure("sensor takeover p50", tot.get("p50_ms"), "ms", "-", None,
                       f"{tot.get('n', 0)} rounds; detection p50 {sensor.get('detect', {}).get('p50_ms')} ms, "
                       f"auction get p50 {sensor.get('auction', {}).get('p50_ms')} ms"))
    figs.append(Figure("sensor takeover p99", tot.get("p99_ms"), "ms", "-", None))
    ratio = None
    if tot.get("p99_ms") is not None and raw.get("p99_ms"):
        ratio = round(tot["p99_ms"] / raw["p99_ms"], 2)
    figs.append(Figure("takeover p99 / raw p99", ratio, "x", f"<= {RATIO_TARGET:g} (at N=20 and N=200)",
                       None if ratio is None or peers not in RATIO_AT else ratio <= RATIO_TARGET,
                       "" if peers in RATIO_AT else f"the target is set at N=20 and N=200; this run has N={peers}"))
    crash_ratio = None
    if crash.get("total", {}).get("p99_ms") is not None and raw.get("p99_ms"):
        crash_ratio = round(crash["total"]["p99_ms"] / raw["p99_ms"], 2)
    figs.append(Figure("crash takeover p99 / raw p99", crash_ratio, "x", "-", None,
                       "no target: a crash waits lease + fence first (its own bound below)"))
    ct = crash.get("total", {})
    bound = (lease_s + FENCE_S) * 1000.0 + CRASH_SLACK_MS
    p99 = ct.get("p99_ms")
    call = crash.get("call", {})
    figs.append(Figure("crash takeover p50", ct.get("p50_ms"), "ms", "-", None,
                       f"{ct.get('n', 0)} kill -9 rounds; kill -> call for bids p50/p99 "
                       f"{call.get('p50_ms')}/{call.get('p99_ms')} ms, the rest the auction"))
    figs.append(Figure("crash takeover p99", p99, "ms", f"<= {KILL_TARGET_MS:g} ms (its links close)",
                       None if p99 is None else p99 <= KILL_TARGET_MS,
                       "" if p99 is None else f"lease + fence would be {bound:g} ms"))
    lost = fanout.get("lost")
    figs.append(Figure("status messages lost", lost, "", f"0 (at N=50 x {status_hz:g} Hz)",
                       None if lost is None else lost == 0 and not fanout.get("silent"),
                       f"{fanout.get('received')} received from {fanout.get('robots')} robots in "
                       f"{fanout.get('seconds')} s, {fanout.get('rate_hz_mean')} Hz each on average; the idle swarm "
                       f"used {fanout.get('swarm_cpu_cores')} cores meanwhile"
                       + (f"; silent: {', '.join(fanout['silent'])}" if fanout.get("silent") else "")))
    one = memory.get("one_proxy", {})
    gw = memory.get("gateway", {})
    figs.append(Figure("one-proxy process peak RSS", one.get("VmHWM"), "MiB", f"<= {ONE_PROXY_MIB:g} MiB",
                       None if one.get("VmHWM") is None else one["VmHWM"] <= ONE_PROXY_MIB,
                       f"VmRSS {one.get('VmRSS')} MiB at the end, "
                       f"{memory.get('at_start', {}).get('one_proxy', {}).get('VmRSS')} MiB once up"))
    n_gw = gw.get("proxies")
    figs.append(Figure(f"{n_gw}-proxy gateway peak RSS", gw.get("VmHWM"), "MiB", f"<= {GATEWAY_MIB:g} MiB (10 proxies)",
                       None if gw.get("VmHWM") is None or n_gw != GATEWAY_SIZE else gw["VmHWM"] <= GATEWAY_MIB,
                       f"VmRSS {gw.get('VmRSS')} MiB at the end, "
                       f"{memory.get('at_start', {}).get('gateway', {}).get('VmRSS')} MiB once up"
                       + ("" if n_gw == GATEWAY_SIZE else f"; the target is for {GATEWAY_SIZE} proxies")))
    per_robot = None if gw.get("VmRSS") is None or not n_gw else round(gw["VmRSS"] / n_gw, 2)
    figs.append(Figure("memory per robot in a gateway", per_robot, "MiB", f"<= {ROBOT_MIB:g} MiB (at N=200)",
                       None if per_robot is None or peers != 200 or n_gw != GATEWAY_SIZE else per_robot <= ROBOT_MIB,
                       f"VmRSS of the {n_gw}-proxy gateway at the end / {n_gw}"))
    return tuple(figs)


def _tls_figures(peers: int, sensor: Mapping[str, Any], crash: Mapping[str, Any],
                 tls: Mapping[str, Any] | None) -> tuple[Figure, ...]:
    if tls is None:
        return ()
    figs = []
    for what, plain, sec in (("sensor", sensor["total"], tls["sensor"]["total"]),
                             ("crash", crash["total"], tls["crash"]["total"])):
        for q in ("p50", "p99"):
            a, b = plain.get(f"{q}_ms"), sec.get(f"{q}_ms")
            ratio = None if a is None or b is None or not a else round(b / a, 2)
            target = f"<= {TLS_RATIO_TARGET:g} (at N=20)" if (what, q) == ("sensor", "p50") else "-"
            ok = None if ratio is None or target == "-" else ratio <= TLS_RATIO_TARGET
            figs.append(Figure(f"TLS {what} takeover {q}", b, "ms", "-", None, f"{sec.get('n', 0)} rounds on mutual TLS + ACL"))
            figs.append(Figure(f"TLS / plain {what} {q}", ratio, "x", target, ok,
                               "" if peers == 20 or ok is None else f"the target is set at N=20; this run has N={peers}"))
    mem = tls.get("memory", {}).get("one_proxy", {}).get("VmHWM")
    figs.append(Figure("TLS one-proxy process peak RSS", mem, "MiB", f"<= {ONE_PROXY_MIB:g} MiB",
                       None if mem is None else mem <= ONE_PROXY_MIB))
    return tuple(figs)


# ------------------------------------------------------------------ processes
class _Child:
    """One child process (a holder's ``ubswarm peer`` or a gateway), its stderr in a log file."""

    def __init__(self, name: str, argv: list[str], log: Path, robots: tuple[str, ...],
                 prefix: Sequence[str] = ()) -> None:
        """``prefix`` runs it somewhere else, e.g. ``("ip", "netns", "exec", ns)``."""
        self.name = name
        self.robots = robots
        self.log = log
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(log, "ab") as err:
            self.proc = subprocess.Popen([*prefix, sys.executable, "-m", *argv], stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, stderr=err, env=env)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill9(self) -> None:
        if self.alive():
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if not self.alive():
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


# ------------------------------------------------------------------ observer
@dataclass(slots=True)
class _Seen:
    t: float  # perf_counter at arrival
    body: Any


@dataclass(slots=True)
class _Fanout:
    seqs: dict[str, set[int]] = field(default_factory=dict)
    status: dict[str, int] = field(default_factory=dict)


class _Observer:
    """The bench's own peer: sends commands and specs, timestamps what comes back."""

    def __init__(self, session: Any, swarm: str) -> None:
        from ..keys import Keys
        from ..wire.guard import Decoder, DropCounter

        self.session = session
        self.keys = Keys(swarm)
        self._decoder = Decoder(DropCounter(time.monotonic))
        self._cond = threading.Condition()
        self.claims: list[_Seen] = []
        self.events: list[_Seen] = []
        self.rounds: list[_Seen] = []
        self.status: dict[str, _Seen] = {}
        self.watch: set[str] = set()  # robots whose status is decoded outside fan-out
        self.fanout: _Fanout | None = None
        # commands and specs come from an operator, numbered without gaps like every other origin's
        self.outbox = Outbox(session, self.keys, TOOL_ID, ScaledClock(1.0, epoch=0.0))
        self._sub = session.subscribe(self.keys.all, self._rx)

    def _rx(self, key: str, payload: bytes) -> None:
        t = time.perf_counter()
        from ..wire.messages import Claim, Event, Round, Status

        fan = self.fanout
        rid = robot_of(key)
        is_status = rid is not None and last_segment(key) == "status"
        if is_status and fan is None and rid not in self.watch:
            return  # not needed now: skip the decode
        env = self._decoder.decode_or_drop(payload, source=key, now=None)
        if env is None or env.origin == "bench":
            return
        if fan is not None:
            fan.seqs.setdefault(env.origin, set()).add(env.seq)
            if is_status:
                fan.status[env.origin] = fan.status.get(env.origin, 0) + 1
        body = env.body
        with self._cond:
            if isinstance(body, Claim):
                self.claims.append(_Seen(t, body))
            elif isinstance(body, Event):
                self.events.append(_Seen(t, body))
            elif isinstance(body, Round):
                self.rounds.append(_Seen(t, body))
            elif isinstance(body, Status):
                self.status[body.robot] = _Seen(t, body)
            else:
                return
            self._cond.notify_all()

    def send(self, body: Any) -> None:
        self.outbox.send(body)

    def command(self, rid: str, action: Any, **args: str) -> None:
        from ..wire.messages import Command

        self.outbox.send(Command(rid, action, args=tuple(sorted(args.items()))))

    def wait(self, pred: Callable[[], Any], timeout: float, what: str) -> Any:
        with self._cond:
            got = self._cond.wait_for(pred, timeout)
        if not got:
            raise MeshTimeoutError(f"{what} not seen within {timeout:g} s")
        return got

    def within(self, pred: Callable[[], Any], timeout: float) -> Any:
        """``pred()`` once it is true, or None after ``timeout`` seconds."""
        with self._cond:
            return self._cond.wait_for(pred, timeout) or None

    def first_claim(self, since: int, pred: Callable[[Any], bool]) -> _Seen | None:
        return next((s for s in self.claims[since:] if pred(s.body)), None)

    def close(self) -> None:
        try:
            self._sub.close()
        except MeshError:
            pass


# ------------------------------------------------------------------ the bench
class _Run:
    """Spawns the swarm, runs the rounds, tears everything down."""

    def __init__(self, layout: Layout, *, lease_s: float, status_hz: float, workdir: Path,
                 progress: Callable[[str], None], timeout: float, seed: int, observer_host: str = "127.0.0.1",
                 secure: bool = False, router: bool = False) -> None:
        from ..kb import load_fleet, load_mission
        from ..mesh.net import free_port
        from ..mesh.session import MeshConfig, open_session

        self.layout = layout
        self.lease_s = lease_s
        self.status_hz = status_hz
        self.dir = workdir
        self.progress = progress
        self.timeout = timeout
        self.rng = random.Random(seed)
        self.swarm = f"fo{secrets.token_hex(4)}"
        self._free_port = free_port
        self.fleet_file = workdir / "fleet.toml"
        self.fleet_file.write_text(fleet_toml(layout, f"failover{len(layout.ids)}", gateways=secure))
        mission_file = workdir / "mission.toml"
        mission_file.write_text(MISSION_TOML)
        fleet = load_fleet(self.fleet_file)  # validate what we generated
        self.pki: Any = None
        if secure:  # every process on mutual TLS as its own identity, under the fleet's ACL
            from ..security.identity import identities
            from ..security.pki import load_pki, make_pki

            make_pki(workdir / "pki", self.swarm, fleet.name, identities(fleet))
            self.pki = load_pki(workdir / "pki")
        self.mission = load_mission(mission_file)
        self.ports = {r: free_port() for r in layout.ids}
        self.observer_ep = f"tcp/{observer_host}:{free_port(observer_host)}"
        # --router: every process a client of one router (one link each, the router fans out), not a peer mesh
        self.router: _Child | None = None
        self.router_ep = f"tcp/{observer_host}:{free_port(observer_host)}" if router else None
        if self.router_ep is not None:
            (workdir / "client.json5").write_text('{ mode: "client" }\n')
            self.router = _Child("router", ["ubswarm_mesh.cli.main", "router", "--listen", self.router_ep,
                                            "--lease", f"{lease_s:g}"], workdir / "router.log", ())
        self.children: list[_Child] = []
        self.holder_proc: dict[str, _Child] = {}
        self.gateway_args: dict[int, list[str]] = {}  # more arguments of gateway i's process
        if self.router_ep is not None:
            self.session = self._client_of_router(MeshConfig(mode="client", connect=(self.router_ep,), lease_s=lease_s))
        else:
            self.session = open_session(MeshConfig(listen=(self.observer_ep,), connect=(),
                                                   multicast_scouting=False, lease_s=lease_s,
                                                   tls=None if self.pki is None else self.pki.tls("operator")))
        self.obs = _Observer(self.session, self.swarm)
        self._round = 0

    def _client_of_router(self, cfg: Any) -> Any:
        """The observer's client session, once the router listens (a client's open fails until then)."""
        from ..mesh.session import open_session

        deadline = time.monotonic() + self.timeout
        while True:
            try:
                return open_session(cfg)
            except MeshError:
                assert self.router is not None
                if not self.router.alive() or time.monotonic() > deadline:
                    self.router.stop()  # no _Run to close it: the bench has not started yet
                    raise MeshError(f"the bench's router did not come up; see {self.router.log}") from None
                time.sleep(0.2)

    def where(self, rid: str) -> tuple[str, tuple[str, ...]]:
        """The address the process of ``rid`` listens on, and the prefix that runs it there
        (here: this machine's loopback; ``bench failover --hosts`` puts them on namespaced hosts)."""
        return "127.0.0.1", ()

    def _endpoint(self, rid: str) -> str:
        return f"tcp/{self.where(rid)[0]}:{self.ports[rid]}"

    def endpoints(self) -> list[str]:
        return [self._endpoint(r) for r in self.ports]

    def _secure_args(self, identity: str | None = None) -> list[str]:
        if self.pki is None:
            return []
        return ["--secure", str(self.pki.dir), *(["--identity", identity] if identity else [])]

    def _connect_args(self) -> list[str]:
        # Only endpoints already listening (children start one after the other).  Listing
        # every endpoint up front (as tests/meshproc.py does) made Zenoh retry the ones not
        # yet up, and those late connects stalled auctions by 0.1-0.4 s some 15 s later;
        # the observer's endpoint alone (gossip for the rest) left peers unseen at N=50.
        # One endpoint per process: a gateway's session listens on all its robots' ports, and dialling
        # each of them opened links Zenoh closes as duplicates (and retries), 10x the churn at N=200.
        if self.router_ep is not None:
            return ["--connect", self.router_ep]
        up = [self._endpoint(c.robots[0]) for c in self.children if c.alive()]
        return [a for ep in [self.observer_ep, *up] for a in ("--connect", ep)]

    def spawn_holder(self, rid: str) -> _Child:
        t0 = time.perf_counter()
        ep = self._endpoint(rid)
        argv = ["ubswarm_mesh.cli.main", "peer", "--fleet", str(self.fleet_file), "--robot", rid, "--speed", "1",
                "--status-hz", f"{self.status_hz:g}", "--swarm", self.swarm,
                *(["--config", str(self.dir / "client.json5")] if self.router_ep else ["--listen", ep]),
                "--lease", f"{self.lease_s:g}", *self._connect_args(),
                # plain on purpose when not --secure: namespaced hosts are this machine's own test hosts
                *(self._secure_args() or ["--insecure"])]
        child = _Child(rid, argv, self.dir / f"{rid}.log", (rid,), self.where(rid)[1])
        self.children.append(child)
        self.wait_alive((rid,), t0)
        self.holder_proc[rid] = child
        return child

    def spawn_gateway(self, i: int, robots: tuple[str, ...]) -> _Child:
        t0 = time.perf_counter()
        host, prefix = self.where(robots[0])
        argv = ["ubswarm_mesh.bench.failover", "--fleet", str(self.fleet_file), "--swarm", self.swarm,
                "--lease", f"{self.lease_s:g}", "--status-hz", f"{self.status_hz:g}", "--host", host]
        argv += self._connect_args() + (["--mode", "client"] if self.router_ep else [])
        argv += [a for r in robots for a in ("--robot", f"{r}={self.ports[r]}")]
        argv += self._secure_args(f"gw{i}")
        argv += self.gateway_args.get(i, [])
        child = _Child(f"gateway{i}", argv, self.dir / f"gateway{i}.log", robots, prefix)
        self.children.append(child)
        self.wait_alive(robots, t0)
        return child

    def check_children(self) -> None:
        dead = [c for c in self.children if not c.alive()]
        if dead:
            raise MeshError(f"bench process {dead[0].name} exited with {dead[0].proc.returncode}; see {dead[0].log}")

    def wait_alive(self, robots: Collection[str], since: float) -> None:
        """Until each robot's token is up and a status of it arrived after ``since``."""
        want = {self.obs.keys.alive(r) for r in robots}
        self.obs.watch.update(robots)
        deadline = time.monotonic() + self.timeout
        while True:
            self.check_children()
            left = deadline - time.monotonic()
            if left <= 0:
                raise MeshTimeoutError(f"robots {', '.join(sorted(robots))} did not come up within {self.timeout:g} s; logs in {self.dir}")
            try:
                self.session.wait_alive(self.obs.keys.alive_all, want, timeout=min(2.0, left))
                break
            except MeshTimeoutError:
                continue
        self.obs.wait(lambda: all(r in self.obs.status and self.obs.status[r].t > since for r in robots),
                      self.timeout, f"a status of each of {', '.join(sorted(robots))}")

    def start(self) -> None:
        self.progress(f"bench failover: {len(self.layout.ids)} proxies in "
                      f"{len(self.layout.holders) + len(self.layout.gateways)} processes starting ...")
        t0 = time.perf_counter()
        for rid in self.layout.holders:
            self.spawn_holder(rid)
        for i, g in enumerate(self.layout.gateways):
            self.spawn_gateway(i, g)
        self.wait_alive(self.layout.ids, t0)
        self.progress(f"  up in {time.perf_counter() - t0:.1f} s")
        self.memory_at_start = self.memory()

    # -- rounds
    def _new_mission(self, kind: str, holder: str) -> tuple[Mission, Any]:
        from ..wire.messages import ClaimState, MissionSpec, RobotState

        self._round += 1
        m = round_mission(self.mission, f"{kind}{self._round:03d}", holder, self.layout)
        mark = len(self.obs.claims)
        spec = MissionSpec(m, started_at=time.time())
        self.obs.send(spec)
        self.obs.wait(lambda: self.obs.first_claim(mark, lambda c: c.mission == m.id and c.state == ClaimState.HELD), self.timeout,
                      f"the initial claim of mission {m.id}")
        first = self.obs.first_claim(mark, lambda c: c.mission == m.id)
        assert first is not None
        if first.body.holders != (holder,):
            raise MeshError(f"mission {m.id}: the plan gave {SUBTASK} to {first.body.holders}, not {holder}; "
                            "the generated batteries should make the holder the fittest")
        # A fault belongs to a running mission: wait until every proxy has made its initial
        # plan (its status is past REASONING), as a crash while some still plan is another case.
        self.obs.wait(lambda: all((s := self.obs.status.get(r)) is not None and s.t > first.t
                                  and s.body.state != RobotState.REASONING for r in self.layout.ids),
                      self.timeout, f"every proxy done planning {m.id}")
        return m, spec

    def _stop(self, spec: Any) -> None:
        self.obs.send(replace(spec, stopped=True))

    def _takeover(self, m: Mission, holder: str, mark: int) -> _Seen:
        from ..wire.messages import ClaimState

        def pred(c: Any) -> bool:
            return c.mission == m.id and c.state == ClaimState.HELD and c.epoch > 1 and holder not in c.holders

        self.obs.wait(lambda: self.obs.first_claim(mark, pred), self.timeout, f"the takeover of mission {m.id}")
        seen = self.obs.first_claim(mark, pred)
        assert seen is not None
        return seen

    def sensor_round(self, holder: str) -> dict[str, Any]:
        from ..wire.messages import Action, DeviceState, EventType, RobotState

        m, spec = self._new_mission("s", holder)
        self.obs.wait(lambda: (s := self.obs.status.get(holder)) is not None and s.body.state == RobotState.WORKING
                      and any(h.mission == m.id for h in s.body.held), self.timeout, f"{holder} working on {m.id}")
        # the WORKING status was sent at one of the holder's ticks: inject at a random phase of the next
        time.sleep(self.rng.uniform(0.0, TICK_S))
        mark, emark, rmark = len(self.obs.claims), len(self.obs.events), len(self.obs.rounds)
        t0 = time.perf_counter()
        self.obs.command(holder, Action.COVER_DEVICE, device=DEVICE)
        new = self._takeover(m, holder, mark)
        ev = next((e for e in self.obs.events[emark:] if e.body.robot == holder and e.body.event == EventType.SENSOR_FAILED), None)
        rnd = self.obs.wait(lambda: next((r for r in self.obs.rounds[rmark:] if r.body.mission == m.id), None),
                            self.timeout, f"the round summary of {m.id}")
        self._stop(spec)
        self.obs.command(holder, Action.RESTORE_DEVICE, device=DEVICE)
        since = time.perf_counter()
        self.obs.wait(lambda: (s := self.obs.status.get(holder)) is not None and s.t > since and not s.body.held
                      and dict(s.body.devices).get(DEVICE) == DeviceState.OK, self.timeout, f"{holder} restored")
        return {"mission": m.id, "holder": holder, "winner": ",".join(new.body.holders),
                "total_ms": (new.t - t0) * 1e3, "detect_ms": None if ev is None else (ev.t - t0) * 1e3,
                "auction_ms": rnd.body.latency_ms, "bids": len(rnd.body.bids), "timeouts": len(rnd.body.timeouts)}

    def crash_round(self, holder: str) -> dict[str, Any]:
        m, spec = self._new_mission("c", holder)
        time.sleep(self.rng.uniform(0.0, TICK_S))
        mark, rmark = len(self.obs.claims), len(self.obs.rounds)
        proc = self.holder_proc[holder]
        t0 = time.perf_counter()
        proc.kill9()
        new = self._takeover(m, holder, mark)
        # the crash auction's round summary, published with its claim
        rnd = self.obs.within(lambda: next((r for r in self.obs.rounds[rmark:] if r.body.mission == m.id), None), 2.0)
        self._stop(spec)
        self.children.remove(proc)
        self.ports[holder] = self._free_port()  # a fresh port: the old one may linger
        self.spawn_holder(holder)
        total = (new.t - t0) * 1e3
        return {"mission": m.id, "holder": holder, "winner": ",".join(new.body.holders), "total_ms": total,
                "call_ms": None if rnd is None else total - rnd.body.latency_ms}  # kill -> the call for bids

    def freeze_round(self, holder: str) -> dict[str, Any]:
        """SIGSTOP of the holder (a silent cut on one host) -> the new claim; then SIGCONT, and the
        thawed holder's statuses, until it no longer holds the old epoch: any that says it works
        (a job running, not paused) on the re-auctioned sub-task is work it must not do."""
        from ..wire.messages import RobotState

        m, spec = self._new_mission("z", holder)
        time.sleep(self.rng.uniform(0.0, TICK_S))
        mark = len(self.obs.claims)
        proc = self.holder_proc[holder]
        t0 = time.perf_counter()
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            new = self._takeover(m, holder, mark)
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        t_cont = time.perf_counter()
        epoch = new.body.epoch
        worked = 0
        last: _Seen | None = None
        deadline = t_cont + self.timeout
        while time.perf_counter() < deadline:  # every status of the holder (10 Hz) stays latest for 100 ms
            s = self.obs.status.get(holder)
            if s is not None and s.t > t_cont and s is not last:
                last = s
                old = [h for h in s.body.held if h.mission == m.id and h.epoch < epoch]
                if old and s.body.state in (RobotState.WORKING, RobotState.NAVIGATING):
                    worked += 1
                if not old:
                    break
            time.sleep(0.005)
        else:
            raise MeshTimeoutError(f"{holder} still held {m.id} at its old epoch {self.timeout:g} s after SIGCONT")
        self._stop(spec)
        since = time.perf_counter()
        self.obs.wait(lambda: (s := self.obs.status.get(holder)) is not None and s.t > since
                      and not any(h.mission == m.id for h in s.body.held), self.timeout, f"{holder} back after SIGCONT")
        return {"mission": m.id, "holder": holder, "winner": ",".join(new.body.holders),
                "total_ms": (new.t - t0) * 1e3, "thawed_working_statuses": worked}

    def fanout(self, seconds: float) -> dict[str, Any]:
        # Every mission is stopped by now; a fresh status of each robot tells which still
        # report claims of stopped missions (a proxy finding, counted, not a bench failure).
        since = time.perf_counter()
        self.obs.wait(lambda: all((s := self.obs.status.get(r)) is not None and s.t > since for r in self.layout.ids),
                      self.timeout, "a fresh status of every robot")
        stale = {r: sorted({h.mission for h in self.obs.status[r].body.held})
                 for r in self.layout.ids if self.obs.status[r].body.held}
        fan = _Fanout()
        cpu0, t0 = self._cpu_s(), time.perf_counter()
        self.obs.fanout = fan
        time.sleep(seconds)  # the measurement window
        self.obs.fanout = None
        cores = (self._cpu_s() - cpu0) / (time.perf_counter() - t0)
        robots = set(self.layout.ids)
        lost = seq_losses({o: s for o, s in fan.seqs.items() if o in robots})
        silent = sorted(robots - set(fan.status))
        received = sum(fan.status.values())
        rates = [fan.status.get(r, 0) / seconds for r in sorted(robots)]
        return {"seconds": seconds, "robots": len(robots), "received": received, "lost": sum(lost.values()),
                "lost_by_robot": {r: n for r, n in sorted(lost.items()) if n}, "silent": silent,
                "stale_claims": stale, "swarm_cpu_cores": round(cores, 2),
                "rate_hz_mean": round(statistics.fmean(rates), 2), "rate_hz_min": round(min(rates), 2)}

    def _cpu_s(self) -> float:
        """User + system CPU seconds used so far by the live child processes."""
        total = 0
        for c in self.children:
            try:
                with open(f"/proc/{c.pid}/stat", encoding="ascii") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                total += int(fields[11]) + int(fields[12])  # utime, stime
            except OSError:
                continue
        return total / os.sysconf("SC_CLK_TCK")

    def memory(self) -> dict[str, Any]:
        """Peak and current RSS of the largest holder process and of a 10-proxy gateway (or the largest)."""
        holders = [c for c in self.children if len(c.robots) == 1 and c.robots[0] in self.layout.holders and c.alive()]
        gws = sorted((c for c in self.children if c.name.startswith("gateway") and c.alive()),
                     key=lambda c: (len(c.robots) != GATEWAY_SIZE, -len(c.robots)))
        one = max((read_memory(c.pid) for c in holders), key=lambda m: m.get("VmHWM", 0.0), default={})
        gw: dict[str, Any] = {}
        if gws:
            size = len(gws[0].robots)
            gw = max((read_memory(c.pid) for c in gws if len(c.robots) == size), key=lambda m: m.get("VmHWM", 0.0))
            gw["proxies"] = size
        return {"one_proxy": one, "gateway": gw, "processes": len(holders), "gateways": len(gws)}

    def close(self) -> None:
        self.obs.close()
        for c in self.children:  # all at once: one by one, 20 gateways outlast a Ctrl-C's grace
            if c.alive():
                c.proc.terminate()
        for c in self.children:
            c.stop()
        try:
            self.session.close()
        except MeshError:
            pass
        if self.router is not None:
            self.router.stop()


def _rounds(run: _Run, layout: Layout, warmup: int, rounds: int, crash_rounds: int,
            progress: Callable[[str], None], tag: str = "") -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The sensor-failure rounds (after ``warmup`` untimed ones) and the kill -9 rounds of one swarm."""
    sensor_rows = []
    for i in range(warmup + rounds):
        row = run.sensor_round(layout.holders[i % len(layout.holders)])
        if i >= warmup:
            sensor_rows.append(row)
        label = f"warm-up {i + 1}/{warmup}" if i < warmup else f"sensor round {i + 1 - warmup}/{rounds}"
        progress(f"{tag}{label}: "
                 f"{row['holder']} -> {row['winner']} in {row['total_ms']:.1f} ms "
                 f"(auction {row['auction_ms']:.1f} ms, {row['bids']} bids)")
    crash_rows = []
    for i in range(crash_rounds):
        row = run.crash_round(layout.holders[i % len(layout.holders)])
        crash_rows.append(row)
        call = "" if row["call_ms"] is None else f" (call for bids at {row['call_ms']:.1f} ms)"
        progress(f"{tag}crash round {i + 1}/{crash_rounds}: kill -9 {row['holder']} -> {row['winner']} in "
                 f"{row['total_ms']:.1f} ms{call}")
    return sensor_rows, crash_rows


def _stop_rounds(run: _Run, layout: Layout, n: int, progress: Callable[[str], None]) -> dict[str, Any]:
    """``n`` SIGSTOP rounds (after the kill -9 ones): take-over latency, and work by the thawed holder."""
    rows = []
    for i in range(n):
        row = run.freeze_round(layout.holders[i % len(layout.holders)])
        rows.append(row)
        progress(f"SIGSTOP round {i + 1}/{n}: {row['holder']} -> {row['winner']} in {row['total_ms']:.1f} ms; "
                 f"{row['thawed_working_statuses']} working statuses after the thaw")
    return {"total": latency_stats([r["total_ms"] for r in rows]),
            "thawed_working_statuses": sum(r["thawed_working_statuses"] for r in rows),
            "winners": sorted({r["winner"] for r in rows})}


def _stop_figures(stop: Mapping[str, Any] | None, lease_s: float) -> tuple[Figure, ...]:
    if not stop or not stop["total"].get("n"):
        return ()
    bound = (lease_s + FENCE_S) * 1000.0 + CRASH_SLACK_MS
    tot = stop["total"]
    p99 = tot.get("p99_ms")
    worked = stop["thawed_working_statuses"]
    return (Figure("SIGSTOP takeover p50", tot.get("p50_ms"), "ms", "-", None,
                   f"{tot.get('n')} SIGSTOP rounds (a silent cut: lease + fence)"),
            Figure("SIGSTOP takeover p99", p99, "ms", f"<= lease + fence + {CRASH_SLACK_MS:g} = {bound:g} ms",
                   None if p99 is None else p99 <= bound, "" if p99 is None else f"margin {bound - p99:.1f} ms"),
            Figure("thawed holder working on a re-auctioned sub-task", worked, "statuses", "0", worked == 0,
                   "statuses after SIGCONT that say it works at the old epoch"))


def _secure_rounds(layout: Layout, workdir: Path, *, lease_s: float, status_hz: float, progress: Callable[[str], None],
                   timeout: float, seed: int, warmup: int, rounds: int, crash_rounds: int) -> dict[str, Any]:
    """The same rounds on a second swarm of the same layout, every process on mutual TLS under the ACL."""
    workdir.mkdir()
    run = _Run(layout, lease_s=lease_s, status_hz=status_hz, workdir=workdir, progress=progress, timeout=timeout,
               seed=seed, secure=True)
    try:
        progress("the same rounds on mutual TLS with the fleet's access control ...")
        run.start()
        sensor, crash = _rounds(run, layout, warmup, rounds, crash_rounds, progress, "TLS ")
        return {"sensor": {"total": latency_stats([r["total_ms"] for r in sensor]),
                           "auction": latency_stats([r["auction_ms"] for r in sensor])},
                "crash": {"total": latency_stats([r["total_ms"] for r in crash])},
                "memory": run.memory()}
    finally:
        run.close()


def bench_failover(
    peers: int = 20,
    *,
    rounds: int = 30,
    warmup: int = 2,
    crash_rounds: int = 10,
    stop_rounds: int = 5,
    lease_s: float = 1.0,
    status_hz: float = 10.0,
    fanout_s: float = 5.0,
    rt_rounds: int = 300,
    holders: int = 3,
    per_gateway: int = GATEWAY_SIZE,
    timeout: float = 120.0,
    keep: bool = False,
    seed: int = 1,
    secure: bool = False,
    router: bool = False,
    progress: Callable[[str], None] = lambda _m: None,
) -> FailoverReport:
    """Run every figure of the module docstring in one go and report them with their targets.

    ``secure``: then a second swarm of the same layout on mutual TLS under the fleet's ACL
    (``--secure``) runs the same sensor and crash rounds; the figures add its takeover
    latencies and their ratio to the plain ones (target: TLS adds under 20 % at N=20).
    ``router``: every process (holders, gateways, the observer) a Zenoh client of one ``ubswarm
    router`` on loopback instead of a peer of all the others; the raw round trip stays a peer mesh.
    """
    from .roundtrip import query_roundtrip

    layout = plan_layout(peers, holders, per_gateway)
    if rounds < 1 or warmup < 0 or crash_rounds < 0 or rt_rounds < 1:
        raise ValueError(f"need --rounds >= 1, --warmup >= 0, --crash-rounds >= 0, --rt-rounds >= 1; "
                         f"got {rounds}, {warmup}, {crash_rounds}, {rt_rounds}")
    if stop_rounds < 0:
        raise ValueError(f"need --stop-rounds >= 0, got {stop_rounds}")
    if not 0.05 <= lease_s <= 60:
        raise ValueError(f"--lease must be 0.05..60 s, got {lease_s}")
    if not 0 < status_hz <= 100 or not fanout_s > 0:
        raise ValueError(f"--status-hz must be in (0, 100] and --fanout-s > 0, got {status_hz}, {fanout_s}")
    if not sys.platform.startswith("linux"):
        raise MeshError("bench failover reads /proc/<pid>/status and needs Linux")
    if router and secure:
        raise ValueError("--router and --secure do not run together yet; run one, then the other")
    t_start = time.perf_counter()
    workdir = Path(tempfile.mkdtemp(prefix="ubswarm-failover-"))
    run = _Run(layout, lease_s=lease_s, status_hz=status_hz, workdir=workdir, progress=progress, timeout=timeout,
               seed=seed, router=router)
    failed = True
    tls: dict[str, Any] | None = None
    try:
        try:
            run.start()
            progress(f"raw query round trip among {peers} peers, {rt_rounds} gets ...")
            # beyond SESSION_PER_PEER_UP_TO, N sessions in this one process would measure this process, not
            # Zenoh: the baseline then has the swarm's own shape, N queryables over one session per process
            procs = len(layout.holders) + len(layout.gateways) + 1
            raw = query_roundtrip(peers, rt_rounds, sessions=None if peers <= SESSION_PER_PEER_UP_TO else procs,
                                  ready_timeout=timeout)  # 30 s was not enough beside 200 proxies (load 200)
            progress(f"  median {raw['median_ms']} ms, p99 {raw['p99_ms']} ms")
            sensor_rows, crash_rows = _rounds(run, layout, warmup, rounds, crash_rounds, progress)
            stop = _stop_rounds(run, layout, stop_rounds, progress)
            progress(f"status fan-out: {peers} proxies at {status_hz:g} Hz for {fanout_s:g} s ...")
            fan = run.fanout(fanout_s)
            progress(f"  {fan['received']} received, {fan['lost']} lost")
            mem = run.memory()
            mem["at_start"] = run.memory_at_start
        finally:
            run.close()
        if secure:
            tls = _secure_rounds(layout, workdir / "tls", lease_s=lease_s, status_hz=status_hz, progress=progress,
                                 timeout=timeout, seed=seed, warmup=warmup, rounds=rounds, crash_rounds=crash_rounds)
        failed = False
    finally:
        if keep or failed:
            progress(f"logs kept in {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    sensor = {
        "total": latency_stats([r["total_ms"] for r in sensor_rows]),
        "detect": latency_stats([r["detect_ms"] for r in sensor_rows if r["detect_ms"] is not None]),
        "auction": latency_stats([r["auction_ms"] for r in sensor_rows]),
        "incomplete_auctions": sum(1 for r in sensor_rows if r["timeouts"]),
        "bids_per_round": min((r["bids"] for r in sensor_rows), default=0),
        # every bidder the call expected, bid in time or named late in the round's summary
        "accounted_per_round": min((r["bids"] + r["timeouts"] for r in sensor_rows), default=0),
        # rounds whose auctioneer did not count every peer live (no token, or no status within silent_s)
        "short_rounds": sum(1 for r in sensor_rows if r["bids"] + r["timeouts"] < peers),
        "winners": sorted({r["winner"] for r in sensor_rows}),
    }
    crash = {"total": latency_stats([r["total_ms"] for r in crash_rows]),
             "call": latency_stats([r["call_ms"] for r in crash_rows if r["call_ms"] is not None]),
             "winners": sorted({r["winner"] for r in crash_rows}), "sigstop": stop}
    figs = (_figures(peers, raw, sensor, crash, fan, mem, lease_s, status_hz) + _stop_figures(stop, lease_s)
            + _tls_figures(peers, sensor, crash, tls))
    lay = {"holders": list(layout.holders), "gateways": [list(g) for g in layout.gateways]}
    notes = []
    if router:
        notes.append("note: --router: every process a client of one router; the raw round trip is a peer mesh")
    if fan["stale_claims"]:
        notes.append("note: after every mission was stopped, these robots still report claims of stopped missions "
                     "(a claim that arrives after the stop is applied again): "
                     + ", ".join(f"{r} ({', '.join(ms)})" for r, ms in fan["stale_claims"].items()))
    if sensor["short_rounds"]:
        notes.append(f"note: in {sensor['short_rounds']} sensor rounds the auctioneer did not count every peer "
                     "live (no token, or no status heard within silent_s)")
    if sensor["incomplete_auctions"]:
        notes.append(f"note: {sensor['incomplete_auctions']} sensor rounds had live peers that did not bid within t_out")
    return FailoverReport(peers, lay, lease_s, status_hz, raw, sensor, crash, fan, mem, figs,
                          round(time.perf_counter() - t_start, 1), tuple(notes), tls)


# ------------------------------------------------------------------ gateway child
def gateway_main(argv: Sequence[str]) -> int:
    """A gateway process for the bench: the named robots, each proxy on its own port."""
    from ..clock import ScaledClock
    from ..kb import load_fleet
    from ..mesh.gateway import Gateway
    from ..mesh.proxy import ProxyOptions
    from ..mesh.session import MeshConfig, open_session

    p = argparse.ArgumentParser(prog="python -m ubswarm_mesh.bench.failover")
    p.add_argument("--fleet", required=True)
    p.add_argument("--swarm", required=True)
    p.add_argument("--lease", type=float, required=True)
    p.add_argument("--status-hz", type=float, required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--robot", action="append", required=True, metavar="ID=PORT")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    p.add_argument("--mode", choices=("peer", "client"), default="peer",
                   help="peer (listens on its robots' ports) or client of the router it connects to")
    p.add_argument("--secure", default=None, metavar="DIR")
    p.add_argument("--identity", default=None)
    p.add_argument("--tracemalloc", default=None, metavar="DIR",
                   help="trace allocations; on SIGUSR1 dump a snapshot to DIR/snap-<k>.tm (bench soak --tracemalloc)")
    args = p.parse_args(argv)
    if args.tracemalloc:
        _trace_on_sigusr1(Path(args.tracemalloc))
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    ports = dict((r, int(port)) for r, _, port in (x.partition("=") for x in args.robot))
    fleet = load_fleet(args.fleet)

    # one session for the whole gateway, listening on every port the layout gave its robots
    own = tuple(f"tcp/{args.host}:{port}" for port in ports.values()) if args.mode == "peer" else ()
    tls = None
    if args.secure:
        from ..security.pki import load_pki

        tls = load_pki(args.secure).tls(args.identity)
    session = open_session(MeshConfig(mode=args.mode, listen=own, connect=tuple(args.connect), multicast_scouting=False,
                                      lease_s=args.lease, scouting_delay_s=0.0, tls=tls))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    gw = Gateway(fleet, list(ports), session, ScaledClock(1.0, epoch=0.0),
                 ProxyOptions(swarm=args.swarm, status_hz=args.status_hz, lease_s=args.lease))
    gw.start()
    sys.stderr.write(f"gateway up: {len(gw.proxies)} proxies\n")
    try:
        while not stop.wait(0.5):  # a timed wait: signal handlers (SIGUSR1) run in this thread
            pass
    except KeyboardInterrupt:
        pass
    finally:
        gw.stop()
    return 0


def _trace_on_sigusr1(out: Path) -> None:
    import tracemalloc

    tracemalloc.start(8)
    out.mkdir(parents=True, exist_ok=True)
    count = [0]

    def dump(*_: object) -> None:
        count[0] += 1
        tmp = out / f"snap-{count[0]}.tm.part"
        tracemalloc.take_snapshot().dump(str(tmp))
        tmp.rename(out / f"snap-{count[0]}.tm")  # whole or absent: the bench waits for the name

    signal.signal(signal.SIGUSR1, dump)


def failover_of_args(args: argparse.Namespace, progress: Callable[[str], None]) -> FailoverReport:
    """:func:`bench_failover` with the options of ``ubswarm bench failover`` (one host)."""
    return bench_failover(
        args.peers, rounds=args.rounds, warmup=args.warmup, crash_rounds=args.crash_rounds, stop_rounds=args.stop_rounds, lease_s=args.lease,
        status_hz=args.status_hz, fanout_s=args.fanout_s, rt_rounds=args.rt_rounds, holders=args.holders,
        per_gateway=args.per_gateway, timeout=args.timeout, keep=args.keep, seed=args.seed, secure=args.secure,
        router=getattr(args, "router", False), progress=progress)


if __name__ == "__main__":  # the gateway child of the bench
    sys.exit(gateway_main(sys.argv[1:]))
