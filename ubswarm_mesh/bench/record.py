"""The recorder's sustained rate beside Zenoh's raw delivery rate, and the file size per robot-hour.

1. **Mix**: the five-robot rescue (seed 0, camera fault, to its end) runs in the
   simulator with the recorder attached (``demo --record``): its messages per
   robot and per mission second are a real swarm's mix (status at 2 Hz, claims
   republished, utilities, events, rounds, the spec), and the file's size over
   robots x mission hours is the size per robot-hour (the proxies' periods run
   on the mission clock, so a mission second stands for a wall second of a
   swarm at speed 1).  The same messages are written again with ``--raw``.
2. **Writer alone**: those messages, cycled to ``--messages``, through the file
   writer in this process (JSON and raw): what the file costs with no network.
3. **Zenoh raw** (the baseline): a publisher process puts the mix as fast as it
   can (reliable, blocking under congestion, so nothing is dropped at the
   sender) to a subscriber process pinned to one core that only counts
   (key and payload read, as any Python consumer must).
4. **Recorder**: the same publisher to a recorder process pinned to one core
   (``MeshRecorder`` + the JSON writer, then ``--raw``); the rate is messages
   over the time from the first received to the file closed, and the loss is
   what was published but is not in the file (with the recorder's default
   queue bound, what it dropped while the writer was that far behind counts).
   The target is judged on a phase whose publisher is held to the target rate
   (``json_paced``): as fast as a publisher can put, it offers more than the
   recorder takes, and a burst of this size overflows the queue bound.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

__all__ = ["add_arguments", "run", "RecordBenchReport"]

TARGET_RATE = 50_000  # messages/s on one core, without loss


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--messages", type=int, default=200_000, metavar="N",
                   help="messages per Zenoh phase and for the writer (default 200000)")
    p.add_argument("--max-time", type=float, default=None, metavar="S",
                   help="simulated seconds of the rescue that gives the mix (default: to its end)")


@dataclass
class RecordBenchReport:
    params: dict[str, Any]
    figures: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"bench": "record", "params": self.params, **self.figures}

    def table(self) -> str:
        f = self.figures
        mix, w, z = f["mix"], f["writer"], f["zenoh"]
        lines = [
            f"record: the rescue's mix ({mix['messages']} messages of {mix['robots']} robots over {mix['mission_s']:.0f} "
            f"mission s: {', '.join(f'{k} {v}' for k, v in mix['by_type'].items())}), {self.params['messages']} "
            f"messages per phase; pinned to CPU {f['cpu']}",
            f"  {'phase':<34}{'msg/s':>10}{'lost':>8}{'vs raw':>9}{'offered':>10}",
            f"  {'zenoh raw delivery (baseline)':<34}{z['raw']['rate']:>10.0f}{z['raw']['lost']:>8}{1.0:>9.2f}"
            f"{_offered(z['raw']):>10.0f}",
        ]
        for name in ("json", "json_paced", "raw", "json_plain"):
            r = z[f"recorder_{name}"]
            lines.append(f"  {f'recorder ({name}) end to end':<34}{r['rate']:>10.0f}{r['lost']:>8}"
                         f"{r['rate'] / z['raw']['rate']:>9.2f}{_offered(r):>10.0f}   queue peak {r['max_backlog']}, "
                         f"dropped {r['dropped']} (bound {r['max_queue']})")
        for name in ("json", "raw", "json_plain"):
            lines.append(f"  {f'writer alone ({name}), no network':<34}{w[name]['rate']:>10.0f}{'-':>8}{'':>9}")
        lines.append("  json_plain: msgpack, the stdlib encoder and mcap's add_message, the JSON path before msgspec, orjson and the "
                     f"one-pack write (x{j_speedup(z, w):.2f} end to end, x{w['json']['rate'] / w['json_plain']['rate']:.2f} "
                     "writer alone, this run)")
        lines.append(f"  offered: the publisher process's own put rate in that phase (a phase cannot go faster); "
                     f"load average {self.params['load_average'][0]:.1f} before, {self.params['load_average_after'][0]:.1f} after")
        lines.append(f"  json_paced: the publisher held to {TARGET_RATE} msg/s; the others put as fast as they can, "
                     f"past what a queue of {z['recorder_json']['max_queue']} items can hold")
        j = z["recorder_json_paced"]
        met = paced_met(j)
        lines.append(f"  target {TARGET_RATE} msg/s on one core without loss (JSON recorder, paced): "
                     f"{'met' if met else 'MISSED'} ({j['rate']:.0f} msg/s recorded of {_offered(j):.0f} offered, "
                     f"{j['lost']} lost); as fast as it is offered: {z['recorder_json']['rate']:.0f} msg/s, "
                     f"{z['recorder_json']['lost']} lost")
        lines.append(f"  file per robot-hour: JSON {mix['mb_per_robot_hour']:.2f} MB, raw {mix['raw_mb_per_robot_hour']:.2f} MB "
                     f"(payloads on the wire: {mix['wire_mb_per_robot_hour']:.2f} MB; "
                     f"{mix['messages_per_robot_hour']:.0f} messages per robot-hour)")
        return "\n".join(lines)


def paced_met(j: dict[str, Any]) -> bool:
    """The JSON recorder kept up with a publisher held to the target rate: nothing lost, and the
    rate it recorded at (first message received to file closed) within 2 % of the target."""
    return j["lost"] == 0 and j["rate"] >= 0.98 * TARGET_RATE


def j_speedup(z: dict[str, Any], _w: dict[str, Any]) -> float:
    plain = z["recorder_json_plain"]["rate"]
    return z["recorder_json"]["rate"] / plain if plain > 0 else 0.0


def _offered(phase: dict[str, Any]) -> float:
    pub = phase["publisher"]
    return pub["published"] / pub["seconds"] if pub["seconds"] > 0 else 0.0


# ------------------------------------------------------------------ the mix


def _mix(max_time: float | None, tmp: Path, progress: Callable[[str], None]) -> tuple[dict[str, Any], list[tuple[str, bytes]]]:
    from ..extras import require

    require("sim", "ubswarm bench record")
    from ubswarm_sim.experiments.rescue import scenario as rescue
    from ubswarm_sim.run.recording import record_run

    from ..kb.loader import resolve
    from ..keys import ALL_SWARMS
    from ..recording import format as fmt

    root = Path(__file__).resolve().parents[2]
    both = resolve(root / "sim" / "scenarios" / "rescue.toml", cwd=root)
    fleet, mission = both.fleet, both.mission
    path = tmp / "mix.mcap"
    progress("bench record: the rescue with the recorder attached (the message mix) ...")
    with rescue.build(fleet, mission, seed=0) as run:
        rec = record_run(run, path)
        run.run(max_time=max_time)
        mission_s, robots = run.now, len(run.hals)
    stats = rec.recorder.stats
    timed = [(it.t_ns, it.key, it.payload) for it in fmt.read(path).items() if it.payload is not None]
    raw_path = tmp / "mix-raw.mcap"
    w = fmt.RecordingWriter(raw_path, keyexpr=ALL_SWARMS, raw=True)
    for t, k, p in timed:
        w.sample(k, p, t)  # the recorded times: the same chunks as a live recorder's
    w.close()
    items = [(k, p) for _, k, p in timed]
    hours = robots * mission_s / 3600.0
    mix = {
        "messages": stats.samples, "tokens": stats.tokens, "robots": robots, "mission_s": round(mission_s, 1),
        "by_type": dict(stats.by_type.most_common()),
        "bytes": path.stat().st_size, "raw_bytes": raw_path.stat().st_size, "wire_bytes": stats.bytes_in,
        "mb_per_robot_hour": round(path.stat().st_size / hours / 1e6, 3),
        "raw_mb_per_robot_hour": round(raw_path.stat().st_size / hours / 1e6, 3),
        "wire_mb_per_robot_hour": round(stats.bytes_in / hours / 1e6, 3),
        "messages_per_robot_hour": round(stats.samples / hours, 1),
    }
    return mix, items


def _writer(items: list[tuple[str, bytes]], n: int, tmp: Path) -> dict[str, Any]:
    from ..keys import ALL_SWARMS
    from ..recording import format as fmt

    out = {}
    for name in ("json", "raw", "json_plain"):
        with _plain(name.endswith("_plain")):
            w = fmt.RecordingWriter(tmp / f"writer-{name}.mcap", keyexpr=ALL_SWARMS, raw=name == "raw")
            m = len(items)
            t0 = time.perf_counter()
            for i in range(n):
                k, p = items[i % m]
                w.sample(k, p, i)
            w.close()
            dt = time.perf_counter() - t0
        out[name] = {"rate": round(n / dt, 1), "seconds": round(dt, 3)}
    return out


@contextmanager
def _plain(on: bool) -> Iterator[None]:
    """With ``on``: the writer's plain paths (msgpack, stdlib json, mcap's add_message), the baseline of its fast ones."""
    from ..recording import format as fmt

    saved = fmt._orjson_dumps, fmt._fast_add_message, fmt._fast_codec
    if on:
        fmt._orjson_dumps, fmt._fast_add_message, fmt._fast_codec = None, lambda w: None, None
    try:
        yield
    finally:
        fmt._orjson_dumps, fmt._fast_add_message, fmt._fast_codec = saved


# ------------------------------------------------------------------ Zenoh phases (child processes)

_CHILD = r"""
import json, os, sys, time, msgpack
from ubswarm_mesh.bench.record import _child
_child(json.loads(sys.argv[1]))
"""


def _say(obj: dict[str, Any]) -> None:
    """A child's one answer to the parent: a JSON line on stdout."""
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _child(a: dict[str, Any]) -> None:
    """One side of a Zenoh phase, in its own process (``a["role"]``: publisher, counter, recorder)."""
    from ..keys import Keys
    from ..mesh.session import MeshConfig, open_session
    from ..wire.messages import Category, Priority
    from ..wire.qos import qos_for

    if a.get("cpu") is not None:
        os.sched_setaffinity(0, {a["cpu"]})
    cfg = MeshConfig(mode="peer", listen=(a["listen"],), connect=tuple(a["connect"]), multicast_scouting=False,
                     scouting_delay_s=0.0)
    s = open_session(cfg)
    keys = Keys(a["swarm"])
    ready = keys.bench("ready")
    if a["role"] == "publisher":
        with open(a["items"], "rb") as f:
            items = msgpack.unpackb(f.read())
        s.wait_alive(keys.bench("*"), [ready], timeout=60.0)
        qos = qos_for(Category.SIMPLE, Priority.DATA)  # reliable and blocking: the sender drops nothing
        n, m, rate = a["n"], len(items), a.get("rate")
        pub, clock, sleep = s.publish, time.perf_counter, time.sleep
        t0 = clock()
        for i in range(n):
            if rate and i % 64 == 0 and (ahead := t0 + i / rate - clock()) > 0:
                sleep(ahead)  # paced: no faster than ``rate`` messages a second
            k, p = items[i % m]
            pub(k, p, qos)
        dt = time.perf_counter() - t0
        _say({"published": n, "seconds": dt})
        sys.stdin.read()  # stay up until the parent has the other side's answer
        s.close()
        return
    sel = keys.all
    n = a["n"]
    state = {"count": 0, "first": None, "last": None}
    if a["role"] == "counter":
        def count(k: str, p: bytes) -> None:
            c = state["count"] = state["count"] + 1
            if c == 1:
                state["first"] = time.perf_counter()
            if c == n:
                state["last"] = time.perf_counter()
        s.subscribe(sel, count)
        tok = s.declare_token(ready)
        deadline = time.monotonic() + a["timeout"]
        while state["last"] is None and time.monotonic() < deadline:
            time.sleep(0.01)
        end = state["last"] or time.perf_counter()
        _say({"received": state["count"], "seconds": end - (state["first"] or end)})
    else:
        from ..recording.format import RecordingWriter
        from ..recording.recorder import MeshRecorder

        with _plain(a.get("plain", False)):
            writer = RecordingWriter(a["out"], keyexpr=sel, raw=a["raw"])
        rec = MeshRecorder(s, writer, sel, tokens=False).start()
        tok = s.declare_token(ready)
        deadline = time.monotonic() + a["timeout"]
        while rec.stats.samples + rec.dropped < n and time.monotonic() < deadline:
            time.sleep(0.005)
        tok.close()
        rec.stop()
        end_ns = rec.now_ns()  # the clock the items were stamped with on arrival
        from mcap.reader import make_reader
        with open(a["out"], "rb") as f:
            in_file = make_reader(f).get_summary().statistics.message_count
        _say({"received": rec.stats.samples, "in_file": in_file, "max_backlog": rec.max_backlog,
              "dropped": rec.dropped, "max_queue": rec.max_queue,
              "seconds": (end_ns - (rec.stats.first_ns or end_ns)) / 1e9})
    s.close()


def _phase(role: str, items: list[tuple[str, bytes]], n: int, cpus: list[int], tmp: Path, **extra: Any) -> dict[str, Any]:
    """One Zenoh phase: the publisher process against a ``role`` process, the mix renamed into a fresh swarm."""
    from ..keys import rename_swarm
    from ..mesh.net import free_port

    swarm = f"bench{secrets.token_hex(3)}"
    items_path = tmp / f"items-{swarm}.msgpack"
    items_path.write_bytes(msgpack.packb([[rename_swarm(k, swarm), p] for k, p in items]))
    p_pub, p_sub = free_port(), free_port()
    ep = lambda port: f"tcp/127.0.0.1:{port}"  # noqa: E731
    common = {"swarm": swarm, "n": n, "timeout": 600.0}
    pub_args = {**common, "role": "publisher", "listen": ep(p_pub), "connect": [], "items": str(items_path),
                "cpu": cpus[0] if len(cpus) > 1 else None, "rate": extra.pop("rate", None)}
    sub_args = {**common, "role": role, "listen": ep(p_sub), "connect": [ep(p_pub)], "cpu": cpus[-1], **extra}
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    pub = subprocess.Popen([sys.executable, "-c", _CHILD, json.dumps(pub_args)], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True, env=env)
    sub = subprocess.Popen([sys.executable, "-c", _CHILD, json.dumps(sub_args)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        sub_out, _ = sub.communicate(timeout=900)
        assert pub.stdout is not None and pub.stdin is not None
        pub_line = pub.stdout.readline()
        pub.stdin.close()
        pub.wait(timeout=60)
    finally:
        for proc in (pub, sub):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if sub.returncode != 0 or not sub_out.strip() or not pub_line.strip():
        raise RuntimeError(f"bench record: the {role} phase failed (exit {sub.returncode}, publisher {pub.returncode})")
    res = json.loads(sub_out.strip().splitlines()[-1])
    res["publisher"] = json.loads(pub_line)
    got = res.get("in_file", res["received"])
    res["lost"] = n - got
    res["rate"] = round(got / res["seconds"], 1) if res["seconds"] > 0 else 0.0
    return res


def run(args: argparse.Namespace, progress: Callable[[str], None]) -> RecordBenchReport:
    if args.messages < 1000:
        raise ValueError(f"--messages must be >= 1000, got {args.messages}")
    cpus = sorted(os.sched_getaffinity(0))
    params = {"messages": args.messages, "max_time": args.max_time, "cpus": cpus, "load_average": list(os.getloadavg())}
    with tempfile.TemporaryDirectory(prefix="ubswarm-bench-record-") as d:
        tmp = Path(d)
        mix, items = _mix(args.max_time, tmp, progress)
        progress(f"bench record: writer alone, {args.messages} messages ...")
        writer = _writer(items, args.messages, tmp)
        zen: dict[str, Any] = {}
        for label, role, extra in (("raw", "counter", {}),
                                   ("recorder_json", "recorder", {"raw": False}),
                                   ("recorder_json_paced", "recorder", {"raw": False, "rate": TARGET_RATE}),
                                   ("recorder_raw", "recorder", {"raw": True}),
                                   ("recorder_json_plain", "recorder", {"raw": False, "plain": True})):
            progress(f"bench record: zenoh phase {label}, {args.messages} messages ...")
            if role == "recorder":
                extra = {**extra, "out": str(tmp / f"{label}.mcap")}
            zen[label] = _phase(role, items, args.messages, cpus, tmp, **extra)
        zen["publisher_rate"] = round(min(r["publisher"]["published"] / r["publisher"]["seconds"]
                                          for r in (zen["raw"], zen["recorder_json"], zen["recorder_raw"],
                                                    zen["recorder_json_plain"])), 1)
    params["load_average_after"] = list(os.getloadavg())
    return RecordBenchReport(params, {"cpu": cpus[-1], "mix": mix, "writer": writer, "zenoh": zen})

