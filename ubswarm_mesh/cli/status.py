"""One-shot table of the swarm: robots (state, battery, held sub-tasks, devices) and missions."""

from __future__ import annotations

import argparse
import json

from ..client.views import plain
from .common import add_mesh_args, client_of


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for answers (default 2)")
    add_mesh_args(p)


def run(args: argparse.Namespace) -> int:
    if not args.timeout > 0:
        raise ValueError(f"--timeout must be > 0 seconds, got {args.timeout}")
    with client_of(args, timeout=args.timeout) as swarm:
        statuses = {rid: r.status for rid, r in swarm.robots.items() if r.status is not None}
        missions = swarm.missions
    if args.json:
        print(json.dumps({"robots": {r: plain(s) for r, s in sorted(statuses.items())},
                          "missions": [m.to_json() for m in missions]}, indent=2, sort_keys=True))
        return 0
    if not statuses:
        print("no robots answered (is `ubswarm peer` running on this swarm?)")
    else:
        print(f"{'robot':<8}{'state':<12}{'mode':<15}{'battery':>9}  {'held':<20} devices")
        for rid, s in sorted(statuses.items()):
            held = ",".join(f"{h.mission}/{h.subtask}" for h in s.held) or "-"
            bad = [f"{n}:{st.value}" for n, st in s.devices if st.value != "ok"]
            print(f"{rid:<8}{s.state.value:<12}{s.mode.value:<15}{s.battery_mah:>7.0f}mAh  {held:<20} {'all ok' if not bad else ' '.join(bad)}")
        # a suspect overran a sub-task; each robot says whom it leaves out of auctions
        for sus in sorted({x for s in statuses.values() for x in s.suspects}):
            by = sorted(r for r, s in statuses.items() if sus in s.suspects)
            print(f"suspect {sus}: left out of auctions by {','.join(by)} ('ubswarm robot restore {sus}' takes it back)")
    for m in missions:
        print(f"mission {m.id} ({m.mode.value}): {m.done}/{m.total} done{' - complete' if m.complete else ''}")
    return 0
