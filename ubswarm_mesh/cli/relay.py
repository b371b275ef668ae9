"""A TCP relay that delays, jitters and stalls a link, for labs where ``tc netem`` is missing.

  ubswarm relay --listen 10.250.1.1:7448 --to 127.0.0.1:7447 --delay 50ms [--jitter 20ms] [--loss 2%] [--rto 200ms]

Put one in front of a host's Zenoh listener and let the other hosts dial the
relay's port instead (``--connect tcp/10.250.1.1:7448``): every byte between
them then arrives ``--delay`` (± ``--jitter``) late, in order.  ``--loss`` is
TCP loss as an application sees it: nothing is dropped (TCP retransmits), but
that share of the chunks, and everything behind them, arrives one
retransmission timeout (``--rto``, default 200 ms) later still.  No bandwidth
limit is applied.  Prints each connection; Ctrl-C or SIGTERM stops it and
prints what it forwarded (``--json``: one object on stdout).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys

from ..mesh.relay import (
    DEFAULT_RTO_S,
    LinkShape,
    Relay,
    parse_duration,
    parse_fraction,
    parse_hostport,
)
from .main import UsageError

__all__ = ["add_parser", "run"]


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", required=True, metavar="HOST:PORT",
                   help="address to accept connections on (HOST may be empty: every interface)")
    p.add_argument("--to", required=True, metavar="HOST:PORT", help="address every accepted connection is relayed to")
    p.add_argument("--delay", default="0ms", metavar="T", help="one-way delay, with a unit: 50ms, 0.05s (0ms)")
    p.add_argument("--jitter", default="0ms", metavar="T", help="uniform jitter around the delay, order kept (0ms)")
    p.add_argument("--loss", default="0", metavar="P",
                   help="share of chunks held one --rto longer, as a lost TCP segment is: 2%% or 0.02 (0)")
    p.add_argument("--rto", default=f"{DEFAULT_RTO_S * 1e3:g}ms", metavar="T",
                   help=f"the retransmission stall of a lost chunk ({DEFAULT_RTO_S * 1e3:g}ms)")
    p.add_argument("--seed", type=int, default=None, help="seed of the jitter and loss draws (random)")
    p.add_argument("--json", action="store_true", help="print the totals as JSON on stdout when stopped")


def shape_of(args: argparse.Namespace) -> LinkShape:
    try:
        return LinkShape(parse_duration(args.delay, "--delay"), parse_duration(args.jitter, "--jitter"),
                         parse_fraction(args.loss, "--loss"), parse_duration(args.rto, "--rto"))
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    shape = shape_of(args)
    try:
        listen, to = parse_hostport(args.listen, "--listen"), parse_hostport(args.to, "--to")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    relay = Relay(listen, to, shape, seed=args.seed)

    async def main() -> None:
        try:
            host, port = await relay.open()
        except OSError as exc:
            raise UsageError(f"cannot listen on {args.listen}: {exc.strerror or exc}") from None
        print(f"relay listening on {host}:{port} -> {to[0]}:{to[1]} ({shape.describe()}); Ctrl-C to stop",
              file=sys.stderr, flush=True)
        task = asyncio.current_task()
        assert task is not None
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, task.cancel)
        await relay.serve()

    try:
        asyncio.run(main())
    except (KeyboardInterrupt, asyncio.CancelledError):
        pass
    totals = relay.stats.as_dict()
    if args.json:
        sys.stdout.write(json.dumps(totals, sort_keys=True) + "\n")
    else:
        print("relay stopped: " + ", ".join(f"{k} {v}" for k, v in totals.items()), file=sys.stderr)
    return 0
