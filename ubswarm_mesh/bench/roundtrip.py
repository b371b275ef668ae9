"""Raw mesh figures: query round trip on a loopback mesh, and memory per session.

Functions return plain dicts (JSON-ready) for ``ubswarm bench`` to print or
store.  Every figure comes from real Zenoh peers on ``tcp/127.0.0.1``.

* :func:`query_roundtrip` times ``MeshSession.get`` from one peer to every
  other peer's queryable (each replies on its own key, like an auction), with
  the early return on the expected keys or, for comparison, without it
  (the get then ends when zenoh finalises the query).  ``stragglers`` adds
  peers whose queryable never answers in time (a frozen robot whose lease has
  not yet run out): with the early return the get still ends when the
  expected bids are in; without it, it waits for its timeout.
* :func:`session_rss` opens ``n`` sessions in a fresh process and reads its
  ``VmRSS`` from ``/proc/self/status`` before and after.

Measured on the shared 2-core dev machine (zenoh 1.10.2, 300 gets, 64-byte
payloads): 2 peers, median 0.12 ms / p99 0.17 ms; 20 peers (19 replies),
median 1.3-1.6 ms / p99 1.9-2.4 ms, the same with one straggler thanks to
the early return (a full timeout without it).  RSS: 25 MiB after importing
zenoh, 33 MiB with 1 session, 44 MiB with 10 (about 2 MiB and 1.2 threads
per extra session).
"""

from __future__ import annotations

import logging
import multiprocessing
import platform
import statistics
import threading
import time
from collections.abc import Sequence
from typing import Any

from ..errors import MeshError
from ..keys import bench_key
from ..mesh.net import open_loopback_mesh

__all__ = ["query_roundtrip", "session_rss", "roundtrip_report"]

log = logging.getLogger(__name__)


def _ms_stats(samples_s: Sequence[float]) -> dict[str, float]:
    ms = sorted(x * 1000.0 for x in samples_s)
    p99 = statistics.quantiles(ms, n=100, method="inclusive")[98] if len(ms) > 1 else ms[0]
    return {
        "min_ms": round(ms[0], 4),
        "median_ms": round(statistics.median(ms), 4),
        "mean_ms": round(statistics.fmean(ms), 4),
        "p99_ms": round(p99, 4),
        "max_ms": round(ms[-1], 4),
    }


def query_roundtrip(
    n_peers: int = 2,
    rounds: int = 300,
    *,
    early: bool = True,
    payload_size: int = 64,
    timeout: float = 5.0,
    warmup: int = 20,
    stragglers: int = 0,
    sessions: int | None = None,
    ready_timeout: float = 30.0,
) -> dict[str, Any]:
    """Median/p99 of a get from peer 0 answered by the ``n_peers - 1`` other peers.

    ``stragglers`` of those peers hold every query until the bench ends; the
    others' keys are the ``expected`` set.  ``sessions``: the answering
    queryables dealt round-robin over this many sessions (the asker's
    included) instead of one session each, as gateways host many robots on
    one session (``bench failover --peers 200``).  ``ready_timeout``: for the mesh to come up and
    every queryable to be seen (a box loaded by 200 proxies needs minutes).
    """
    if n_peers < 2:
        raise ValueError(f"a round trip needs at least 2 peers, got {n_peers}")
    if not 0 <= stragglers < n_peers - 1:
        raise ValueError(f"stragglers must leave at least one answering peer, got {stragglers}")
    if rounds < 1 or warmup < 0:
        raise ValueError(f"rounds must be >= 1 and warmup >= 0, got {rounds}, {warmup}")
    n_sessions = n_peers if sessions is None else sessions
    if not 2 <= n_sessions <= n_peers:
        raise ValueError(f"sessions must be 2..{n_peers}, got {sessions}")
    release = threading.Event()
    t_open = time.perf_counter()
    mesh = open_loopback_mesh(n_sessions, ready_timeout=ready_timeout)
    ready_s = time.perf_counter() - t_open
    at = [mesh[1 + (i - 1) % (n_sessions - 1)] for i in range(n_peers)]  # peer i's session (i >= 1)
    try:
        reply = b"r" * payload_size
        keys = [bench_key("rt", str(i)) for i in range(1, n_peers - stragglers)]
        for i, key in enumerate(keys, start=1):
            at[i].queryable(key, lambda _k, _p, key=key: [(key, reply)])
        for i in range(n_peers - stragglers, n_peers):
            at[i].queryable(bench_key("rt", str(i)), lambda _k, _p: release.wait(timeout * 4) and [])
        ready = [bench_key("ready", str(i)) for i in range(1, n_peers)]
        for i, key in enumerate(ready, start=1):
            at[i].declare_token(key)  # after the queryable: seeing it means the queryable is known
        asker = mesh[0]
        asker.wait_alive(bench_key("ready", "*"), ready, timeout=ready_timeout)
        expected = set(keys) if early else None
        payload = b"q" * payload_size
        samples: list[float] = []
        complete = 0
        for i in range(warmup + rounds):
            t0 = time.perf_counter()
            replies = asker.get(bench_key("rt", "*"), payload, timeout=timeout, expected=expected)
            dt = time.perf_counter() - t0
            if i >= warmup:
                samples.append(dt)
                complete += len(replies) == len(keys)
    finally:
        release.set()
        try:
            mesh.close()
        except MeshError as exc:  # the figures stand: Zenoh's teardown timed out (200 peers, a busy box)
            log.warning("query round trip: closing its sessions: %s", exc)
    return {
        "bench": "query_roundtrip",
        "peers": n_peers,
        "sessions": n_sessions,
        "replies_per_get": len(keys),
        "stragglers": stragglers,
        "early_return": early,
        "rounds": rounds,
        "complete_rounds": complete,
        "payload_bytes": payload_size,
        "mesh_ready_s": round(ready_s, 4),
        **_ms_stats(samples),
    }


def _read_status() -> dict[str, int]:
    out: dict[str, int] = {}
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            name, _, rest = line.partition(":")
            if name in ("VmRSS", "VmHWM", "Threads"):
                out[name] = int(rest.split()[0])
    return out


def _rss_child(n_sessions: int, conn: Any) -> None:
    try:
        import zenoh  # noqa: F401  (the baseline includes the zenoh extension)

        base = _read_status()
        mesh = open_loopback_mesh(n_sessions)
        after = _read_status()
        mesh.close()
        conn.send({"base": base, "after": after})
    except Exception as exc:  # reported to the parent, which raises
        conn.send({"error": f"{type(exc).__name__}: {exc}"})
    finally:
        conn.close()


def session_rss(n_sessions: int, timeout: float = 120.0) -> dict[str, Any]:
    """VmRSS of a fresh process after importing zenoh, and after opening ``n_sessions`` connected peers."""
    if n_sessions < 1:
        raise ValueError(f"n_sessions must be >= 1, got {n_sessions}")
    if platform.system() != "Linux":
        raise RuntimeError("session_rss reads /proc/self/status and needs Linux")
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_rss_child, args=(n_sessions, child), daemon=True)
    proc.start()
    child.close()
    try:
        if not parent.poll(timeout):
            raise TimeoutError(f"the RSS probe with {n_sessions} sessions did not answer in {timeout} s")
        res = parent.recv()
    finally:
        proc.join(timeout=30)
        if proc.is_alive():
            proc.kill()
    if "error" in res:
        raise RuntimeError(f"RSS probe failed: {res['error']}")
    base, after = res["base"], res["after"]
    return {
        "bench": "session_rss",
        "sessions": n_sessions,
        "rss_base_mib": round(base["VmRSS"] / 1024, 2),
        "rss_mib": round(after["VmRSS"] / 1024, 2),
        "per_session_mib": round((after["VmRSS"] - base["VmRSS"]) / 1024 / n_sessions, 2),
        "threads_base": base["Threads"],
        "threads": after["Threads"],
    }


def roundtrip_report(
    peers: Sequence[int] = (2, 20), rounds: int = 300, sessions: Sequence[int] = (1, 10)
) -> dict[str, Any]:
    """Every figure above: round trips (early and finalised) per mesh size, one straggler
    among the largest mesh (early return only: without it each get is a full timeout),
    and RSS per session count."""
    rows = [query_roundtrip(n, rounds, early=early) for n in peers for early in (True, False)]
    if max(peers) >= 3:
        rows.append(query_roundtrip(max(peers), rounds, early=True, stragglers=1))
    return {
        "roundtrip": rows,
        "rss": [session_rss(n) for n in sessions],
    }
