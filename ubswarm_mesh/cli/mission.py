"""Start, stop or inspect missions on the mesh.

  ubswarm mission start FILE [--mode centralized] [--wait]
  ubswarm mission stop MISSION_ID
  ubswarm mission status [MISSION_ID] [--json]
  ubswarm mission rm MISSION_ID

A finished or stopped mission stays queryable (its record) until ``rm`` or a
restart of the swarm.
"""

from __future__ import annotations

import argparse
import json
import sys

from ..keys import check_name
from ..wire.messages import Mode
from .common import (
    add_mesh_args,
    add_speed_arg,
    client_of,
    clock_of,
    mesh_config,
    require_commander,
)


def add_parser(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True, parser_class=type(p))
    s = sub.add_parser("start", help="announce a mission (decentralized by default)", description="Announce a mission to every proxy.")
    s.add_argument("file", help="mission TOML file (e.g. sim/scenarios/rescue.toml)")
    s.add_argument("--mode", choices=[m.value for m in Mode], default=Mode.DECENTRALIZED.value)
    s.add_argument("--wait", action="store_true", help="follow progress until the mission completes")
    s.add_argument("--timeout", type=float, default=600.0, help="with --wait: give up after this many wall seconds")
    s.add_argument("--json", action="store_true", help="with --wait: print the final summary as JSON")
    s.add_argument("--silence", type=float, default=30.0, metavar="S",
                   help="with --wait: give up when no proxy says anything about the mission for S wall seconds (30)")
    add_speed_arg(s)
    add_mesh_args(s)
    t = sub.add_parser("stop", help="stop a mission on every proxy", description="Stop a mission on every proxy.")
    t.add_argument("mission", help="mission id")
    add_mesh_args(t)
    u = sub.add_parser("status", help="claims and progress of running missions", description="Claims and progress of running missions.")
    u.add_argument("mission", nargs="?", help="mission id (default: all)")
    u.add_argument("--json", action="store_true")
    u.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for answers")
    add_mesh_args(u)
    r = sub.add_parser("rm", help="delete a finished mission's record", description="Delete a finished or stopped mission's record on every robot.")
    r.add_argument("mission", help="mission id")
    add_mesh_args(r)


def run(args: argparse.Namespace) -> int:
    if args.action == "start":
        from ..kb import load_mission

        mission = load_mission(args.file)
        if not args.silence > 0:
            raise ValueError(f"--silence must be > 0 seconds, got {args.silence}")
        clock_of(args)  # --speed must be > 0
        require_commander(mesh_config(args), "starting a mission")  # the ACL would drop it silently
        with client_of(args, speed=args.speed) as swarm:
            handle = swarm.start(mission, Mode(args.mode))
            if not handle.robots:
                print("ubswarm mission: warning: no proxy answered yet; announced anyway", file=sys.stderr)
            print(f"mission {mission.id} started ({args.mode}, {len(mission.subtasks)} sub-tasks, speed {handle.spec.speed:g})",
                  file=sys.stderr)
            if not args.wait:
                return 0
            summary = handle.follow(args.timeout, silence=args.silence,
                                    on_change=lambda line: print(line, file=sys.stderr, flush=True))
            if not summary["answered"]:
                print(f"ubswarm mission: no proxy said anything about mission {mission.id} for {args.silence:g} s; "
                      "are peers running on this swarm and speed? (see 'ubswarm status')", file=sys.stderr)
                return 1
            if args.json:
                print(json.dumps(summary, indent=2, sort_keys=True))
            else:
                state = "complete" if summary["complete"] else "NOT complete"
                print(f"mission {mission.id} {state} after {summary['wall_s']:.1f} s wall, {summary['mission_s']:.1f} s mission time")
            return 0 if summary["complete"] else 1
    if args.action == "stop":
        mid = check_name(args.mission, "mission id")
        require_commander(mesh_config(args), "stopping a mission")
        with client_of(args) as swarm:
            swarm.stop(mid)
        print(f"mission {mid} stopped", file=sys.stderr)
        return 0
    if args.action == "rm":
        mid = check_name(args.mission, "mission id")
        require_commander(mesh_config(args), "deleting a record")
        with client_of(args) as swarm:
            n = swarm.forget(mid)
        print(f"record of mission {mid} deleted on {n} robot(s)", file=sys.stderr)
        return 0
    mid = check_name(args.mission, "mission id") if args.mission else None
    with client_of(args, timeout=args.timeout) as swarm:
        missions = swarm.missions if mid is None else [m for m in [swarm.mission(mid)] if m is not None]
    if args.json:
        print(json.dumps([m.to_json() for m in missions], indent=2, sort_keys=True))
        return 0
    if not missions:
        print("no running missions" if mid is None else f"no proxy knows mission {mid}")
        return 0 if mid is None else 1
    for m in missions:
        end = {"running": "", "complete": " - complete", "stopped": " - stopped"}.get(m.outcome, "")
        took = f" in {m.duration_s:.1f} s mission time, {m.handovers} hand-overs" if m.record is not None else ""
        print(f"mission {m.id} ({m.mode.value}): {m.done}/{m.total} sub-tasks done{end}{took}")
        for c in m.subtasks:
            print(f"  {c.id:<14} {c.state:<9} epoch {c.epoch:<3} {','.join(c.holders) or '-'}")
    return 0
