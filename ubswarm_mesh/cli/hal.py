"""One device of a remote robot: read, write, get or set its attributes, open, close, or lock it.

  ubswarm hal R1 read front_us              a reading (realtime: --budget ms, default 500)
  ubswarm hal R1 write wheels 0.1,0.0       a value: number, true/false, text, or a,b,... list
  ubswarm hal R2 set arm speed=0.5          attributes as name=value
  ubswarm hal R2 get arm                    the device's attributes
  ubswarm hal R1 open front_us              kind, model, pin and state (error if failed)
  ubswarm hal R1 close wheel_left           a drive stops, a sensor powers off
  ubswarm hal R1 lock wheel_left --lease 5 -- COMMAND ...
                                            run COMMAND while holding (and renewing) the lock

A write, set or close on a device the robot's current sub-task uses is refused
unless you hold its lock; while you hold it the sub-task waits.  COMMAND runs
with UBSWARM_HAL_CLIENT set, so the `ubswarm hal` commands it runs act as the
lock's holder; the lock ends when COMMAND exits, when this process dies, or
when its lease lapses unrenewed.  Exit codes: 0 done; 1 the robot refused or
failed (busy, failed device, missed deadline); 2 a bad robot, device or value;
under lock, COMMAND's own exit code.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

from ..errors import DeviceBusy, DeviceFailed, HalError, HalTimeoutError, MeshTimeoutError
from ..keys import Keys, check_name
from .common import add_mesh_args, mesh_config, swarm_of
from .main import UsageError

OPS = ("read", "write", "get", "set", "open", "close", "lock")
CLIENT_ENV = "UBSWARM_HAL_CLIENT"


def _options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--lease", dest="lock_lease", type=float, default=5.0, metavar="S",
                   help="lock: lease in seconds, renewed every third of it (default 5)")
    p.add_argument("--budget", type=float, default=500.0, metavar="MS", help="read: deadline in milliseconds (default 500)")
    p.add_argument("--wait", type=float, default=5.0, metavar="S", help="seconds to wait for the robot to be seen (default 5)")
    p.add_argument("--json", action="store_true", help="machine-readable output (one JSON object)")


def add_parser(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("robot", help="robot id, e.g. R1")
    p.add_argument("op", choices=OPS, help="the operation")
    p.add_argument("device", help="device name from the fleet file, or wheels / battery")
    # everything after the device (values, options, "-- COMMAND ...") is split in run()
    p.add_argument("args", nargs=argparse.REMAINDER, metavar="ARG ...",
                   help="write: the value; set: name=value ...; lock: -- COMMAND ...")
    _options(p)
    # --lease is the lock's here; the session keeps the Zenoh lease of its config (default 10 s)
    add_mesh_args(p, lease=False)


def _split(args: argparse.Namespace) -> None:
    """Options given after the device, the values, and the command after ``--``."""
    rest = list(args.args)
    args.run_cmd = []
    if "--" in rest:
        i = rest.index("--")
        rest, args.run_cmd = rest[:i], rest[i + 1:]
    tail = argparse.ArgumentParser(prog=f"ubswarm hal {args.robot} {args.op} {args.device}", add_help=False)
    tail.error = lambda message: (_ for _ in ()).throw(UsageError(f"{message} (see ubswarm hal --help)"))  # type: ignore[method-assign]
    _options(tail)
    add_mesh_args(tail, lease=False)
    tail.add_argument("values", nargs="*")
    defaults = {a.dest: getattr(args, a.dest) for a in tail._actions if hasattr(args, a.dest)}
    tail.set_defaults(**defaults)
    tail.parse_intermixed_args(rest, namespace=args)
    args.args = args.values


def parse_value(text: str) -> Any:
    """``0.5`` -> 0.5, ``3`` -> 3, ``true`` -> True, ``a,b`` -> ("a", "b") (each item parsed), else the text."""
    if "," in text:
        return tuple(parse_value(t.strip()) for t in text.split(","))
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            v = conv(text)
        except ValueError:
            continue
        if isinstance(v, float) and v != v or v in (float("inf"), float("-inf")):
            raise UsageError(f"value {text!r} is not a finite number")
        return v
    return text


def parse_attrs(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq or not name:
            raise UsageError(f"attribute {item!r}: write name=value, e.g. speed=0.5")
        out[name.strip()] = parse_value(value.strip())
    return out


def _check(args: argparse.Namespace) -> None:
    _split(args)
    try:
        check_name(args.robot, "robot id")
        check_name(args.device, "device name")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.op == "write" and len(args.args) != 1:
        raise UsageError("write takes one value, e.g. `ubswarm hal R1 write wheels 0.1,0.0`")
    if args.op == "set" and not args.args:
        raise UsageError("set takes name=value attributes, e.g. `ubswarm hal R2 set arm speed=0.5`")
    if args.op == "lock" and args.args:
        raise UsageError(f"lock takes no value; put the command after --: lock {args.device} -- {' '.join(args.args)}")
    if args.op != "lock" and args.run_cmd:
        raise UsageError(f"only lock runs a command (after --); {args.op} does not")
    if args.op == "lock" and not args.run_cmd:
        raise UsageError("lock runs a command while it holds the lock: `ubswarm hal R1 lock wheel_left --lease 5 -- COMMAND`")
    if args.op in ("read", "get", "open", "close") and args.args:
        raise UsageError(f"{args.op} takes no value (got {' '.join(args.args)})")
    from ..mesh.halserver import MAX_LEASE_S

    if not 0 < args.lock_lease <= MAX_LEASE_S:
        raise UsageError(f"--lease must be > 0 and at most {MAX_LEASE_S:g} seconds (it is renewed while the command "
                         f"runs), got {args.lock_lease:g}")
    if not 0 < args.budget <= 60000:
        raise UsageError(f"--budget must be > 0 and at most 60000 ms, got {args.budget:g}")


def run(args: argparse.Namespace) -> int:
    from ..mesh.halclient import RemoteHal
    from ..mesh.session import open_session

    _check(args)
    keys = Keys(swarm_of(args))
    inherited = os.environ.get(CLIENT_ENV)
    with open_session(mesh_config(args)) as session:
        try:
            session.wait_alive(keys.alive_all, {keys.alive(args.robot)}, timeout=args.wait)
        except MeshTimeoutError:
            alive = sorted(filter(None, map(keys.alive_id, session.alive(keys.alive_all, timeout=1.0)))) or ["none"]
            raise UsageError(f"no robot {args.robot!r} on swarm {keys.swarm!r} within {args.wait:g} s "
                             f"(alive: {', '.join(r for r in alive if r != 'supervisor')}); check the id and --swarm") from None
        with RemoteHal(session, keys, client=inherited, token=inherited is None) as hal:
            t0 = time.perf_counter()
            try:
                if args.op == "lock":
                    return _locked(hal, args)
                out = _do(hal, args)
            except (DeviceBusy, DeviceFailed, HalTimeoutError) as exc:
                return _fail(args, exc, 1)
            except HalError as exc:
                return _fail(args, exc, 2)
            ms = (time.perf_counter() - t0) * 1000.0
    _print(args, out, ms)
    return 0


def _do(hal: Any, args: argparse.Namespace) -> dict[str, Any]:
    r, d = args.robot, args.device
    if args.op == "read":
        return {"value": hal.read(r, d, budget_s=args.budget / 1000.0)}
    if args.op == "write":
        hal.write(r, d, parse_value(args.args[0]))
        return {}
    if args.op == "set":
        hal.set(r, d, **parse_attrs(args.args))
        return {}
    if args.op == "get":
        return {"attrs": hal.get(r, d)}
    if args.op == "open":
        return {"attrs": hal.open(r, d)}
    hal.close_device(r, d)
    return {}


def _locked(hal: Any, args: argparse.Namespace) -> int:
    with hal.locked(args.robot, args.device, lease_s=args.lock_lease):
        print(f"locked {args.robot} {args.device} (lease {args.lock_lease:g} s) as {hal.client}: "
              f"running {' '.join(args.run_cmd)}", file=sys.stderr, flush=True)
        env = dict(os.environ, **{CLIENT_ENV: hal.client})
        try:
            rc = subprocess.call(args.run_cmd, env=env)
        except OSError as exc:
            raise UsageError(f"cannot run {args.run_cmd[0]!r}: {exc}") from None
    print(f"released {args.robot} {args.device}; the command exited with {rc}", file=sys.stderr, flush=True)
    return rc


def _fail(args: argparse.Namespace, exc: HalError, rc: int) -> int:
    if args.json:
        print(json.dumps({"robot": args.robot, "device": args.device, "op": args.op,
                          "error": type(exc).__name__, "message": str(exc)}, sort_keys=True))
    print(f"ubswarm hal: error: {exc}", file=sys.stderr)
    return rc


def _print(args: argparse.Namespace, out: dict[str, Any], ms: float) -> None:
    if args.json:
        print(json.dumps({"robot": args.robot, "device": args.device, "op": args.op, "ms": round(ms, 3),
                          **{k: _jsonable(v) for k, v in out.items()}}, sort_keys=True))
        return
    if "value" in out:
        print(_text(out["value"]))
    elif "attrs" in out:
        for k, v in out["attrs"].items():
            print(f"{k} = {_text(v)}")
    else:
        print(f"{args.robot} {args.device}: {args.op} done")


def _jsonable(v: Any) -> Any:
    if isinstance(v, tuple | list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def _text(v: Any) -> str:
    if isinstance(v, tuple | list):
        if len(v) > 16:
            return f"array of {len(v)} items (use --json for all)"
        return ",".join(_text(x) for x in v)
    return str(v)
