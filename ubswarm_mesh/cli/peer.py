"""Launch robot proxies for the robots of a fleet file, on one Zenoh session per process.

All robots of the fleet by default, or those named with --robot.  Runs until
interrupted (Ctrl-C or SIGTERM).  Robots with url = "virtual" drive a simple
kinematic body; a serial url (a device path, socket://, rfc2217://) opens a
board running the firmware.  Without --listen the process binds the first
free port of tcp/127.0.0.1:7447..7462.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from ..kb import Fleet, load_fleet
from ..mesh.gateway import Gateway
from ..mesh.proxy import DEFAULT_LEASE_S, ProxyOptions
from ..mesh.session import MeshConfig
from .common import (
    add_mesh_args,
    add_speed_arg,
    clock_of,
    mesh_config,
    open_peer_session,
    swarm_of,
)


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fleet", required=True, metavar="FILE", help="fleet TOML file (e.g. deploy/fleets/paper.toml)")
    p.add_argument("--robot", action="append", default=[], metavar="ID", help="only this robot (repeatable)")
    p.add_argument("--status-hz", type=float, default=2.0, help="status publications per second (default 2)")
    p.add_argument("--eventlog", metavar="DIR", default=None, help="write each proxy's claim events to DIR/<robot>.jsonl")
    p.add_argument("--fence", type=float, default=1.0, metavar="S",
                   help="seconds without quorum before a robot abandons its work (default 1); "
                        "a crashed robot's work is re-auctioned after the lease plus this")
    add_speed_arg(p)
    add_mesh_args(p)


def session_config(args: argparse.Namespace, fleet: Fleet) -> MeshConfig:
    """The session of this process: its robots' identity with --secure (one robot: itself; several: a gateway)."""
    return mesh_config(args, listen_default=(), role="robot", robots=args.robot or fleet.ids)


def run(args: argparse.Namespace) -> int:
    fleet = load_fleet(args.fleet)
    if not args.status_hz > 0:
        raise ValueError(f"--status-hz must be > 0, got {args.status_hz}")
    if not 0 < args.fence <= 3600:
        raise ValueError(f"--fence must be > 0 seconds (and at most 3600), got {args.fence}")
    clock = clock_of(args)
    swarm = swarm_of(args)
    cfg = session_config(args, fleet)
    # one session for every robot of this process (a gateway): one listener, one set of links
    session, where = open_peer_session(cfg)
    lease = cfg.lease_s if cfg.lease_s is not None else DEFAULT_LEASE_S
    gw = Gateway(
        fleet, args.robot, session, clock,
        ProxyOptions(swarm=swarm, status_hz=args.status_hz, lease_s=lease, fence_s=args.fence, insecure=args.insecure),
        eventlog_dir=args.eventlog,
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    gw.start(on_started=lambda p: print(f"peer {p.rid} up ({p.robot.board}, {p.hal.backend})", file=sys.stderr, flush=True))
    secured = f", mutual TLS as {cfg.tls.identity}" if cfg.tls else ""
    # the lease and the take-over wait it gives (lease + fence: a crashed robot's work is re-auctioned then)
    print(f"{len(gw.proxies)} proxies on swarm '{swarm}' at speed {clock.speed:g}, lease {lease:g} s, "
          f"take-over after {lease + args.fence:g} s, listening on {where}{secured}; Ctrl-C to stop",
          file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        gw.stop()
    return 0
