"""Who the dashboard obeys: its operator's token, its own origin, the hosts it serves.

The rules (pure; the server applies them to every request before any route):

* **Host.**  The ``Host`` header names a host the dashboard serves:
  ``localhost``, ``127.0.0.1``, ``::1``, the ``--host`` it binds (unless a
  wildcard) and each ``--allow-host``.  Anything else is a DNS-rebinding page
  (403), even with a valid token.
* **Token.**  Every request but the shipped static files carries the
  operator's token: the ``HttpOnly``, ``SameSite=Strict`` cookie that opening
  ``/?token=T`` sets, or ``Authorization: Bearer T``.  Compared in constant
  time.  No token: 401.
* **Commands.**  A request to a command path (every ``POST`` route) is a
  ``POST`` with ``Content-Type: application/json`` (a browser cannot send that
  cross-site without a CORS preflight, which this server never answers), and
  its ``Origin`` (else ``Referer``) is the dashboard's own.  A script that
  authenticates with the ``Authorization`` header (which no other page can
  make a browser send) may omit both; a mismatched one is refused all the
  same.  Else 403.

Each refusal is one line: :class:`Refusal` ``(status, reason)``.
"""

from __future__ import annotations

import hmac
import ipaddress
import re
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from urllib.parse import urlsplit

__all__ = ["Access", "Refusal", "ENV_TOKEN", "new_token", "cookie_name", "SECURITY_HEADERS", "COMMAND_PATH"]

ENV_TOKEN = "UBSWARM_DASHBOARD_TOKEN"
LOCAL_HOSTS = ("localhost", "127.0.0.1", "::1")
WILDCARDS = ("0.0.0.0", "::", "")
#: every path that changes something (the POST routes of the server)
COMMAND_PATH = re.compile(r"^/api/(missions(/[^/]+/stop)?|stop-all|robots/[^/]+/(fault|remove|add|firmware(/prepare)?))/?$")
STATIC_PATH = re.compile(r"^/static/")

#: sent with every response: no framing (clickjacking), scripts and data from this origin only
SECURITY_HEADERS: tuple[tuple[str, str], ...] = (
    ("content-security-policy",
     "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
     "object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"),
    ("x-frame-options", "DENY"),
    ("x-content-type-options", "nosniff"),
    ("referrer-policy", "same-origin"),
    ("cache-control", "no-store"),
)


def new_token() -> str:
    """A fresh random token (192 bits, URL-safe)."""
    return secrets.token_urlsafe(24)


def cookie_name(port: int | None) -> str:
    """The cookie's name: one per port, since a browser shares a host's cookies across its ports."""
    return f"ubswarm-dashboard-{port or 0}"


@dataclass(frozen=True, slots=True)
class Refusal:
    status: int  # 401: who are you; 403: not like this
    reason: str


def _host_only(host_header: str) -> str:
    """``name:port``, ``[v6]:port`` or a bare name -> the lower-cased host."""
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    if h.count(":") == 1:
        return h.split(":", 1)[0]
    return h


def _canonical(host: str) -> str:
    try:
        return str(ipaddress.ip_address(host.strip("[]")))
    except ValueError:
        return host.strip("[]").lower().rstrip(".")


class Access:
    """The rules for one dashboard: its token and the host names it serves."""

    def __init__(self, token: str, *, bind_host: str = "127.0.0.1", allow_hosts: Iterable[str] = ()) -> None:
        if not isinstance(token, str) or len(token) < 8:
            raise ValueError("the dashboard token must be at least 8 characters (or leave it out to draw one)")
        self.token = token
        hosts = {_canonical(h) for h in LOCAL_HOSTS}
        if bind_host not in WILDCARDS:
            hosts.add(_canonical(bind_host))
        hosts.update(_canonical(h) for h in allow_hosts if h)
        self.hosts = frozenset(hosts)

    def token_ok(self, given: str | None) -> bool:
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())  # type: ignore[union-attr]

    def check(self, method: str, path: str, headers: Mapping[str, str], cookies: Mapping[str, str],
              scheme: str, port: int | None) -> Refusal | None:
        """None when the request may go on, else why not.  ``headers``: lower-cased names."""
        host_header = headers.get("host", "")
        host = _canonical(_host_only(host_header))
        if host not in self.hosts:
            return Refusal(403, f"Host {host_header or '(none)'} is not one this dashboard serves; "
                                "start it with --allow-host NAME to serve that name")
        if STATIC_PATH.match(path):
            return None
        bearer = None
        auth = headers.get("authorization", "")
        scheme_word, _, value = auth.partition(" ")
        if scheme_word.lower() in ("bearer", "token"):
            bearer = value.strip()
        by_header = self.token_ok(bearer)
        if not by_header and not self.token_ok(cookies.get(cookie_name(port))):
            why = "a wrong token" if bearer else "no token"
            return Refusal(401, f"{why}: open the URL with ?token= the dashboard printed, or send "
                                "'Authorization: Bearer TOKEN'")
        if COMMAND_PATH.match(path):
            if method != "POST":
                return Refusal(403, f"{path} is a command: POST it with Content-Type: application/json")
            ctype = headers.get("content-type", "").split(";", 1)[0].strip().lower()
            if ctype != "application/json":
                return Refusal(403, f"commands need Content-Type: application/json, not {ctype or '(none)'}")
            own = f"{scheme}://{host_header.strip().lower()}"
            origin = headers.get("origin")
            if origin is None and headers.get("referer"):
                parts = urlsplit(headers["referer"])
                origin = f"{parts.scheme}://{parts.netloc}"
            if origin is None or origin == "null":
                if not by_header:
                    return Refusal(403, "a command from a page must carry its Origin (or Referer); "
                                        "scripts send 'Authorization: Bearer TOKEN' instead")
            elif origin.lower() != own:
                return Refusal(403, f"Origin {origin} is not this dashboard's ({own}); commands come from its own page")
        return None
