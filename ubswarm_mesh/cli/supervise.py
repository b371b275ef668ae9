"""Run the optional supervisor: Algorithm 1 over the statuses it sees (centralized mode).

It plans every mission started with `--mode centralized` and sends the
assignments as Commands; proxies obey.  Kill it and the proxies finish the
mission decentralized.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from ..kb import load_fleet
from .common import add_mesh_args, add_speed_arg, clock_of, mesh_config, swarm_of


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fleet", required=True, metavar="FILE", help="the fleet file the robots were launched from")
    add_speed_arg(p)
    add_mesh_args(p)


def session_config(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    """The supervisor's session: it listens on loopback only; with --secure it is the ``supervisor`` identity."""
    return mesh_config(args, listen_default=["tcp/127.0.0.1:0"], role="supervisor")


def run(args: argparse.Namespace) -> int:
    from ..mesh.session import open_session
    from ..mesh.supervisor import Supervisor

    fleet = load_fleet(args.fleet)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(session_config(args)) as session:
        sup = Supervisor(fleet, session, clock_of(args), swarm=swarm_of(args))
        sup.start()
        print(f"supervisor up for fleet {fleet.name} ({len(fleet.robots)} robots); Ctrl-C to stop", file=sys.stderr, flush=True)
        try:
            while not stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            sup.stop()
    return 0
