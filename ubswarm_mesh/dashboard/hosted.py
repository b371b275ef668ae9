"""The dashboard on a simulation this process drives (``ubswarm demo --dashboard``).

:class:`SimDashboard` joins the run's loopback mesh as one more peer that the
lockstep barrier does not count (an outside tool: what it sends reaches the
robots at their next tick), starts missions on the run's own clock, and runs a
kill from the page on the driver's thread (a simulated robot is killed by its
driver, never from an HTTP thread in the middle of a tick).  Its
:meth:`~SimDashboard.until` goes into ``SimRun.run(until=...)``: it applies
those kills and paces the run to ``pace`` times real time, so a person can
watch it.  The run is duck-typed: ``sessions`` (their ``config.listen``),
``proxies``, ``clock``, ``keys``, ``now``, ``complete``, ``alive(rid)``, ``kill(rid)``.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..clock import Pacer
from ..errors import MeshError
from ..mesh.session import MeshConfig, open_session

__all__ = ["SimDashboard"]

log = logging.getLogger(__name__)


class SimDashboard:
    """A dashboard server on a running simulation: :meth:`attach`, then ``until`` each tick, :meth:`close`."""

    def __init__(self, *, host: str = "127.0.0.1", port: int = 0, pace: float = 10.0,
                 mission_dirs: Sequence[str | Path] = (), compare_dirs: Sequence[str | Path] = ()) -> None:
        if not pace >= 0:
            raise ValueError(f"pace must be >= 0 (0: as fast as it can), got {pace!r}")
        self.host, self.port, self.pace = host, port, float(pace)
        self.mission_dirs, self.compare_dirs = tuple(mission_dirs), tuple(compare_dirs)
        self.session: Any = None
        self.server: Any = None
        self.dash: Any = None
        self._kills: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._pacer = Pacer(self.pace)

    @property
    def url(self) -> str:
        """The operator's URL, with the token that logs the browser in."""
        return self.server.login_url(self.dash.token)

    def attach(self, run: Any) -> SimDashboard:
        """Join ``run``'s mesh and serve; raises MeshError when the port cannot be had."""
        from .server import Dashboard, ServerThread

        endpoints = tuple(dict.fromkeys(ep for s in run.sessions.values() for ep in s.config.listen))
        if not endpoints:
            raise MeshError("the simulation's peers listen on no endpoint; cannot join its mesh")
        self.session = open_session(MeshConfig(mode="peer", connect=endpoints, multicast_scouting=False,
                                               scouting_delay_s=0.0))
        try:
            self.dash = Dashboard(self.session, run.keys.swarm, mission_dirs=self.mission_dirs,
                                  compare_dirs=self.compare_dirs, clock=run.clock, kill=self._kills.put)
            self.server = ServerThread(self.dash.app, self.host, self.port).start()
        except Exception:
            self.session.close()
            self.session = None
            raise
        return self

    def until(self, run: Any) -> bool:
        """Called by the driver every tick: kills asked from the page, pacing; True once the mission is done."""
        while True:
            try:
                rid = self._kills.get_nowait()
            except queue.Empty:
                break
            if rid in run.proxies and run.alive(rid):
                log.warning("t=%.1f s: %s killed from the dashboard", run.now, rid)
                run.kill(rid)
        self._pacer.wait(run.now)
        return bool(run.complete)

    def linger(self, seconds: float | None) -> None:
        """Keep serving after the run: ``seconds``, or until Ctrl-C when None."""
        if self.server is None:
            return
        if seconds is None:
            self.server.wait()
        elif seconds > 0:
            deadline = time.monotonic() + seconds
            while time.monotonic() < deadline and self.server.server.started:
                time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None
        if self.session is not None:
            try:
                self.session.close()
            except MeshError as exc:
                log.debug("closing the dashboard's session: %s", exc)
            self.session = None

    def __enter__(self) -> SimDashboard:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
