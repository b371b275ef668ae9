"""Replay one seeded schedule of the coordinator's deterministic simulation.

  ubswarm chaos SEED [--robots N] [--liars K] [--host core|proxy] [--no-shrink] [--json]

Runs the schedule the seed makes (the same one ``ubswarm bench chaos``
ran), checks the invariants, and, if one breaks, shrinks the schedule to the
fewest faults that still break it and prints that history up to the first
violation.  Exit 0 when every invariant held, 1 when one broke.  With
``--liars K``, the liar-mode schedule of ``bench chaos --liars K`` (5, 7 or 9
robots by the seed unless ``--robots``), its K liars named.  With ``--host
proxy``, every robot is the production proxy on a simulated Zenoh session
(:mod:`ubswarm_mesh.chaos.hosted`), not the simulator's own small host.
"""

from __future__ import annotations

import argparse
import functools
import json


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("seed", type=int, help="the schedule's seed")
    p.add_argument("--robots", type=int, default=None, metavar="N", help="team size (as given to bench chaos)")
    p.add_argument("--liars", type=int, default=0, metavar="K",
                   help="replay the seed of bench chaos --liars K: K robots lie (0)")
    p.add_argument("--host", choices=("core", "proxy"), default="core",
                   help="core: the simulator's own host (fast); proxy: the production proxy on a simulated session")
    p.add_argument("--no-shrink", action="store_true", help="print the full failing history, unshrunk")
    p.add_argument("--all", action="store_true", help="print the whole trace, not only claims and faults")
    p.add_argument("--json", action="store_true", help="machine-readable outcome")


def run(args: argparse.Namespace) -> int:
    import logging

    from ..chaos import random_schedule, run_schedule, shrink

    if not args.verbose:  # the simulated faults make the coordinators warn; the trace says it all
        logging.getLogger("ubswarm_mesh.mesh.coordinator").setLevel(logging.ERROR)

    if args.robots is not None and not 3 <= args.robots <= 200:
        raise ValueError(f"--robots must be 3..200, got {args.robots}")
    if args.liars < 0:
        raise ValueError(f"--liars must be >= 0, got {args.liars}")
    if args.liars and args.host != "core":
        raise ValueError("liar mode runs on the core host only (--host core); "
                         "the lying proxy is shown on a real mesh by ubswarm demo --liar")
    if args.liars:
        from ..chaos.liars import liar_schedule, pick_liars, run_liar_schedule

        sched = liar_schedule(args.seed, args.robots)
        liars = pick_liars(sched, args.liars)
        run_one = functools.partial(run_liar_schedule, liars=liars)
    else:
        sched = random_schedule(args.seed, args.robots)
        liars = frozenset()
        run_one = functools.partial(run_schedule, host=args.host)
    out = run_one(sched)
    if not out.ok and not args.no_shrink:
        sched = shrink(sched, run=run_one)
    out = run_one(sched, trace=True)
    first = min((v.t for v in out.violations), default=None)
    trace = [line for line in out.trace if first is None or float(line.split()[0]) <= first + 1e-9]
    if args.json:
        print(json.dumps({
            "seed": args.seed, "host": args.host, "ok": out.ok, "robots": [r.id for r in sched.robots], "liars": sorted(liars),
            "faults": [f.describe() for f in sched.faults], "violations": [str(v) for v in out.violations],
            "trace": trace,
        }, indent=2))
        return 0 if out.ok else 1
    m = sched.mission
    subs = ", ".join(s.id + ("<-" + ",".join(s.after) if s.after else "") for s in m.subtasks)
    print(f"seed {args.seed}: {len(sched.robots)} robots, mission of {len(m.subtasks)} sub-tasks ({subs}), "
          f"loss {sched.net.loss:g}")
    if liars:
        print(f"liars: {', '.join(sorted(liars))}")
    print("faults:" + ("".join(f"\n  {f.describe()}" for f in sched.faults) or " none"))
    shown = trace if args.all or out.ok else [line for line in trace if any(w in line for w in ("FAULT", "publishes", "starts", "stops", "finishes", "heal", "thaws"))]
    if not out.ok:
        print(f"history up to the first violation ({len(shown)} lines):")
        for line in shown:
            print("  " + line)
        for v in out.violations:
            print(f"VIOLATION {v}")
        return 1
    print(f"every invariant held ({out.sim_time:.1f} s simulated, {out.messages} messages)")
    return 0
