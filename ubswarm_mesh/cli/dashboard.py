"""The operator dashboard: a web page for the swarm, live from Zenoh.

  ubswarm dashboard [--swarm S] [--port 8470] [--host 127.0.0.1] [--connect EP] [--listen EP]
                    [--compare DIR] [--fleet F --flash] [--token T] [--allow-host NAME] [--secure DIR]

Serves http://HOST:PORT/ from one Zenoh session subscribed to
ubswarm/<swarm>/**: robots, missions and their holders over time, auction
rounds, the event log; start and stop missions, inject faults, take robots
out of service and back, plot `ubswarm compare` results (--compare) and, on
the machine the boards are plugged into, upload firmware (--fleet F --flash).  The page and
its scripts ship with the package (no internet, no build step).  Bind
--host 0.0.0.0 (and --allow-host with the name or address they dial) to let
other laptops and phones on the LAN open it.

It obeys only its operator: it prints its URL with a random token (or
--token / UBSWARM_DASHBOARD_TOKEN), and opening that URL logs the browser
in; other pages, other Host names and tokenless requests are refused.  With
--secure DIR it serves HTTPS with the operator's certificate from DIR.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

from ..client.views import DEFAULT_STALE_S
from .common import add_mesh_args, mesh_config, swarm_of
from .main import UsageError

__all__ = ["add_parser", "run", "default_mission_dirs"]

DEFAULT_PORT = 8470


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"HTTP port (default {DEFAULT_PORT}; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; 0.0.0.0 serves the LAN: give --allow-host the name others open it at)")
    p.add_argument("--missions", action="append", default=None, metavar="DIR",
                   help="folder of mission files the page offers (repeatable; default: the shipped scenarios)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="clock speed-up for missions started before any robot reported its own (default 1)")
    p.add_argument("--stale", type=float, default=DEFAULT_STALE_S, metavar="S",
                   help="seconds of silence after which a robot turns grey and the swarm shows stale "
                        f"(default {DEFAULT_STALE_S:g}, as for every client)")
    p.add_argument("--coalesce", type=float, default=0.1, metavar="S",
                   help="send each robot's changes at most once per S seconds (default 0.1: about 10 Hz; 0: every one)")
    p.add_argument("--compare", action="append", default=None, metavar="DIR",
                   help="folder (or compare.json) of `ubswarm compare` results to plot (repeatable; "
                        "default: ./ubswarm-compare-*/ here)")
    p.add_argument("--fleet", metavar="FILE", default=None,
                   help="fleet file: which robots have serial boards (for --flash)")
    p.add_argument("--token", default=None, metavar="T",
                   help="the operator's token, for scripts (env UBSWARM_DASHBOARD_TOKEN; default: a fresh random one, "
                        "printed in the URL)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="one more Host name the page may be opened at besides localhost, 127.0.0.1, ::1 and --host "
                        "(repeatable), e.g. the LAN address with --host 0.0.0.0")
    p.add_argument("--flash", action="store_true",
                   help="let the page build and upload firmware to the fleet's serial boards on this machine "
                        "(runs make and avrdude, as `ubswarm flash` does)")
    add_mesh_args(p)


def default_compare_dirs() -> list[Path]:
    return sorted(Path.cwd().glob("ubswarm-compare-*"))


def default_mission_dirs() -> list[Path]:
    spec = importlib.util.find_spec("ubswarm_sim")  # the folder only: importing the simulator is not needed
    if spec is None or not spec.submodule_search_locations:
        return []
    return [Path(p) / "scenarios" for p in spec.submodule_search_locations]


def _check_deps() -> None:
    missing = [m for m in ("starlette", "uvicorn", "sse_starlette") if importlib.util.find_spec(m) is None]
    if missing:
        raise UsageError(f"the dashboard needs {', '.join(missing)}: pip install 'ubswarm-mesh[dashboard]'")


def run(args: argparse.Namespace) -> int:
    _check_deps()
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port must be 0..65535, got {args.port}")
    if not args.speed > 0:
        raise UsageError(f"--speed must be > 0, got {args.speed}")
    if not args.stale > 0:
        raise UsageError(f"--stale must be > 0 seconds, got {args.stale}")
    if not args.coalesce >= 0:
        raise UsageError(f"--coalesce must be >= 0 seconds, got {args.coalesce}")
    dirs = [Path(d) for d in args.missions] if args.missions else default_mission_dirs()
    for d in dirs:
        if args.missions and not d.is_dir():
            raise UsageError(f"--missions {d}: no such folder; give a folder of mission .toml files")
    if args.token is not None and len(args.token) < 8:
        raise UsageError("--token must be at least 8 characters (leave it out to draw a random one)")
    if args.flash and not args.fleet:
        raise UsageError("--flash needs --fleet FILE: the fleet file says which robot has which board on which port")
    fleet = None
    if args.fleet:
        from ..kb import load_fleet

        fleet = load_fleet(args.fleet)
    compare = [Path(d) for d in args.compare] if args.compare else default_compare_dirs()
    for d in compare:
        if args.compare and not d.exists():
            raise UsageError(f"--compare {d}: no such folder or file; give the folder `ubswarm compare` wrote")
    from ..dashboard.server import Dashboard, ServerThread
    from ..mesh.session import open_session

    swarm = swarm_of(args)
    cfg = mesh_config(args)
    tls = (cfg.tls.cert, cfg.tls.key) if cfg.tls is not None else None  # HTTPS with the operator's certificate
    with open_session(cfg) as session:
        dash = Dashboard(session, swarm, speed=args.speed, mission_dirs=dirs, stale_s=args.stale,
                         coalesce_s=args.coalesce, compare_dirs=compare, fleet=fleet, flash=args.flash,
                         token=args.token, bind_host=args.host, allow_hosts=args.allow_host)
        server = ServerThread(dash.app, args.host, args.port, tls=tls)
        try:
            server.start()
        except Exception as exc:
            raise UsageError(f"cannot serve on {args.host}:{args.port}: {exc}; is the port taken? try --port 0") from exc
        print(f"dashboard of swarm {swarm} on {server.login_url(dash.token)} (Ctrl-C to stop)", file=sys.stderr,
              flush=True)
        try:
            server.wait()
        finally:
            server.stop()
    return 0
