"""``ubswarm bench failover --hosts H``: the take-overs with the swarm spread over H hosts, beside one host's.

Needs root and iproute2: the hosts are Linux network namespaces made for the
run (:mod:`ubswarm_mesh.netlab`: one bridge, a veth per host, addresses
``10.250.1.<k>``; no traffic leaves them) and removed at the end.

One run measures, in this order:

1. every figure of ``bench failover`` on this machine's loopback (the
   single-host baseline, the same layout and options);
2. the same layout with its processes dealt round-robin over H hosts
   (holder ``h00`` on host 1, ``h01`` on host 2, ..., then the gateway
   processes), the bench's observer on a host of its own, each process
   listening on its host's address and dialling the others across the
   bridge; warm-up, sensor-failure and ``kill -9`` rounds as in 1.

and prints the sensor and crash take-over p50/p99 of both side by side, with
the ratio hosts / one host.  The hosts share this machine's kernel and
cores: the figures show what crossing real network stacks (a veth and a
bridge, separate loopbacks, no shared interface) costs the protocol, not a
slower network; put ``ubswarm relay`` between hosts for that.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import MeshError
from .failover import (
    CRASH_SLACK_MS,
    FENCE_S,
    FailoverReport,
    Layout,
    _Run,
    failover_of_args,
    latency_stats,
    plan_layout,
)

__all__ = ["MAX_HOSTS", "HostsReport", "placement", "run_hosts", "child_main"]

MAX_HOSTS = 9
LAN = 1
OBSERVER_N = 100  # the observer host's last octet


def placement(layout: Layout, hosts: int) -> dict[str, int]:
    """Robot -> host index (0-based): the holder processes, then the gateway processes, dealt round-robin."""
    out = {r: i % hosts for i, r in enumerate(layout.holders)}
    for i, g in enumerate(layout.gateways, start=len(layout.holders)):
        out.update({r: i % hosts for r in g})
    return out


class _HostsRun(_Run):
    """A :class:`_Run` whose processes live on namespaced hosts."""

    def __init__(self, layout: Layout, hosts: Sequence[tuple[str, str]], **kw: Any) -> None:
        self._hosts = list(hosts)  # (namespace, address) per host
        self._place = placement(layout, len(hosts))
        super().__init__(layout, **kw)

    def where(self, rid: str) -> tuple[str, tuple[str, ...]]:
        ns, ip = self._hosts[self._place[rid]]
        return ip, ("ip", "netns", "exec", ns)


@dataclass(frozen=True, slots=True)
class HostsReport:
    single: FailoverReport
    hosts: int
    placement: dict[str, int]
    sensor: dict[str, Any]
    crash: dict[str, Any]
    wall_s: float

    def _rows(self) -> list[tuple[str, float | None, float | None, str, bool | None]]:
        bound = (self.single.lease_s + FENCE_S) * 1000.0 + CRASH_SLACK_MS
        one_s, one_c = self.single.sensor.get("total", {}), self.single.crash.get("total", {})
        many_s, many_c = self.sensor.get("total", {}), self.crash.get("total", {})
        rows: list[tuple[str, float | None, float | None, str, bool | None]] = []
        for label, one, many in (("sensor takeover", one_s, many_s), ("crash takeover", one_c, many_c)):
            for q in ("p50_ms", "p99_ms"):
                target, ok = "-", None
                if label == "crash takeover" and q == "p99_ms" and many.get(q) is not None:
                    target, ok = f"<= {bound:g} ms", many[q] <= bound
                rows.append((f"{label} {q[:3]}", one.get(q), many.get(q), target, ok))
        return rows

    def to_dict(self) -> dict[str, Any]:
        d = {"single": self.single.to_dict(), "hosts": self.hosts, "placement": self.placement,
             "sensor": self.sensor, "crash": self.crash, "wall_s": self.wall_s,
             "side_by_side": [dict(zip(("figure", "one_host_ms", "hosts_ms", "target", "ok"), r, strict=True))
                              for r in self._rows()]}
        d["ok"] = d["single"]["ok"] and all(r[4] is not False for r in self._rows())
        return d

    def table(self) -> str:
        head = ("figure", "1 host", f"{self.hosts} hosts", "ratio", "target", "")
        rows = [head]
        for name, one, many, target, ok in self._rows():
            ratio = f"{many / one:.2f}x" if one and many is not None else "-"
            rows.append((name, "-" if one is None else f"{one:g} ms", "-" if many is None else f"{many:g} ms", ratio,
                         target, {True: "pass", False: "FAIL", None: "-"}[ok]))
        widths = [max(len(r[k]) for r in rows) for k in range(len(head))]
        per_host: dict[int, list[str]] = {}
        for r, h in sorted(self.placement.items()):
            per_host.setdefault(h, []).append(r)
        out = [self.single.table(), "",
               f"the same layout over {self.hosts} namespaced hosts (" + "; ".join(
                   f"host {h + 1}: {', '.join(rs)}" for h, rs in sorted(per_host.items()))
               + f"), {self.sensor.get('total', {}).get('n', 0)} sensor and {self.crash.get('total', {}).get('n', 0)} "
               f"crash rounds; the whole run took {self.wall_s:.0f} s"]
        out += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
        return "\n".join(out)


# ------------------------------------------------------------------ the parent (root namespace)
def _check(args: argparse.Namespace) -> None:
    from ..netlab import netns_unavailable

    if not 2 <= args.hosts <= MAX_HOSTS:
        raise ValueError(f"--hosts must be 1 (this host only) or 2..{MAX_HOSTS}, got {args.hosts}")
    why = netns_unavailable()
    if why:
        raise ValueError(f"bench failover --hosts {args.hosts} makes network namespaces and needs root and "
                         f"iproute2 ({why}): run it as root, or without --hosts")


def run_hosts(args: argparse.Namespace, progress: Callable[[str], None]) -> HostsReport:
    """One host's full bench, then the rounds over ``args.hosts`` namespaced hosts."""
    from ..netlab import Lab

    _check(args)
    plan_layout(args.peers, args.holders, args.per_gateway)  # bad sizes fail before anything runs
    t0 = time.perf_counter()
    single_args = argparse.Namespace(**{**vars(args), "hosts": 1})
    progress("-- one host (loopback) --")
    single = failover_of_args(single_args, progress)
    progress(f"-- {args.hosts} namespaced hosts --")
    with Lab() as lab:
        hosts = [lab.host(f"h{k + 1}", lans={LAN: k + 1}) for k in range(args.hosts)]
        obs = lab.host("obs", lans={LAN: OBSERVER_N})
        spec = {"hosts": [(h.ns, h.ip) for h in hosts], "observer": obs.ip}
        argv = [*obs.prefix(), sys.executable, "-m", "ubswarm_mesh.bench.failover_hosts", "--spec", json.dumps(spec),
                "--peers", str(args.peers), "--rounds", str(args.rounds), "--warmup", str(args.warmup),
                "--crash-rounds", str(args.crash_rounds), "--lease", f"{args.lease:g}",
                "--status-hz", f"{args.status_hz:g}", "--holders", str(args.holders),
                "--per-gateway", str(args.per_gateway), "--timeout", f"{args.timeout:g}", "--seed", str(args.seed)]
        if args.keep:
            argv.append("--keep")
        child = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
        out: list[str] = []
        reader = threading.Thread(target=lambda: out.extend(child.stdout or ()), daemon=True)
        reader.start()
        assert child.stderr is not None
        for line in child.stderr:
            progress("  " + line.rstrip("\n"))
        rc = child.wait()
        reader.join(30)
    if rc != 0:
        raise MeshError(f"the namespaced run failed (exit {rc}); its output is above")
    res = json.loads("".join(out))
    return HostsReport(single, args.hosts, res["placement"], res["sensor"], res["crash"],
                       round(time.perf_counter() - t0, 1))


# ------------------------------------------------------------------ the child (the observer's namespace)
def child_main(argv: Sequence[str]) -> int:
    import logging

    p = argparse.ArgumentParser(prog="python -m ubswarm_mesh.bench.failover_hosts",
                                description="the namespaced half of bench failover --hosts (run by it)")
    p.add_argument("--spec", required=True, help='JSON: {"hosts": [[ns, ip], ...], "observer": ip}')
    for name, kind in (("--peers", int), ("--rounds", int), ("--warmup", int), ("--crash-rounds", int),
                       ("--lease", float), ("--status-hz", float), ("--holders", int), ("--per-gateway", int),
                       ("--timeout", float), ("--seed", int)):
        p.add_argument(name, type=kind, required=True)
    p.add_argument("--keep", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    spec = json.loads(args.spec)
    hosts = [tuple(h) for h in spec["hosts"]]
    layout = plan_layout(args.peers, args.holders, args.per_gateway)
    workdir = Path(tempfile.mkdtemp(prefix="ubswarm-failover-hosts-"))

    def say(msg: str) -> None:
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()

    run = _HostsRun(layout, hosts, lease_s=args.lease, status_hz=args.status_hz, workdir=workdir, progress=say,
                    timeout=args.timeout, seed=args.seed, observer_host=spec["observer"])
    sensor_rows: list[Mapping[str, Any]] = []
    crash_rows: list[Mapping[str, Any]] = []
    try:
        run.start()
        for i in range(args.warmup + args.rounds):
            row = run.sensor_round(layout.holders[i % len(layout.holders)])
            if i >= args.warmup:
                sensor_rows.append(row)
            say(f"sensor round {i + 1}/{args.warmup + args.rounds}: {row['holder']} -> {row['winner']} "
                f"in {row['total_ms']:.1f} ms{' (warm-up)' if i < args.warmup else ''}")
        for i in range(args.crash_rounds):
            row = run.crash_round(layout.holders[i % len(layout.holders)])
            crash_rows.append(row)
            say(f"crash round {i + 1}/{args.crash_rounds}: kill -9 {row['holder']} -> {row['winner']} "
                f"in {row['total_ms']:.1f} ms")
    finally:
        run.close()
        if args.keep:
            say(f"logs kept in {workdir}")
        else:
            for f in workdir.iterdir():
                f.unlink()
            workdir.rmdir()
    res = {"placement": placement(layout, len(hosts)),
           "sensor": {"total": latency_stats([r["total_ms"] for r in sensor_rows]),
                      "winners": sorted({r["winner"] for r in sensor_rows})},
           "crash": {"total": latency_stats([r["total_ms"] for r in crash_rows]),
                     "winners": sorted({r["winner"] for r in crash_rows})}}
    sys.stdout.write(json.dumps(res) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))
