"""The remote HAL, robot side: answers gets on ``robot/<rid>/hal/<device>`` (docs/design.md "Remote HAL").

Each request (:class:`~ubswarm_mesh.wire.messages.HalRequest`) is one of the
HAL's operations on one device; the reply is a value or an error code of the
HAL's error tree (:data:`CODES`).  Rules, all decided here:

* **Reads are realtime.**  The asker names its budget (``budget_ms``, wall
  time: the robot's clock may run at another speed, or in lockstep); a reply
  that the HAL made later than that is not sent, and counted (``late``) and
  logged as an expired drop.  The asker drops and counts a reply that reaches
  it after its own deadline.
* **Locks** have an owner: a lock is granted only to a client whose
  liveliness token ``client/<cid>`` is live, and ``cid`` is the lock's
  holder (a :class:`~.halclient.RemoteHal` declares it).  The lease, in wall
  seconds, is at most :data:`MAX_LEASE_S` and renewed by locking again; a
  lock ends when its lease lapses, on unlock or close, or when the owner's
  token goes away (a killed tool), so no tool can wedge a robot.
* **Who may change a device.**  With ``--secure`` the access control lets
  only operators ask for writes and locks.  In plain mode the caller says
  ``writes_from()``: a reason to refuse every write and lock now (the proxy
  refuses while any of its session's links leaves this machine, unless the
  robot was started with ``--insecure``), or None.
* **Writes** (write, set, close) to a device in use by the robot's current
  sub-task are refused (``busy``) unless the asker holds the device's lock;
  so are writes to a device another client has locked.  While a client holds
  the lock of a device a sub-task uses, the proxy pauses that sub-task's
  behaviour (the robot stands still) until the lock ends.
* A request that cannot be decoded, or that does not belong on its key, is
  dropped, counted and logged by the proxy's drop counter; it never raises.

The HAL is thread-safe (:class:`~ubswarm_mesh.hal.base.Hal` locks every
operation), so requests are served on Zenoh's callback thread: a read never
waits for the robot's loop.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Any

from ..errors import (
    DeviceBusy,
    DeviceFailed,
    HalError,
    HalTimeoutError,
    InvalidHalRequest,
    NoSuchDevice,
    UbswarmError,
)
from ..hal.base import BATTERY, WHEELS, Hal
from ..kb.model import DeviceClass, Robot, SubTask
from ..keys import Keys
from ..wire.guard import Decoder, DropCounter, DropReason
from ..wire.messages import HalCode, HalOp, HalReply, HalRequest

__all__ = [
    "CODES",
    "MAX_LEASE_S",
    "HalLock",
    "LockTable",
    "HalServer",
    "code_for",
    "error_for",
    "devices_in_use",
    "plain_value",
    "LOCKING",
]

log = logging.getLogger(__name__)

MAX_LEASE_S = 60.0  # a lock lasts at most this long without renewal (renew it to keep it)
WRITES = frozenset({HalOp.WRITE, HalOp.SET, HalOp.CLOSE})
LOCKING = WRITES | {HalOp.LOCK}  # what changes a device or who may: refused from strangers
_DRIVE = frozenset({DeviceClass.SERVO, DeviceClass.ENCODER})
_POWERED = frozenset({DeviceClass.ULTRASONIC, DeviceClass.SONAR, DeviceClass.INFRARED, DeviceClass.CAMERA})

#: error code -> the class of the HAL's error tree it stands for (most specific first)
CODES: dict[HalCode, type[HalError]] = {
    HalCode.NO_DEVICE: NoSuchDevice,
    HalCode.BUSY: DeviceBusy,
    HalCode.DEVICE_FAILED: DeviceFailed,
    HalCode.TIMEOUT: HalTimeoutError,
    HalCode.BAD_REQUEST: InvalidHalRequest,
    HalCode.HAL_ERROR: HalError,
}


def code_for(exc: HalError) -> HalCode:
    """The wire code of a HAL error (its most specific class in :data:`CODES`)."""
    for code, cls in CODES.items():
        if isinstance(exc, cls):
            return code
    return HalCode.HAL_ERROR  # pragma: no cover - HalError is last


def error_for(reply: HalReply) -> HalError:
    """The exception an error reply stands for."""
    cls = CODES.get(reply.code, HalError)
    msg = reply.error or f"{reply.robot}: {reply.op.value} {reply.device} failed ({reply.code.value})"
    if cls is DeviceBusy:
        return DeviceBusy(msg, op=reply.op.value, device=reply.device, holder=reply.holder)
    return cls(msg, op=reply.op.value, device=reply.device)


def devices_in_use(robot: Robot, subtasks: Iterable[tuple[str, SubTask]]) -> dict[str, str]:
    """Device -> ``mission/sub-task`` using it, for the sub-tasks running on ``robot``.

    A running sub-task drives (``wheels``, the wheel servos, the encoders) and
    uses every device of a class it requires.
    """
    out: dict[str, str] = {}
    for mid, st in subtasks:
        who = f"{mid}/{st.id}"
        out.setdefault(WHEELS, who)
        for d in robot.devices:
            if d.kind in _DRIVE or d.kind in st.requires:
                out.setdefault(d.name, who)
    return out


def plain_value(value: Any, _depth: int = 0) -> Any:
    """A HAL value as the codec's plain data: numpy arrays and scalars become lists and numbers,
    mappings become ``[name, value]`` pairs; anything else its ``str``."""
    if isinstance(value, bool | int | float | str):
        return value if not (isinstance(value, float) and not math.isfinite(value)) else str(value)
    if value is None:
        return ""
    tolist = getattr(value, "tolist", None)
    if callable(tolist):  # numpy array or scalar
        return plain_value(tolist(), _depth)
    if isinstance(value, list | tuple) and _depth < 4:
        return [plain_value(v, _depth + 1) for v in value]
    return str(value)


def _attrs(mapping: Mapping[str, Any]) -> tuple[tuple[str, object], ...]:
    return tuple((str(k), plain_value(v, 1)) for k, v in mapping.items())


@dataclass(frozen=True, slots=True)
class HalLock:
    device: str
    owner: str
    lease_s: float
    expires: float  # monotonic seconds

    def left(self, now: float) -> float:
        return max(0.0, self.expires - now)


class LockTable:
    """Who holds which device's lock, until when.  Pure (``now`` is passed in); thread-safe."""

    def __init__(self) -> None:
        self._locks: dict[str, HalLock] = {}
        self._mutex = threading.Lock()

    def _live(self, device: str, now: float) -> HalLock | None:
        lk = self._locks.get(device)
        if lk is not None and lk.expires <= now:
            del self._locks[device]
            log.info("lock on %s by %s lapsed (lease %.1f s not renewed)", device, lk.owner, lk.lease_s)
            return None
        return lk

    def holder(self, device: str, now: float) -> HalLock | None:
        with self._mutex:
            return self._live(device, now)

    def acquire(self, device: str, owner: str, lease_s: float, now: float) -> HalLock:
        """Take or renew ``device``'s lock; DeviceBusy if another owner holds it."""
        if not (isinstance(lease_s, float | int) and 0 < lease_s <= MAX_LEASE_S):
            raise ValueError(f"lock lease must be > 0 and at most {MAX_LEASE_S:g} seconds (renew it to hold it "
                             f"longer), got {lease_s!r}")
        with self._mutex:
            lk = self._live(device, now)
            if lk is not None and lk.owner != owner:
                raise DeviceBusy(
                    f"{device} is locked by {lk.owner} for {lk.left(now):.1f} s more; wait for it to end",
                    op="lock", device=device, holder=lk.owner,
                )
            new = HalLock(device, owner, float(lease_s), now + float(lease_s))
            self._locks[device] = new
            return new

    def release(self, device: str, owner: str, now: float) -> bool:
        """End ``owner``'s lock on ``device`` (False: it held none); DeviceBusy if another holds it."""
        with self._mutex:
            lk = self._live(device, now)
            if lk is None:
                return False
            if lk.owner != owner:
                raise DeviceBusy(f"{device} is locked by {lk.owner}, not by {owner}", op="unlock", device=device,
                                 holder=lk.owner)
            del self._locks[device]
            return True

    def drop_owner(self, owner: str) -> list[str]:
        """End every lock of ``owner`` (its session went away); the devices it held."""
        with self._mutex:
            gone = [d for d, lk in self._locks.items() if lk.owner == owner]
            for d in gone:
                del self._locks[d]
            return gone

    def held(self, now: float) -> dict[str, HalLock]:
        with self._mutex:
            for d in list(self._locks):
                self._live(d, now)
            return dict(self._locks)


class HalServer:
    """Serve one robot's HAL to remote clients (see the module docstring).

    ``in_use()`` gives the devices the robot's running sub-tasks use
    (:func:`devices_in_use`), read without a lock; ``encode(reply, deadline)``
    wraps a reply in the robot's envelope (the request's deadline, if any,
    makes it realtime); ``state_of(device)`` is the device's state as the
    robot last saw it (``open`` answers with it, and reads a sensor, rather
    than re-scan a board).
    """

    def __init__(
        self,
        robot: Robot,
        hal: Hal,
        keys: Keys,
        *,
        encode: Callable[[HalReply, float | None], bytes],
        drops: DropCounter,
        in_use: Callable[[], Mapping[str, str]],
        monotonic: Callable[[], float] = time.monotonic,
        on_served: Callable[[float], None] | None = None,
        state_of: Callable[[str], str] = lambda _device: "ok",
        client_alive: Callable[[str], bool] | None = None,
        writes_from: Callable[[], str | None] | None = None,
    ) -> None:
        self.robot = robot
        self.rid = robot.id
        self.hal = hal
        self.keys = keys
        self.locks = LockTable()
        self._encode = encode
        self.drops = drops
        self._decoder = Decoder(drops, expect={HalRequest})
        self._in_use = in_use
        self._now = monotonic
        self._devices = frozenset({d.name for d in robot.devices} | {WHEELS, BATTERY})
        self._on_served = on_served  # ms per answered request (the proxy's service times)
        self._state_of = state_of  # a device's state as the robot last saw it (its scans, its failures)
        # live client tokens: told by the liveliness watch; ``client_alive`` asks the mesh for one not yet told
        self._clients: set[str] = set()
        self._client_alive = client_alive
        self._writes_from = writes_from
        self._counts_lock = threading.Lock()
        self.served = 0  # requests answered (errors included)
        self.late = 0  # replies not sent: the HAL made them after the asker's budget
        self.refused: dict[HalCode, int] = {}  # error replies, by code
        self._last_log = -1e18

    # ------------------------------------------------------------- the edge
    def answer(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        """The queryable's handler: decode, serve, encode.  Never raises."""
        t0 = self._now()
        try:
            target = self.keys.parse_hal(key)
            if target is None or target[0] != self.rid:
                self.drops.drop(key, DropReason.UNEXPECTED, "not a remote-HAL key of this robot")
                return []
            env = self._decoder.decode_or_drop(payload or b"", source=key, now=None)
            if env is None:
                return []
            req = env.body
            assert isinstance(req, HalRequest)
            if req.robot != self.rid or req.device != target[1]:
                self.drops.drop(key, DropReason.UNEXPECTED,
                                f"request for {req.robot}/{req.device} does not belong on this key")
                return []
            reply = self.handle(req)
            elapsed_ms = (self._now() - t0) * 1000.0
            if req.budget_ms > 0 and elapsed_ms > req.budget_ms:
                with self._counts_lock:
                    self.late += 1
                self.drops.drop(key, DropReason.EXPIRED,
                                f"{req.op.value} for {req.client} took {elapsed_ms:.0f} ms, past its "
                                f"{req.budget_ms:.0f} ms budget; reply not sent")
                return []
            self._count(reply, elapsed_ms)
            return [(key, self._encode(reply, env.deadline))]
        except Exception:  # a bug here must not take the robot down: count it, keep the trace
            log.exception("%s: remote HAL failed on %s", self.rid, key)
            self.drops.drop(key, DropReason.MALFORMED, "internal error serving a remote-HAL request (see the log)")
            return []

    def _count(self, reply: HalReply, elapsed_ms: float) -> None:
        now = self._now()
        quiet = True
        with self._counts_lock:
            self.served += 1
            if reply.code is not HalCode.OK:
                self.refused[reply.code] = self.refused.get(reply.code, 0) + 1
                quiet, self._last_log = now - self._last_log < 1.0, now if now - self._last_log >= 1.0 else self._last_log
        if not quiet:  # at most one line a second
            log.info("%s: refused %s %s: %s (%s)", self.rid, reply.op.value, reply.device, reply.error, reply.code.value)
        if self._on_served is not None:
            self._on_served(elapsed_ms)

    def client_joined(self, cid: str) -> None:
        """The client's liveliness token appeared: it may hold locks."""
        with self._counts_lock:
            self._clients.add(cid)

    def client_left(self, cid: str) -> None:
        """The client's liveliness token went away: its locks end."""
        with self._counts_lock:
            self._clients.discard(cid)
        for dev in self.locks.drop_owner(cid):
            log.info("%s: lock on %s released: its holder %s went away", self.rid, dev, cid)

    def _has_token(self, cid: str) -> bool:
        with self._counts_lock:
            if cid in self._clients:
                return True
        if self._client_alive is None or not self._client_alive(cid):  # the watch may not have told us yet
            return False
        with self._counts_lock:
            self._clients.add(cid)
        return True

    def overridden(self) -> frozenset[str]:
        """Devices the running sub-tasks use that a client holds the lock of (the proxy pauses them)."""
        held = self.locks.held(self._now())
        return frozenset(d for d in self._in_use() if d in held) if held else frozenset()

    # ------------------------------------------------------------ the rules
    def handle(self, req: HalRequest) -> HalReply:
        """Serve one decoded request: the reply, an error code and message on failure."""
        try:
            return self._serve(req)
        except HalError as exc:
            holder = exc.holder if isinstance(exc, DeviceBusy) else ""
            return _err(self._base(req), code_for(exc), str(exc), holder)
        except (ValueError, TypeError) as exc:  # the request's value or attributes are wrong
            return _err(self._base(req), HalCode.BAD_REQUEST, f"{self.rid}: {req.op.value} {req.device}: {exc}")
        except UbswarmError as exc:
            return _err(self._base(req), HalCode.HAL_ERROR, f"{self.rid}: {req.op.value} {req.device}: {exc}")

    def _base(self, req: HalRequest) -> HalReply:
        return HalReply(self.rid, req.device, req.op)

    def _serve(self, req: HalRequest) -> HalReply:
        dev, op, hal = req.device, req.op, self.hal
        if dev not in self._devices:
            raise NoSuchDevice(
                f"{self.rid} has no device {dev!r}; devices: {', '.join(sorted(self._devices))}", op=op.value, device=dev
            )
        now = self._now()
        if op in LOCKING and self._writes_from is not None:
            why = self._writes_from()
            if why is not None:
                raise ValueError(f"{op.value} refused: {why}")
        if op in WRITES:
            self._check_writable(dev, req.client, op, now)
        if op is HalOp.READ:
            return HalReply(self.rid, dev, op, value=plain_value(hal.read(dev)))
        base = self._base(req)
        if op is HalOp.WRITE:
            hal.write(dev, _writable(req.value))
            return base
        if op is HalOp.GET:
            return _ok(base, attrs=_attrs(hal.get_attributes(dev)))
        if op is HalOp.SET:
            if not req.attrs:
                raise ValueError("set needs at least one attribute (name=value)")
            hal.set_attributes(dev, **dict(req.attrs))
            return base
        if op is HalOp.OPEN:
            hal.open()  # a no-op when the robot runs (its board is open)
            state = self._state_of(dev)
            if state != "ok":
                raise DeviceFailed(f"{self.rid}: {dev} is {state}", op="open", device=dev)
            d = next((d for d in self.robot.devices if d.name == dev), None)
            if d is not None and d.kind in _POWERED:
                hal.read(dev)  # a sensor is usable when it reads (DeviceFailed if not), without re-scanning the board
            info = {"state": state} if d is None else {"kind": str(d.kind), "model": d.model,
                                                       "pin": d.pins[0] if d.pins else -1, "state": state}
            return _ok(base, attrs=_attrs(info))
        if op is HalOp.CLOSE:
            self._stop(dev)
            released = self.locks.release(dev, req.client, now)
            return _ok(base, value="released" if released else "")
        if op is HalOp.LOCK:
            if not self._has_token(req.client):
                raise ValueError(f"lock refused: no live client token {self.keys.client(req.client)}; a lock belongs "
                                 "to a client whose token is live (RemoteHal declares it), and ends with it")
            lk = self.locks.acquire(dev, req.client, req.lease_s, now)
            return _ok(base, holder=lk.owner, lease_s=lk.lease_s)
        if op is HalOp.UNLOCK:
            released = self.locks.release(dev, req.client, now)
            return _ok(base, value="released" if released else "")
        raise ValueError(f"unknown operation {op!r}")  # pragma: no cover - HalOp is closed

    def _check_writable(self, dev: str, client: str, op: HalOp, now: float) -> None:
        lk = self.locks.holder(dev, now)
        if lk is not None:
            if lk.owner == client:
                return
            raise DeviceBusy(
                f"{self.rid}: {dev} is locked by {lk.owner} for {lk.left(now):.1f} s more; "
                f"{op.value} refused (wait for the lock to end)", op=op.value, device=dev, holder=lk.owner,
            )
        user = self._in_use().get(dev)
        if user is not None:
            raise DeviceBusy(
                f"{self.rid}: {dev} is in use by sub-task {user}; {op.value} refused unless you hold its lock "
                f"(ubswarm hal {self.rid} lock {dev} --lease S -- COMMAND)", op=op.value, device=dev,
            )

    def _stop(self, dev: str) -> None:
        """Close one device: a drive stops, a powered sensor stops drawing current."""
        kind = next((d.kind for d in self.robot.devices if d.name == dev), None)
        if dev == WHEELS or kind is DeviceClass.SERVO:
            self.hal.write(WHEELS, (0.0, 0.0))
        elif kind in _POWERED:
            try:
                self.hal.set_attributes("power", **{dev: False})
            except HalError as exc:  # a backend without power switching: nothing to stop
                log.debug("%s: close %s: %s", self.rid, dev, exc)


def _ok(base: HalReply, **kw: Any) -> HalReply:
    return replace(base, **kw)


def _err(base: HalReply, code: HalCode, message: str, holder: str = "") -> HalReply:
    return replace(base, code=code, error=message[:2000], holder=holder)


def _writable(value: object) -> object:
    """A wire value as the HAL takes it (arrays arrive as tuples)."""
    if value == "":
        raise ValueError("write needs a value (e.g. wheels 0.1,0.0 or gripper close)")
    return value
