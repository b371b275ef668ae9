"""Serve the swarm live to Foxglove: a Foxglove WebSocket server fed from the mesh (like `watch`).

Subscribes to KEYEXPR (default ubswarm/<swarm>/**) and the liveliness tokens
under it, and serves the Foxglove channels (docs/foxglove.md): every robot as a
box coloured by state on /robots, its estimated pose on /tf, range readings,
sightings, events, claims and rounds on /log, battery and utilities for the
Plot panel.  In Foxglove: Open connection, Foxglove WebSocket, ws://127.0.0.1:PORT,
then import docs/foxglove-layout.json.  The server binds 127.0.0.1 only; it has
no authentication (foxglove-sdk offers no hook for a token), so --host another
address lets anyone who reaches it watch the swarm.  --secure joins a mutual-TLS
mesh as usual.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from .common import add_mesh_args, check_keyexpr, mesh_config, swarm_of
from .main import UsageError

__all__ = ["add_parser", "run", "check_server_args"]


def add_parser(p: argparse.ArgumentParser) -> None:
    from ..foxglove.live import DEFAULT_PORT

    p.add_argument("keyexpr", nargs="?", help="key expression to serve (default ubswarm/<swarm>/**)")
    add_server_args(p, DEFAULT_PORT)
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--json", action="store_true", help="print the server's URL as one JSON line on stdout, and a summary at the end")
    add_mesh_args(p)


def add_server_args(p: argparse.ArgumentParser, default_port: int, prefix: str = "") -> None:
    """--port and --host of the Foxglove server (``prefix`` "foxglove-" for demo and replay)."""
    p.add_argument(f"--{prefix}port", type=int, default=default_port, metavar="P",
                   help=f"the Foxglove WebSocket server's port (default {default_port}; 0: any free port)")
    p.add_argument(f"--{prefix}host", default="127.0.0.1", metavar="ADDR",
                   help="address the Foxglove server binds (default 127.0.0.1; another lets anyone who reaches it "
                        "watch the swarm: the server has no authentication)")


def check_server_args(host: str, port: int, flag: str = "--port") -> None:
    if not 0 <= port <= 65535:
        raise UsageError(f"{flag} must be 0..65535, got {port}")
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: the Foxglove server on {host} has no authentication: anyone who reaches {host}:{port} "
              "sees the swarm (keep it on 127.0.0.1 and tunnel, e.g. ssh -L)", file=sys.stderr, flush=True)


def start_server(host: str, port: int, name: str, flag: str = "--port"):  # type: ignore[no-untyped-def]
    """The SDK's server, or one clear error when the port cannot be had."""
    from ..foxglove.live import FoxgloveServer

    check_server_args(host, port, flag)
    try:
        return FoxgloveServer(host=host, port=port, name=name)
    except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types for a taken port or bad address
        raise UsageError(f"cannot serve Foxglove on {host}:{port}: {exc}; is the port taken? try {flag} 0") from exc


def run(args: argparse.Namespace) -> int:
    from ..foxglove.live import MeshFeed
    from ..keys import Keys
    from ..mesh.session import open_session

    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be > 0 seconds, got {args.duration}")
    swarm = swarm_of(args)
    sel = args.keyexpr or Keys(swarm).all
    check_keyexpr(sel)
    cfg = mesh_config(args)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    server = start_server(args.host, args.port, f"ubswarm {swarm}")
    t0 = time.monotonic()
    try:
        with open_session(cfg) as session:
            feed = MeshFeed(session, server, sel).start()
            print(f"Foxglove WebSocket server for {sel} on {server.url} (in Foxglove: Open connection, "
                  "Foxglove WebSocket); Ctrl-C to stop", file=sys.stderr, flush=True)
            if args.json:
                print(json.dumps({"url": server.url, "port": server.port, "keyexpr": sel}), flush=True)
            deadline = None if args.duration is None else t0 + args.duration
            try:
                while not stop.wait(0.2):
                    if deadline is not None and time.monotonic() >= deadline:
                        break
            except KeyboardInterrupt:
                pass
            feed.close()
    finally:
        server.close()
    st = feed.translator.stats
    print(f"served {server.sent} Foxglove messages from {st.samples} mesh messages in {time.monotonic() - t0:.1f} s"
          + (f" ({st.skipped} undecodable skipped)" if st.skipped else "")
          + (f"; DROPPED {feed.dropped} (the translator fell behind)" if feed.dropped else ""), file=sys.stderr)
    if args.json:
        print(json.dumps({"sent": server.sent, "samples": st.samples, "skipped": st.skipped, "dropped": feed.dropped,
                          "by_topic": dict(sorted(st.by_topic.items()))}), flush=True)
    return 0
