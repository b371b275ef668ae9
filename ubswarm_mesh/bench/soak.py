"""``ubswarm bench soak``: does memory stay flat while a swarm runs for minutes?

N robot proxies (default 50) in the layout of ``bench failover`` (three
one-proxy ``ubswarm peer`` processes, the rest in gateway processes of 10,
every session on loopback) publish their status at 10 Hz for ``--seconds``
(default 600), one of them holding a sensing sub-task of a running mission
the whole time (its claim republished, its status carrying it).  The resident
memory (``VmRSS``) of the largest one-proxy process and of the largest
10-proxy gateway is read every few seconds and reported at 1, 5 and 10
minutes (or the marks the run reaches, and its end), with the growth from
minute 1 to the end.  The status sequence numbers of every robot are counted
over the whole run: a gap is a lost status.  At the end each process's memory is
split (``/proc/<pid>/smaps_rollup``) into its private pages and the library pages it
shares with every other process (RSS counts those in each, and how many of them are
resident varies from run to run by several MiB).

Targets: a gateway of 10 proxies at most 100 MiB and flat within 10 % from
minute 1 to the end; one proxy at most 60 MiB.

A 10-minute run is long: on a shared machine run it once, under ``nice``;
``--seconds 120`` tells most of it (whatever grows is visible by then).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..errors import MeshError

__all__ = ["add_arguments", "run", "SoakReport", "bench_soak", "growth", "checkpoints",
           "GATEWAY_MIB", "ONE_PROXY_MIB", "FLAT_WITHIN"]

GATEWAY_MIB = 100.0
ONE_PROXY_MIB = 60.0
FLAT_WITHIN = 0.10  # the gateway's RSS from minute 1 to the end, relative
MARKS_S = (60.0, 300.0, 600.0)
SAMPLE_S = 5.0


def checkpoints(seconds: float) -> tuple[float, ...]:
    """The marks reported: 1, 5 and 10 minutes as far as the run goes, and its end."""
    return tuple(sorted({*(m for m in MARKS_S if m < seconds), float(seconds)}))


def growth(samples: list[tuple[float, float]], start_s: float) -> float | None:
    """Relative RSS growth from the sample nearest ``start_s`` to the last one (None if too few)."""
    after = [s for s in samples if s[0] >= start_s - SAMPLE_S / 2]
    if len(after) < 2 or after[0][1] <= 0:
        return None
    return round((after[-1][1] - after[0][1]) / after[0][1], 4)


@dataclass
class SoakReport:
    params: dict[str, Any]
    marks: list[dict[str, Any]]
    samples: dict[str, list[tuple[float, float]]]
    status: dict[str, Any]
    figures: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    growth_sites: list[dict[str, Any]] = field(default_factory=list)  # --tracemalloc: what grew in the gateway

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["bench"] = "soak"
        d["ok"] = all(f["ok"] is not False for f in self.figures)
        return d

    def table(self) -> str:
        p = self.params
        out = [f"ubswarm bench soak: {p['peers']} proxies ({p['holders']} one-proxy processes, {p['gateways']} gateways), "
               f"status {p['status_hz']:g} Hz, lease {p['lease_s']:g} s, {p['seconds']:g} s"]
        out.append(f"  {'at':>8}  {'one proxy RSS':>14}  {'10-proxy gateway RSS':>21}")
        for m in self.marks:
            out.append(f"  {m['t_s']:>7.0f}s  {m['one_proxy_mib']:>10.1f} MiB  {m['gateway_mib']:>17.1f} MiB")
        for f in self.figures:
            val = "-" if f["value"] is None else f"{f['value']:g} {f['unit']}"
            note = f" ({f['note']})" if f.get("note") else ""
            out.append(f"  {f['name']}: {val}, target {f['target']}: {({True: 'pass', False: 'FAIL', None: '-'})[f['ok']]}{note}")
        s = self.status
        out.append(f"  status: {s['received']} received from {s['robots']} robots, {s['lost']} lost"
                   + (f" ({s['lost_by_robot']})" if s["lost"] else ""))
        if self.growth_sites:
            out.append("  the traced gateway's Python allocations that grew most, first mark (or start) to the end "
                       "(--tracemalloc):")
            out += [f"    {r['kib']:>8.1f} KiB {r['blocks']:>6} blocks  {r['where']}" for r in self.growth_sites]
        return "\n".join(out)


def _figures(marks: list[dict[str, Any]], samples: dict[str, list[tuple[float, float]]], seconds: float,
             peak: dict[str, float], shares: dict[str, dict[str, float]]) -> list[dict[str, Any]]:
    start = MARKS_S[0] if seconds > MARKS_S[0] else 0.0
    g = growth(samples["gateway"], start)
    o = growth(samples["one_proxy"], start)
    last = marks[-1]
    return [
        {"name": "10-proxy gateway RSS at the end", "value": last["gateway_mib"], "unit": "MiB",
         "target": f"<= {GATEWAY_MIB:g} MiB", "ok": last["gateway_mib"] <= GATEWAY_MIB},
        {"name": "10-proxy gateway peak RSS (VmHWM)", "value": peak["gateway"], "unit": "MiB", "target": "-", "ok": None},
        {"name": f"gateway growth, {start:.0f} s to the end", "value": None if g is None else round(100 * g, 1), "unit": "%",
         "target": f"within {100 * FLAT_WITHIN:g} %", "ok": None if g is None else abs(g) <= FLAT_WITHIN},
        {"name": "one-proxy RSS at the end", "value": last["one_proxy_mib"], "unit": "MiB",
         "target": f"<= {ONE_PROXY_MIB:g} MiB", "ok": last["one_proxy_mib"] <= ONE_PROXY_MIB},
        {"name": f"one-proxy growth, {start:.0f} s to the end", "value": None if o is None else round(100 * o, 1),
         "unit": "%", "target": "-", "ok": None},
        # RSS counts every resident page of the libraries (Zenoh's, Python's, numpy's) again in each
        # process, and how many are resident varies from run to run; what a process adds is its own
        *({"name": f"{who} private memory at the end", "value": shares[key]["private"], "unit": "MiB", "target": "-",
           "ok": None, "note": f"PSS {shares[key]['pss']:g} MiB; shared library pages resident {shares[key]['shared']:g} MiB"}
          for who, key in (("one-proxy", "one_proxy"), ("10-proxy gateway", "gateway"))),
    ]


def bench_soak(peers: int = 50, *, seconds: float = 600.0, status_hz: float = 10.0, lease_s: float = 1.0,
               timeout: float = 120.0, keep: bool = False, trace: bool = False, progress: Callable[[str], None] = lambda _m: None) -> SoakReport:
    from .failover import (
        GATEWAY_SIZE,
        _Fanout,
        _Run,
        plan_layout,
        read_memory,
        read_shares,
        seq_losses,
    )

    if not seconds >= 10:
        raise ValueError(f"--seconds must be >= 10, got {seconds}")
    if not 0 < status_hz <= 100:
        raise ValueError(f"--status-hz must be in (0, 100], got {status_hz}")
    if not sys.platform.startswith("linux"):
        raise MeshError("bench soak reads /proc/<pid>/status and needs Linux")
    layout = plan_layout(peers)
    t_start = time.perf_counter()
    workdir = Path(tempfile.mkdtemp(prefix="ubswarm-soak-"))
    run = _Run(layout, lease_s=lease_s, status_hz=status_hz, workdir=workdir, progress=progress, timeout=timeout, seed=1)
    traces = workdir / "tracemalloc"
    if trace:
        run.gateway_args[0] = ["--tracemalloc", str(traces)]
    sites: list[dict[str, Any]] = []
    failed = True
    try:
        run.start()
        holder = layout.holders[0]
        run._new_mission("soak", holder)  # one sub-task held the whole run
        one = next(c for c in run.children if c.robots == (holder,))
        gws = [c for c in run.children if c.name.startswith("gateway") and len(c.robots) == GATEWAY_SIZE]
        if not gws:
            raise ValueError(f"--peers {peers} makes no gateway of {GATEWAY_SIZE} proxies; give at least {GATEWAY_SIZE + 3}")
        gw = gws[0]
        if trace and gw is not run.children[len(layout.holders)]:
            raise ValueError("--tracemalloc traces the first gateway, which must have 10 proxies")
        fan = _Fanout()
        run.obs.fanout = fan
        marks_at = checkpoints(seconds)
        samples: dict[str, list[tuple[float, float]]] = {"one_proxy": [], "gateway": []}
        marks: list[dict[str, Any]] = []
        progress(f"bench soak: {peers} proxies up; sampling RSS every {SAMPLE_S:g} s for {seconds:g} s ...")
        if trace and len(marks_at) == 1:  # one mark only: compare the start with it
            _snapshot(gw.pid, traces, 1, timeout)
        t0 = time.monotonic()
        next_sample = 0.0
        while True:
            run.check_children()
            now = time.monotonic() - t0
            if now >= next_sample or (marks_at and now >= marks_at[0]):
                o, g = read_memory(one.pid)["VmRSS"], read_memory(gw.pid)["VmRSS"]
                samples["one_proxy"].append((round(now, 1), o))
                samples["gateway"].append((round(now, 1), g))
                next_sample += SAMPLE_S
                if marks_at and now >= marks_at[0]:
                    marks.append({"t_s": round(now, 1), "one_proxy_mib": o, "gateway_mib": g})
                    if trace and (len(marks) == 1 < len(marks_at) or len(marks_at) == 1):
                        _snapshot(gw.pid, traces, len(list(traces.glob("snap-*.tm"))) + 1, timeout)
                    progress(f"  {now:.0f} s: one proxy {o:.1f} MiB, gateway of {GATEWAY_SIZE} {g:.1f} MiB")
                    marks_at = marks_at[1:]
                    if not marks_at:
                        break
            time.sleep(max(0.0, min(next_sample, marks_at[0] if marks_at else next_sample) - (time.monotonic() - t0)))
        run.obs.fanout = None
        if trace:
            sites = _growth_sites(traces)
        peak = {"one_proxy": read_memory(one.pid)["VmHWM"], "gateway": read_memory(gw.pid)["VmHWM"]}
        shares = {"one_proxy": read_shares(one.pid), "gateway": read_shares(gw.pid)}
        robots = set(layout.ids)
        lost = seq_losses({r: s for r, s in fan.seqs.items() if r in robots})
        status = {"received": sum(fan.status.values()), "robots": len(fan.status), "lost": sum(lost.values()),
                  "lost_by_robot": {r: n for r, n in sorted(lost.items()) if n}}
        failed = False
    finally:
        run.close()
        if keep or failed:
            progress(f"logs kept in {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    params = {"peers": peers, "seconds": seconds, "status_hz": status_hz, "lease_s": lease_s,
              "holders": len(layout.holders), "gateways": len(layout.gateways)}
    return SoakReport(params, marks, samples, status, _figures(marks, samples, seconds, peak, shares),
                      round(time.perf_counter() - t_start, 1), sites)


def _snapshot(pid: int, out: Path, k: int, timeout: float) -> None:
    """Ask the traced gateway for its k-th tracemalloc snapshot and wait until it is written."""
    os.kill(pid, signal.SIGUSR1)
    deadline = time.monotonic() + timeout
    while not (out / f"snap-{k}.tm").exists():
        if time.monotonic() > deadline:
            raise MeshError(f"the traced gateway wrote no snapshot {k} within {timeout:g} s")
        time.sleep(0.2)


def _growth_sites(out: Path, top: int = 12) -> list[dict[str, Any]]:
    """Where the traced gateway's Python allocations grew between its first and last snapshot."""
    import tracemalloc

    snaps = sorted(out.glob("snap-*.tm"), key=lambda p: int(p.stem.split("-")[1].split(".")[0]))
    if len(snaps) < 2:
        return []
    first, last = tracemalloc.Snapshot.load(str(snaps[0])), tracemalloc.Snapshot.load(str(snaps[-1]))
    stats = last.compare_to(first, "traceback")
    rows = []
    for st in sorted(stats, key=lambda s: s.size_diff, reverse=True)[:top]:
        frames = [f"{f.filename.rsplit('site-packages/', 1)[-1].rsplit('ubswarm_mesh/', 1)[-1]}:{f.lineno}"
                  for f in st.traceback][-4:]
        rows.append({"kib": round(st.size_diff / 1024, 1), "blocks": st.count_diff, "where": " < ".join(reversed(frames))})
    return rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--peers", type=int, default=50, metavar="N", help="robot proxies (50; at least 13 for a gateway of 10)")
    p.add_argument("--seconds", type=float, default=600.0, metavar="S", help="how long the swarm runs (600)")
    p.add_argument("--status-hz", type=float, default=10.0, metavar="HZ", help="status rate of every proxy (10)")
    p.add_argument("--lease", type=float, default=1.0, metavar="S", help="Zenoh lease of every peer, seconds (1)")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S", help="give up on any one wait after S seconds (120)")
    p.add_argument("--keep", action="store_true", help="keep the generated fleet and the processes' logs")
    p.add_argument("--tracemalloc", action="store_true",
                   help="trace the first gateway's Python allocations and list what grew (slower; its RSS is then "
                        "no figure to compare)")


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> SoakReport:
    return bench_soak(args.peers, seconds=args.seconds, status_hz=args.status_hz, lease_s=args.lease,
                      timeout=args.timeout, keep=args.keep, trace=args.tracemalloc, progress=progress)
