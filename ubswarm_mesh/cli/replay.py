"""Republish a recording (`ubswarm record`, `demo --record`) so `watch`, `status` and other tools see the run again.

Every message goes back on its key with its recorded bytes, at the recorded
times scaled by --speed; the robots' liveliness tokens appear and vanish as
they did; gets are answered with the latest replayed message of each key.
The replay listens like `ubswarm peer` (the first free port of
tcp/127.0.0.1:7447..7462), so tools on this machine find it with no flags.
It refuses a swarm that has live robots: replay into another with --swarm.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from .common import add_mesh_args, mesh_config, open_peer_session
from .main import UsageError


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="the recording (an MCAP file of `ubswarm record`)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="play X times faster than recorded (default 1: the original timing)")
    p.add_argument("--hold", action="store_true",
                   help="after the last message, keep the robots' tokens and answers until Ctrl-C (for `ubswarm status`)")
    p.add_argument("--json", action="store_true", help="print the final summary as JSON on stdout")
    add_mesh_args(p)  # --swarm: replay into this swarm (default: the recorded one)


def run(args: argparse.Namespace) -> int:
    import os

    from ..errors import MeshError
    from ..keys import Keys, check_name
    from ..recording.format import read
    from ..recording.replay import Replayer

    if not args.speed > 0:
        raise UsageError(f"--speed must be > 0, got {args.speed}")
    rec = read(args.file)
    swarm = args.swarm or os.environ.get("UBSWARM_SWARM")
    if swarm is not None:
        check_name(swarm, "swarm name")
    target = swarm or rec.info.get("swarm")
    cfg = mesh_config(args, listen_default=())
    session, where = open_peer_session(cfg)
    err = sys.stderr
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    player = Replayer(session, rec, speed=args.speed, swarm=swarm)
    try:
        if target:
            keys = Keys(target)
            try:
                live = session.alive(keys.alive_all, timeout=1.0)
            except MeshError:
                live = set()
            if live:
                names = ", ".join(sorted(filter(None, map(keys.alive_id, live))))
                raise UsageError(f"swarm {target!r} has live robots ({names}); replaying into it would mix two runs: "
                                 "give another --swarm NAME")
        shown = f"swarm '{target}'" if target else f"the recorded keys ({rec.info.get('keyexpr', '?')})"
        print(f"replaying {args.file} into {shown} at speed {args.speed:g}, listening on {where} "
              f"(watch it: ubswarm watch{f' --swarm {target}' if target else ''}); Ctrl-C to stop", file=err, flush=True)

        def progress(st) -> None:  # type: ignore[no-untyped-def]
            print(f"  [{st.t_s:7.1f} s of the recording] {st.published} messages, {st.tokens} token changes, "
                  f"{len(player.alive)} tokens held", file=err, flush=True)

        t0 = time.monotonic()
        try:
            st = player.run(stop, on_progress=progress)
            wall = time.monotonic() - t0
            if not rec.complete:
                print(f"warning: {args.file}: {rec.problem}; replayed what it holds", file=err, flush=True)
            print(f"replayed {st.published} messages and {st.tokens} token changes ({st.span_s:.1f} s recorded) "
                  f"in {wall:.1f} s", file=err, flush=True)
            if args.hold and not stop.is_set():
                print(f"holding {len(player.alive)} tokens and the last messages; Ctrl-C to stop", file=err, flush=True)
                while not stop.wait(0.5):
                    pass
        except KeyboardInterrupt:
            st, wall = player.stats, time.monotonic() - t0
        if args.json:
            print(json.dumps({"file": args.file, "swarm": target, "published": st.published, "tokens": st.tokens,
                              "recorded_s": round(st.t_s, 3), "wall_s": round(wall, 3), "max_lag_s": round(st.max_lag_s, 3),
                              "complete": rec.complete, "problem": rec.problem}, indent=1))
    finally:
        player.close()
        session.close()
    return 0
