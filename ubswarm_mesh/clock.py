"""The Clock seam: every timeout, lease and deadline reads the clock it is given.

``WallClock`` is for real robots.  ``ScaledClock`` runs wall time faster by a
factor (``--speed X``), shared by every proxy of a run so they agree on time.
``ManualClock`` is advanced explicitly (simulator ticks, pure-logic tests).
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "WallClock", "ScaledClock", "ManualClock", "Pacer"]


@runtime_checkable
class Clock(Protocol):
    """Seconds as a float; ``now()`` never goes backwards."""

    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` of *this clock's* time."""
        ...

    def to_wall(self, seconds: float) -> float:
        """Wall-clock seconds that ``seconds`` of this clock's time take."""
        ...


class WallClock:
    """Real time (``time.monotonic`` for intervals, epoch-based for stamps)."""

    def __init__(self) -> None:
        self._t0_mono = time.monotonic()
        self._t0_wall = time.time()

    def now(self) -> float:
        return self._t0_wall + (time.monotonic() - self._t0_mono)

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def to_wall(self, seconds: float) -> float:
        return seconds


class ScaledClock:
    """Wall time accelerated by ``speed``, anchored at ``epoch`` (wall seconds).

    Every process of a run passes the same ``epoch`` and ``speed`` so all their
    clocks read the same mission time.
    """

    def __init__(self, speed: float = 1.0, epoch: float | None = None) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.speed = float(speed)
        self.epoch = time.time() if epoch is None else float(epoch)

    def now(self) -> float:
        return (time.time() - self.epoch) * self.speed

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds / self.speed)

    def to_wall(self, seconds: float) -> float:
        return seconds / self.speed


class ManualClock:
    """A clock that moves only when told; ``sleep`` waits until it is advanced."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._cond = threading.Condition()

    def now(self) -> float:
        with self._cond:
            return self._t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError("a clock cannot go backwards")
        with self._cond:
            self._t += dt
            self._cond.notify_all()
            return self._t

    def set(self, t: float) -> None:
        with self._cond:
            if t < self._t:
                raise ValueError("a clock cannot go backwards")
            self._t = t
            self._cond.notify_all()

    def sleep(self, seconds: float) -> None:
        with self._cond:
            target = self._t + seconds
            while self._t < target:
                self._cond.wait()

    def to_wall(self, seconds: float) -> float:
        return 0.0


class Pacer:
    """Holds a simulated run to ``pace`` times real time (0: as fast as it goes): :meth:`wait` with
    the run's time sleeps until the wall clock has caught up, counted from the first call."""

    def __init__(self, pace: float) -> None:
        self.pace = float(pace)
        self._wall0: float | None = None
        self._sim0 = 0.0

    def wait(self, sim_now: float) -> None:
        if self.pace <= 0:
            return
        now = time.monotonic()
        if self._wall0 is None:
            self._wall0, self._sim0 = now, sim_now
        ahead = self._wall0 + (sim_now - self._sim0) / self.pace - now
        if ahead > 0:
            time.sleep(ahead)
