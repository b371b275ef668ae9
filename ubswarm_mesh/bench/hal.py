"""Remote HAL: read round trip p50/p99 beside a raw Zenoh query in the same run; reads/s over 5 robots.

Five robots of the paper fleet (kinematic bodies), each a real ``ubswarm
peer`` process, and one client (this process), all peers on
``tcp/127.0.0.1``.  The baseline is a plain ``MeshSession.get`` to a
queryable in one more process that answers with bytes of a read reply's
size: what the remote HAL adds is the codec (request and reply envelopes,
both validated), the robot's checks and the HAL read itself.  Raw gets and
remote reads alternate, so both see the same machine load.  Throughput:
reads cycling over the five robots, one in flight, then one thread per robot
sharing the client (five in flight).  ``--inproc`` runs the proxies and the
raw queryable in this process instead (one interpreter for everything).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "run", "HalBenchReport"]

TARGET_RATIO = 1.5
FLEET = Path(__file__).resolve().parents[2] / "deploy" / "fleets" / "paper.toml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rounds", type=int, default=1000, help="round trips of each kind, alternating (default 1000)")
    p.add_argument("--seconds", type=float, default=3.0, help="seconds of each throughput run (default 3)")
    p.add_argument("--budget", type=float, default=500.0, metavar="MS", help="each read's deadline in ms (default 500)")
    p.add_argument("--inproc", action="store_true", help="proxies and the raw queryable in this process (no peer processes)")


def _pct(ms: Sequence[float], q: float) -> float:
    s = sorted(ms)
    if len(s) == 1:
        return s[0]
    return statistics.quantiles(s, n=100, method="inclusive")[int(q) - 1]


@dataclass(frozen=True, slots=True)
class HalBenchReport:
    rounds: int
    raw_p50_ms: float
    raw_p99_ms: float
    hal_p50_ms: float
    hal_p99_ms: float
    ratio_p50: float
    ratio_p99: float
    target_ratio: float
    reply_bytes: int
    robots: int
    seq_reads_per_s: float
    par_reads_per_s: float
    late_client: int
    late_robots: int  # -1: not known (the robots run in other processes)
    failed_reads: int
    processes: bool = True  # robots and the raw queryable in processes of their own

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def table(self) -> str:
        r = self
        ok = "met" if r.ratio_p50 <= r.target_ratio and r.ratio_p99 <= r.target_ratio else "NOT met"
        where = "robots and raw queryable in their own processes" if r.processes else "everything in one process"
        robots_late = "n/a" if r.late_robots < 0 else str(r.late_robots)
        return "\n".join([
            f"remote HAL read vs raw Zenoh query, loopback, {where}, {r.rounds} alternating round trips "
            f"(reply {r.reply_bytes} B)",
            f"{'':<26}{'p50 ms':>10}{'p99 ms':>10}",
            f"{'raw Zenoh get':<26}{r.raw_p50_ms:>10.3f}{r.raw_p99_ms:>10.3f}",
            f"{'remote HAL read':<26}{r.hal_p50_ms:>10.3f}{r.hal_p99_ms:>10.3f}",
            f"{'ratio (target <= 1.5x)':<26}{r.ratio_p50:>9.2f}x{r.ratio_p99:>9.2f}x   target {ok}",
            f"reads/s from one client over {r.robots} robots: {r.seq_reads_per_s:,.0f} one in flight, "
            f"{r.par_reads_per_s:,.0f} with {r.robots} in flight",
            f"late or missing replies: {r.late_client} at the client, {robots_late} dropped by the robots; "
            f"failed reads {r.failed_reads}",
        ])


_RAW_CHILD = r"""
import sys
from ubswarm_mesh.mesh.session import MeshConfig, open_session
listen, key, reply, ready = sys.argv[1], sys.argv[2], bytes.fromhex(sys.argv[3]), sys.argv[4]
s = open_session(MeshConfig(listen=(listen,), connect=tuple(sys.argv[5:]), multicast_scouting=False))
s.queryable(key, lambda _k, _p: [(key, reply)])
s.declare_token(ready)
sys.stdin.read()
s.close()
"""


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> HalBenchReport:
    from ..clock import ScaledClock
    from ..errors import HalError
    from ..kb import load_fleet
    from ..keys import Keys
    from ..mesh.halclient import RemoteHal
    from ..wire import codec
    from ..wire.messages import HalOp, HalReply, HalRequest

    if args.rounds < 10 or not args.seconds > 0 or not args.budget > 0:
        raise ValueError("--rounds must be >= 10, --seconds and --budget > 0")
    fleet = load_fleet(FLEET)
    robots = fleet.robots[:5]
    clock = ScaledClock(1.0, epoch=0.0)
    keys = Keys(f"benchhal{os.getpid()}")
    sensor = {r.id: next(d.name for d in r.devices if d.kind.value in ("ultrasonic", "infrared", "sonar"))
              for r in robots}
    r0 = robots[0].id
    sample = HalReply(r0, sensor[r0], HalOp.READ, value=1.234567)
    reply = codec.encode(codec.envelope(sample, r0, 1, clock.now(), deadline=clock.now() + 1.0))
    raw_key, ready = keys.bench("raw"), keys.bench("ready")
    with ExitStack() as stack:
        if args.inproc:
            client, proxies = _in_process(stack, fleet, robots, keys, clock, raw_key, reply, ready, progress)
        else:
            client, proxies = _processes(stack, robots, keys, raw_key, reply, ready, progress)
        client.wait_alive(keys.alive_all, {keys.alive(r.id) for r in robots}, timeout=60.0)
        client.wait_alive(ready, {ready}, timeout=60.0)
        budget = args.budget / 1000.0
        hal = RemoteHal(client, keys, clock=clock, budget_s=budget)
        request = HalRequest(r0, sensor[r0], HalOp.READ, hal.client, budget_ms=args.budget)
        query = b"q" * len(codec.encode(codec.envelope(request, hal.client, 1, clock.now(), deadline=clock.now() + budget)))
        progress(f"{args.rounds} raw gets and {args.rounds} remote reads, alternating ...")
        raw_ms: list[float] = []
        hal_ms: list[float] = []
        failed = 0
        for i in range(args.rounds + 50):
            t0 = time.perf_counter()
            client.get(raw_key, query, timeout=budget + 0.5, expected=1)
            t1 = time.perf_counter()
            try:
                hal.read(r0, sensor[r0])
            except HalError:
                failed += 1
            t2 = time.perf_counter()
            if i >= 50:  # warm-up
                raw_ms.append((t1 - t0) * 1000.0)
                hal_ms.append((t2 - t1) * 1000.0)
        progress(f"throughput: {args.seconds:g} s one read in flight, {args.seconds:g} s with {len(robots)} ...")
        ids = [r.id for r in robots]
        n = 0
        t_end = time.perf_counter() + args.seconds
        t0 = time.perf_counter()
        while time.perf_counter() < t_end:
            rid = ids[n % len(ids)]
            try:
                hal.read(rid, sensor[rid])
            except HalError:
                failed += 1
            n += 1
        seq = n / (time.perf_counter() - t0)
        counts = [0] * len(ids)
        fails = [0] * len(ids)
        t_end = time.perf_counter() + args.seconds

        def worker(k: int) -> None:
            rid = ids[k]
            while time.perf_counter() < t_end:
                try:
                    hal.read(rid, sensor[rid])
                except HalError:
                    fails[k] += 1
                counts[k] += 1

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(len(ids))]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        par = sum(counts) / (time.perf_counter() - t0)
        failed += sum(fails)
        late_robots = sum(p.hal_server.late for p in proxies) if proxies is not None else -1
        hal.close()
    raw50, raw99, hal50, hal99 = _pct(raw_ms, 50), _pct(raw_ms, 99), _pct(hal_ms, 50), _pct(hal_ms, 99)
    return HalBenchReport(
        rounds=args.rounds,
        raw_p50_ms=round(raw50, 4), raw_p99_ms=round(raw99, 4),
        hal_p50_ms=round(hal50, 4), hal_p99_ms=round(hal99, 4),
        ratio_p50=round(hal50 / raw50, 3), ratio_p99=round(hal99 / raw99, 3), target_ratio=TARGET_RATIO,
        reply_bytes=len(reply), robots=len(robots),
        seq_reads_per_s=round(seq, 1), par_reads_per_s=round(par, 1),
        late_client=hal.late, late_robots=late_robots, failed_reads=failed, processes=not args.inproc,
    )


def _in_process(stack: ExitStack, fleet: Any, robots: Sequence[Any], keys: Any, clock: Any, raw_key: str,
                reply: bytes, ready: str, progress: Callable[[str], None]) -> tuple[Any, list[Any] | None]:
    from ..hal.kinematic import KinematicHal
    from ..mesh.net import open_loopback_mesh
    from ..mesh.proxy import ProxyOptions, RobotProxy

    progress(f"opening {len(robots) + 1} loopback peers and {len(robots)} proxies in this process ...")
    mesh = open_loopback_mesh(len(robots) + 1)
    stack.callback(mesh.close)
    proxies = []
    for i, r in enumerate(robots):
        p = RobotProxy(r, mesh[i], KinematicHal(r, clock, seed=i), clock, ProxyOptions(swarm=keys.swarm), fleet=fleet)
        p.start()
        stack.callback(p.stop)
        proxies.append(p)
    mesh[0].queryable(raw_key, lambda _k, _p: [(raw_key, reply)])
    mesh[0].declare_token(ready)
    return mesh[len(robots)], proxies


def _processes(stack: ExitStack, robots: Sequence[Any], keys: Any, raw_key: str, reply: bytes, ready: str,
               progress: Callable[[str], None]) -> tuple[Any, None]:
    from ..mesh.net import free_port, loopback_endpoint
    from ..mesh.session import MeshConfig, open_session

    progress(f"starting {len(robots)} `ubswarm peer` processes and a raw queryable process ...")
    eps = [loopback_endpoint(free_port()) for _ in range(len(robots) + 2)]  # robots, raw, client
    procs: list[subprocess.Popen[bytes]] = []

    def stop_all() -> None:
        for pr in procs:
            if pr.poll() is None:
                pr.terminate()
        for pr in procs:
            try:
                pr.wait(timeout=15)
            except subprocess.TimeoutExpired:
                pr.kill()

    stack.callback(stop_all)
    for i, r in enumerate(robots):
        others = [a for e in eps if e != eps[i] for a in ("--connect", e)]
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "ubswarm_mesh.cli.main", "peer", "--fleet", str(FLEET), "--robot", r.id,
             "--swarm", keys.swarm, "--listen", eps[i], "--lease", "2", *others],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    procs.append(subprocess.Popen(
        [sys.executable, "-c", _RAW_CHILD, eps[-2], raw_key, reply.hex(), ready, *(e for e in eps if e != eps[-2])],
        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    client = open_session(MeshConfig(listen=(eps[-1],), connect=tuple(eps[:-1]), multicast_scouting=False))
    stack.callback(client.close)
    return client, None
