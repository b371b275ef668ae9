"""Log each robot's state, battery and holdings every PERIOD seconds; a silent robot is marked stale.

    python examples/status_logger.py [--period 1] [--count N]

Connects as every ubswarm command does: UBSWARM_SWARM, UBSWARM_CONNECT, ...
or the embedded default (the `ubswarm peer` processes on this machine).
"""

from __future__ import annotations

import argparse
import sys
import time

from ubswarm_mesh import Swarm
from ubswarm_mesh.errors import UbswarmError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--period", type=float, default=1.0, help="seconds between two logs (default 1)")
    p.add_argument("--count", type=int, default=0, help="stop after N logs (default: never)")
    args = p.parse_args(argv)
    try:
        with Swarm() as swarm:
            n = 0
            while not args.count or n < args.count:
                for r in swarm.robots.values():
                    if r.status is None:
                        continue
                    held = ",".join(f"{h.mission}/{h.subtask}" for h in r.holdings) or "-"
                    print(f"{time.strftime('%H:%M:%S')} {r.id} {r.state.value} {r.battery_mah:.0f} mAh "
                          f"holds {held}{' STALE' if r.stale else ''}", flush=True)
                n += 1
                time.sleep(args.period)
    except UbswarmError as exc:
        print(f"status_logger: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
