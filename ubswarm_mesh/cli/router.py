"""Run a Zenoh router from Python (no other binary): it joins sites, or serves a LAN without multicast.

  ubswarm router [--listen tcp/[::]:7447] [--connect tcp/<other site's router>:7447] [--config FILE]

The router carries the swarm's keys between the peers and routers connected
to it; it runs no proxy and owns no key.  Peers reach it with ``--connect
tcp/<router-host>:7447``.  Listens on ``tcp/[::]:7447`` (every interface)
unless ``--listen`` or a json5 file (``deploy/zenoh/router.json5``) says
otherwise, and dials only what ``--connect`` (or the file) lists: between two
sites only one router lists the other.  Prints each peer or router that
connects or leaves (``--json``: one object per line on stdout).  Runs until
Ctrl-C or SIGTERM.  ``--secure DIR``: mutual TLS as the fleet's router
identity, enforcing the fleet's access-control policy on the peers behind it
(they see only the router, so it must).  Without it, a router that listens
beyond loopback (the default) needs ``--insecure``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from typing import Any

from .common import add_secure_args, check_plain, env_list, file_lease_s, tls_of

__all__ = ["add_parser", "run", "DEFAULT_LISTEN"]

DEFAULT_LISTEN = ("tcp/[::]:7447",)


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; env UBSWARM_LISTEN; default tcp/[::]:7447 without --config)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="router of another site to dial (repeatable; env UBSWARM_CONNECT); none by default")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="a Zenoh json5 file (env UBSWARM_ZENOH_CONFIG), e.g. deploy/zenoh/router.json5; arguments override it")
    p.add_argument("--swarm", default=None, help="with --secure: must be the PKI's swarm (default: the PKI's)")
    p.add_argument("--lease", type=float, default=None, metavar="S",
                   help="Zenoh lease in seconds (default: the file's, else 10); the same as every peer's")
    p.add_argument("--json", action="store_true", help="one JSON object per event on stdout")
    add_secure_args(p)  # a secure router enforces the fleet's ACL for the peers behind it


def _config(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from ..mesh.session import MeshConfig

    cfg_file = args.config or os.environ.get("UBSWARM_ZENOH_CONFIG")
    listen = args.listen or env_list("UBSWARM_LISTEN") or (() if cfg_file else DEFAULT_LISTEN)
    connect = args.connect or env_list("UBSWARM_CONNECT") or ()
    if args.lease is not None and not args.lease > 0:
        raise ValueError(f"--lease must be > 0 seconds, got {args.lease}")
    cfg = MeshConfig(mode="router", listen=tuple(listen), connect=tuple(connect), config_file=cfg_file,
                     lease_s=args.lease, tls=tls_of(args, "router"))
    check_plain(cfg, args)
    return cfg


def run(args: argparse.Namespace) -> int:
    from ..mesh.session import open_session

    cfg = _config(args)
    zcfg = cfg.to_zenoh_config()  # a bad file or key fails here, before anything listens
    listen = json.loads(zcfg.get_json("listen/endpoints"))
    connect = json.loads(zcfg.get_json("connect/endpoints"))
    lease = cfg.lease_s if cfg.lease_s is not None else file_lease_s(cfg)
    session = open_session(cfg)
    lock = threading.Lock()

    def emit(obj: dict[str, Any], line: str) -> None:
        with lock:
            if args.json:
                sys.stdout.write(json.dumps(obj, sort_keys=True) + "\n")
                sys.stdout.flush()
            else:
                print(line, file=sys.stderr, flush=True)

    def on_change(ch: Any) -> None:
        emit({"event": "transport", "zid": ch.zid, "whatami": ch.whatami, "up": ch.up, "connected": len(ch.connected)},
             f"router: {ch.whatami} {ch.zid} {'connected' if ch.up else 'left'} ({len(ch.connected)} connected)")

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        emit({"event": "up", "zid": session.zid, "listen": listen, "connect": connect, "lease_s": lease},
             f"router {session.zid} up, listening on {', '.join(_flat(listen)) or 'nothing'}"
             f"{'; dialling ' + ', '.join(_flat(connect)) if _flat(connect) else ''}; lease {lease:g} s; Ctrl-C to stop")
        session.watch_transports(on_change, history=True)
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0


def _flat(eps: Any) -> list[str]:
    """Endpoint lists may be per mode ({"router": [...], "peer": [...]}); a router uses its own."""
    if isinstance(eps, dict):
        eps = eps.get("router", [])
    return [str(e) for e in eps or ()]
