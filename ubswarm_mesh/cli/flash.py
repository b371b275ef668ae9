"""Build the firmware and upload it to a board with avrdude.

Builds ``firmware/`` (make) and uploads ``ubswarm.hex`` through the board's boot loader.
With ``--fleet F --robot R`` the robot's pin assignments are compiled in (a build of its
own under firmware/build/<robot>/); ``--uid`` writes the board's unique id to EEPROM.
``--dry-run`` prints the exact commands and runs nothing.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
from pathlib import Path

from ..kb import load_fleet
from ..serial.flashing import (
    SUPPORTED,
    assignments_header,
    avrdude_command,
    check_uid,
    make_command,
)
from ..serial.simboard import firmware_dir


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", required=True, help="the board's serial port, e.g. /dev/ttyACM0 (see `ubswarm boards`)")
    p.add_argument("--board", default=None, help=f"board type ({', '.join(SUPPORTED)}; default: the robot's, else uno)")
    p.add_argument("--fleet", help="fleet file whose robot's pin assignments to compile in")
    p.add_argument("--robot", help="robot id in --fleet")
    p.add_argument("--uid", help="16 hex digits: the board's unique id, written to EEPROM")
    p.add_argument("--hex", type=Path, help="upload this .hex instead of building")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")


def run(args: argparse.Namespace) -> int:
    if (args.fleet is None) != (args.robot is None):
        raise ValueError("--fleet and --robot go together; give both or neither")
    if args.uid is not None:
        check_uid(args.uid)
    fw = firmware_dir()
    board = args.board
    header: str | None = None
    build = fw / "build"
    if args.robot:
        fleet = load_fleet(args.fleet)
        try:
            robot = fleet.robot(args.robot)
        except KeyError:
            raise ValueError(f"no robot {args.robot!r} in {args.fleet}; it has {', '.join(fleet.ids)}") from None
        board = board or robot.board
        header = assignments_header(robot)
        build = fw / "build" / robot.id
    board = board or "uno"
    if board not in SUPPORTED:
        raise ValueError(f"flashing board {board!r} is not supported yet; supported: {', '.join(SUPPORTED)}")
    steps: list[list[str]] = []
    if args.hex is None:
        assignments = build / "assignments.h" if header is not None else None
        steps.append(make_command(fw, build, assignments))
        hex_file = build / "ubswarm.hex"
    else:
        assignments = None
        hex_file = args.hex
    steps.append(avrdude_command(args.port, hex_file, board=board, uid=args.uid))
    if args.dry_run:
        if header is not None:
            print(f"# would write {assignments}:")
            print("# " + header.strip().replace("\n", "\n# "))
        for cmd in steps:
            print(shlex.join(cmd))
        return 0
    if header is not None and assignments is not None:
        assignments.parent.mkdir(parents=True, exist_ok=True)
        assignments.write_text(header)
    for cmd in steps:
        print(f"ubswarm flash: {shlex.join(cmd)}", flush=True)
        proc = subprocess.run(cmd)
        if proc.returncode != 0:
            print(f"ubswarm flash: error: {cmd[0]} exited {proc.returncode}", flush=True)
            return 2
    return 0
