"""Inject a device fault into whichever robot takes a sub-task, and print who takes it over.

    python examples/fault_injector.py detect cam            # cover the camera of detect's holder
    python examples/fault_injector.py grip arm --fault fail

Waits (up to --timeout) for a robot to hold SUBTASK of --mission, sends it the
fault (the `cover_device`/`fail_device` command `ubswarm demo` injects
through the simulator), then waits for the sub-task's hand-over.  Connects as
every ubswarm command does (UBSWARM_SWARM, UBSWARM_CONNECT, ... or the default).
"""

from __future__ import annotations

import argparse
import sys

from ubswarm_mesh import Swarm
from ubswarm_mesh.errors import UbswarmError
from ubswarm_mesh.wire.messages import Claim, ClaimState


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("subtask", help="the sub-task whose holder gets the fault")
    p.add_argument("device", help="the holder's device, e.g. cam")
    p.add_argument("--mission", default="rescue", help="mission id (default rescue)")
    p.add_argument("--fault", default="cover", help="cover (default), fail")
    p.add_argument("--timeout", type=float, default=120.0, help="give up after this many seconds (default 120)")
    args = p.parse_args(argv)
    try:
        with Swarm() as swarm, swarm.events(f"mission/{args.mission}/claim/{args.subtask}/*",
                                            duration=args.timeout) as claims:
            print(f"waiting for a holder of {args.mission}/{args.subtask}", file=sys.stderr, flush=True)
            victim = None
            for msg in claims:
                c = msg.body
                if not isinstance(c, Claim) or c.state is not ClaimState.HELD:
                    continue
                if victim is None:
                    victim = c.holders[0]
                    swarm.fault(victim, args.device, args.fault)
                    print(f"{args.fault} {victim}/{args.device} (holds {args.subtask} at epoch {c.epoch})", flush=True)
                elif victim not in c.holders:
                    print(f"{args.subtask} handed over to {','.join(c.holders)} at epoch {c.epoch}", flush=True)
                    return 0
    except UbswarmError as exc:
        print(f"fault_injector: {exc}", file=sys.stderr)
        return 2
    print(f"fault_injector: no {'holder' if victim is None else 'hand-over'} of {args.subtask} "
          f"within {args.timeout:g} s", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
