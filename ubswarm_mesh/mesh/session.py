"""The thin Zenoh layer every peer uses: one :class:`MeshSession` per proxy.

This module and ``wire/qos.py`` are the only ones that touch zenoh, and they
import it lazily (inside functions), so importing them loads nothing heavy.
Every ``zenoh.ZError`` is translated here into :class:`~ubswarm_mesh.errors.MeshError`
(or :class:`~ubswarm_mesh.errors.MeshTimeoutError`), chained with ``from``.

Configuration precedence (as python-can's ``load_config``), highest first:

1. an explicit argument (a :class:`MeshConfig` field, or an argument of
   :meth:`MeshConfig.resolve`);
2. the environment: ``UBSWARM_CONNECT`` and ``UBSWARM_LISTEN`` (endpoints,
   comma- or space-separated) and ``UBSWARM_ZENOH_CONFIG`` (a json5 file);
3. the json5 file (``config_file``), loaded first and then overridden;
4. the default: mode peer, multicast scouting **off**, Zenoh's own defaults
   for the rest (lease 10 s, listen ``tcp/[::]:0``).

``MeshConfig.tls`` (``--secure``) is applied last, over the file: mutual TLS
only, ``tcp/`` endpoints rewritten to ``tls/``, and the fleet's access
control (``security/tls.py``).

An empty ``listen``/``connect`` tuple and ``None`` fields mean "not set".

Zenoh-python API facts this layer relies on (checked against eclipse-zenoh
1.10.2, the version in the venv):

* Config keys: ``mode``, ``listen/endpoints``, ``connect/endpoints``,
  ``scouting/multicast/enabled``, ``transport/link/tx/lease`` (ms, the lease a
  node *announces*: the others declare it gone after this much silence) and
  ``transport/link/tx/keep_alive`` (keep-alives sent per lease, default 4).
  ``Config.get_json(key)`` returns ``"null"`` for a key no file has set.
* ``transport/shared_memory/enabled`` (default true, with ``transport_optimization``: a
  message over 3,072 bytes goes through a 16 MiB ``/dev/shm`` pool): always set false here.
* ``scouting/delay`` (ms, default 500): in peer mode ``zenoh.open`` may
  spend up to this long scouting before it returns (measured: most opens of
  a second loopback peer took 0.5 s); 0 makes open return at once, and
  :mod:`.net` then waits for the mesh by liveliness instead.
* A peer's failure is detected after the lease *it* announced; a killed
  process is seen at once, because its TCP connection is closed by the kernel.
  A frozen process (SIGSTOP) is declared gone after its lease; when it thaws,
  it sees its own transports close and reconnects (the connect endpoints are
  retried), so both sides see a leave and then a join.
* ``Session.get`` with the default consolidation (AUTO) merges replies on the
  same key; we always ask with ``ConsolidationMode.NONE`` and
  ``QueryTarget.ALL`` so every queryable is asked and no reply is merged.
  Queryables reply on their own keys anyway (``auction/<mid>/<sid>/<rid>``).
* A get's handler can be ``zenoh.handlers.Callback(on_reply, on_done)``: the
  *drop* callback fires when the query is finalised, i.e. when every reached
  queryable has dropped its ``Query`` or the timeout expired.  A queryable
  must call ``Query.drop()`` (or use ``with query:``) or the asker waits for
  the whole timeout: :meth:`MeshSession.queryable` always drops.
  ``expected`` lets :meth:`MeshSession.get` return before finalisation, and a
  ``zenoh.CancellationToken`` (unstable in 1.10) then cancels the query.
* Replies must intersect the query's key expression (``ReplyKeyExpr``
  default MATCHING_QUERY); a reply on another key raises ``ZError``.
* Liveliness: ``session.liveliness().declare_token(key)``; a liveliness
  subscriber (``declare_subscriber(key, cb, history=True)``) gets a PUT
  sample when a token appears (history included) and a DELETE when it goes;
  ``liveliness().get(key)`` answers with one reply per live token.
* Connectivity: ``session.info.declare_transport_events_listener(cb,
  history=True)`` reports a ``TransportEvent`` (kind PUT = opened, DELETE =
  closed, ``.transport.zid``/``.whatami``) per remote peer or router;
  ``session.info.peers_zid()`` / ``routers_zid()`` list current ones.  This is
  how a proxy learns it was cut off from everyone: :meth:`MeshSession.watch_transports`
  reports each change with the remaining set, empty when isolated.  (The
  ``@/...`` admin space needs ``adminspace/enabled``; we do not use it.)
* User callbacks run on Python threads zenoh starts (``Callback(indirect=True)``,
  the default); one that raises is logged here and never reaches zenoh.  The
  reply collector of a get only appends under a lock, so it runs directly on
  zenoh's thread (``indirect=False``), saving a thread hop per reply.
* Priorities are ``zenoh.Priority.REAL_TIME`` (1) .. ``BACKGROUND`` (7), not
  a Python ``enum``: mapped by name.  Reliability is a publisher option only.
* A process that exits with an open session holding Python callbacks hangs
  at interpreter exit; every session opened here is closed by an ``atexit``
  hook (registered on the first open, not at import).
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import re
import threading
from collections import OrderedDict
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from ..errors import ConfigError, MeshError, MeshTimeoutError
from ..limits import MAX_PUBLISHERS, MAX_TRANSPORT_MESSAGE_BYTES
from ..security.tls import TlsSettings, zenoh_settings

if TYPE_CHECKING:  # pragma: no cover
    import zenoh

__all__ = [
    "ENV_CONNECT",
    "ENV_LISTEN",
    "ENV_ZENOH_CONFIG",
    "MODES",
    "MeshConfig",
    "MeshSession",
    "QosLike",
    "Declaration",
    "TransportChange",
    "check_endpoint",
    "open_session",
]

log = logging.getLogger(__name__)


ENV_CONNECT = "UBSWARM_CONNECT"
ENV_LISTEN = "UBSWARM_LISTEN"
ENV_ZENOH_CONFIG = "UBSWARM_ZENOH_CONFIG"
MODES = ("peer", "client", "router")

_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_ENDPOINT_RE = re.compile(
    r"(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^?#]+)(?P<meta>\?[^#]*)?(?P<cfg>#.*)?"
)
_HOSTPORT_RE = re.compile(r"(?P<host>\[[0-9A-Fa-f:.%a-zA-Z]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]+)")
_EXAMPLE = "e.g. tcp/127.0.0.1:7447"


def check_endpoint(endpoint: object) -> str:
    """Return ``endpoint`` if it is ``<proto>/<host>:<port>`` (or a unix socket path).

    Accepted protocols: tcp, udp, tls, quic, ws (host:port, IPv6 in brackets)
    and unixsock-stream (a path).  Raises ValueError naming what to fix.
    """
    if not isinstance(endpoint, str) or not endpoint.strip():
        raise ValueError(f"invalid Zenoh endpoint {endpoint!r}: give a string like {_EXAMPLE}")
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        raise ValueError(
            f"invalid Zenoh endpoint {endpoint!r}: expected <protocol>/<host>:<port>, {_EXAMPLE}"
        )
    proto, addr = m["proto"], m["addr"]
    if proto == "unixsock-stream":
        return endpoint
    if proto not in _IP_PROTOCOLS:
        raise ValueError(
            f"invalid Zenoh endpoint {endpoint!r}: unknown protocol {proto!r}; "
            f"use one of {', '.join((*_IP_PROTOCOLS, 'unixsock-stream'))}, {_EXAMPLE}"
        )
    hp = _HOSTPORT_RE.fullmatch(addr)
    if hp is None:
        raise ValueError(
            f"invalid Zenoh endpoint {endpoint!r}: the address must be <host>:<port> "
            f"(IPv6 in brackets, e.g. tcp/[::1]:7447), {_EXAMPLE}"
        )
    if not 0 <= int(hp["port"]) <= 65535:
        raise ValueError(f"invalid Zenoh endpoint {endpoint!r}: port must be 0..65535, {_EXAMPLE}")
    return endpoint


def _split_env(value: str | None) -> tuple[str, ...]:
    if not value:
        return ()
    return tuple(e for e in re.split(r"[,\s]+", value) if e)


@dataclass(frozen=True, slots=True)
class MeshConfig:
    """How one session joins the mesh.  ``None`` / empty means "not set" (see module doc)."""

    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool | None = None
    lease_s: float | None = None
    keep_alive: int | None = None
    config_file: str | None = None
    scouting_delay_s: float | None = None
    # mutual TLS only, and the fleet's ACL (``--secure DIR``, see security/tls.py); applied last
    tls: TlsSettings | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"invalid Zenoh mode {self.mode!r}: use one of {', '.join(MODES)}")
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise ValueError(f"MeshConfig.{name} must be a sequence of endpoints, not one string")
            eps = tuple(check_endpoint(e) for e in value)
            object.__setattr__(self, name, eps)
        if self.multicast_scouting is not None and not isinstance(self.multicast_scouting, bool):
            raise ValueError(f"multicast_scouting must be True, False or None, got {self.multicast_scouting!r}")
        if self.lease_s is not None:
            if isinstance(self.lease_s, bool) or not isinstance(self.lease_s, int | float):
                raise ValueError(f"lease_s must be a number of seconds, got {self.lease_s!r}")
            if not 0.05 <= self.lease_s <= 3600:
                raise ValueError(f"lease_s must be between 0.05 and 3600 seconds, got {self.lease_s}")
        if self.keep_alive is not None and (
            type(self.keep_alive) is not int or not 1 <= self.keep_alive <= 100
        ):
            raise ValueError(f"keep_alive (keep-alives per lease) must be an int 1..100, got {self.keep_alive!r}")
        if self.scouting_delay_s is not None and (
            isinstance(self.scouting_delay_s, bool)
            or not isinstance(self.scouting_delay_s, int | float)
            or not 0 <= self.scouting_delay_s <= 60
        ):
            raise ValueError(f"scouting_delay_s must be 0..60 seconds, got {self.scouting_delay_s!r}")
        if self.config_file is not None:
            path = Path(self.config_file)
            if not path.is_file():
                raise ConfigError(
                    "no such Zenoh config file; give the path of a json5 file or unset it",
                    file=str(self.config_file),
                )
            object.__setattr__(self, "config_file", str(path))

    @classmethod
    def resolve(
        cls,
        *,
        mode: str | None = None,
        listen: Iterable[str] | None = None,
        connect: Iterable[str] | None = None,
        multicast_scouting: bool | None = None,
        lease_s: float | None = None,
        keep_alive: int | None = None,
        config_file: str | os.PathLike[str] | None = None,
        environ: Mapping[str, str] | None = None,
    ) -> MeshConfig:
        """Arguments first, then ``UBSWARM_*`` environment variables; the file and defaults follow."""
        env = os.environ if environ is None else environ
        return cls(
            mode=mode,
            listen=tuple(listen) if listen else _split_env(env.get(ENV_LISTEN)),
            connect=tuple(connect) if connect else _split_env(env.get(ENV_CONNECT)),
            multicast_scouting=multicast_scouting,
            lease_s=lease_s,
            keep_alive=keep_alive,
            config_file=str(config_file) if config_file else (env.get(ENV_ZENOH_CONFIG) or None),
        )

    @property
    def lease_ms(self) -> int | None:
        return None if self.lease_s is None else max(1, round(self.lease_s * 1000))

    def describe(self) -> str:
        parts = [f"mode={self.mode or 'peer'}"]
        shown = (lambda e: e.replace("tcp/", "tls/", 1)) if self.tls is not None else (lambda e: e)
        if self.listen:
            parts.append(f"listen={','.join(map(shown, self.listen))}")
        if self.connect:
            parts.append(f"connect={','.join(map(shown, self.connect))}")
        if self.config_file:
            parts.append(f"file={self.config_file}")
        if self.tls is not None:
            parts.append(f"tls as {self.tls.identity or self.tls.cert}")
        return " ".join(parts)

    def to_zenoh_config(self) -> zenoh.Config:
        """The ``zenoh.Config``: the file (if any), overridden by every field that is set."""
        z = _zenoh()
        if self.config_file:
            try:
                cfg = z.Config.from_file(self.config_file)
            except z.ZError as exc:
                raise ConfigError(
                    f"cannot load Zenoh config: {str(exc).rstrip('.')}; fix the json5 (see deploy/zenoh/*.json5)",
                    file=self.config_file,
                ) from exc
        else:
            cfg = z.Config()

        def unset(key: str) -> bool:
            return cfg.get_json(key) in ("null", None)

        def put(key: str, value: object) -> None:
            try:
                cfg.insert_json5(key, json.dumps(value))
            except z.ZError as exc:
                raise MeshError(f"cannot set Zenoh config {key}={value!r}: {exc}") from exc

        if self.mode is not None:
            put("mode", self.mode)
        elif unset("mode"):
            put("mode", "peer")
        if self.listen:
            put("listen/endpoints", list(self.listen))
        if self.connect:
            put("connect/endpoints", list(self.connect))
        if self.multicast_scouting is not None:
            put("scouting/multicast/enabled", self.multicast_scouting)
        elif unset("scouting/multicast/enabled"):
            put("scouting/multicast/enabled", False)
        if self.lease_ms is not None:
            put("transport/link/tx/lease", self.lease_ms)
        if self.keep_alive is not None:
            put("transport/link/tx/keep_alive", self.keep_alive)
        if self.scouting_delay_s is not None:
            put("scouting/delay", round(self.scouting_delay_s * 1000))
        # Zenoh 1.x copies every message over 3 KB (claims with their round's bids, catch-up
        # answers) into a 16 MiB shared-memory pool per process, which every peer on the machine
        # maps: 50 proxies measured 220 MiB a process instead of 60, and a killed process leaves
        # its pool in /dev/shm.  Our messages are small; loopback TCP carries them.
        put("transport/shared_memory/enabled", False)
        # Zenoh reassembles a message whole (1 GiB by default) before anything can refuse it:
        # never take more than the codec does (a config file may lower it further, not raise it)
        rx_max = json.loads(cfg.get_json("transport/link/rx/max_message_size") or "null")
        if not isinstance(rx_max, int) or rx_max > MAX_TRANSPORT_MESSAGE_BYTES:
            put("transport/link/rx/max_message_size", MAX_TRANSPORT_MESSAGE_BYTES)
        if self.tls is not None:
            try:
                settings = zenoh_settings(self.tls, json.loads(cfg.get_json("listen/endpoints")),
                                          json.loads(cfg.get_json("connect/endpoints")))
            except ValueError as exc:
                raise MeshError(str(exc)) from exc
            for key, value in settings.items():
                put(key, value)
        return cfg


# ------------------------------------------------------------------ QoS


class QosLike(Protocol):
    """What :meth:`MeshSession.publish` needs (``wire.qos.QosSpec`` fits)."""

    @property
    def priority(self) -> int: ...
    @property
    def express(self) -> bool: ...
    @property
    def congestion(self) -> str: ...
    @property
    def reliable(self) -> bool: ...


_PRIORITY_NAMES = (
    "REAL_TIME",
    "INTERACTIVE_HIGH",
    "INTERACTIVE_LOW",
    "DATA_HIGH",
    "DATA",
    "DATA_LOW",
    "BACKGROUND",
)


def _qos_tuple(qos: QosLike | None) -> tuple[int, bool, str, bool]:
    if qos is None:
        return (5, False, "drop", True)  # zenoh's defaults: DATA, not express, drop, reliable
    prio = qos.priority
    if isinstance(prio, bool) or not isinstance(prio, int) or not 1 <= int(prio) <= 7:
        raise ValueError(f"QoS priority must be 1 (highest) .. 7, got {prio!r}")
    cong = qos.congestion
    cong = str(getattr(cong, "value", cong)).lower()
    if cong not in ("drop", "block"):
        raise ValueError(f"QoS congestion must be 'drop' or 'block', got {qos.congestion!r}")
    return (int(prio), bool(qos.express), cong, bool(qos.reliable))


def _put_options(q: tuple[int, bool, str, bool]) -> dict[str, Any]:
    z = _zenoh()
    return {
        "priority": getattr(z.Priority, _PRIORITY_NAMES[q[0] - 1]),
        "express": q[1],
        "congestion_control": z.CongestionControl.BLOCK if q[2] == "block" else z.CongestionControl.DROP,
    }


# ------------------------------------------------------------------ helpers


def _zenoh() -> Any:
    import zenoh  # lazy: the only place zenoh is imported in this module

    return zenoh


def _payload_bytes(zbytes: Any) -> bytes:
    return b"" if zbytes is None else zbytes.to_bytes()


def _guarded(what: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a user callback run on a zenoh thread: an exception is logged, never raised into zenoh."""

    def run(*args: Any) -> Any:
        try:
            return fn(*args)
        except Exception:
            log.exception("%s callback %r raised", what, fn)
            return None

    return run


class Declaration:
    """A handle on something declared on the mesh; ``close()`` undeclares it (idempotent).

    The session keeps every declaration alive until it is closed (or the
    session is), so dropping the handle does not undeclare it: a zenoh
    liveliness token, for one, is undeclared when its Python object is freed.
    """

    __slots__ = ("what", "key", "_obj", "_lock", "_closed", "_on_close")

    def __init__(
        self, what: str, key: str, obj: Any, on_close: Callable[[Declaration], None] | None = None
    ) -> None:
        self.what = what
        self.key = key
        self._obj = obj
        self._lock = threading.Lock()
        self._closed = False
        self._on_close = on_close

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            obj, self._obj = self._obj, None
            on_close, self._on_close = self._on_close, None
        if on_close is not None:
            on_close(self)
        try:
            obj.undeclare()
        except Exception as exc:  # undeclaring after the session closed is harmless
            log.debug("undeclare %s %s: %s", self.what, self.key, exc)

    def __enter__(self) -> Declaration:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Declaration({self.what} {self.key!r}{', closed' if self._closed else ''})"


@dataclass(frozen=True, slots=True)
class TransportChange:
    """One transport (a direct connection to a remote peer or router) opened or closed."""

    zid: str
    whatami: str
    up: bool
    connected: frozenset[str] = field(default_factory=frozenset)

    @property
    def isolated(self) -> bool:
        """True when this session has no transport left: it is cut off from everyone."""
        return not self.connected


class _Replies:
    """Collects a get's replies; wakes the asker when finalised or when ``expected`` is met."""

    __slots__ = ("_cond", "replies", "keys", "errors", "finished", "_want_keys", "_want_n")

    def __init__(self, expected: Collection[str] | int | None) -> None:
        self._cond = threading.Condition()
        self.replies: list[tuple[str, bytes]] = []
        self.keys: set[str] = set()
        self.errors = 0
        self.finished = False
        self._want_keys: frozenset[str] | None = None
        self._want_n: int | None = None
        if isinstance(expected, bool):
            raise ValueError("expected must be a count or a collection of reply keys, not a bool")
        if isinstance(expected, int):
            if expected < 0:
                raise ValueError(f"expected count must be >= 0, got {expected}")
            self._want_n = expected
        elif isinstance(expected, str):
            raise ValueError("expected must be a collection of reply keys, not one string")
        elif expected is not None:
            self._want_keys = frozenset(str(k) for k in expected)

    def satisfied(self) -> bool:
        if self._want_n is not None:
            return len(self.replies) >= self._want_n
        if self._want_keys is not None:
            return self._want_keys <= self.keys
        return False

    def on_reply(self, reply: Any) -> None:
        sample = reply.ok
        with self._cond:
            if sample is None:
                self.errors += 1
                err = reply.err
                log.debug("error reply: %s", None if err is None else _payload_bytes(err.payload)[:200])
            else:
                key = str(sample.key_expr)
                self.replies.append((key, _payload_bytes(sample.payload)))
                self.keys.add(key)
            if self.satisfied():
                self._cond.notify_all()

    def on_done(self) -> None:
        with self._cond:
            self.finished = True
            self._cond.notify_all()

    def wait(self, timeout: float) -> bool:
        """Wait until finalised or satisfied; True if the wait ended before ``timeout``."""
        with self._cond:
            return self._cond.wait_for(lambda: self.finished or self.satisfied(), timeout)

    def snapshot(self) -> list[tuple[str, bytes]]:
        with self._cond:
            return list(self.replies)


_OPEN: set[MeshSession] = set()
_OPEN_LOCK = threading.Lock()
_ATEXIT_REGISTERED = False


def _close_all_at_exit() -> None:
    with _OPEN_LOCK:
        sessions = list(_OPEN)
    for s in sessions:
        try:
            s.close()
        except MeshError as exc:
            log.debug("closing %s at exit: %s", s, exc)


def _track(session: MeshSession) -> None:
    global _ATEXIT_REGISTERED
    with _OPEN_LOCK:
        if not _ATEXIT_REGISTERED:
            atexit.register(_close_all_at_exit)
            _ATEXIT_REGISTERED = True
        _OPEN.add(session)


def _untrack(session: MeshSession) -> None:
    with _OPEN_LOCK:
        _OPEN.discard(session)


# ------------------------------------------------------------------ the session


def open_session(cfg: MeshConfig | None = None) -> MeshSession:
    """Open a Zenoh session for ``cfg`` (default: :meth:`MeshConfig.resolve` from the environment)."""
    cfg = MeshConfig.resolve() if cfg is None else cfg
    zconf = cfg.to_zenoh_config()
    z = _zenoh()
    try:
        zs = z.open(zconf)
    except z.ZError as exc:
        raise MeshError(
            f"cannot open a Zenoh session ({cfg.describe()}): {exc}; "
            "check that the listen port is free and the endpoints are right"
        ) from exc
    return MeshSession(zs, cfg)


class MeshSession:
    """One Zenoh session (one peer): publish, subscribe, query, liveliness, connectivity.

    Thread-safe.  Callbacks run on zenoh's Python threads; keep them short.
    """

    def __init__(self, zsession: Any, cfg: MeshConfig) -> None:
        self._z = zsession
        self.config = cfg
        self._zid = str(zsession.zid())
        self._lock = threading.RLock()
        self._closed = False
        # declared publishers, most recently used last; bounded: every mission brings new keys
        self._publishers: OrderedDict[tuple[str, tuple[int, bool, str, bool]], Any] = OrderedDict()
        self._decls: set[Declaration] = set()
        _track(self)

    # -- identity and state

    @property
    def zid(self) -> str:
        """This session's Zenoh id (hex)."""
        return self._zid

    @property
    def closed(self) -> bool:
        return self._closed

    def __repr__(self) -> str:
        return f"MeshSession(zid={self._zid}{', closed' if self._closed else ''})"

    def __enter__(self) -> MeshSession:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _live(self) -> Any:
        if self._closed:
            raise MeshError(f"session {self._zid} is closed")
        return self._z

    def _keep(self, what: str, key: str, obj: Any) -> Declaration:
        decl = Declaration(what, key, obj, self._forget)
        with self._lock:
            self._decls.add(decl)
        return decl

    def _forget(self, decl: Declaration) -> None:
        with self._lock:
            self._decls.discard(decl)

    def _fail(self, what: str, exc: Exception) -> MeshError:
        if self._closed:
            return MeshError(f"session {self._zid} is closed ({what})")
        return MeshError(f"{what} failed: {exc}")

    # -- pub/sub

    def publish(self, key: str, payload: bytes, qos: QosLike | None = None) -> None:
        """Put ``payload`` on ``key`` through a publisher declared once per (key, QoS)."""
        q = _qos_tuple(qos)
        z = _zenoh()
        with self._lock:
            zs = self._live()
            pub = self._publishers.get((key, q))
            if pub is not None:
                self._publishers.move_to_end((key, q))
            else:
                opts = _put_options(q)
                opts["reliability"] = z.Reliability.RELIABLE if q[3] else z.Reliability.BEST_EFFORT
                try:
                    pub = zs.declare_publisher(key, **opts)
                except z.ZError as exc:
                    raise self._fail(f"declaring a publisher on {key!r}", exc) from exc
                self._publishers[(key, q)] = pub
                while len(self._publishers) > MAX_PUBLISHERS:
                    _, old = self._publishers.popitem(last=False)
                    try:
                        old.undeclare()
                    except Exception as exc:  # noqa: BLE001 - a closing session
                        log.debug("undeclaring an old publisher: %s", exc)
        try:
            pub.put(payload)
        except z.ZError as exc:
            raise self._fail(f"publishing on {key!r}", exc) from exc

    def subscribe(self, keyexpr: str, callback: Callable[[str, bytes], Any]) -> Declaration:
        """Call ``callback(key, payload)`` for every sample put on ``keyexpr`` (deletes ignored)."""
        z = _zenoh()
        cb = _guarded(f"subscriber {keyexpr}", callback)
        put_kind = z.SampleKind.PUT

        def on_sample(sample: Any) -> None:
            if sample.kind == put_kind:
                cb(str(sample.key_expr), _payload_bytes(sample.payload))

        try:
            sub = self._live().declare_subscriber(keyexpr, on_sample)
        except z.ZError as exc:
            raise self._fail(f"subscribing to {keyexpr!r}", exc) from exc
        return self._keep("subscriber", keyexpr, sub)

    # -- query/reply

    def queryable(
        self,
        keyexpr: str,
        handler: Callable[[str, bytes | None], Iterable[tuple[str, bytes]] | None],
        *,
        complete: bool = False,
    ) -> Declaration:
        """Answer gets on ``keyexpr``: ``handler(query_key, payload_or_None)`` returns ``[(reply_key, bytes)]``.

        Every query is dropped (finalised) as soon as the handler returns, so
        the asker is not kept waiting for its timeout.  A handler that raises
        sends an error reply; a reply key that does not match the query is
        logged and skipped.
        """
        z = _zenoh()

        def on_query(query: Any) -> None:
            try:
                key = str(query.key_expr)
                payload = None if query.payload is None else query.payload.to_bytes()
                try:
                    replies = handler(key, payload)
                except Exception as exc:
                    log.exception("queryable %s handler raised on %s", keyexpr, key)
                    query.reply_err(f"{type(exc).__name__}: {exc}".encode())
                    return
                for reply_key, data in replies or ():
                    try:
                        query.reply(reply_key, data)
                    except z.ZError as exc:
                        log.error(
                            "queryable %s: cannot reply on %r to a query on %r: %s "
                            "(a reply key must match the query's key expression)",
                            keyexpr, reply_key, key, exc,
                        )
            except Exception:
                log.exception("queryable %s failed on a query", keyexpr)
            finally:
                try:
                    query.drop()
                except Exception as exc:
                    log.debug("dropping a query on %s: %s", keyexpr, exc)

        try:
            qbl = self._live().declare_queryable(keyexpr, on_query, complete=complete)
        except z.ZError as exc:
            raise self._fail(f"declaring a queryable on {keyexpr!r}", exc) from exc
        return self._keep("queryable", keyexpr, qbl)

    def get(
        self,
        selector: str,
        payload: bytes | None = None,
        *,
        timeout: float = 5.0,
        expected: Collection[str] | int | None = None,
        qos: QosLike | None = None,
    ) -> list[tuple[str, bytes]]:
        """Ask every queryable matching ``selector``; return every reply as ``(key, bytes)``.

        Returns when the query is finalised (every reached queryable answered),
        when ``timeout`` seconds passed (with what arrived so far), or EARLY as
        soon as ``expected`` is met: a count of replies, or a collection of
        reply keys that must all have arrived.  Consolidation NONE, target ALL.
        Error replies are not returned (they are logged at debug level).
        """
        if not timeout > 0:
            raise ValueError(f"get timeout must be > 0 seconds, got {timeout}")
        z = _zenoh()
        box = _Replies(expected)
        if box.satisfied():
            return []
        token = z.CancellationToken() if hasattr(z, "CancellationToken") else None
        opts: dict[str, Any] = {
            "target": z.QueryTarget.ALL,
            "consolidation": z.ConsolidationMode.NONE,
            "timeout": timeout,
        }
        if payload is not None:
            opts["payload"] = payload
        if qos is not None:
            opts.update(_put_options(_qos_tuple(qos)))
        if token is not None:
            opts["cancellation_token"] = token
        try:
            self._live().get(
                selector, z.handlers.Callback(box.on_reply, box.on_done, indirect=False), **opts
            )
        except z.ZError as exc:
            raise self._fail(f"get {selector!r}", exc) from exc
        # zenoh enforces `timeout` itself and then calls on_done; the margin covers scheduling.
        box.wait(timeout + 1.0)
        if not box.finished and token is not None:
            try:
                token.cancel()
            except Exception as exc:
                log.debug("cancelling get %s: %s", selector, exc)
        return box.snapshot()

    # -- liveliness

    def declare_token(self, key: str) -> Declaration:
        """A liveliness token on ``key``: present while this session lives (or until closed)."""
        z = _zenoh()
        try:
            tok = self._live().liveliness().declare_token(key)
        except z.ZError as exc:
            raise self._fail(f"declaring a liveliness token on {key!r}", exc) from exc
        return self._keep("token", key, tok)

    def watch_liveliness(
        self,
        keyexpr: str,
        on_join: Callable[[str], Any],
        on_leave: Callable[[str], Any],
        history: bool = True,
    ) -> Declaration:
        """``on_join(key)`` when a token matching ``keyexpr`` appears (present ones too if ``history``), ``on_leave(key)`` when it goes."""
        z = _zenoh()
        join = _guarded(f"liveliness join {keyexpr}", on_join)
        leave = _guarded(f"liveliness leave {keyexpr}", on_leave)
        put_kind = z.SampleKind.PUT

        def on_sample(sample: Any) -> None:
            (join if sample.kind == put_kind else leave)(str(sample.key_expr))

        try:
            sub = self._live().liveliness().declare_subscriber(keyexpr, on_sample, history=history)
        except z.ZError as exc:
            raise self._fail(f"watching liveliness on {keyexpr!r}", exc) from exc
        return self._keep("liveliness subscriber", keyexpr, sub)

    def alive(self, keyexpr: str, timeout: float = 5.0) -> set[str]:
        """The keys of the liveliness tokens matching ``keyexpr`` now (a liveliness get)."""
        if not timeout > 0:
            raise ValueError(f"alive timeout must be > 0 seconds, got {timeout}")
        z = _zenoh()
        box = _Replies(None)
        try:
            self._live().liveliness().get(
                keyexpr, z.handlers.Callback(box.on_reply, box.on_done, indirect=False), timeout=timeout
            )
        except z.ZError as exc:
            raise self._fail(f"liveliness get {keyexpr!r}", exc) from exc
        if not box.wait(timeout + 1.0):
            raise MeshTimeoutError(f"liveliness get {keyexpr!r} did not finish within {timeout} s")
        return {k for k, _ in box.snapshot()}

    def wait_alive(self, keyexpr: str, keys: Collection[str], timeout: float = 10.0) -> None:
        """Block until every key of ``keys`` has a live token matching ``keyexpr``.

        Event-based (a liveliness subscriber with history).  Raises
        MeshTimeoutError naming the missing keys.
        """
        want = set(keys)
        seen: set[str] = set()
        cond = threading.Condition()

        def join(k: str) -> None:
            with cond:
                seen.add(k)
                cond.notify_all()

        def leave(k: str) -> None:
            with cond:
                seen.discard(k)

        with self.watch_liveliness(keyexpr, join, leave, history=True), cond:
            if not cond.wait_for(lambda: want <= seen, timeout):
                missing = sorted(want - seen)
                raise MeshTimeoutError(
                    f"{self._zid}: liveliness tokens not seen within {timeout} s: {', '.join(missing)}"
                )

    # -- connectivity

    def peers(self) -> frozenset[str]:
        """Zenoh ids of the peers and routers this session has a transport to right now."""
        z = _zenoh()
        try:
            info = self._live().info
            return frozenset(str(x) for x in (*info.peers_zid(), *info.routers_zid()))
        except z.ZError as exc:
            raise self._fail("reading session info", exc) from exc

    def link_addresses(self) -> list[str]:
        """The remote end of every link this session has now, e.g. ``tcp/127.0.0.1:40312``
        (``SessionInfo.links()``: a link's ``dst`` is the other side)."""
        z = _zenoh()
        try:
            return [str(link.dst) for link in self._live().info.links()]
        except z.ZError as exc:
            raise self._fail("reading session links", exc) from exc

    def watch_transports(
        self, on_change: Callable[[TransportChange], Any], history: bool = True
    ) -> Declaration:
        """``on_change(TransportChange)`` whenever a transport opens or closes.

        ``change.connected`` is the set left after the change; ``change.isolated``
        (empty set) means this session is cut off from every other node.  With
        ``history`` the transports already open are reported first.
        """
        z = _zenoh()
        cb = _guarded("transport events", on_change)
        lock = threading.Lock()
        current: set[str] = set()
        put_kind = z.SampleKind.PUT

        def on_event(ev: Any) -> None:
            tr = ev.transport
            zid = str(tr.zid)
            up = ev.kind == put_kind
            with lock:
                (current.add if up else current.discard)(zid)
                change = TransportChange(zid, str(tr.whatami), up, frozenset(current))
            cb(change)

        try:
            lst = self._live().info.declare_transport_events_listener(on_event, history=history)
        except z.ZError as exc:
            raise self._fail("watching transports", exc) from exc
        return self._keep("transport listener", "", lst)

    # -- closing

    def close(self) -> None:
        """Close the session and everything declared on it.  Idempotent, callable from any thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._publishers.clear()
            self._decls.clear()  # zenoh undeclares them with the session
        _untrack(self)
        z = _zenoh()
        try:
            self._z.close()
        except z.ZError as exc:
            raise MeshError(f"closing session {self._zid} failed: {exc}") from exc

