"""List serial ports and the robot boards found on them (auto-detection by USB identity).

Every serial port the system has is listed; those whose USB vendor/product id
is a known Arduino or chipKIT board (or a USB-serial adapter such boards use)
are marked.  Use the port as a robot's `url` in the fleet file.  With `--handshake`
each listed port (and each `--url`) is opened and asked for the ubswarm firmware's
handshake: board type, firmware version and unique id (an Uno resets on open, so this
takes a few seconds per board).
"""

from __future__ import annotations

import argparse
import json

from ..kb.usb import identify


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--all", action="store_true", help="also list ports with no known board")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--handshake", action="store_true", help="open each board and ask its firmware who it is")
    p.add_argument("--url", action="append", default=[],
                   help="also probe this port or URL (socket://host:port, a pty, ...); implies --handshake")
    p.add_argument("--reset-wait", type=float, default=4.0, help="seconds to wait out a board's reset (default 4)")


def _handshake(url: str, reset_s: float) -> dict[str, str]:
    from ..errors import HalError
    from ..serial.link import BoardLink

    link = BoardLink(url, reset_s=reset_s, reconnect=False)
    try:
        hello = link.open()
    except HalError as exc:
        return {"firmware": "", "uid": "", "handshake": str(exc)}
    finally:
        link.close()
    return {"board": hello.board_name, "firmware": hello.firmware_version, "uid": hello.uid_hex, "handshake": "ok"}


def run(args: argparse.Namespace) -> int:
    from serial.tools import list_ports

    rows = []
    for port in sorted(list_ports.comports(), key=lambda p: p.device):
        known = identify(port.vid, port.pid)
        if known is None and not args.all:
            continue
        rows.append({
            "port": port.device,
            "board": known.board if known else "",
            "what": known.what if known else (port.description or ""),
            "vid": f"{port.vid:04x}" if port.vid is not None else "",
            "pid": f"{port.pid:04x}" if port.pid is not None else "",
            "serial_number": port.serial_number or "",
        })
    for url in args.url:
        rows.append({"port": url, "board": "", "what": "given with --url", "vid": "", "pid": "", "serial_number": ""})
    if args.handshake or args.url:
        for row in rows:
            found = _handshake(row["port"], args.reset_wait)
            row.update({k: v for k, v in found.items() if k != "board" or v})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("no robot boards found on USB" + ("" if args.all else " (--all lists every serial port)"))
        return 0
    shake = args.handshake or bool(args.url)
    print(f"{'port':<22}{'board':<10}{'usb':<11}" + (f"{'firmware':<10}{'id':<18}" if shake else "") + "what")
    for r in rows:
        extra = f"{r['firmware'] or '-':<10}{r['uid'] or '-':<18}" if shake else ""
        what = r["what"] if not shake or r["handshake"] == "ok" else f"{r['what']} ({r['handshake']})"
        print(f"{r['port']:<22}{r['board'] or '?':<10}{r['vid'] + ':' + r['pid'] if r['vid'] else '-':<11}{extra}{what}")
    return 0
