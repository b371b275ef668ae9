"""``ubswarm bench failover``'s command line: one host's figures (:mod:`.failover`), or beside H hosts' (:mod:`.failover_hosts`).

Its own module so that neither of those two imports the other both ways:
``failover_hosts`` builds on ``failover``, and this one on both.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from . import failover
from .failover import GATEWAY_SIZE, MAX_PEERS, TLS_RATIO_TARGET, failover_of_args
from .failover_hosts import run_hosts

__all__ = ["add_arguments", "run", "describe"]


def describe() -> str:
    return failover.__doc__ or ""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--peers", type=int, default=20, metavar="N", help=f"robot proxies, 3..{MAX_PEERS} (20)")
    p.add_argument("--rounds", type=int, default=30, metavar="R", help="timed sensor-failure rounds (30)")
    p.add_argument("--warmup", type=int, default=2, help="untimed sensor rounds first (2)")
    p.add_argument("--crash-rounds", type=int, default=10, metavar="C", help="kill -9 rounds (10)")
    p.add_argument("--stop-rounds", type=int, default=5, metavar="Z",
                   help="SIGSTOP rounds: a frozen holder, a silent cut (5)")
    p.add_argument("--lease", type=float, default=1.0, metavar="S", help="Zenoh lease of every peer, seconds (1)")
    p.add_argument("--status-hz", type=float, default=10.0, metavar="HZ", help="status rate of every proxy (10)")
    p.add_argument("--fanout-s", type=float, default=5.0, metavar="T", help="seconds of status counted (5)")
    p.add_argument("--rt-rounds", type=int, default=300, help="gets timed for the raw round trip (300)")
    p.add_argument("--holders", type=int, default=3, help="holder processes, one robot each (3)")
    p.add_argument("--per-gateway", type=int, default=GATEWAY_SIZE, help=f"proxies per gateway process ({GATEWAY_SIZE})")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S", help="give up on any one wait after S seconds (120)")
    p.add_argument("--seed", type=int, default=1, help="seed of the injection phases (1)")
    p.add_argument("--keep", action="store_true", help="keep the generated fleet and the processes' logs")
    p.add_argument("--hosts", type=int, default=1, metavar="H",
                   help="also run the sensor and crash rounds with the processes spread over H hosts in network "
                        "namespaces (2..9), beside this host's figures. "
                        "NEEDS ROOT and iproute2 (1: this host only)")
    p.add_argument("--router", action="store_true",
                   help="every process a Zenoh client of one `ubswarm router` on loopback (one link each, the "
                        "router fans out) instead of a peer of all the others")
    p.add_argument("--secure", action="store_true",
                   help="then run the same rounds on mutual TLS under the fleet's ACL and report the ratio "
                        f"(target <= {TLS_RATIO_TARGET:g}x at N=20)")


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> Any:
    if getattr(args, "hosts", 1) != 1:
        for flag in ("secure", "router"):
            if getattr(args, flag, False):
                raise ValueError(f"--hosts and --{flag} do not run together yet; run one, then the other")
        return run_hosts(args, progress)
    return failover_of_args(args, progress)
