"""Record every message on the mesh into an MCAP file (Foxglove, the mcap tools and `ubswarm replay` open it).

Subscribes to KEYEXPR (default: the whole swarm, ubswarm/<swarm>/**) and to the
liveliness tokens under it, and writes each message as JSON with a JSON Schema
per message type, one channel per key; anything JSON cannot carry exactly is
kept verbatim (msgpack).  Progress on stderr; Ctrl-C or SIGTERM closes the file
cleanly (a recorder killed outright leaves every finished chunk readable).  When
the file writer falls --max-queue items behind, what arrives is dropped and
counted (in the progress, the summary and --json) instead of growing in memory.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from typing import Any

from ..keys import Keys, swarm_of_key
from .common import add_mesh_args, check_keyexpr, mesh_config, swarm_of
from .main import UsageError


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("keyexpr", nargs="?", help="key expression to record (default ubswarm/<swarm>/**)")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="the MCAP file to write (e.g. run.mcap)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--count", type=int, default=None, metavar="N", help="stop after N messages")
    p.add_argument("--raw", action="store_true",
                   help="keep every message as its MessagePack bytes only (faster; replays the same, but viewers see no fields)")
    p.add_argument("--from", dest="source", metavar="RECORDING", default=None,
                   help="instead of the mesh, re-encode this recording into FILE (e.g. a --raw one as JSON for viewers)")
    p.add_argument("--no-foxglove", action="store_true",
                   help="leave out the Foxglove channels (3D scene, poses, log, plots) written beside the raw ones")
    p.add_argument("--no-tokens", action="store_true", help="do not record liveliness tokens (robots appearing and vanishing)")
    p.add_argument("--max-queue", type=int, default=None, metavar="N",
                   help="messages waiting for the file writer at most; beyond, new ones are dropped and counted "
                        "(default 100000, about 25 MB)")
    p.add_argument("--json", action="store_true", help="print the final summary as JSON on stdout")
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    add_mesh_args(p)


def run(args: argparse.Namespace) -> int:
    from ..mesh.session import open_session
    from ..recording.recorder import MAX_QUEUE, MeshRecorder

    keys = Keys(swarm_of(args))
    sel = args.keyexpr or keys.all
    max_queue = MAX_QUEUE if args.max_queue is None else args.max_queue
    if max_queue < 1:
        raise UsageError(f"--max-queue must be >= 1 (messages waiting for the writer), got {max_queue}")
    if args.count is not None and args.count < 1:
        raise UsageError("--count must be >= 1")
    if args.duration is not None and not args.duration > 0:
        raise UsageError("--duration must be > 0 seconds")
    if os.path.exists(args.output) and not args.force:
        raise UsageError(f"{args.output} exists; give another -o FILE or --force to overwrite it")
    if args.source is not None:
        return _convert(args)
    check_keyexpr(sel)
    cfg = mesh_config(args)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    err = sys.stderr
    with open_session(cfg) as session:
        swarm = swarm_of_key(sel)
        info = {"swarm": swarm} if swarm is not None else {}
        writer = _writer(args)(args.output, keyexpr=sel, raw=args.raw, info=info)
        rec = MeshRecorder(session, writer, sel, tokens=not args.no_tokens, max_queue=max_queue).start()
        print(f"recording {sel} into {args.output} (Ctrl-C to stop)", file=err, flush=True)
        t0 = time.monotonic()
        deadline = None if args.duration is None else t0 + args.duration
        last, last_n = t0, 0
        try:
            while not stop.wait(0.2):
                now = time.monotonic()
                st = rec.stats
                if deadline is not None and now >= deadline:
                    break
                if args.count is not None and st.samples >= args.count:
                    break
                if rec.error is not None:
                    break
                if now - last >= 2.0:
                    rate = (st.samples - last_n) / (now - last)
                    print(f"  [{now - t0:6.1f} s] {st.samples} messages ({rate:.0f}/s), {st.tokens} token changes, "
                          f"{_size(args.output)}{_dropped(rec)}", file=err, flush=True)
                    last, last_n = now, st.samples
        except KeyboardInterrupt:
            pass
        rec.stop()
    st = rec.stats
    summary = {"file": args.output, "keyexpr": sel, "seconds": round(time.monotonic() - t0, 3), "bytes": os.path.getsize(args.output),
               **st.as_dict(), "dropped": rec.dropped, "dropped_tokens": rec.dropped_tokens, "max_queue": max_queue}
    types = ", ".join(f"{k} {v}" for k, v in summary["by_type"].items()) or "nothing"
    print(f"recorded {st.samples} messages and {st.tokens} token changes in {summary['seconds']:.1f} s into {args.output} "
          f"({_size(args.output)}): {types}{_dropped(rec)}", file=err, flush=True)
    if args.json:
        print(json.dumps(summary, indent=1))
    return 0


def _convert(args: argparse.Namespace) -> int:
    """Re-encode a recording: the same items, times and metadata, JSON (or --raw) channels."""
    from ..recording.format import read

    src = read(args.source)
    keep = {k: v for k, v in src.info.items() if k not in ("format", "version", "keyexpr", "clock", "encoding")}
    w = _writer(args)(args.output, keyexpr=src.info.get("keyexpr", "?"), clock=src.info.get("clock", "wall"),
                      raw=args.raw, info=keep)
    try:
        for it in src.items():
            if it.payload is not None:
                w.sample(it.key, it.payload, it.t_ns)
            elif not args.no_tokens:
                w.token(it.key, bool(it.alive), it.t_ns)
    finally:
        w.close()
    st = w.stats
    if not src.complete:
        print(f"warning: {args.source}: {src.problem}; converted what it holds", file=sys.stderr)
    print(f"re-encoded {st.samples} messages ({st.raw} kept verbatim) and {st.tokens} token changes from {args.source} "
          f"into {args.output} ({_size(args.output)})", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"file": args.output, "from": args.source, "bytes": os.path.getsize(args.output), **st.as_dict()},
                         indent=1))
    return 0


def _writer(args: argparse.Namespace) -> Any:
    """The writer class: with the Foxglove channels unless --no-foxglove."""
    if args.no_foxglove:
        from ..recording.format import RecordingWriter

        return RecordingWriter
    from ..foxglove.record import FoxgloveRecordingWriter

    return FoxgloveRecordingWriter


def _dropped(rec: Any) -> str:
    if not (rec.dropped or rec.dropped_tokens):
        return ""
    return (f"; DROPPED {rec.dropped} messages and {rec.dropped_tokens} token changes (the writer fell "
            f"--max-queue {rec.max_queue} behind; raise it, or record --raw, which writes faster)")


def _size(path: str) -> str:
    try:
        n = os.path.getsize(path)
    except OSError:
        return "?"
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"
