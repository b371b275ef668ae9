"""The runtime interpreter: services, routing, quality of service, errors.

Each proxy registers the services it offers (a name, the message type it
consumes, a handler).  ``dispatch`` routes a decoded envelope to the service
for its body type, times the handler, and turns a handler's failure into an
error report (the proxy publishes it on its event key) instead of a crash.
Request-reply services (bids) record their response times too; the proxy
exposes the running means in its status.  Realtime messages past their
deadline never get here: the codec refuses them and the drop counter
counts them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..errors import UbswarmError
from ..wire.messages import Envelope

__all__ = ["Interpreter", "Service"]

log = logging.getLogger(__name__)

Handler = Callable[[Envelope, str], None]


@dataclass(slots=True)
class Service:
    name: str
    body_type: type
    handler: Handler | None
    request_reply: bool = False
    calls: int = 0
    errors: int = 0
    mean_ms: float = 0.0  # exponentially weighted mean response time

    def record(self, ms: float) -> None:
        self.calls += 1
        self.mean_ms = ms if self.calls == 1 else 0.9 * self.mean_ms + 0.1 * ms


class Interpreter:
    """Routes messages to a proxy's registered services."""

    def __init__(self, owner: str, on_error: Callable[[str], None]) -> None:
        self.owner = owner
        self._services: dict[str, Service] = {}
        self._by_type: dict[type, Service] = {}
        self._on_error = on_error
        self.unrouted = 0

    def register(self, name: str, body_type: type, handler: Handler | None, *, request_reply: bool = False) -> Service:
        if name in self._services:
            raise ValueError(f"service {name!r} is already registered on {self.owner}")
        svc = Service(name, body_type, handler, request_reply)
        self._services[name] = svc
        if handler is not None:
            self._by_type[body_type] = svc
        return svc

    @property
    def services(self) -> tuple[str, ...]:
        return tuple(sorted(self._services))

    def record(self, name: str, ms: float) -> None:
        """Record the response time of a service answered outside dispatch (a queryable)."""
        self._services[name].record(ms)

    def dispatch(self, env: Envelope, key: str) -> bool:
        svc = self._by_type.get(type(env.body))
        if svc is None or svc.handler is None:
            self.unrouted += 1
            return False
        t0 = time.perf_counter()
        try:
            svc.handler(env, key)
        except (UbswarmError, ValueError, KeyError) as exc:
            svc.errors += 1
            self._on_error(f"service {svc.name} failed on {key}: {exc}")
        finally:
            svc.record((time.perf_counter() - t0) * 1000.0)
        return True

    def response_times(self) -> tuple[tuple[str, float], ...]:
        return tuple((s.name, round(s.mean_ms, 3)) for s in sorted(self._services.values(), key=lambda s: s.name) if s.calls)

    def describe(self) -> dict[str, Any]:
        return {
            s.name: {"type": s.body_type.__name__, "request_reply": s.request_reply, "calls": s.calls, "errors": s.errors, "mean_ms": s.mean_ms}
            for s in self._services.values()
        }
