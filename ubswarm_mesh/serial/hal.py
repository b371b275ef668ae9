"""The ``serial`` HAL backend: a board running the ubswarm firmware, reached by URL.

:class:`SerialHal` implements the HAL hooks on a :class:`.link.BoardLink`.  On open it
handshakes, sends the fleet file's pin assignments (SET_ATTR KIND per device pin), and
runs the polling routine.  Devices the firmware serves: ultrasonic (metres from the echo
width), sonar and infra-red (metres from the ADC counts, by the sensor's voltage law),
servos, arm joints and grippers (degrees).  ``wheels`` drives two continuous-rotation
servos whose names contain ``left`` and ``right`` (a robot without them has nothing to
stop: writing ``(0, 0)`` is accepted, any motion refused).  ``battery`` reads the fleet
file's figure: the Uno has no battery gauge.  ``power`` (which sensors draw current) is
recorded only: the Uno cannot switch a sensor's supply.  Encoders and cameras are not
served by this firmware: they appear in the scan as ``absent`` and reading them raises
:class:`~ubswarm_mesh.errors.DeviceFailed`.

Board loss: while the board is away every device reads as :class:`~ubswarm_mesh.errors.DeviceFailed`
and the scan marks every device ``failed``; the link reconnects on its own and the HAL
re-sends the assignments and rescans.  Listeners (:meth:`SerialHal.subscribe`, the HAL's
news) hear ``("scan", devices)`` after every scan the host did not ask for itself (a
button press, a device that works again, a device error, the periodic poll every
``poll_s`` seconds, a board lost or back), ``("device_error", name)``, ``("board_lost",
reason)`` and ``("board_back", "<board> firmware <version> id <uid>")``.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

from ..clock import Clock
from ..errors import DeviceFailed, HalError
from ..hal.base import BATTERY, WHEELS, DeviceInfo, Hal, HalListener, Subscription
from ..kb.boards import get_board
from ..kb.model import DeviceClass, Robot
from .framing import Frame
from .link import BoardError, BoardLink
from .protocol import (
    CLASS_KIND,
    CONST,
    KIND_CLASS,
    Attr,
    DeviceError,
    Err,
    Kind,
    Msg,
    ScanReport,
    State,
    attr_body,
    parse_attr_value,
    parse_value,
    pin_body,
    value_body,
)

__all__ = ["SerialHal", "make", "to_metres", "ADC_MAX", "POLL_S"]

log = logging.getLogger(__name__)

ADC_MAX = 1023
_FAILED = (Err.NO_DEVICE, Err.NO_ECHO)
POLL_S = 5.0  # wall seconds between the host's own scans (its periodic poll)
WHEEL_BASE_M, WHEEL_TOP_MPS = 0.15, 0.5  # wheel base; speed at full continuous-servo deflection


def to_metres(kind: int, raw: int) -> float:
    """A range reading as the firmware reports it (mm, or ADC counts) in metres."""
    if kind == Kind.ULTRASONIC:
        return raw / 1000.0
    if kind == Kind.SONAR:  # Vcc/512 per inch on a Vcc-referenced 10-bit ADC
        return raw * 512.0 / ADC_MAX * 0.0254
    if kind == Kind.INFRARED:  # Sharp GP2Y0A21: cm = 27.728 * V^-1.2045, 10..80 cm
        volts = raw * 5.0 / ADC_MAX
        if volts <= 0:
            return 0.8
        return min(0.8, max(0.1, 27.728 * volts ** -1.2045 / 100.0))
    raise ValueError(f"kind {kind} is not a range sensor")


class SerialHal(Hal):
    backend = "serial"

    def __init__(self, robot: Robot, clock: Clock, *, url: str | None = None, link: BoardLink | None = None,
                 poll_s: float = POLL_S, **link_options: Any) -> None:
        super().__init__()
        if not (isinstance(poll_s, int | float) and math.isfinite(poll_s) and poll_s >= 0):
            raise ValueError(f"poll_s must be a number of seconds >= 0 (0: no periodic poll), got {poll_s!r}")
        self.robot = robot
        self.clock = clock
        self.poll_s = float(poll_s)
        self.link = link or BoardLink(url or robot.url, **link_options)
        self._devices = {d.name: d for d in robot.devices}
        # fleet devices the firmware serves: name -> (pins, firmware kind)
        self._served = {d.name: (d.pins, CLASS_KIND[d.kind]) for d in robot.devices
                        if d.kind in CLASS_KIND and d.pins}
        self._found: dict[int, tuple[int, int]] = {}  # pin -> (kind, state) from the last report
        self._inventory: tuple[DeviceInfo, ...] = ()
        self._listeners: list[HalListener] = []
        self._news_lock = threading.Lock()  # scans are told in the order they happened
        self._poll_stop = threading.Event()
        self._powered: set[str] = set()
        self._battery = robot.battery_mah
        self._wheels = (0.0, 0.0)
        self.link.add_listener(self._on_link)

    # --- news ----------------------------------------------------------------
    def subscribe(self, listener: HalListener) -> Subscription:
        self._listeners.append(listener)
        return Subscription(lambda: self._listeners.remove(listener) if listener in self._listeners else None)

    def _emit(self, what: str, detail: Any) -> None:
        for fn in list(self._listeners):
            try:
                fn(what, detail)
            except Exception:
                log.exception("SerialHal listener failed on %s", what)

    def _emit_scan(self) -> None:
        # the inventory as it is when told, under one lock: a slower thread never tells an older one last
        with self._news_lock:
            self._emit("scan", self.inventory)

    def _poll_loop(self, stop: threading.Event) -> None:
        while not stop.wait(self.poll_s):
            if not self.link.is_up:
                continue  # lost: its failed inventory was told when it went
            try:
                with self._lock:
                    if stop.is_set():
                        return
                    self._do_scan()
            except HalError as exc:
                log.debug("%s: periodic scan failed: %s", self.robot.id, exc)
                continue
            self._emit_scan()

    def _on_link(self, what: str, detail: Any) -> None:
        if what == "report":
            self._on_report(detail)
        elif what == "down":
            self._emit("board_lost", detail)
            self._emit_scan()
        elif what == "up":
            # the reconnect thread: the reader runs elsewhere, so requests are fine here
            try:
                with self._lock:
                    self._configure()
            except HalError as exc:
                log.warning("%s: board back but not configured: %s", self.robot.id, exc)
                return
            self._emit("board_back", f"{detail.board_name} firmware {detail.firmware_version} id {detail.uid_hex}")
            self._emit_scan()

    def _on_report(self, frame: Frame) -> None:
        if not self.link.is_up:
            # sent before the handshake ended (the boot report of a board that was waiting in the
            # port): the scan that follows the handshake says what is there, and is told then
            log.debug("%s: board report before the handshake ended, superseded by its scan", self.robot.id)
            return
        try:
            if frame.type == Msg.SCAN_REPORT:
                self._apply(ScanReport.parse(frame.body))
                self._emit_scan()
            elif frame.type == Msg.DEVICE_ERROR:
                err = DeviceError.parse(frame.body)
                self._found[err.pin] = (err.kind, State.FAILED)
                self._inventory = self._build_inventory()
                self._emit("device_error", self._name_of(err.pin))
                self._emit_scan()
        except ValueError as exc:  # FrameError: a malformed report is dropped and logged
            log.warning("%s: malformed board report dropped: %s", self.robot.id, exc)

    # --- inventory -------------------------------------------------------------
    def _name_of(self, pin: int) -> str:
        for name, (pins, _) in self._served.items():
            if pin in pins:
                return name
        kind = self._found.get(pin, (0, 0))[0]
        label = get_board(self.robot.board).pin_label(pin) if self.robot.board else f"D{pin}"
        kname = Kind(kind).name.lower() if kind in Kind._value2member_map_ else f"kind{kind}"
        return f"{kname}_{label}"

    def _apply(self, report: ScanReport) -> None:
        self._found = {e.pin: (int(e.kind), int(e.state)) for e in report.entries}
        self._inventory = self._build_inventory()

    def _build_inventory(self) -> tuple[DeviceInfo, ...]:
        out: list[DeviceInfo] = []
        seen: set[int] = set()
        for d in self.robot.devices:
            pin = d.pins[0] if d.pins else -1
            if d.name in self._served:
                seen.update(d.pins)
                states = [self._found.get(p, (0, State.ABSENT))[1] for p in d.pins]
                state = "ok" if all(s == State.OK for s in states) else (
                    "failed" if any(s == State.FAILED for s in states) else "absent")
            elif d.kind is DeviceClass.BUTTON:
                state = "ok"  # the poll button: it is how scans happen
            else:
                state = "absent"  # not served by this firmware (encoders, cameras)
            out.append(DeviceInfo(name=d.name, kind=d.kind, model=d.model, pin=pin, ok=state == "ok", state=state))
        for pin, (kind, st) in sorted(self._found.items()):
            if pin in seen or kind not in KIND_CLASS or st == State.ABSENT:
                continue
            state = "ok" if st == State.OK else "failed"
            out.append(DeviceInfo(name=self._name_of(pin), kind=KIND_CLASS[Kind(kind)], model="found by scan",
                                  pin=pin, ok=state == "ok", state=state))
        return tuple(out)

    def _lost_inventory(self) -> tuple[DeviceInfo, ...]:
        return tuple(DeviceInfo(name=d.name, kind=d.kind, model=d.model, pin=d.pins[0] if d.pins else -1,
                                ok=False, state="failed") for d in self.robot.devices)

    @property
    def inventory(self) -> tuple[DeviceInfo, ...]:
        """The last scan's devices (the board's own reports included), without asking the board."""
        return self._inventory if self.link.is_up else self._lost_inventory()

    # --- setup -------------------------------------------------------------------
    def _configure(self) -> None:
        hello = self.link.hello
        if hello is not None and self.robot.board and hello.board_name != self.robot.board:
            log.warning("%s: fleet file says board %r, the board at %s says %r", self.robot.id, self.robot.board,
                        self.link.url, hello.board_name)
        for name, (pins, kind) in self._served.items():
            for pin in pins:
                self.link.request(Msg.SET_ATTR, attr_body(pin, Attr.KIND, int(kind)), op="open", device=name)
        self._do_scan()

    def _do_scan(self) -> tuple[DeviceInfo, ...]:
        frame = self.link.request(Msg.SCAN, op="read")
        self._apply(ScanReport.parse(frame.body))
        return self._inventory

    # --- HAL hooks ---------------------------------------------------------------
    def _open(self) -> None:
        self.link.open()
        try:
            self._configure()
        except HalError:
            self.link.close()
            raise
        if self.poll_s > 0:
            self._poll_stop = stop = threading.Event()
            threading.Thread(target=self._poll_loop, args=(stop,), name=f"serial-poll {self.robot.id}",
                             daemon=True).start()

    def _close(self) -> None:
        self._poll_stop.set()  # not joined: it may be waiting for the lock this close holds
        try:
            if self.link.is_up:
                try:
                    for name, (pins, kind) in self._served.items():
                        if kind == Kind.SERVO:
                            for pin in pins:
                                self._request(Msg.CLOSE, pin_body(pin), "close", name)
                except HalError as exc:  # the board went while closing: nothing left to stop
                    log.info("%s: servos not stopped on close: %s", self.robot.id, exc)
        finally:
            self.link.close()

    def _scan(self) -> tuple[DeviceInfo, ...]:
        if not self.link.is_up:
            return self._lost_inventory()
        return self._do_scan()  # the caller has the result: no news

    def _request(self, type_: Msg, body: bytes, op: str, device: str) -> Frame:
        if not self.link.is_up:
            raise DeviceFailed(f"{self.robot.id}: {device}: board at {self.link.url} is lost", op=op, device=device)
        try:
            return self.link.request(type_, body, op=op, device=device)
        except BoardError as exc:
            if exc.code in _FAILED:
                raise DeviceFailed(f"{self.robot.id}: {device}: {Err(exc.code).name.lower()}", op=op,
                                   device=device) from exc
            raise
        except HalError as exc:
            if self.link.is_up:
                raise
            # the board went away while this request was on the line: the device failed with it
            raise DeviceFailed(f"{self.robot.id}: {device}: board at {self.link.url} is lost ({exc})", op=op,
                               device=device) from exc

    def _pin_request(self, type_: Msg, body: bytes, op: str, device: str) -> Frame:
        """A per-pin request; a device found by a later scan is opened on first use."""
        try:
            return self._request(type_, body, op, device)
        except BoardError as exc:
            if exc.code != Err.NOT_OPEN:
                raise
        self._request(Msg.OPEN, body[:1], "open", device)
        return self._request(type_, body, op, device)

    def _target(self, device: str) -> tuple[tuple[int, ...], int]:
        if device in self._served:
            return self._served[device]
        for pin, (kind, _) in self._found.items():
            if self._name_of(pin) == device:
                return (pin,), kind
        if device in self._devices:
            raise DeviceFailed(f"{self.robot.id}: {device} ({self._devices[device].kind}) is not served by the "
                               "ubswarm firmware (it scans as absent)", device=device)
        raise HalError(f"no device {device!r} on {self.robot.id}", device=device)

    def _read(self, device: str) -> Any:
        if device == BATTERY:
            return self._battery
        if device == WHEELS:
            return self._wheels
        pins, kind = self._target(device)
        values = []
        for pin in pins:
            _, raw = parse_value(self._pin_request(Msg.READ, pin_body(pin), "read", device).body)
            values.append(raw)
        cls = self._devices[device].kind if device in self._devices else KIND_CLASS.get(Kind(kind))
        if kind == Kind.SERVO:
            if cls is DeviceClass.GRIPPER:
                return values[0] >= 90
            return tuple(values) if len(values) > 1 else values[0]
        return to_metres(kind, values[0])

    def _write_angle(self, device: str, pin: int, degrees: Any) -> None:
        value = int(round(float(degrees)))
        self._pin_request(Msg.WRITE, value_body(pin, value), "write", device)

    def _write(self, device: str, value: Any) -> None:
        if device == WHEELS:
            self._write_wheels(value)
            return
        pins, kind = self._target(device)
        if kind != Kind.SERVO:
            raise HalError(f"{device} is a sensor and cannot be written", op="write", device=device)
        cls = self._devices[device].kind if device in self._devices else DeviceClass.SERVO
        if cls is DeviceClass.GRIPPER and not isinstance(value, int | float):
            value = 180 if value in ("close", True) else 0
        values = list(value) if isinstance(value, tuple | list) else [value]
        if len(values) != len(pins):
            raise ValueError(f"{device} has {len(pins)} joint(s); give {len(pins)} angle(s), got {value!r}")
        for pin, v in zip(pins, values, strict=True):
            self._write_angle(device, pin, v)

    def _write_wheels(self, value: Any) -> None:
        v, w = float(value[0]), float(value[1])
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError(f"wheel command must be finite, got {value!r}")
        left, right = self._wheel_servos()
        if left is None or right is None:
            if v == 0.0 and w == 0.0:
                return  # nothing drives it: it stands still already
            raise HalError(f"{self.robot.id} has no left/right wheel servos", op="write", device=WHEELS)
        base, top = WHEEL_BASE_M, WHEEL_TOP_MPS
        vl, vr = v - w * base / 2, v + w * base / 2
        # continuous-rotation servos: 90 degrees stops, 0/180 full speed; the right one is mirrored
        self._write_angle(left, self._served[left][0][0], max(0, min(180, 90 + 90 * vl / top)))
        self._write_angle(right, self._served[right][0][0], max(0, min(180, 90 - 90 * vr / top)))
        self._wheels = (v, w)

    def _wheel_servos(self) -> tuple[str | None, str | None]:
        servos = [n for n, d in self._devices.items() if d.kind is DeviceClass.SERVO]
        return next((n for n in servos if "left" in n), None), next((n for n in servos if "right" in n), None)

    def _get_attributes(self, device: str) -> Mapping[str, Any]:
        if device == WHEELS:
            left, right = self._wheel_servos()
            return {"wheel_base_m": WHEEL_BASE_M, "max_speed_mps": WHEEL_TOP_MPS, "servos": (left, right),
                    "driven": left is not None and right is not None}
        if device == "power":
            return {name: name in self._powered for name in self._devices}
        if device == "board":
            hello = self.link.hello
            out: dict[str, Any] = {"url": self.link.url, "connected": self.link.is_up,
                                   "reconnects": self.link.reconnects, "host_rx": dict(self.link.decoder.stats)}
            if hello is not None:
                out.update(board=hello.board_name, firmware=hello.firmware_version, uid=hello.uid_hex)
            if self.link.is_up:
                for attr in (Attr.RX_FRAMES, Attr.RX_ERRORS, Attr.UPTIME_MS, Attr.SCANS):
                    frame = self._request(Msg.GET_ATTR, attr_body(CONST["BOARD_PIN"], attr), "get", "board")
                    out[attr.name.lower()] = parse_attr_value(frame.body)[2]
            return out
        pins, kind = self._target(device)
        dev = self._devices.get(device)
        out = {"kind": str(dev.kind if dev else KIND_CLASS[Kind(kind)]), "pins": pins}
        if dev is not None:
            out.update(model=dev.model, current_ma=dev.current_ma)
        for attr in (Attr.STATE, Attr.IS_OPEN, Attr.RAW, Attr.SERVO_US):
            frame = self._request(Msg.GET_ATTR, attr_body(pins[0], attr), "get", device)
            value = parse_attr_value(frame.body)[2]
            out[attr.name.lower()] = State(value).name.lower() if attr is Attr.STATE else value
        return out

    def _set_attributes(self, device: str, attrs: Mapping[str, Any]) -> None:
        if device == "power":  # which sensors a sub-task uses; the Uno cannot switch their supply
            for name, on in attrs.items():
                if name not in self._devices:
                    raise HalError(f"no device {name!r} on {self.robot.id}", op="set", device=name)
                (self._powered.add if on else self._powered.discard)(name)
            return
        settable = {"servo_us": Attr.SERVO_US, "echo_timeout_us": Attr.ECHO_TIMEOUT_US}
        for key, value in attrs.items():
            if key not in settable:
                raise HalError(f"attribute {key!r} cannot be set on {device}; settable: {', '.join(settable)}",
                               op="set", device=device)
            if device == "board":
                pin = CONST["BOARD_PIN"]
            else:
                pin = self._target(device)[0][0]
            self._request(Msg.SET_ATTR, struct.pack("<BBi", pin, settable[key], int(value)), "set", device)

    @contextmanager
    def lock(self) -> Iterator[Hal]:
        """Exclusive use of the board: the polling routine waits until the block ends."""
        with self._lock:
            self._request(Msg.LOCK, b"\x01", "lock", "board")
            try:
                yield self
            finally:
                if self.link.is_up:
                    self._request(Msg.LOCK, b"\x00", "lock", "board")


def make(robot: Robot, clock: Clock, *, world: Any = None, seed: int = 0) -> Hal:
    """Entry point ``serial`` (group ``ubswarm_mesh.hal``): the board at ``robot.url``."""
    return SerialHal(robot, clock)

