"""Dashboard latency: from a status publication to the SSE event reaching a browser-like client.

A real ``ubswarm dashboard`` process (its own Zenoh peer and HTTP server) is
fed by ``--robots`` simulated robots publishing Status messages at
``--rate`` Hz from plain Zenoh sessions of this process (no proxies), while
``--clients`` SSE clients read ``/api/stream``.  Each robot event the server
sends carries the envelope time of the status it shows, so a client's
latency is its receive time minus that publication time (one machine, one
clock).  Figures over the measurement window after a warm-up: latency
p50/p99/max per event received by any client, events per client, statuses
published, resyncs (a client queue that overflowed), and the server
process's CPU (from /proc: its user + system time over the window, as a
share of one core).

Coalescing is part of what is measured: the server sends at most one change
per robot per 0.1 s, so a status that comes sooner waits (or is replaced by
the next one, which is then what is timed).
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import re
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..keys import Keys
from ..mesh.net import open_loopback_mesh
from ..wire import codec
from ..wire.messages import DeviceState, Mode, RobotState, Status

__all__ = ["add_arguments", "run", "DashboardBenchReport"]

_URL_RE = re.compile(r"on http://([0-9.]+):([0-9]+)/\?token=(\S+)")


@dataclass
class DashboardBenchReport:
    params: dict[str, Any]
    figures: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"bench": "dashboard", "params": self.params, **self.figures}

    def table(self) -> str:
        f, p = self.figures, self.params
        lat = f["latency_ms"]
        lines = [
            f"dashboard: {p['robots']} robots x {p['rate_hz']:g} Hz status, {p['clients']} SSE clients, "
            f"{f['window_s']:.1f} s measured after {p['warmup_s']:g} s warm-up",
            f"  status -> SSE latency   p50 {lat['p50']:.1f} ms   p99 {lat['p99']:.1f} ms   max {lat['max']:.1f} ms"
            f"   ({lat['n']} events)",
            f"  statuses published      {f['published']} ({f['published_per_s']:.0f}/s)",
            f"  events per client       {', '.join(str(n) for n in f['events_per_client'])} "
            f"({f['robot_event_rate_per_client']:.0f}/s each)",
            f"  resyncs (overflowed)    {f['resyncs']}",
            f"  server CPU              {100 * f['server_cpu_share']:.0f} % of one core "
            f"({100 * f['server_cpu_share'] / max(1, f['cpus']):.0f} % of {f['cpus']} cores)",
        ]
        return "\n".join(lines)


class _Client:
    def __init__(self, host: str, port: int, token: str) -> None:
        self.conn = http.client.HTTPConnection(host, port, timeout=60)
        self.conn.request("GET", "/api/stream", headers={"accept": "text/event-stream",
                                                         "authorization": f"Bearer {token}"})
        self.resp = self.conn.getresponse()
        if self.resp.status != 200:
            raise RuntimeError(f"/api/stream answered HTTP {self.resp.status}")
        self.measuring = False
        self.latencies: list[float] = []
        self.events = 0
        self.resyncs = 0
        self.stop = False
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        kind, data = "", ""
        try:
            while not self.stop:
                raw = self.resp.readline()
                if not raw:
                    return
                line = raw.decode().rstrip("\r\n")
                if line.startswith("event:"):
                    kind = line[6:].strip()
                elif line.startswith("data:"):
                    data = line[5:].strip()
                elif not line and data:
                    now = time.time()
                    if kind == "robot" and self.measuring:
                        ts = json.loads(data).get("ts")
                        if ts is not None:
                            self.latencies.append(now - ts)
                            self.events += 1
                    elif kind == "resync" and self.measuring:
                        self.resyncs += 1
                    kind, data = "", ""
        except (OSError, ValueError, http.client.HTTPException):
            return

    def close(self) -> None:
        self.stop = True
        sock = self.conn.sock
        if sock is not None:
            try:
                sock.shutdown(2)
            except OSError:
                pass
        self.thread.join(timeout=10)
        self.conn.close()


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _pct(xs: list[float], q: float) -> float:
    if len(xs) == 1:
        return xs[0]
    return statistics.quantiles(xs, n=1000, method="inclusive")[int(q * 1000) - 1]


def measure(robots: int, rate_hz: float, clients: int, duration_s: float, warmup_s: float,
            progress: Callable[[str], None], coalesce_s: float = 0.1) -> DashboardBenchReport:
    if robots < 1 or clients < 1 or not rate_hz > 0 or not duration_s > 0 or warmup_s < 0:
        raise ValueError("robots and clients must be >= 1, rate and duration > 0, warm-up >= 0")
    params = {"robots": robots, "rate_hz": rate_hz, "clients": clients, "duration_s": duration_s,
              "warmup_s": warmup_s, "coalesce_s": coalesce_s}
    swarm = f"bench{os.getpid()}"
    keys = Keys(swarm)
    n_sessions = max(1, min(5, robots))
    progress(f"opening {n_sessions} publisher sessions ...")
    mesh = open_loopback_mesh(n_sessions)
    argv = [sys.executable, "-m", "ubswarm_mesh.cli.main", "dashboard", "--swarm", swarm, "--port", "0",
            "--stale", "10", "--coalesce", str(coalesce_s)]
    for ep in mesh.endpoints:
        argv += ["--connect", ep]
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    stop = threading.Event()
    cl: list[_Client] = []
    published = [0]
    counting = threading.Event()
    pub_threads: list[threading.Thread] = []
    try:
        assert proc.stderr is not None
        host = port = token = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            m = _URL_RE.search(line)
            if m:
                host, port, token = m.group(1), int(m.group(2)), m.group(3)
                break
        if port is None:
            raise RuntimeError(f"the dashboard process did not start (exit code {proc.poll()})")
        threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()  # type: ignore[union-attr]
        progress(f"dashboard on {host}:{port} (pid {proc.pid}); {robots} robots publishing at {rate_hz:g} Hz")

        def publish(idx: int) -> None:
            session = mesh[idx]
            mine = [f"B{i:03d}" for i in range(idx, robots, n_sessions)]
            seq = 0
            period = 1.0 / rate_hz
            nxt = time.monotonic()
            while not stop.is_set():
                for rid in mine:
                    seq += 1
                    t = time.time()
                    st = Status(rid, RobotState.NAVIGATING, (seq % 100) / 20.0, float(idx), 0.0, 2000.0, 1.0,
                                Mode.DECENTRALIZED, (), (("cam", DeviceState.OK),))
                    session.publish(keys.status(rid), codec.encode(codec.envelope(st, rid, seq, t, rate_hz=rate_hz)))
                    if counting.is_set():
                        published[0] += 1
                nxt += period
                delay = nxt - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                else:
                    nxt = time.monotonic()  # behind: do not burst to catch up

        for i in range(n_sessions):
            t = threading.Thread(target=publish, args=(i,), daemon=True)
            t.start()
            pub_threads.append(t)
        # every robot reached the server before measuring
        deadline = time.monotonic() + 60
        while True:
            conn = http.client.HTTPConnection(host, port, timeout=10)
            conn.request("GET", "/api/state", headers={"authorization": f"Bearer {token}"})
            n = len(json.loads(conn.getresponse().read())["robots"])
            conn.close()
            if n >= robots:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"only {n} of {robots} robots reached the dashboard in 60 s")
            time.sleep(0.2)
        cl = [_Client(host, port, token) for _ in range(clients)]
        progress(f"{clients} SSE clients connected; warming up {warmup_s:g} s ...")
        time.sleep(warmup_s)
        for c in cl:
            c.measuring = True
        counting.set()
        cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
        progress(f"measuring {duration_s:g} s ...")
        time.sleep(duration_s)
        cpu1, t1 = _cpu_s(proc.pid), time.monotonic()
        counting.clear()
        for c in cl:
            c.measuring = False
    finally:
        stop.set()
        for t in pub_threads:
            t.join(timeout=5)
        for c in cl:
            c.close()
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        mesh.close()
    window = t1 - t0
    lat = sorted(x * 1000.0 for c in cl for x in c.latencies)
    if not lat:
        raise RuntimeError("no robot event reached any client during the measurement")
    figures = {
        "window_s": round(window, 3),
        "latency_ms": {"n": len(lat), "p50": round(_pct(lat, 0.5), 2), "p99": round(_pct(lat, 0.99), 2),
                       "max": round(lat[-1], 2), "mean": round(statistics.fmean(lat), 2)},
        "published": published[0],
        "published_per_s": round(published[0] / window, 1),
        "events_per_client": [c.events for c in cl],
        "robot_event_rate_per_client": round(statistics.fmean(c.events for c in cl) / window, 1),
        "resyncs": sum(c.resyncs for c in cl),
        "server_cpu_share": round((cpu1 - cpu0) / window, 3),
        "cpus": os.cpu_count() or 1,
    }
    return DashboardBenchReport(params, figures)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robots", type=int, default=50, help="simulated robots publishing status (default 50)")
    p.add_argument("--rate", type=float, default=10.0, metavar="HZ", help="status rate per robot (default 10 Hz)")
    p.add_argument("--clients", type=int, default=5, help="SSE clients (default 5)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="measurement window (default 20 s)")
    p.add_argument("--coalesce", type=float, default=0.1, metavar="S",
                   help="the server's per-robot coalescing interval (default 0.1 s, as `ubswarm dashboard`)")
    p.add_argument("--warmup", type=float, default=3.0, metavar="S", help="warm-up before measuring (default 3 s)")


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> DashboardBenchReport:
    return measure(args.robots, args.rate, args.clients, args.duration, args.warmup, progress, args.coalesce)
