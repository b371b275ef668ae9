"""Message codes and bodies of the serial protocol (docs/serial-protocol.md).

The codes are the generated enums of :mod:`.codes` (from ``firmware/protocol.def``,
the table the firmware's ``protocol.h`` is built from).  This module adds the
typed bodies: pure functions from bytes to frozen values and back, raising
:class:`~ubswarm_mesh.errors.FrameError` on a body that does not parse.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from ..errors import FrameError
from ..kb.model import DeviceClass
from .codes import CONST, Attr, BoardType, Err, Kind, Msg, Reason, State

__all__ = [
    "CONST",
    "Msg",
    "Err",
    "Kind",
    "State",
    "Attr",
    "BoardType",
    "Reason",
    "Hello",
    "ScanEntry",
    "ScanReport",
    "ErrorReply",
    "DeviceError",
    "KIND_CLASS",
    "CLASS_KIND",
    "BOARD_NAMES",
    "REQUESTS",
    "pin_body",
    "value_body",
    "attr_body",
    "parse_value",
    "parse_attr_value",
]

#: firmware device kind -> knowledge-base device class
KIND_CLASS: dict[Kind, DeviceClass] = {
    Kind.ULTRASONIC: DeviceClass.ULTRASONIC,
    Kind.SERVO: DeviceClass.SERVO,
    Kind.INFRARED: DeviceClass.INFRARED,
    Kind.SONAR: DeviceClass.SONAR,
}
#: knowledge-base class -> the firmware kind that drives it (arms and grippers are servos)
CLASS_KIND: dict[DeviceClass, Kind] = {
    DeviceClass.ULTRASONIC: Kind.ULTRASONIC,
    DeviceClass.SERVO: Kind.SERVO,
    DeviceClass.ARM: Kind.SERVO,
    DeviceClass.GRIPPER: Kind.SERVO,
    DeviceClass.INFRARED: Kind.INFRARED,
    DeviceClass.SONAR: Kind.SONAR,
}
#: board type code -> kb.boards name
BOARD_NAMES: dict[BoardType, str] = {
    BoardType.UNO: "uno",
    BoardType.MEGA2560: "mega2560",
    BoardType.DUE: "due",
    BoardType.MAX32: "max32",
}
REQUESTS = frozenset(m for m in Msg if m < Msg.OK)


def _enum(cls: type, value: int) -> int:
    try:
        return cls(value)  # type: ignore[no-any-return]
    except ValueError:
        return value


@dataclass(frozen=True, slots=True)
class Hello:
    """The handshake: what board this is, its firmware and its unique id."""

    board: int  # BoardType code
    protocol: int
    firmware: tuple[int, int, int]
    uid: bytes

    @property
    def board_name(self) -> str:
        return BOARD_NAMES.get(self.board, f"unknown-{self.board}")  # type: ignore[call-overload]

    @property
    def firmware_version(self) -> str:
        return ".".join(str(x) for x in self.firmware)

    @property
    def uid_hex(self) -> str:
        return self.uid.hex()

    @classmethod
    def parse(cls, body: bytes) -> Hello:
        n = 5 + CONST["UID_LEN"]
        if len(body) != n:
            raise FrameError(f"short: handshake body of {len(body)} bytes, expected {n}")
        return cls(board=_enum(BoardType, body[0]), protocol=body[1], firmware=(body[2], body[3], body[4]),
                   uid=bytes(body[5:]))

    def to_bytes(self) -> bytes:
        return bytes((int(self.board), self.protocol, *self.firmware)) + self.uid


@dataclass(frozen=True, slots=True)
class ScanEntry:
    pin: int
    kind: int  # Kind
    state: int  # State


@dataclass(frozen=True, slots=True)
class ScanReport:
    """The polling routine's inventory: per pin what was found and in what state."""

    reason: int  # Reason
    entries: tuple[ScanEntry, ...]

    @classmethod
    def parse(cls, body: bytes) -> ScanReport:
        if len(body) < 2:
            raise FrameError(f"short: scan report of {len(body)} bytes")
        count = body[1]
        if len(body) != 2 + 3 * count:
            raise FrameError(f"short: scan report says {count} entries but has {len(body) - 2} bytes of them")
        entries = tuple(
            ScanEntry(pin=body[2 + 3 * i], kind=_enum(Kind, body[3 + 3 * i]), state=_enum(State, body[4 + 3 * i]))
            for i in range(count)
        )
        return cls(reason=_enum(Reason, body[0]), entries=entries)

    def to_bytes(self) -> bytes:
        out = bytearray((int(self.reason), len(self.entries)))
        for e in self.entries:
            out += bytes((e.pin, int(e.kind), int(e.state)))
        return bytes(out)


@dataclass(frozen=True, slots=True)
class ErrorReply:
    error: int  # Err
    request: int  # Msg
    pin: int

    @classmethod
    def parse(cls, body: bytes) -> ErrorReply:
        if len(body) != 3:
            raise FrameError(f"short: error body of {len(body)} bytes, expected 3")
        return cls(error=_enum(Err, body[0]), request=_enum(Msg, body[1]), pin=body[2])


@dataclass(frozen=True, slots=True)
class DeviceError:
    pin: int
    kind: int
    error: int

    @classmethod
    def parse(cls, body: bytes) -> DeviceError:
        if len(body) != 3:
            raise FrameError(f"short: device-error body of {len(body)} bytes, expected 3")
        return cls(pin=body[0], kind=_enum(Kind, body[1]), error=_enum(Err, body[2]))


def pin_body(pin: int) -> bytes:
    return bytes((pin,))


def value_body(pin: int, value: int) -> bytes:
    return struct.pack("<Bi", pin, value)


def attr_body(pin: int, attr: int, value: int | None = None) -> bytes:
    return struct.pack("<BB", pin, attr) if value is None else struct.pack("<BBi", pin, attr, value)


def parse_value(body: bytes) -> tuple[int, int]:
    """(pin, value) of a READ's OK body."""
    if len(body) != 5:
        raise FrameError(f"short: read reply of {len(body)} bytes, expected 5")
    pin, value = struct.unpack("<Bi", body)
    return pin, value


def parse_attr_value(body: bytes) -> tuple[int, int, int]:
    """(pin, attr, value) of a GET_ATTR's OK body."""
    if len(body) != 6:
        raise FrameError(f"short: attribute reply of {len(body)} bytes, expected 6")
    pin, attr, value = struct.unpack("<BBi", body)
    return pin, attr, value
