"""A link to one board: the port (by URL), a reader thread, request/response, reconnect.

:class:`BoardLink` owns the I/O; the byte parsing is :class:`.framing.FrameDecoder`'s.
It opens the port with :func:`serial.serial_for_url` (a device path, ``socket://``,
``rfc2217://``, ``loop://``), then handshakes: it sends HELLO every ``retry_s`` until the
board answers or ``reset_s`` has passed, which waits out the reset an Uno does when its
port is opened.  Requests carry sequence numbers 1..255; a reply is matched by its
sequence, and a request with no reply within ``timeout_s`` raises
:class:`~ubswarm_mesh.errors.HalTimeoutError`.

When the port fails (the board is unplugged, the simulator dies) the link goes *down*:
pending requests fail, listeners hear ``("down", reason)``, and, unless closed, the link
tries to reopen the same URL every ``reconnect_s``; a board that answers the handshake
again brings it back *up* (listeners hear ``("up", Hello)``).  Asynchronous reports reach
listeners as ``("report", Frame)``.  Serial exceptions are translated to
:class:`~ubswarm_mesh.errors.HalError` here, once.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import serial

from ..errors import HalError, HalTimeoutError
from .framing import Frame, FrameDecoder, encode_frame
from .protocol import CONST, Err, ErrorReply, Hello, Msg

__all__ = ["BoardLink", "BoardError", "Listener"]

log = logging.getLogger(__name__)

Listener = Callable[[str, Any], None]

# What a port raises when its line fails.  TypeError/AttributeError: pyserial's fd is gone
# because another thread closed the port between our look-up and the call (its select()
# is then handed None); on either side, reader or writer, that is the same lost board.
_LINE_ERRORS = (serial.SerialException, OSError, TypeError, AttributeError)


class BoardError(HalError):
    """The board answered a request with ERROR; ``code`` is the :class:`.codes.Err`."""

    def __init__(self, message: str, *, code: int, op: str | None = None, device: str | None = None) -> None:
        self.code = code
        super().__init__(message, op=op, device=device)


class _Pending:
    __slots__ = ("event", "frame")

    def __init__(self) -> None:
        self.event = threading.Event()
        self.frame: Frame | None = None


class BoardLink:
    def __init__(
        self,
        url: str,
        *,
        baudrate: int = CONST["BAUD"],
        timeout_s: float = 2.0,
        reset_s: float = 4.0,
        retry_s: float = 0.25,
        reconnect: bool = True,
        reconnect_s: float = 0.5,
    ) -> None:
        self.url = url
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.reset_s = reset_s
        self.retry_s = retry_s
        self.reconnect = reconnect
        self.reconnect_s = reconnect_s
        self.decoder = FrameDecoder()
        self.hello: Hello | None = None
        self.reconnects = 0
        self._port: serial.SerialBase | None = None
        self._write_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._pending: dict[int, _Pending] = {}
        self._seq = 0
        self._listeners: list[Listener] = []
        self._closing = threading.Event()
        self._up = threading.Event()
        self._reader: threading.Thread | None = None
        self._reconnector: threading.Thread | None = None

    # --- public ------------------------------------------------------------
    @property
    def is_up(self) -> bool:
        return self._up.is_set()

    def add_listener(self, fn: Listener) -> None:
        self._listeners.append(fn)

    def open(self) -> Hello:
        """Open the port and handshake; HalError / HalTimeoutError if the board is not there."""
        self._closing.clear()
        return self._connect()

    def close(self) -> None:
        self._closing.set()
        self._drop_port()
        self._up.clear()
        for t in (self._reader, self._reconnector):
            if t is not None and t is not threading.current_thread():
                t.join(timeout=2.0)
        self._fail_pending("link closed")

    def wait_up(self, timeout: float) -> bool:
        return self._up.wait(timeout)

    def request(self, type_: Msg, body: bytes = b"", *, timeout: float | None = None, op: str | None = None,
                device: str | None = None) -> Frame:
        """Send one request; its OK frame, or BoardError (ERROR), HalTimeoutError, HalError (link down)."""
        if not self._up.is_set() and type_ is not Msg.HELLO:
            raise HalError(f"board at {self.url} is not connected (lost or not opened)", op=op, device=device)
        frame = self._exchange(type_, body, timeout if timeout is not None else self.timeout_s, op, device)
        if frame.type == Msg.ERROR:
            err = ErrorReply.parse(frame.body)
            name = Err(err.error).name if err.error in Err._value2member_map_ else str(err.error)
            raise BoardError(f"board at {self.url}: {type_.name} pin {err.pin} failed: {name}", code=err.error,
                             op=op, device=device)
        return frame

    def send_raw(self, data: bytes) -> None:
        """Write bytes as they are (tests and benches inject noise with this)."""
        self._write(data)

    # --- internals -------------------------------------------------------------
    def _connect(self) -> Hello:
        try:
            port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.05, write_timeout=2.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise HalError(f"cannot open board at {self.url}: {exc}", op="open") from exc
        with self._state_lock:
            self._port = port
        self.decoder = FrameDecoder()
        self._reader = threading.Thread(target=self._read_loop, args=(port,), name=f"serial-reader {self.url}",
                                        daemon=True)
        self._reader.start()
        try:
            self._write(b"\x00")  # end whatever half frame the board holds
            hello = self._handshake()
        except HalError:
            self._drop_port()
            raise
        self.hello = hello
        self._up.set()
        log.info("board at %s: %s firmware %s id %s", self.url, hello.board_name, hello.firmware_version, hello.uid_hex)
        return hello

    def _handshake(self) -> Hello:
        deadline = time.monotonic() + self.reset_s
        while True:
            try:
                frame = self._exchange(Msg.HELLO, b"", self.retry_s, "open", None)
            except HalTimeoutError:
                if time.monotonic() >= deadline:
                    raise HalTimeoutError(
                        f"no handshake from a board at {self.url} within {self.reset_s:.1f} s; is the "
                        "ubswarm firmware on it (ubswarm flash) and the baud rate "
                        f"{self.baudrate}?", op="open") from None
                continue
            if frame.type != Msg.OK:
                raise HalError(f"board at {self.url} refused the handshake", op="open")
            return Hello.parse(frame.body)

    def _next_seq(self) -> int:
        with self._state_lock:
            for _ in range(255):
                self._seq = self._seq % 255 + 1
                if self._seq not in self._pending:
                    return self._seq
        raise HalError(f"board at {self.url}: 255 requests outstanding", op="write")

    def _exchange(self, type_: int, body: bytes, timeout: float, op: str | None, device: str | None) -> Frame:
        seq = self._next_seq()
        pending = _Pending()
        with self._state_lock:
            self._pending[seq] = pending
        try:
            # a leading 0x00 ends any half frame that line noise left in the board's decoder
            self._write(b"\x00" + encode_frame(int(type_), seq, body), op=op, device=device)
            if not pending.event.wait(timeout):
                raise HalTimeoutError(
                    f"board at {self.url} did not answer {Msg(type_).name} (seq {seq}) within {timeout:.2f} s",
                    op=op, device=device)
        finally:
            with self._state_lock:
                self._pending.pop(seq, None)
        if pending.frame is None:
            raise HalError(f"board at {self.url} was lost during {Msg(type_).name}", op=op, device=device)
        return pending.frame

    def _write(self, data: bytes, *, op: str | None = "write", device: str | None = None) -> None:
        with self._state_lock:
            port = self._port
        if port is None:
            raise HalError(f"board at {self.url} is not connected", op=op, device=device)
        try:
            with self._write_lock:
                port.write(data)
        except _LINE_ERRORS as exc:
            self._lost(port, exc)
            raise HalError(f"board at {self.url}: write failed: {exc}", op=op, device=device) from exc

    def _read_loop(self, port: serial.SerialBase) -> None:
        while not self._closing.is_set():
            try:
                data = port.read(port.in_waiting or 1)
            except _LINE_ERRORS as exc:
                self._lost(port, exc)
                return
            if not data:
                continue
            for frame in self.decoder.feed(data):
                self._dispatch(frame)

    def _dispatch(self, frame: Frame) -> None:
        if frame.type in (Msg.OK, Msg.ERROR):
            with self._state_lock:
                pending = self._pending.get(frame.seq)
            if pending is None:
                log.debug("board at %s: reply seq %d matches no request (late, dropped)", self.url, frame.seq)
                return
            pending.frame = frame
            pending.event.set()
            return
        if frame.type >= Msg.BOOT:
            self._notify("report", frame)
            return
        log.debug("board at %s: unexpected frame type %#x dropped", self.url, frame.type)

    def _notify(self, what: str, detail: Any) -> None:
        for fn in list(self._listeners):
            try:
                fn(what, detail)
            except Exception:  # a listener's bug must not kill the reader
                log.exception("serial link listener failed on %s", what)

    def _drop_port(self) -> None:
        with self._state_lock:
            port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _fail_pending(self, why: str) -> None:
        with self._state_lock:
            pending = list(self._pending.values())
        for p in pending:
            p.event.set()  # frame stays None: the waiter raises "lost"

    def _lost(self, port: serial.SerialBase, exc: BaseException) -> None:
        with self._state_lock:
            if self._port is not port:
                return  # already handled, or an old port
            # down before the port closes: a request that fails on the closed port then finds the
            # board lost (a failed device), not an error of the line
            was_up = self._up.is_set()
            self._up.clear()
        self._drop_port()
        self._fail_pending(str(exc))
        if self._closing.is_set():
            return
        log.warning("board at %s lost: %s", self.url, exc)
        if was_up:
            self._notify("down", str(exc))
        if self.reconnect and (self._reconnector is None or not self._reconnector.is_alive()):
            self._reconnector = threading.Thread(target=self._reconnect_loop, name=f"serial-reconnect {self.url}",
                                                 daemon=True)
            self._reconnector.start()

    def _reconnect_loop(self) -> None:
        while not self._closing.wait(self.reconnect_s):
            try:
                hello = self._connect()
            except HalError as exc:
                log.debug("board at %s: reconnect failed: %s", self.url, exc)
                continue
            self.reconnects += 1
            self._notify("up", hello)
            return
