"""Start a mission, follow it until it ends, and print its record.

    python examples/launch_mission.py sim/scenarios/rescue.toml [--mode centralized]

The mission is announced at the swarm's own speed.  Connects as every
ubswarm command does (UBSWARM_SWARM, UBSWARM_CONNECT, ... or the default).
"""

from __future__ import annotations

import argparse
import sys

from ubswarm_mesh import Swarm
from ubswarm_mesh.errors import UbswarmError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mission", help="a mission file")
    p.add_argument("--mode", default="decentralized", help="decentralized (default) or centralized")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds (default 600)")
    args = p.parse_args(argv)
    try:
        with Swarm() as swarm:
            record = swarm.start(args.mission, mode=args.mode, wait=True, timeout=args.timeout,
                                 on_change=lambda line: print(line, file=sys.stderr, flush=True))
    except UbswarmError as exc:
        print(f"launch_mission: {exc}", file=sys.stderr)
        return 2
    print(f"mission {record.mission}: {record.outcome.value} in {record.ended_at - record.started_at:.1f} s "
          f"mission time ({record.mode.value})")
    for h in record.handovers:
        why = f", {h.reason}" if h.reason else ""
        print(f"  {h.t - record.started_at:7.1f} s  {h.subtask:<10} {h.state.value:<8} epoch {h.epoch} "
              f"-> {','.join(h.holders) or '-'}{why}")
    return 0 if record.outcome.value == "complete" else 1


if __name__ == "__main__":
    sys.exit(main())
