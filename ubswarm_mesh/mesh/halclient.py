"""The remote HAL, client side: any robot's devices from a tool or script (docs/design.md "Remote HAL").

::

    with open_session(cfg) as session, RemoteHal(session, Keys("default")) as hal:
        print(hal.read("R1", "front_us"))            # realtime, 0.5 s budget
        hal.set("R2", "arm", speed=0.5)
        with hal.locked("R1", "wheel_left", lease_s=5):  # renewed while the block runs
            hal.write("R1", "wheels", (0.1, 0.0))

A :class:`RemoteHal` declares the liveliness token ``client/<cid>``: the
locks it takes end when that token goes (its process exits or is killed), or
when their lease lapses without renewal.  Errors come back as the HAL's own
exceptions (:func:`~.halserver.error_for`).  A read's reply that reaches the
client after its deadline is dropped and counted (:attr:`RemoteHal.late`,
:attr:`RemoteHal.drops`), and the read raises ``HalTimeoutError``.
"""

from __future__ import annotations

import functools
import logging
import secrets
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

from ..clock import Clock, ScaledClock
from ..errors import HalError, HalTimeoutError, NoSuchDevice
from ..keys import Keys, check_name
from ..wire import codec
from ..wire.guard import Decoder, DropCounter
from ..wire.messages import HalCode, HalOp, HalReply, HalRequest, Kind
from ..wire.qos import qos_for
from .halserver import error_for

__all__ = ["RemoteHal", "DEFAULT_BUDGET_S", "DEFAULT_TIMEOUT_S"]

log = logging.getLogger(__name__)

DEFAULT_BUDGET_S = 0.5  # a read's deadline, wall seconds after it is sent
DEFAULT_TIMEOUT_S = 5.0  # every other operation's wait for its reply


class RemoteHal:
    """The HAL's operations on any robot of a swarm, over Request-Reply on ``robot/<rid>/hal/<device>``."""

    def __init__(
        self,
        session: Any,  # mesh.session.MeshSession
        keys: Keys,
        *,
        client: str | None = None,
        clock: Clock | None = None,
        budget_s: float = DEFAULT_BUDGET_S,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        token: bool = True,
    ) -> None:
        """``token=False``: act for a client whose token another process declares (a command run
        under ``ubswarm hal ... lock``, which shares its client id); its locks end with that one."""
        if not budget_s > 0 or not timeout_s > 0:
            raise ValueError(f"budget and timeout must be > 0 seconds, got {budget_s!r} and {timeout_s!r}")
        self.session = session
        self.keys = keys
        self.client = check_name(client or f"hal-{secrets.token_hex(4)}", "client id")
        self.clock = clock or ScaledClock(1.0, epoch=0.0)
        self.budget_s = float(budget_s)
        self.timeout_s = float(timeout_s)
        self.drops = DropCounter(time.monotonic)
        self._decoder = Decoder(self.drops, expect={HalReply})
        self._seq = 0
        self._mutex = threading.Lock()
        self.reads = 0
        self.late = 0  # reads whose reply was dropped for coming after the deadline, or never came
        self._token = session.declare_token(keys.client(self.client)) if token else None

    def close(self) -> None:
        """End the client: its token goes, and with it every lock it holds."""
        if self._token is not None:
            self._token.close()

    def __enter__(self) -> RemoteHal:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ operations
    def read(self, rid: str, device: str, *, budget_s: float | None = None) -> Any:
        """The device's reading (realtime: a late reply is dropped and raises HalTimeoutError)."""
        return self.request(rid, device, HalOp.READ, budget_s=budget_s or self.budget_s).value

    def write(self, rid: str, device: str, value: Any) -> None:
        self.request(rid, device, HalOp.WRITE, value=_plain(value))

    def get(self, rid: str, device: str) -> dict[str, Any]:
        """The device's attributes."""
        return dict(self.request(rid, device, HalOp.GET).attrs)

    def set(self, rid: str, device: str, **attrs: Any) -> None:
        self.request(rid, device, HalOp.SET, attrs=tuple((k, _plain(v)) for k, v in attrs.items()))

    def open(self, rid: str, device: str) -> dict[str, Any]:
        """Check the device is there and usable: its kind, model, pin and state."""
        return dict(self.request(rid, device, HalOp.OPEN).attrs)

    def close_device(self, rid: str, device: str) -> None:
        """Done with the device: a drive stops, a sensor powers off, this client's lock on it ends."""
        self.request(rid, device, HalOp.CLOSE)

    def lock(self, rid: str, device: str, lease_s: float) -> float:
        """Take (or renew) the device's lock for ``lease_s`` seconds; the lease granted."""
        return self.request(rid, device, HalOp.LOCK, lease_s=float(lease_s)).lease_s

    def unlock(self, rid: str, device: str) -> None:
        self.request(rid, device, HalOp.UNLOCK)

    @contextmanager
    def locked(self, rid: str, device: str, lease_s: float = 5.0) -> Iterator[None]:
        """Hold the device's lock while the block runs, renewing it every third of its lease.

        A renewal that fails (the robot refused or did not answer) is logged; the
        block is not interrupted, but writes will be refused once the lease lapsed.
        """
        self.lock(rid, device, lease_s)
        stop = threading.Event()

        def renew() -> None:
            while not stop.wait(lease_s / 3.0):
                try:
                    self.lock(rid, device, lease_s)
                except HalError as exc:
                    log.warning("renewing the lock on %s %s failed: %s", rid, device, exc)

        t = threading.Thread(target=renew, name=f"renew-{rid}-{device}", daemon=True)
        t.start()
        try:
            yield
        finally:
            stop.set()
            t.join(timeout=lease_s)
            try:
                self.unlock(rid, device)
            except HalError as exc:
                log.warning("unlocking %s %s: %s (its lease ends it)", rid, device, exc)

    # ----------------------------------------------------------------- wire
    def request(
        self,
        rid: str,
        device: str,
        op: HalOp,
        *,
        value: object = "",
        attrs: tuple[tuple[str, object], ...] = (),
        lease_s: float = 0.0,
        budget_s: float | None = None,
    ) -> HalReply:
        """Send one request; the reply, or the HAL error it carries raised."""
        key = self.keys.hal(rid, device)
        body = HalRequest(rid, device, op, self.client, value, attrs, lease_s,
                          budget_ms=0.0 if budget_s is None else budget_s * 1000.0)
        with self._mutex:
            self._seq += 1
            seq = self._seq
        now = self.clock.now()
        speed = float(getattr(self.clock, "speed", 1.0))
        if budget_s is not None:  # realtime: the deadline, on this client's clock
            env = codec.envelope(body, self.client, seq, now, kind=Kind.REQUEST_REPLY,
                                 deadline=now + budget_s * speed)
            wait = budget_s + max(0.2, budget_s)  # a straggler is still heard, to be counted
        else:
            env = codec.envelope(body, self.client, seq, now, kind=Kind.REQUEST_REPLY)
            wait = self.timeout_s
        t0 = time.monotonic()
        replies = self.session.get(key, codec.encode(env), timeout=wait, expected=1, qos=_qos(env.category, env.priority))
        got = None
        for rkey, payload in replies:
            renv = self._decoder.decode_or_drop(payload, source=rkey, now=self.clock.now() if budget_s else None)
            if renv is not None and isinstance(renv.body, HalReply) and renv.body.robot == rid:
                got = renv.body
                break
        took = time.monotonic() - t0
        if got is None and replies and budget_s is not None:
            self._count_read(late=True)
            raise HalTimeoutError(f"{rid}: the reply to {op.value} {device} came after its {budget_s * 1000:.0f} ms "
                                  "deadline and was dropped", op=op.value, device=device)
        if got is None:
            err = self._no_answer(rid, device, op, wait)
            if budget_s is not None and not isinstance(err, NoSuchDevice):
                self._count_read(late=True)
                why = "the robot dropped its late reply" if took < wait * 0.9 else f"no reply within {wait:g} s"
                raise HalTimeoutError(f"{rid}: {op.value} {device} missed its {budget_s * 1000:.0f} ms deadline "
                                      f"({why}); counted as late", op=op.value, device=device)
            raise err
        if budget_s is not None:
            self._count_read(late=False)
        if got.code is not HalCode.OK:
            raise error_for(got)
        return got

    def _count_read(self, *, late: bool) -> None:
        with self._mutex:
            self.reads += 1
            self.late += late

    def _no_answer(self, rid: str, device: str, op: HalOp, wait: float) -> HalError:
        try:
            alive = sorted(filter(None, map(self.keys.alive_id, self.session.alive(self.keys.alive_all, timeout=1.0))))
        except Exception as exc:  # noqa: BLE001 - only to word the error
            log.debug("liveliness get: %s", exc)
            alive = []
        alive = [r for r in alive if r != "supervisor"]
        if rid not in alive:
            return NoSuchDevice(
                f"no robot {rid!r} on swarm {self.keys.swarm!r} (alive: {', '.join(alive) or 'none'}); "
                "check the robot id and --swarm", op=op.value, device=device,
            )
        return HalTimeoutError(f"{rid}: {op.value} {device}: no answer within {wait:g} s", op=op.value, device=device)


_qos = functools.lru_cache(maxsize=None)(qos_for)  # two categories, one priority: computed once


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        raise ValueError("a value must be a number, a string, a bool or a list of them, not a mapping")
    if isinstance(value, list | tuple):
        return tuple(_plain(v) for v in value)
    tolist = getattr(value, "tolist", None)
    return tolist() if callable(tolist) else value

