"""Plan a mission centrally with Algorithm 1 and print the plan.

Each stage of the plan is an exact assignment of the ready sub-tasks to the
free robots (see ubswarm_mesh/planner.py); the table lists who does which
sub-task when, the team utility and the team (the robot ordering).

Without --fail the plan is made at mission time --at.  With --fail ROBOT the
initial plan is made at t = 0, ROBOT fails at --at, and the plan after the
re-assignment is printed with what moved.  --fleet defaults to the fleet file
the mission names.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from .main import UsageError

if TYPE_CHECKING:
    from ..planner import Plan

__all__ = ["add_parser", "run", "format_table"]


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mission", required=True, metavar="FILE", help="mission TOML file")
    p.add_argument("--fleet", metavar="FILE",
                   help="fleet TOML file (default: the fleet the mission names)")
    p.add_argument("--at", type=float, default=0.0, metavar="T",
                   help="mission time in seconds: of the plan, or of the failure with --fail")
    p.add_argument("--fail", action="append", default=[], metavar="ROBOT",
                   help="robot that fails at --at (repeatable)")
    p.add_argument("--grow", choices=("best", "sum"), default="best",
                   help="the order robots join the ordering in, and who joins first when "
                        "the mission's K trials run out: highest single utility over the "
                        "unassigned sub-tasks (best, default) or highest summed utility (sum)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..kb.loader import resolve
    from ..planner import plan, replan

    at = float(args.at)
    if not math.isfinite(at) or at < 0:
        raise UsageError(f"--at must be a number of seconds >= 0, got {args.at!r}")
    both = resolve(Path(args.mission), args.fleet)
    fleet, mission = both.fleet, both.mission
    unknown = [r for r in args.fail if r not in fleet.ids]
    if unknown:
        raise UsageError(f"--fail {unknown[0]}: no such robot in fleet {fleet.name!r}; "
                         f"use one of {', '.join(fleet.ids)}")

    if not args.fail:
        result = plan(fleet, mission, at=at, grow=args.grow)
        initial = None
    else:
        initial = plan(fleet, mission, grow=args.grow)
        result = initial
        for rid in args.fail:
            result = replan(result, fleet, mission, rid, at, grow=args.grow)

    moves = _moves(initial, result) if initial is not None else []
    if args.json:
        out = result.to_dict()
        if initial is not None:
            out["initial"] = initial.to_dict()
            out["reassignments"] = moves
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        if initial is not None:
            print("initial plan (t = 0 s):")
            print(format_table(initial))
            print()
            print(f"after {', '.join(args.fail)} failed at t = {at:g} s:")
        print(format_table(result))
        if moves:
            print()
            print("re-assignments:")
            for mv in moves:
                print(f"  {mv['subtask']}: {', '.join(mv['from']) or '-'} -> "
                      f"{', '.join(mv['to']) or 'unassigned'}")
    return 0


def _moves(before: Plan, after: Plan) -> list[dict[str, object]]:
    return [{"subtask": sid, "from": list(before.holders(sid)), "to": list(after.holders(sid))}
            for sid in after.reassigned]


def _table(rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]


def format_table(p: Plan) -> str:
    """A readable table of a :class:`~ubswarm_mesh.planner.Plan`."""
    rows = [("robot", "sub-task", "utility", "fitness", "start s", "end s")]
    for a in p.assignments:
        rows.append((a.robot, a.subtask, f"{a.utility:.4g}", f"{a.fitness:.4g}",
                     f"{a.start:.1f}", f"{a.end:.1f}"))
    lines = _table(rows) if p.assignments else ["(no assignments)"]
    state = "complete" if p.complete else "INCOMPLETE"
    lines.append("")
    lines.append(f"mission {p.mission} at t = {p.at:g} s: {state}")
    lines.append(f"team utility: {p.team_utility:.4g}")
    lines.append(f"optimal team size: {p.team_size} (ordering {', '.join(p.ordering) or '-'}; "
                 f"{p.trials} trial{'s' if p.trials != 1 else ''}, "
                 f"{p.stages} stage{'s' if p.stages != 1 else ''})")
    if p.failed:
        lines.append(f"failed: {', '.join(sorted(p.failed))}")
    for u in p.unassigned:
        lines.append(f"unassigned {u.subtask}: {u.reason}")
    return "\n".join(lines)
