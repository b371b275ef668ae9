"""The hardware abstraction layer: seven operations over any board (as in the UBSwarm paper, Robotics 2016, 5, 22).

``Open``, ``Close``, ``Read``, ``Write``, ``Get attributes``, ``Set attributes``
and ``Lock``.  Each reports failure by raising a :class:`~ubswarm_mesh.errors.HalError`
(``DeviceFailed`` for a known device that has failed or is covered).

Template method, as python-can's ``BusABC``: :class:`Hal` owns state checks,
locking and error translation; a backend implements only the ``_``-prefixed
hooks.  Backends: ``kinematic`` (a simple body, :mod:`.kinematic`), the
pymunk virtual robot (``ubswarm_sim``), and the serial bridge (real boards).

News.  A backend whose hardware speaks on its own (a serial board reports its
scans and failing devices, and can be unplugged) tells :meth:`Hal.subscribe`
listeners, on its own threads: ``("scan", inventory)`` after a scan nobody
asked for (a button press, a device back, a periodic poll, a board lost or
back), ``("device_error", name)``, ``("board_lost", reason)`` and
``("board_back", description)``.  Backends with nothing to say (the default)
never call them.

Device names are those of the fleet file.  Two virtual device names exist on
every robot: ``wheels`` (write ``(v_mps, omega_radps)``) and ``battery``
(read: remaining mAh).  What a read returns per class:

=============  ==========================================================
encoder        ``(left_ticks, right_ticks)`` cumulative
ultrasonic     range in metres (0.0 is a known bad reading of some models)
sonar/infrared range in metres
camera         an ``numpy.ndarray`` frame (H x W x 3, uint8)
arm/gripper    current position / ``True`` when closed on something
battery        remaining mAh
=============  ==========================================================
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from ..errors import HalError
from ..kb.model import DeviceClass

__all__ = ["Hal", "DeviceInfo", "HalListener", "Subscription", "WHEELS", "BATTERY", "NEWS"]

WHEELS = "wheels"
BATTERY = "battery"
#: what a :meth:`Hal.subscribe` listener may hear
NEWS = frozenset({"scan", "device_error", "board_lost", "board_back"})

HalListener = Callable[[str, Any], None]


class Subscription:
    """A listener's registration; ``close()`` ends it (closing twice is harmless)."""

    __slots__ = ("_cancel",)

    def __init__(self, cancel: Callable[[], None] | None = None) -> None:
        self._cancel = cancel

    def close(self) -> None:
        cancel, self._cancel = self._cancel, None
        if cancel is not None:
            cancel()


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """One entry of a hardware scan (the polling routine's report)."""

    name: str
    kind: DeviceClass
    model: str
    pin: int  # -1 if not on a pin
    ok: bool = True
    state: str = "ok"  # ok | failed | covered | absent


class Hal(ABC):
    """A board or virtual robot behind the seven HAL operations."""

    #: backend name, as used in ``open_hal``
    backend: str = "abstract"

    def __init__(self) -> None:
        self._opened = False
        self._lock = threading.RLock()

    # --- the seven operations -------------------------------------------
    def open(self) -> None:
        with self._lock:
            if self._opened:
                return
            self._wrap("open", None, self._open)
            self._opened = True

    def close(self) -> None:
        with self._lock:
            if not self._opened:
                return
            try:
                self._wrap("close", None, self._close)
            finally:
                self._opened = False

    def read(self, device: str) -> Any:
        with self._lock:
            self._check_open("read", device)
            return self._wrap("read", device, self._read, device)

    def write(self, device: str, value: Any) -> None:
        with self._lock:
            self._check_open("write", device)
            self._wrap("write", device, self._write, device, value)

    def get_attributes(self, device: str) -> Mapping[str, Any]:
        with self._lock:
            self._check_open("get", device)
            return dict(self._wrap("get", device, self._get_attributes, device))

    def set_attributes(self, device: str, **attrs: Any) -> None:
        with self._lock:
            self._check_open("set", device)
            self._wrap("set", device, self._set_attributes, device, attrs)

    @contextmanager
    def lock(self) -> Iterator[Hal]:
        """Exclusive use of the board for a sequence of operations."""
        with self._lock:
            yield self

    # --- extra, built on the above ---------------------------------------
    def scan(self) -> tuple[DeviceInfo, ...]:
        """Run the polling routine: what is attached, on which pin, in what state."""
        with self._lock:
            self._check_open("read", None)
            return tuple(self._wrap("read", None, self._scan))

    def subscribe(self, listener: HalListener) -> Subscription:
        """Hear what the hardware reports without being asked (see the module's *News*).

        ``listener(what, detail)`` runs on the backend's own threads, possibly while
        another thread uses the HAL: it should only hand the news on (enqueue it).
        The default backend has no news and never calls it.
        """
        return Subscription()

    @property
    def is_open(self) -> bool:
        return self._opened

    def __enter__(self) -> Hal:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- backend hooks ------------------------------------------------------
    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    @abstractmethod
    def _read(self, device: str) -> Any: ...

    @abstractmethod
    def _write(self, device: str, value: Any) -> None: ...

    @abstractmethod
    def _get_attributes(self, device: str) -> Mapping[str, Any]: ...

    @abstractmethod
    def _set_attributes(self, device: str, attrs: Mapping[str, Any]) -> None: ...

    @abstractmethod
    def _scan(self) -> tuple[DeviceInfo, ...]: ...

    # --- helpers ------------------------------------------------------------
    def _check_open(self, op: str, device: str | None) -> None:
        if not self._opened:
            raise HalError(f"{op} on a closed {self.backend} HAL; call open() first", op=op, device=device)

    def _wrap(self, op: str, device: str | None, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except HalError:
            raise
        except (OSError, ValueError, KeyError) as exc:
            # translate foreign errors once, here
            raise HalError(f"{self.backend}: {op} {device or ''} failed: {exc}", op=op, device=device) from exc
