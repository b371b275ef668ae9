"""Loopback meshes of real Zenoh peers, for tests, benches and demos on one machine.

:func:`loopback_mesh` opens ``n`` peers on ``tcp/127.0.0.1:<free port>`` with
multicast scouting off; each listens on its own port and connects to every
peer opened before it (``topology="full"``, the default) or to the first one
only (``"star"``: the others are then found by Zenoh's gossip scouting).  It
returns only once every peer sees every other one's liveliness token, so
declarations flow both ways between every pair.

Peers are opened with ``scouting/delay`` 0: Zenoh's 500 ms default made most
opens that slow, and readiness is awaited by liveliness anyway.  Measured on
the 2-core dev machine: 20 peers ready in about 0.12 s (full or star);
closing a full mesh is faster (0.2 s against 1.7 s for star).
"""

from __future__ import annotations

import functools
import logging
import random
import secrets
import socket
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Literal

from ..errors import MeshError
from ..keys import HARNESS_PREFIX, harness_key  # readiness tokens live outside every swarm
from ..security.tls import TlsSettings
from .session import MeshConfig, MeshSession, open_session

__all__ = ["free_port", "loopback_endpoint", "LoopbackMesh", "open_loopback_mesh", "loopback_mesh", "HARNESS_PREFIX"]

log = logging.getLogger(__name__)

Topology = Literal["full", "star"]
_OPEN_ATTEMPTS = 3  # a port found free can be taken before zenoh binds it
_EPHEMERAL = "/proc/sys/net/ipv4/ip_local_port_range"
# listen ports are drawn from here up to the ephemeral range: above the embedded defaults
# (rendezvous 7447.., the dashboard's 8470, Foxglove's 8765), which are never drawn
_LOW_PORT = 20000
_given: set[int] = set()
_given_lock = threading.Lock()
_draw = random.SystemRandom()


@functools.cache
def _listen_ports() -> range:
    """Ports no outgoing connection takes: below the kernel's ephemeral range (or above it)."""
    try:
        with open(_EPHEMERAL) as f:
            lo, hi = (int(x) for x in f.read().split())
    except (OSError, ValueError):
        return range(0)
    if lo - _LOW_PORT >= 2000:
        return range(_LOW_PORT, lo)
    return range(hi + 1, 65536) if 65535 - hi >= 2000 else range(0)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` a moment ago, that this process has not handed out before.

    Drawn at random outside the kernel's ephemeral range: the port of ``bind(0)`` comes from that
    range, where every outgoing connection (each Zenoh link) takes its source port, so on a busy
    machine it was often gone again before the caller bound it.  Concurrent processes (a test suite
    on several workers) draw independently and rarely meet.  Falls back to ``bind(0)``.
    """
    ports = _listen_ports()
    for _ in range(64 if ports else 0):
        port = _draw.choice(ports)
        with _given_lock:
            if port in _given:
                continue
            _given.add(port)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
        return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class LoopbackMesh:
    """``n`` open sessions on loopback; index it, iterate it, close it."""

    def __init__(self, sessions: Sequence[MeshSession], endpoints: Sequence[str], lease_s: float | None) -> None:
        self.sessions: tuple[MeshSession, ...] = tuple(sessions)
        self.endpoints: tuple[str, ...] = tuple(endpoints)
        self.lease_s = lease_s

    def __len__(self) -> int:
        return len(self.sessions)

    def __getitem__(self, i: int) -> MeshSession:
        return self.sessions[i]

    def __iter__(self) -> Iterator[MeshSession]:
        return iter(self.sessions)

    def peer_config(self, *, lease_s: float | None = None) -> MeshConfig:
        """A config for one more peer (e.g. in a child process) joining this mesh."""
        return MeshConfig(
            mode="peer",
            listen=(loopback_endpoint(free_port()),),
            connect=self.endpoints,
            multicast_scouting=False,
            lease_s=self.lease_s if lease_s is None else lease_s,
        )

    def close(self) -> None:
        errors: list[MeshError] = []
        for s in reversed(self.sessions):
            try:
                s.close()
            except MeshError as exc:
                errors.append(exc)
        if errors:
            raise errors[0]

    def __enter__(self) -> LoopbackMesh:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _open_peer(connect: tuple[str, ...], lease_s: float | None, keep_alive: int | None,
               tls: TlsSettings | None = None) -> tuple[MeshSession, str]:
    last: MeshError | None = None
    for _ in range(_OPEN_ATTEMPTS):
        ep = loopback_endpoint(free_port())
        cfg = MeshConfig(
            mode="peer",
            listen=(ep,),
            connect=connect,
            multicast_scouting=False,
            lease_s=lease_s,
            keep_alive=keep_alive,
            scouting_delay_s=0.0,  # readiness is awaited by liveliness below
            tls=tls,
        )
        try:
            return open_session(cfg), ep
        except MeshError as exc:
            log.debug("opening a loopback peer on %s failed, retrying: %s", ep, exc)
            last = exc
    assert last is not None
    raise last


def open_loopback_mesh(
    n: int,
    *,
    lease_s: float | None = None,
    keep_alive: int | None = None,
    topology: Topology = "full",
    ready_timeout: float = 30.0,
    tls: Sequence[TlsSettings | None] | None = None,
) -> LoopbackMesh:
    """Open ``n`` connected loopback peers and wait until they all see each other.  Caller closes.

    ``tls``: peer i's mutual-TLS identity (``--secure``); its endpoints are then ``tls/``.
    """
    if type(n) is not int or n < 1:
        raise ValueError(f"a loopback mesh needs n >= 1 peers, got {n!r}")
    if topology not in ("full", "star"):
        raise ValueError(f"topology must be 'full' or 'star', got {topology!r}")
    if tls is not None and len(tls) != n:
        raise ValueError(f"tls needs one entry per peer: {n}, got {len(tls)}")
    sessions: list[MeshSession] = []
    endpoints: list[str] = []
    try:
        for _ in range(n):
            connect = tuple(endpoints) if topology == "full" else tuple(endpoints[:1])
            s, ep = _open_peer(connect, lease_s, keep_alive, None if tls is None else tls[len(sessions)])
            sessions.append(s)
            endpoints.append(ep)
        run = f"mesh{secrets.token_hex(6)}"
        keys = [harness_key(run, "ready", str(i)) for i in range(n)]
        tokens = [s.declare_token(k) for s, k in zip(sessions, keys, strict=True)]
        try:
            for s in sessions:
                s.wait_alive(harness_key(run, "ready", "*"), keys, timeout=ready_timeout)
        finally:
            for t in tokens:
                t.close()
    except BaseException:
        try:
            LoopbackMesh(sessions, endpoints, lease_s).close()
        except MeshError as exc:  # the reason it failed to open is what the caller must see
            log.warning("closing a loopback mesh that did not come up: %s", exc)
        raise
    return LoopbackMesh(sessions, endpoints, lease_s)


@contextmanager
def loopback_mesh(
    n: int,
    *,
    lease_s: float | None = None,
    keep_alive: int | None = None,
    topology: Topology = "full",
    ready_timeout: float = 30.0,
) -> Iterator[LoopbackMesh]:
    """Context manager around :func:`open_loopback_mesh`; closes every session on exit."""
    mesh = open_loopback_mesh(
        n, lease_s=lease_s, keep_alive=keep_alive, topology=topology, ready_timeout=ready_timeout
    )
    try:
        yield mesh
    finally:
        mesh.close()
