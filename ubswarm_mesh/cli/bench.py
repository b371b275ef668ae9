"""Benchmarks: ``ubswarm bench <name> [options] [--json]``.

Each benchmark is a module with ``add_arguments(parser)`` and
``run(args, progress) -> report``; the report has ``table() -> str`` and
``to_dict()``.  Add one with a line in ``BENCHES``; modules are imported only
when their benchmark is built into the parser.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from types import ModuleType

__all__ = ["BENCHES", "add_parser", "run"]

# name -> (module, one-line help)
BENCHES: dict[str, tuple[str, str]] = {
    "plan": ("ubswarm_mesh.bench.plan",
             "time the utility matrix and Algorithm 1; team utility vs the optimum"),
    "failover": ("ubswarm_mesh.bench.failover_cmd",
                 "takeover latency (sensor failure, kill -9) vs the raw round trip; status loss; memory"),
    "soak": ("ubswarm_mesh.bench.soak",
             "RSS of one proxy and of a 10-proxy gateway over minutes of a 50-robot swarm at 10 Hz status"),
    "sim": ("ubswarm_mesh.bench.sim", "real-time factor of the five-robot rescue on the mesh; wall time of a 24-run grid"),
    "chaos": ("ubswarm_mesh.bench.chaos", "seeded fault schedules of the coordinator: schedules/min, violations"),
    "dashboard": ("ubswarm_mesh.bench.dashboard",
                  "status -> SSE latency p50/p99 of `ubswarm dashboard` with 50 robots at 10 Hz and 5 clients; server CPU"),
    "record": ("ubswarm_mesh.bench.record",
               "the recorder's sustained rate (one core, no loss) vs Zenoh's raw delivery; file size per robot-hour"),
    "serial": ("ubswarm_mesh.bench.serial_link", "serial round trip and throughput vs the 115200-baud line limit, simulated Uno"),
    "hal": ("ubswarm_mesh.bench.hal", "remote HAL read round trip p50/p99 vs a raw Zenoh query; reads/s over 5 robots"),
}


def _load(module: str) -> ModuleType | None:
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            return None  # not built yet
        raise


def add_parser(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", metavar="BENCH", parser_class=type(p))
    for name, (module, help_) in BENCHES.items():
        mod = _load(module)
        if mod is None:
            continue
        describe = getattr(mod, "describe", None)  # a help text that reads what it describes
        text = describe() if callable(describe) else mod.__doc__
        bp = sub.add_parser(name, help=help_, description=(text or help_).strip(),
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(bp)
        bp.add_argument("--json", action="store_true", help="print JSON instead of a table")
        bp.set_defaults(_bench=mod)


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    mod = getattr(args, "_bench", None)
    if mod is None:
        names = ", ".join(BENCHES)
        print(f"ubswarm bench: choose a benchmark: {names} (see --help)", file=sys.stderr)
        return 2
    report = mod.run(args, _progress)
    if args.json:
        json.dump(report.to_dict(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(report.table())
    return 0
