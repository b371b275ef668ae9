"""Serial framing: COBS, CRC-16, version, sequence numbers; a pure, never-raising decoder.

On the wire one frame is::

    COBS( version | type | seq | body ... | crc_lo | crc_hi ) 0x00

The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no
final xor) over ``version | type | seq | body``.  COBS removes every 0x00
from the frame so 0x00 only ever delimits frames: a reader that lost its
place throws bytes away up to the next 0x00 and is in step again.

:class:`FrameDecoder` is pure (no I/O, no clock): ``feed(bytes)`` returns
the good frames and counts the bad ones per reason in ``stats``; it never
raises.  :func:`decode_frame` is the one-frame check that raises
:class:`~ubswarm_mesh.errors.FrameError`, which the decoder catches and
counts.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from ..errors import FrameError
from .codes import CONST

__all__ = [
    "Frame",
    "FrameDecoder",
    "crc16",
    "cobs_encode",
    "cobs_decode",
    "encode_frame",
    "decode_frame",
    "VERSION",
    "MAX_BODY",
    "MAX_ENCODED",
    "REASONS",
]

log = logging.getLogger(__name__)

VERSION = CONST["VERSION"]
MAX_BODY = CONST["MAX_BODY"]
HEADER_LEN = CONST["HEADER_LEN"]
CRC_LEN = CONST["CRC_LEN"]
MAX_ENCODED = CONST["MAX_ENCODED"]
MIN_RAW = HEADER_LEN + CRC_LEN

#: why a frame was rejected (keys of FrameDecoder.stats besides "frames")
REASONS = ("cobs", "short", "crc", "version", "oversized")


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded frame. ``type`` is the raw code (see :class:`.codes.Msg`)."""

    type: int
    seq: int
    body: bytes = b""
    version: int = VERSION


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE; ``crc16(b"123456789") == 0x29B1``."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def cobs_encode(data: bytes) -> bytes:
    """Consistent overhead byte stuffing: the result has no 0x00 byte."""
    out = bytearray()
    code_at = 0
    out.append(0)
    code = 1
    for byte in data:
        if byte == 0:
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
            continue
        out.append(byte)
        code += 1
        if code == 0xFF:
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; FrameError if ``data`` is not valid COBS."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise FrameError("COBS: a 0x00 byte inside a frame")
        end = i + code
        if end > n:
            raise FrameError(f"COBS: block of {code - 1} bytes runs past the frame end ({n - i - 1} left)")
        block = data[i + 1 : end]
        if 0 in block:
            raise FrameError("COBS: a 0x00 byte inside a frame")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(type_: int, seq: int, body: bytes = b"", *, version: int = VERSION) -> bytes:
    """The bytes to write for one frame, delimiter included."""
    if not 0 <= type_ <= 0xFF or not 0 <= seq <= 0xFF:
        raise ValueError(f"type and seq are bytes (0-255), got type={type_}, seq={seq}")
    if len(body) > MAX_BODY:
        raise ValueError(f"frame body of {len(body)} bytes is over the {MAX_BODY}-byte limit; split it")
    raw = bytes((version, type_, seq)) + bytes(body)
    crc = crc16(raw)
    return cobs_encode(raw + bytes((crc & 0xFF, crc >> 8))) + b"\x00"


def decode_frame(encoded: bytes) -> Frame:
    """One frame from its COBS bytes (no delimiter); FrameError naming the reason."""
    if len(encoded) > MAX_ENCODED:
        raise FrameError(f"oversized: {len(encoded)} encoded bytes, limit {MAX_ENCODED}")
    raw = cobs_decode(encoded)
    if len(raw) < MIN_RAW:
        raise FrameError(f"short: {len(raw)} bytes, a frame has at least {MIN_RAW}")
    if len(raw) > MIN_RAW + MAX_BODY:
        raise FrameError(f"oversized: body of {len(raw) - MIN_RAW} bytes, limit {MAX_BODY}")
    got = raw[-2] | (raw[-1] << 8)
    want = crc16(raw[:-2])
    if got != want:
        raise FrameError(f"crc: frame says {got:#06x}, contents give {want:#06x}")
    if raw[0] != VERSION:
        raise FrameError(f"version: frame is version {raw[0]}, this side speaks {VERSION}")
    return Frame(type=raw[1], seq=raw[2], body=bytes(raw[3:-2]), version=raw[0])


def _reason(exc: FrameError) -> str:
    text = str(exc)
    for reason in REASONS:
        if text.startswith(reason) or (reason == "cobs" and text.startswith("COBS")):
            return reason
    return "cobs"


@dataclass
class FrameDecoder:
    """Bytes in, frames out. Rejects and counts corrupt, truncated and oversized frames.

    ``stats`` counts good ``frames`` and each rejection reason of :data:`REASONS`;
    ``last_error`` keeps the last rejection's message.  Empty frames (two
    delimiters in a row) are ignored: a writer may send 0x00 to flush the line.
    """

    stats: dict[str, int] = field(default_factory=lambda: dict.fromkeys(("frames", *REASONS), 0))
    last_error: str | None = None
    _buf: bytearray = field(default_factory=bytearray, repr=False)
    _overflow: bool = field(default=False, repr=False)

    def feed(self, data: bytes) -> list[Frame]:
        frames: list[Frame] = []
        buf = self._buf
        start = 0
        while start <= len(data):
            end = data.find(0, start)
            chunk = data[start:] if end < 0 else data[start:end]
            if not self._overflow:
                buf += chunk
                if len(buf) > MAX_ENCODED:
                    self._overflow = True
                    buf.clear()
            if end < 0:
                break
            # a delimiter: the frame so far is complete
            if self._overflow:
                self._reject(FrameError(f"oversized: more than {MAX_ENCODED} encoded bytes before a delimiter"))
                self._overflow = False
            elif buf:
                try:
                    frames.append(decode_frame(bytes(buf)))
                    self.stats["frames"] += 1
                except FrameError as exc:
                    self._reject(exc)
            buf.clear()
            start = end + 1
        return frames

    @property
    def rejected(self) -> int:
        return sum(self.stats[r] for r in REASONS)

    def _reject(self, exc: FrameError) -> None:
        reason = _reason(exc)
        self.stats[reason] += 1
        self.last_error = str(exc)
        log.debug("frame rejected (%s): %s", reason, exc)
