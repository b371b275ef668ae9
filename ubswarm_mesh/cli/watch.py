"""Live view of the swarm's keys: states, holders, utilities, auctions as they happen.

Subscribes to KEYEXPR (default: everything of the swarm, ubswarm/<swarm>/**).
A table of robots is redrawn on change; with --json every decoded message
is printed as one JSON line instead (for tools: `ubswarm watch --json | jq`).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from ..client import Message
from ..client.views import plain
from ..wire.messages import Claim, Event, Round, Status, Utility
from .common import add_mesh_args, client_of

__all__ = ["add_parser", "run", "plain"]


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("keyexpr", nargs="?",
                   help="key expression to watch: under ubswarm/<swarm>/ (robot/*/status) or whole (default ubswarm/<swarm>/**)")
    p.add_argument("--json", action="store_true", help="one JSON object per message on stdout")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--count", type=int, default=None, metavar="N", help="stop after N messages")
    add_mesh_args(p)


def run(args: argparse.Namespace) -> int:
    if args.count is not None and args.count < 1:
        raise ValueError("--count must be >= 1")
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be > 0 seconds, got {args.duration}")
    seen = 0
    robots: dict[str, dict[str, Any]] = {}
    with client_of(args) as swarm:
        sel = swarm.selector(args.keyexpr or "**")
        with swarm.events(sel, undecodable=True, duration=args.duration) as events:
            if not args.json:
                print(f"watching {sel} (Ctrl-C to stop)", file=sys.stderr, flush=True)
            try:
                for msg in events:
                    if not isinstance(msg, Message):
                        if args.json:
                            print(json.dumps({"key": msg.key, "error": msg.error}), flush=True)
                        else:
                            print(f"! {msg.key}: undecodable message: {msg.error}", flush=True)
                        continue
                    seen += 1
                    if args.json:
                        print(json.dumps({"key": msg.key, "type": msg.type, "origin": msg.origin,
                                          "seq": msg.seq, "ts": msg.ts, "body": plain(msg.body)}), flush=True)
                    else:
                        _show(msg.body, robots)
                    if args.count is not None and seen >= args.count:
                        break
            except KeyboardInterrupt:
                pass
    return 0


def _show(body: Any, robots: dict[str, dict[str, Any]]) -> None:
    if isinstance(body, Status):
        new = {"state": body.state.value, "battery": round(body.battery_mah), "held": ",".join(f"{h.subtask}@{h.epoch}" for h in body.held)}
        if robots.get(body.robot) != new:
            robots[body.robot] = new
            print(f"{body.robot:<6} {new['state']:<11} battery {new['battery']:>5} mAh  holds {new['held'] or '-'}", flush=True)
    elif isinstance(body, Claim):
        print(f"claim  {body.mission}/{body.subtask}: {body.state.value} epoch {body.epoch} -> {','.join(body.holders) or '-'}", flush=True)
    elif isinstance(body, Round):
        print(f"round  {body.mission}/{body.subtask} ({body.reason}, by {body.caller}): {len(body.bids)} bids, "
              f"{body.latency_ms:.1f} ms -> {body.winner or 'no winner'}", flush=True)
    elif isinstance(body, Event):
        print(f"event  {body.robot}: {body.event.value} {body.mission}/{body.subtask} {body.detail}".rstrip(), flush=True)
    elif isinstance(body, Utility):
        vals = ", ".join(f"{v.subtask}={v.utility:.3g}" for v in body.values)
        print(f"util   {body.robot}: {vals}", flush=True)
