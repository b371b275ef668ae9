"""How a process finds its swarm: the one path from connection options to a :class:`MeshConfig`.

Every mesh command and :class:`ubswarm_mesh.Swarm` resolve their options here.
Precedence (as python-can's ``load_config``): an argument, then the
environment (``UBSWARM_SWARM``, ``UBSWARM_CONNECT``, ``UBSWARM_LISTEN``,
``UBSWARM_ZENOH_CONFIG``; :meth:`MeshConfig.resolve`), then the Zenoh json5
file, then the embedded default: peers on loopback, multicast scouting off,
every process connecting to the rendezvous ports ``tcp/127.0.0.1:7447..7462``
where ``ubswarm peer`` processes listen (the first free one each), so two
terminals on one machine find each other with no router and no flags.

The lease: ``--lease`` if given, else the json5 file's, else
:data:`LOOPBACK_LEASE_S` (1 s) when every endpoint is on loopback (the
embedded default: nothing on loopback is silent for a second unless it froze),
else Zenoh's 10 s.  The proxies' take-over waits are this lease plus the fence,
so the two-terminal tour's kill -9 is taken over in about 2 s, not 11 s.
The deploy/ files announce a LAN-sized lease (5 s) of their own.
"""

from __future__ import annotations

import ipaddress
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from typing import Any

from ..keys import check_name
from .session import MeshConfig

__all__ = ["BASE_PORT", "RENDEZVOUS", "TOOL_LISTEN", "ENV_SWARM", "LOOPBACK_LEASE_S", "swarm_name", "resolve_connection",
           "file_lease_s", "is_loopback_endpoint", "plain_exposure"]

BASE_PORT = 7447
RENDEZVOUS = 16  # ports scanned from BASE_PORT
TOOL_LISTEN = ("tcp/127.0.0.1:0",)  # tools dial out; they listen on loopback only
ENV_SWARM = "UBSWARM_SWARM"
LOOPBACK_LEASE_S = 1.0  # the lease announced when every endpoint is on loopback and no file or --lease says otherwise


def swarm_name(swarm: str | None = None, environ: Mapping[str, str] | None = None) -> str:
    """The swarm name: ``swarm``, else ``UBSWARM_SWARM``, else ``default`` (checked: ``[A-Za-z0-9_-]+``)."""
    env = os.environ if environ is None else environ
    return check_name(swarm or env.get(ENV_SWARM) or "default", "swarm name")


def resolve_connection(
    *,
    connect: Iterable[str] | None = None,
    listen: Iterable[str] | None = None,
    config_file: str | os.PathLike[str] | None = None,
    lease_s: float | None = None,
    listen_default: Sequence[str] = TOOL_LISTEN,
    environ: Mapping[str, str] | None = None,
) -> MeshConfig:
    """The :class:`MeshConfig` for these options (see the module docstring for precedence).

    Without ``listen`` (or a json5 file) a tool listens on ``listen_default``,
    a random loopback port: never on every interface.  Without ``connect`` (or
    a json5 file) it dials the rendezvous ports.  With a json5 file and no
    ``lease_s``, the lease is the one the file announces (or Zenoh's default),
    because the proxies' take-over waits count on it.
    """
    if lease_s is not None and not (isinstance(lease_s, int | float) and not isinstance(lease_s, bool) and lease_s > 0):
        raise ValueError(f"--lease must be > 0 seconds, got {lease_s}")
    cfg = MeshConfig.resolve(connect=connect, listen=listen, config_file=config_file, lease_s=lease_s, environ=environ)
    if not cfg.connect and cfg.config_file is None:
        cfg = replace(cfg, connect=tuple(f"tcp/127.0.0.1:{BASE_PORT + i}" for i in range(RENDEZVOUS)))
    if not cfg.listen and cfg.config_file is None:
        cfg = replace(cfg, listen=tuple(listen_default))
    if cfg.lease_s is None and cfg.config_file:
        cfg = replace(cfg, lease_s=file_lease_s(cfg))
    if cfg.lease_s is None and _on_loopback_only(cfg):
        cfg = replace(cfg, lease_s=LOOPBACK_LEASE_S)
    return cfg


def _on_loopback_only(cfg: MeshConfig) -> bool:
    """Every listen and connect endpoint is on a loopback address (and there is at least one)."""
    eps = (*cfg.listen, *cfg.connect)
    return bool(eps) and all(is_loopback_endpoint(e) for e in eps)


def file_lease_s(cfg: MeshConfig) -> float:
    """The Zenoh lease, in seconds, that ``cfg`` (its json5 file, then Zenoh's default) makes a session announce."""
    raw = cfg.to_zenoh_config().get_json("transport/link/tx/lease")
    try:
        ms = float(json.loads(raw))
    except (TypeError, ValueError):
        raise ValueError(f"{cfg.config_file}: transport/link/tx/lease must be a number of milliseconds, got {raw}") from None
    return ms / 1000.0


# ------------------------------------------------------------------ plain text beyond loopback


def is_loopback_endpoint(endpoint: str) -> bool:
    """True when ``endpoint`` stays on this machine: a unix socket, or a host in 127.0.0.0/8, ``::1`` or
    ``localhost``.  A wildcard (``0.0.0.0``, ``[::]``) listens on every interface: not loopback."""
    proto, _, rest = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    addr = rest.split("?", 1)[0].split("#", 1)[0]
    host = addr[1:addr.find("]")] if addr.startswith("[") else addr.rsplit(":", 1)[0]
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False  # a host name: it may resolve anywhere


def _endpoints(raw: Any) -> list[str]:
    """A Zenoh endpoint list, flat (a file may give one list per mode: {"peer": [...], "router": [...]})."""
    if isinstance(raw, dict):
        return [str(e) for eps in raw.values() for e in (eps or ())]
    return [str(e) for e in raw or ()]


def plain_exposure(cfg: MeshConfig) -> str | None:
    """What would carry the swarm off this machine in clear text under ``cfg`` (None: nothing, it stays on loopback).

    Read from the Zenoh config the session would open with (its file included): every listen and connect
    endpoint must be loopback, and multicast scouting off.  Not asked of a ``--secure`` config.
    """
    z = cfg.to_zenoh_config()

    def get(key: str) -> Any:
        try:
            return json.loads(z.get_json(key))
        except (TypeError, ValueError):
            return None

    for what, key in (("listening on", "listen/endpoints"), ("connecting to", "connect/endpoints")):
        if key.startswith("listen") and not cfg.listen and not cfg.config_file:
            continue  # none given: the caller listens on a loopback port it picks (``ubswarm peer``'s rendezvous)
        for ep in _endpoints(get(key)):
            if not is_loopback_endpoint(ep):
                return f"{what} {ep}"
    if get("scouting/multicast/enabled") is True:
        return "multicast scouting (the Zenoh config enables it)"
    return None
