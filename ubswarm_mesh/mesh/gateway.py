"""A gateway: several robot proxies in one process, sharing one Zenoh session.

One session means one listener and one set of links for the whole process,
whatever the number of robots; each proxy still declares its own liveliness
token, subscriptions, queryables and keys; their statuses leave together
(:mod:`.train`).  :func:`open_on_free_port` binds a
default port instead of probing it first: probing leaves a window in which
another process takes the port (five ``ubswarm peer`` started at once).
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from ..clock import Clock
from ..errors import MeshError
from ..hal import make_hal
from ..kb.model import Fleet
from .proxy import ProxyOptions, RobotProxy
from .session import MeshConfig, MeshSession, open_session
from .train import StatusTrain

__all__ = ["Gateway", "open_on_free_port"]

log = logging.getLogger(__name__)


def _in_use(exc: MeshError) -> bool:
    text = str(exc).lower()
    return "address already in use" in text or "addrinuse" in text or "os error 98" in text


def open_on_free_port(cfg: MeshConfig, host: str, base: int, count: int) -> tuple[MeshSession, int]:
    """Open a session listening on the first of ``host:base .. base+count-1`` that binds.

    Each port is tried by binding it for real (Zenoh's listener), so two
    processes racing for one port cannot both believe they have it; a taken
    port moves on to the next.  Raises MeshError when every port is taken.
    """
    last: MeshError | None = None
    for port in range(base, base + count):
        try:
            return open_session(replace(cfg, listen=(f"tcp/{host}:{port}",))), port
        except MeshError as exc:
            if not _in_use(exc):
                raise
            last = exc
            log.debug("port %d is taken, trying the next", port)
    raise MeshError(
        f"every port of tcp/{host}:{base}..{base + count - 1} is taken ({last}); "
        "stop some peers or give --listen tcp/<host>:<port>"
    )


class Gateway:
    """Start and stop the proxies of some robots of a fleet, on one shared session."""

    def __init__(
        self,
        fleet: Fleet,
        robots: Sequence[str],
        session: Any,
        clock: Clock,
        options: ProxyOptions,
        *,
        eventlog_dir: str | None = None,
        hal_factory: Callable[[Any], Any] | None = None,
        owns_session: bool = True,
    ) -> None:
        unknown = [r for r in robots if r not in fleet.ids]
        if unknown:
            raise ValueError(f"robot(s) {', '.join(unknown)} not in fleet {fleet.name}; known: {', '.join(fleet.ids)}")
        self.fleet = fleet
        self.robot_ids = tuple(robots) or fleet.ids
        self.session = session
        # a stable per-robot seed (str hash() changes with every process)
        self._hal_factory = hal_factory or (lambda r: make_hal(r, clock, seed=zlib.crc32(r.id.encode())))
        self.clock = clock
        self.options = options
        self.eventlog_dir = eventlog_dir
        self.proxies: list[RobotProxy] = []
        self._owns = owns_session
        self.train: StatusTrain | None = None

    def start(self, on_started: Callable[[RobotProxy], None] | None = None) -> None:
        # several robots' statuses on one session leave together (:mod:`.train`); its thread starts here
        if len(self.robot_ids) > 1 and not self.options.driven:
            self.train = StatusTrain(self.session)
        try:
            for rid in self.robot_ids:
                robot = self.fleet.robot(rid)
                opts = replace(self.options, local=self.robot_ids)
                if self.eventlog_dir:
                    Path(self.eventlog_dir).mkdir(parents=True, exist_ok=True)
                    opts = replace(opts, eventlog=str(Path(self.eventlog_dir) / f"{rid}.jsonl"))
                proxy = RobotProxy(robot, self.session, self._hal_factory(robot), self.clock, opts, fleet=self.fleet,
                                   train=self.train)
                proxy.start()
                self.proxies.append(proxy)
                if on_started:
                    on_started(proxy)
        except MeshError:
            self.stop()
            raise

    def stop(self) -> None:
        for p in self.proxies:
            p.stop()
        self.proxies.clear()
        if self.train is not None:
            self.train.close()
        if self._owns:
            try:
                self.session.close()
            except MeshError as exc:
                log.debug("closing the gateway's session: %s", exc)
