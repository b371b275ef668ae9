"""One error tree for the whole library.

::

    UbswarmError
     ├── ConfigError            a fleet or mission file is wrong (names file, entry, fix)
     ├── NameError_             a swarm/robot/mission/sub-task name is not [A-Za-z0-9_-]+
     │     (exported as InvalidNameError; also a ValueError)
     ├── PlanningError          the planner was given something it cannot plan
     ├── BehaviourError         a mission names a behaviour that cannot be found or loaded
     ├── WireError              a message could not be decoded or validated
     │    └── DeadlineExpired   a realtime message arrived after its deadline
     ├── HalError               a hardware operation failed (open/close/read/write/...)
     │    ├── DeviceFailed      the device is known and has failed (or is covered)
     │    ├── NoSuchDevice      the robot has no device of that name
     │    ├── DeviceBusy        in use by the robot's current sub-task, or locked by another
     │    ├── InvalidHalRequest a remote HAL request's value, attributes or lease is wrong
     │    │     (also a ValueError)
     │    └── HalTimeoutError   the hardware (or a remote HAL) did not answer in time
     │                          (also TimeoutError)
     ├── FrameError             a serial frame was corrupt or truncated
     ├── EventLogError          a claims event-log line or record is malformed
     ├── MissingExtraError      a command needs an optional extra that is not installed
     │     (also an ImportError)
     ├── RequestError           a client's request cannot be carried out: an unknown
     │     mission or robot, a mode or speed the swarm does not take (also a ValueError)
     ├── MeshError              a Zenoh-level operation failed (translated at the edge)
     │    └── MeshTimeoutError  (also TimeoutError)
     ├── RecordingError         a recording (MCAP file) cannot be written or read (also a ValueError)
     └── FaultError             a fault to inject, or one that happened, is invalid (also a ValueError)

Foreign exceptions (zenoh, serial, tomllib, msgpack) are translated once, at
the boundary where they occur, and chained with ``from``.
"""

from __future__ import annotations

__all__ = [
    "UbswarmError",
    "ConfigError",
    "InvalidNameError",
    "PlanningError",
    "BehaviourError",
    "WireError",
    "DeadlineExpired",
    "HalError",
    "DeviceFailed",
    "NoSuchDevice",
    "DeviceBusy",
    "InvalidHalRequest",
    "HalTimeoutError",
    "FrameError",
    "EventLogError",
    "MissingExtraError",
    "RequestError",
    "MeshError",
    "MeshTimeoutError",
    "RecordingError",
    "FaultError",
]


class UbswarmError(Exception):
    """Base of every error this library raises on purpose."""


class ConfigError(UbswarmError, ValueError):
    """A knowledge-base file is invalid.

    ``str(err)`` is one line: ``<file>: <entry>: <what is wrong>; <how to fix>``.
    """

    def __init__(self, message: str, *, file: str | None = None, entry: str | None = None) -> None:
        self.file = file
        self.entry = entry
        self.reason = message
        parts = [p for p in (file, entry) if p]
        super().__init__(": ".join([*parts, message]))


class InvalidNameError(UbswarmError, ValueError):
    """A name used in a key expression contains characters outside [A-Za-z0-9_-]."""


class PlanningError(UbswarmError, ValueError):
    """The planner cannot work on its input (e.g. an unknown robot marked as failed)."""


class BehaviourError(UbswarmError, ValueError):
    """A behaviour name is unknown, or its factory cannot be imported or is not callable."""


class WireError(UbswarmError, ValueError):
    """A message on the wire is malformed, of an unknown schema, or inconsistent."""


class DeadlineExpired(WireError):
    """A realtime message was received after its deadline and must be dropped."""


class HalError(UbswarmError):
    """A HAL operation failed. ``op`` names it (open, close, read, write, get, set, lock)."""

    def __init__(self, message: str, *, op: str | None = None, device: str | None = None) -> None:
        self.op = op
        self.device = device
        super().__init__(message)


class DeviceFailed(HalError):
    """The device exists but has failed (broken, covered, unplugged)."""


class NoSuchDevice(HalError):
    """The robot has no device of that name (the fleet file's names, plus ``wheels`` and ``battery``)."""


class DeviceBusy(HalError):
    """A remote write was refused: the device is in use by the robot's current sub-task, or
    another client holds its lock. ``holder`` names the lock's owner (empty: the sub-task)."""

    def __init__(self, message: str, *, op: str | None = None, device: str | None = None, holder: str = "") -> None:
        self.holder = holder
        super().__init__(message, op=op, device=device)


class InvalidHalRequest(HalError, ValueError):
    """A remote HAL request is wrong in itself: its value, attributes or lease (the message says which)."""


class HalTimeoutError(HalError, TimeoutError):
    """The hardware did not answer in time."""


class FrameError(UbswarmError, ValueError):
    """A serial frame failed its length, CRC or framing check."""


class EventLogError(UbswarmError, ValueError):
    """A claims event-log record is invalid, or a log file has a corrupt line (names file and line)."""


class MissingExtraError(UbswarmError, ImportError):
    """A command needs an optional extra (e.g. ``sim``) whose packages are not installed.

    ``str(err)`` says which command, which packages are missing and the pip command that adds them.
    """

    def __init__(self, message: str, *, extra: str, missing: tuple[str, ...] = ()) -> None:
        self.extra = extra
        self.missing = missing
        super().__init__(message)


class RequestError(UbswarmError, ValueError):
    """A request to the swarm is wrong (:class:`ubswarm_mesh.Swarm`); the message names what and how to fix it."""


class MeshError(UbswarmError):
    """A Zenoh session or operation failed."""


class MeshTimeoutError(MeshError, TimeoutError):
    """A Zenoh query or wait did not complete in time."""


class RecordingError(UbswarmError, ValueError):
    """A recording (an MCAP file of ``ubswarm record``) cannot be written or read (names the file and why)."""


class FaultError(UbswarmError, ValueError):
    """A fault (what to inject, or what happened: :class:`ubswarm_mesh.faults.Fault`) is invalid."""
