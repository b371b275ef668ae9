"""``ubswarm robot``: operator actions on one robot of the swarm.

``restore ID`` takes a suspect back into auctions.  A robot becomes a suspect
when it keeps a sub-task far past its duration without finishing it (every
robot sees that on its own clock; docs/threat-model.md "Hog"), and stays one
until an operator restores it: the command goes to every live robot.
"""

from __future__ import annotations

import argparse
import sys

from ..keys import check_name
from .common import add_mesh_args, client_of, mesh_config, require_commander


def add_parser(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True, parser_class=type(p))
    r = sub.add_parser("restore", help="take a suspect robot back into auctions",
                       description="Clear a suspect mark on every live robot: the robot bids and is given work again.")
    r.add_argument("robot", help="robot id (as `ubswarm status` lists it among the suspects)")
    add_mesh_args(r)


def run(args: argparse.Namespace) -> int:
    rid = check_name(args.robot, "robot id")
    require_commander(mesh_config(args), "restoring a robot")  # the ACL would drop it silently
    with client_of(args) as swarm:
        n = swarm.restore(rid)
    print(f"{rid} restored on {n} robot(s)", file=sys.stderr)
    return 0
