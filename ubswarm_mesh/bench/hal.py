"""Remote HAL: read round trip p50/p99 beside a raw Zenoh query in the same run; reads/s over 5 robots.

Five robot proxies (the paper fleet, kinematic bodies) and one client, each
on its own Zenoh peer on ``tcp/127.0.0.1``.  The baseline is a plain
``MeshSession.get`` to a queryable on the first robot's session that answers
with bytes of a read reply's size: what the remote HAL adds is the codec
(request and reply envelopes, both validated), the server's checks and the
HAL read itself.  Raw gets and remote reads alternate, so both see the same
machine load.  Throughput: reads cycling over the five robots, one in flight,
then one thread per robot sharing the client (five in flight).
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time
from collections.abc import Callable, Sequence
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
    late_robots: int
    failed_reads: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def table(self) -> str:
        r = self
        ok = "met" if r.ratio_p50 <= r.target_ratio and r.ratio_p99 <= r.target_ratio else "NOT met"
        return "\n".join([
            f"remote HAL read vs raw Zenoh query, loopback, {r.rounds} alternating round trips "
            f"(reply {r.reply_bytes} B)",
            f"{'':<26}{'p50 ms':>10}{'p99 ms':>10}",
            f"{'raw Zenoh get':<26}{r.raw_p50_ms:>10.3f}{r.raw_p99_ms:>10.3f}",
            f"{'remote HAL read':<26}{r.hal_p50_ms:>10.3f}{r.hal_p99_ms:>10.3f}",
            f"{'ratio (target <= 1.5x)':<26}{r.ratio_p50:>9.2f}x{r.ratio_p99:>9.2f}x   target {ok}",
            f"reads/s from one client over {r.robots} robots: {r.seq_reads_per_s:,.0f} one in flight, "
            f"{r.par_reads_per_s:,.0f} with {r.robots} in flight",
            f"late or missing replies: {r.late_client} at the client, {r.late_robots} dropped by the robots; "
            f"failed reads {r.failed_reads}",
        ])


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> HalBenchReport:
    from ..clock import ScaledClock
    from ..errors import HalError
    from ..hal.kinematic import KinematicHal
    from ..kb import load_fleet
    from ..keys import Keys
    from ..mesh.halclient import RemoteHal
    from ..mesh.net import open_loopback_mesh
    from ..mesh.proxy import ProxyOptions, RobotProxy
    from ..wire import codec
    from ..wire.messages import HalOp, HalReply, HalRequest

    if args.rounds < 10 or not args.seconds > 0 or not args.budget > 0:
        raise ValueError("--rounds must be >= 10, --seconds and --budget > 0")
    fleet = load_fleet(FLEET)
    robots = fleet.robots[:5]
    clock = ScaledClock(1.0, epoch=0.0)
    keys = Keys(f"benchhal{int(time.time()) % 100000}")
    progress(f"opening {len(robots) + 1} loopback peers and {len(robots)} proxies ...")
    mesh = open_loopback_mesh(len(robots) + 1)
    proxies = []
    try:
        for i, r in enumerate(robots):
            p = RobotProxy(r, mesh[i], KinematicHal(r, clock, seed=i), clock, ProxyOptions(swarm=keys.swarm),
                           fleet=fleet)
            p.start()
            proxies.append(p)
        client = mesh[len(robots)]
        client.wait_alive(keys.alive_all, {keys.alive(r.id) for r in robots}, timeout=30.0)
        sensor = {r.id: next(d.name for d in r.devices if d.kind.value in ("ultrasonic", "infrared", "sonar"))
                  for r in robots}
        r0 = robots[0].id
        sample = HalReply(r0, sensor[r0], HalOp.READ, value=1.234567)
        reply = codec.encode(codec.envelope(sample, r0, 1, clock.now(), deadline=clock.now() + 1.0))
        raw_key = f"{keys.prefix}/_bench/raw"
        mesh[0].queryable(raw_key, lambda _k, _p: [(raw_key, reply)])
        ready = f"{keys.prefix}/_bench/ready"
        mesh[0].declare_token(ready)
        client.wait_alive(ready, {ready}, timeout=30.0)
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
        late_robots = sum(p.hal_server.late for p in proxies)
        hal.close()
    finally:
        for p in proxies:
            p.stop()
        mesh.close()
    raw50, raw99, hal50, hal99 = _pct(raw_ms, 50), _pct(raw_ms, 99), _pct(hal_ms, 50), _pct(hal_ms, 99)
    return HalBenchReport(
        rounds=args.rounds,
        raw_p50_ms=round(raw50, 4), raw_p99_ms=round(raw99, 4),
        hal_p50_ms=round(hal50, 4), hal_p99_ms=round(hal99, 4),
        ratio_p50=round(hal50 / raw50, 3), ratio_p99=round(hal99 / raw99, 3), target_ratio=TARGET_RATIO,
        reply_bytes=len(reply), robots=len(robots),
        seq_reads_per_s=round(seq, 1), par_reads_per_s=round(par, 1),
        late_client=hal.late, late_robots=late_robots, failed_reads=failed,
    )
