"""Serial link against the simulated Uno: command round trip and throughput at 115200 baud.

The real firmware runs in simavr (``firmware/build/ubswarm-sim``) behind a pty; the host
side is the real :class:`~ubswarm_mesh.serial.link.BoardLink`.  simavr paces its UART at the
baud rate in *simulated* cycles but does not run at real speed, so every figure is taken
in simulated time, from the cycle at which each frame's first byte and its delimiter
crossed the UART (the harness logs them), and set beside the line's theoretical limit for
the same frames: a round trip can be no shorter than the request's and the reply's frame
times, and a stream of replies no faster than one reply frame time each.  Wall-clock
figures (pyserial on the pty, the harness's thread, the OS) are shown beside them.
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from ..serial.framing import encode_frame
from ..serial.link import BoardLink
from ..serial.protocol import CONST, Msg
from ..serial.simboard import SimBoard

__all__ = ["add_arguments", "run", "SerialBenchReport"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rounds", type=int, default=300, help="sequential round trips (default 300)")
    p.add_argument("--stream", type=int, default=600, help="requests in the throughput run (default 600)")
    p.add_argument("--payload", type=int, default=16, help="PING payload bytes, 0..64 (default 16)")
    p.add_argument("--window", type=int, default=6, help="requests in flight in the throughput run (default 6)")


def _pct(xs: Sequence[float], q: int) -> float:
    if len(xs) == 1:
        return xs[0]
    return statistics.quantiles(sorted(xs), n=100, method="inclusive")[q - 1]


@dataclass(frozen=True, slots=True)
class SerialBenchReport:
    baud_nominal: int
    baud_simulated: float  # the Uno's UBRR gives 117647 baud for 115200
    request_bytes: int
    reply_bytes: int
    payload_bytes: int
    rounds: int
    rtt_sim_p50_us: float
    rtt_sim_p99_us: float
    rtt_limit_us: float  # request frame time + reply frame time
    rtt_ratio_p50: float  # p50 / limit (target <= 2)
    rtt_wall_p50_us: float
    rtt_wall_p99_us: float
    stream_requests: int
    window: int
    throughput_sim_Bps: float  # reply payload bytes per simulated second
    throughput_limit_Bps: float  # payload bytes per second with frames back to back on the busier direction
    throughput_ratio: float  # target >= 0.8
    throughput_wall_Bps: float
    sim_speed: float  # simulated seconds per wall second during the stream
    host_rejected: int  # frames the host rejected after the handshake (target 0)
    open_rejected: int  # before it: a boot report cut in half by the port's open (pyserial flushes input)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def table(self) -> str:
        r = self
        return "\n".join([
            f"serial link, simulated Uno, {r.baud_nominal} baud nominal ({r.baud_simulated:.0f} as the Uno's "
            f"UBRR makes it); PING with {r.payload_bytes}-byte payload: request {r.request_bytes} B, "
            f"reply {r.reply_bytes} B on the wire",
            f"{'':<28}{'simulated':>12}{'limit':>12}{'ratio':>8}{'wall':>12}",
            f"{'round trip p50 (us)':<28}{r.rtt_sim_p50_us:>12.0f}{r.rtt_limit_us:>12.0f}"
            f"{r.rtt_ratio_p50:>8.2f}{r.rtt_wall_p50_us:>12.0f}",
            f"{'round trip p99 (us)':<28}{r.rtt_sim_p99_us:>12.0f}{r.rtt_limit_us:>12.0f}"
            f"{r.rtt_sim_p99_us / r.rtt_limit_us:>8.2f}{r.rtt_wall_p99_us:>12.0f}",
            f"{'throughput (payload B/s)':<28}{r.throughput_sim_Bps:>12.0f}{r.throughput_limit_Bps:>12.0f}"
            f"{r.throughput_ratio:>8.2f}{r.throughput_wall_Bps:>12.0f}",
            f"{r.rounds} round trips, {r.stream_requests} streamed requests ({r.window} in flight); simulator ran "
            f"at {r.sim_speed:.2f}x real time; frames the host rejected: {r.host_rejected}"
            + (f" (and {r.open_rejected} cut by the port's open)" if r.open_rejected else ""),
        ])


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> SerialBenchReport:
    if not 0 <= args.payload <= CONST["MAX_BODY"]:
        raise ValueError(f"--payload must be 0..{CONST['MAX_BODY']}, got {args.payload}")
    if args.rounds < 2 or args.stream < 2 or args.window < 1:
        raise ValueError("--rounds and --stream must be >= 2 and --window >= 1")
    payload = bytes((i * 37 + 11) & 0xFF for i in range(args.payload))
    # the link sends a 0x00 before each request (it ends any half frame noise left behind)
    req_len = 1 + len(encode_frame(Msg.PING, 1, payload))
    rep_len = len(encode_frame(Msg.OK, 1, payload))  # the same bytes, so the same COBS length
    progress("starting the simulated Uno ...")
    with SimBoard() as sim:
        link = BoardLink(sim.pty, reconnect=False, timeout_s=5.0)
        link.open()
        at_open = link.decoder.rejected
        try:
            for _ in range(20):
                link.request(Msg.PING, payload)
            _, hz, cpb = sim.cycles()
            sim.timing()  # clear the log
            progress(f"{args.rounds} round trips ...")
            wall: list[float] = []
            for _ in range(args.rounds):
                t0 = time.perf_counter()
                link.request(Msg.PING, payload)
                wall.append(time.perf_counter() - t0)
            rx, tx = sim.timing()
            # rx starts at the first byte after the leading 0x00, which shares its arrival cycle:
            # count that 0x00's byte time too, as the limit does
            if len(rx) != args.rounds or len(tx) != args.rounds:
                raise RuntimeError(f"expected {args.rounds} frames each way on the UART, saw {len(rx)} and {len(tx)}")
            us_per_cycle = 1e6 / hz
            sim_rtt = [((t[1] + cpb) - r[0]) * us_per_cycle for r, t in zip(rx, tx, strict=True)]

            progress(f"{args.stream} requests, {args.window} in flight ...")
            count = [0]
            lock = threading.Lock()

            def worker() -> None:
                while True:
                    with lock:
                        if count[0] >= args.stream:
                            return
                        count[0] += 1
                    link.request(Msg.PING, payload)

            c0 = sim.cycles()[0]
            t0 = time.perf_counter()
            threads = [threading.Thread(target=worker) for _ in range(args.window)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            wall_stream = time.perf_counter() - t0
            c1 = sim.cycles()[0]
            rx, tx = sim.timing()
            span_s = ((tx[-1][1] + cpb) - rx[0][0]) / hz
        finally:
            link.close()
    byte_s = cpb / hz
    limit_rtt = (req_len + rep_len) * byte_s * 1e6
    # a stream runs no faster than its busier direction
    limit_bps = args.payload / (max(req_len, rep_len) * byte_s)
    thr = args.stream * args.payload / span_s
    p50 = statistics.median(sim_rtt)
    return SerialBenchReport(
        baud_nominal=CONST["BAUD"],
        baud_simulated=10 / byte_s,
        request_bytes=req_len,
        reply_bytes=rep_len,
        payload_bytes=args.payload,
        rounds=args.rounds,
        rtt_sim_p50_us=round(p50, 1),
        rtt_sim_p99_us=round(_pct(sim_rtt, 99), 1),
        rtt_limit_us=round(limit_rtt, 1),
        rtt_ratio_p50=round(p50 / limit_rtt, 3),
        rtt_wall_p50_us=round(statistics.median(wall) * 1e6, 1),
        rtt_wall_p99_us=round(_pct(wall, 99) * 1e6, 1),
        stream_requests=args.stream,
        window=args.window,
        throughput_sim_Bps=round(thr, 1),
        throughput_limit_Bps=round(limit_bps, 1),
        throughput_ratio=round(thr / limit_bps, 3) if limit_bps else 0.0,
        throughput_wall_Bps=round(args.stream * args.payload / wall_stream, 1),
        sim_speed=round((c1 - c0) / hz / wall_stream, 3),
        host_rejected=link.decoder.rejected - at_open,
        open_rejected=at_open,
    )
