"""One fault type: what a run injects, and what the invariant checkers replay.

A :class:`Fault` happens at time ``t`` to ``robot`` (a robot id, or ``supervisor``):

* ``kill`` (also spelled :attr:`FaultKind.CRASH`): the process dies at once (``kill -9``) and
  says nothing; it is down until a ``restart``;
* ``partition``: the robot is cut off from every other until a ``heal``;
* ``cover`` / ``fail`` / ``restore`` a ``device`` of the robot (covered: it reads nothing;
  failed: it errors); ``device``: one failed or was covered, no more said (what a log knows).

``via`` is how a simulated run injects a device fault: a Command on the robot's ``cmd`` key,
as a user would, or straight into its HAL.  ``detail`` is free text for a report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

from .errors import FaultError, InvalidNameError
from .names import check_name

__all__ = ["FaultKind", "Fault", "DEVICE_KINDS", "INJECTED_KINDS"]


class FaultKind(StrEnum):
    KILL = "kill"  # the process died (kill -9): down until RESTART
    CRASH = "kill"  # the same: what a log calls it
    RESTART = "restart"
    PARTITION = "partition"  # cut off from every other: until HEAL
    HEAL = "heal"
    COVER = "cover"  # the device reads nothing until RESTORE
    FAIL = "fail"  # the device errors until RESTORE
    RESTORE = "restore"
    DEVICE = "device"  # a device failed or was covered; the robot lives on


DEVICE_KINDS = frozenset({FaultKind.COVER, FaultKind.FAIL, FaultKind.RESTORE})  # these name their device
INJECTED_KINDS = (FaultKind.COVER, FaultKind.FAIL, FaultKind.RESTORE, FaultKind.KILL)  # what a simulated run injects


@dataclass(frozen=True, slots=True)
class Fault:
    t: float
    robot: str
    kind: FaultKind
    device: str = ""
    detail: str = ""
    via: Literal["command", "hal"] = "command"

    def __post_init__(self) -> None:
        if type(self.t) not in (int, float) or not math.isfinite(self.t) or self.t < 0:
            raise FaultError(f"fault time must be a finite number >= 0 s, got {self.t!r}")
        try:
            object.__setattr__(self, "kind", FaultKind(self.kind))
        except ValueError:
            raise FaultError(f"fault kind {self.kind!r}: use one of {', '.join(k.value for k in FaultKind)}") from None
        try:
            check_name(self.robot, "robot id")
        except InvalidNameError as e:
            raise FaultError(f"fault {self.kind.value}: {e}") from None
        if self.kind in DEVICE_KINDS and not self.device:
            raise FaultError(f"fault {self.kind.value} on {self.robot}: name the device (e.g. device='cam')")
        if self.via not in ("command", "hal"):
            raise FaultError(f"fault via {self.via!r}: use 'command' or 'hal'")

    def describe(self) -> str:
        return f"{self.kind.value} {self.robot}" + (f".{self.device}" if self.device else "")
