"""What ``--secure DIR`` adds to a session's Zenoh config: mutual TLS only, and the fleet's ACL.

Zenoh 1.10 keys (checked against ``DEFAULT_CONFIG.json5`` and by experiment):

* ``transport/link/tls``: ``root_ca_certificate`` (the fleet CA: both ends
  check the other's chain), ``listen_certificate``/``listen_private_key`` and
  ``connect_certificate``/``connect_private_key`` (one certificate for both:
  a peer listens and dials), ``enable_mtls`` (a listener demands a client
  certificate), ``verify_name_on_connect`` (the dialled host must be one of
  the listener's subject alternative names; on), ``close_link_on_expiration``;
* ``transport/link/protocols`` = ``["tls"]``: no other link protocol is even
  started, so nothing falls back to plain TCP;
* ``access_control``: the policy of :mod:`.acl`, matched on each remote
  node's certificate common name (``cert_common_names``).

Endpoints are rewritten ``tcp/`` -> ``tls/``: ``--connect tcp/10.0.0.2:7447``
and the rendezvous ports then mean the same thing secured.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ConfigError

__all__ = ["TlsSettings", "secure_endpoint", "zenoh_settings"]

_TCP = re.compile(r"^tcp/")


@dataclass(frozen=True, slots=True)
class TlsSettings:
    """One identity's files in a PKI directory, and the policy every node enforces."""

    ca: str
    cert: str
    key: str
    identity: str = ""
    role: str = ""  # the identity's role (security.identity.ROLES), for a clear error before the ACL drops a put
    acl: str | None = None  # json of the access_control section; None: TLS without ACL (tests only)

    def __post_init__(self) -> None:
        for what in ("ca", "cert", "key"):
            p = Path(getattr(self, what))
            if not p.is_file():
                raise ConfigError(f"missing TLS file ({what}); rerun ubswarm certs --fleet F --out {p.parent}",
                                  file=str(p))
            object.__setattr__(self, what, str(p))


def secure_endpoint(endpoint: str) -> str:
    """``tcp/host:port`` -> ``tls/host:port``; ``tls/`` kept; anything else refused (ValueError)."""
    if endpoint.startswith("tls/"):
        return endpoint
    if _TCP.match(endpoint):
        return "tls/" + endpoint[4:]
    raise ValueError(f"endpoint {endpoint!r} cannot be secured: with --secure every endpoint is tls/<host>:<port> "
                     "(tcp/ is rewritten to tls/)")


def _secure_list(eps: Any) -> Any:
    if isinstance(eps, dict):  # per-mode lists: {"router": [...], "peer": [...]}
        return {m: _secure_list(v) for m, v in eps.items()}
    return [secure_endpoint(str(e)) for e in eps or ()]


def zenoh_settings(tls: TlsSettings, listen: Any, connect: Any) -> dict[str, Any]:
    """Config key -> value to insert (json-able), given the endpoints the config has so far."""
    out: dict[str, Any] = {
        "transport/link/tls": {
            "root_ca_certificate": tls.ca,
            "listen_certificate": tls.cert,
            "listen_private_key": tls.key,
            "connect_certificate": tls.cert,
            "connect_private_key": tls.key,
            "enable_mtls": True,
            "verify_name_on_connect": True,
            "close_link_on_expiration": True,
        },
        "transport/link/protocols": ["tls"],
        "listen/endpoints": _secure_list(listen),
        "connect/endpoints": _secure_list(connect),
    }
    if tls.acl is not None:
        out["access_control"] = json.loads(tls.acl)
    return out
