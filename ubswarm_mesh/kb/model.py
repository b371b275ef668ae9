"""Typed, immutable objects of the knowledge base (fleets and missions).

Files are parsed and validated by :mod:`ubswarm_mesh.kb.loader`; everything
else in the library works on these values only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

__all__ = [
    "DeviceClass",
    "WorkType",
    "Device",
    "Pose",
    "Robot",
    "GatewaySpec",
    "Fleet",
    "SubTask",
    "Gains",
    "Mission",
    "WORK_DEVICES",
]


class DeviceClass(StrEnum):
    """What a device is, as the polling routine classifies it."""

    ULTRASONIC = "ultrasonic"  # digital/PWM pin (URM V3.2, PING)
    SONAR = "sonar"  # analog pin
    INFRARED = "infrared"  # analog pin
    ENCODER = "encoder"  # interrupt pins
    CAMERA = "camera"  # not on a pin: a serial/USB camera module
    SERVO = "servo"  # wheel servo, digital/PWM pin
    ARM = "arm"  # n-DoF arm: one servo per DoF, digital/PWM pins
    GRIPPER = "gripper"  # gripper servo, digital/PWM pin
    BUTTON = "button"  # the poll trigger wired to an interrupt pin


class WorkType(StrEnum):
    """Kinds of work a sub-task involves (a sub-task may mix several)."""

    NAVIGATION = "navigation"
    MANIPULATION = "manipulation"
    SENSING = "sensing"


# Which device classes draw current for each kind of work (RUTA rates).
WORK_DEVICES: dict[WorkType, frozenset[DeviceClass]] = {
    WorkType.NAVIGATION: frozenset({DeviceClass.SERVO}),
    WorkType.MANIPULATION: frozenset({DeviceClass.ARM, DeviceClass.GRIPPER}),
    WorkType.SENSING: frozenset(
        {DeviceClass.ULTRASONIC, DeviceClass.SONAR, DeviceClass.INFRARED, DeviceClass.CAMERA}
    ),
}


@dataclass(frozen=True, slots=True)
class Device:
    """One component attached to a board."""

    name: str
    kind: DeviceClass
    model: str
    pins: tuple[int, ...]  # board pin numbers (see kb.boards); empty for bus devices
    current_ma: float  # drawn while in use
    dof: int = 1  # arms: degrees of freedom


@dataclass(frozen=True, slots=True)
class Pose:
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0  # radians


@dataclass(frozen=True, slots=True)
class Robot:
    """r_i = (id, w_i, Prem_i) plus what the knowledge base knows of it."""

    id: str
    board: str  # a key of kb.boards.BOARDS
    url: str  # "virtual", "/dev/ttyACM0", "socket://host:port", "rfc2217://..."
    slip: float  # w_i, wheel-slip factor (1.0 = no slip; larger slips more)
    battery_mah: float  # Prem_i, remaining charge
    capacity_mah: float  # full charge
    devices: tuple[Device, ...] = ()
    pose: Pose = field(default_factory=Pose)
    speed_mps: float = 0.2  # cruise speed, for travel-time estimates

    def has(self, kind: DeviceClass) -> bool:
        return any(d.kind == kind for d in self.devices)

    def device_kinds(self) -> frozenset[DeviceClass]:
        return frozenset(d.kind for d in self.devices)

    def draw_ma(self, work: WorkType) -> float:
        """Current this robot's own devices draw for ``work`` (mA); 0 if none."""
        kinds = WORK_DEVICES[work]
        return float(sum(d.current_ma for d in self.devices if d.kind in kinds))


@dataclass(frozen=True, slots=True)
class GatewaySpec:
    """A process that runs several robots on one Zenoh session (one certificate for all of them)."""

    id: str
    robots: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class Fleet:
    name: str
    robots: tuple[Robot, ...]
    source: str = "<memory>"
    # the identities that may send commands and mission specs (one TLS certificate each)
    operators: tuple[str, ...] = ("operator",)
    routers: tuple[str, ...] = ("router",)
    gateways: tuple[GatewaySpec, ...] = ()  # as listed; none listed = one implied gateway of every robot
    # lying members tolerated (None: default_liars); see docs/threat-model.md
    liars: int | None = None

    def robot(self, rid: str) -> Robot:
        for r in self.robots:
            if r.id == rid:
                return r
        raise KeyError(rid)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.robots)

    @property
    def tolerated_liars(self) -> int:
        return default_liars(len(self.robots)) if self.liars is None else self.liars


def default_liars(n: int) -> int:
    """Lying members a fleet of ``n`` tolerates by default: the most for which the honest robots
    alone can still finish work, (n - 1) // 3 (one from four robots up, two from seven).  A relayed
    claim or spec then needs liars + 1 relayers and a finish ``ceil((n + liars + 1) / 2)``
    acceptances (``coordinator.Params.done_quorum``)."""
    return (n - 1) // 3


@dataclass(frozen=True, slots=True)
class SubTask:
    """v_j = (type, ts_j, rate_j) plus location, ordering and needs."""

    id: str
    work: frozenset[WorkType]
    duration_s: float  # ts_j
    # Current drawn by the devices the sub-task uses, per kind of work (mA).
    # None: use the robot's own devices' draw for that kind of work.
    rate_act_ma: float | None = None
    rate_servo_ma: float | None = None
    rate_sens_ma: float | None = None
    location: tuple[float, float] | None = None  # metres; None -> d_ij = 1
    after: tuple[str, ...] = ()  # sub-tasks that must finish first
    requires: frozenset[DeviceClass] = frozenset()  # device classes a robot must have
    robots: int = 1  # robots needed at once (e.g. a heavy pull)
    allowed: tuple[str, ...] = ()  # robot ids allowed; empty = any
    announced_at: float | None = None  # t_j; None = part of the initial plan (priority 1)
    behaviour: str | None = None  # the behaviour that carries it out; None: [scenario] behaviours, else generic
    params: tuple[tuple[str, object], ...] = ()  # the behaviour's parameters ([subtask.params], sorted)

    def param(self, name: str, default: object = None) -> object:
        return dict(self.params).get(name, default)


@dataclass(frozen=True, slots=True)
class Gains:
    u1: float = 0.05  # priority growth per second after announcement (eq. 5)
    u2: float = 1.0  # utility weighting gain (eq. 6)
    K: int = 10  # planner trials (Algorithm 1)
    t_out: float = 2.0  # bid window, seconds of mission time (Algorithm 2)


@dataclass(frozen=True, slots=True)
class Mission:
    id: str
    task: str  # human name of the task T
    subtasks: tuple[SubTask, ...]
    gains: Gains = field(default_factory=Gains)
    budget_s: float = 600.0  # t'_m: each robot's total time budget for its sub-tasks
    robots: tuple[str, ...] = ()  # robot ids taking part; empty = the whole fleet
    scenario: str | None = None  # simulator scenario name (sim/scenarios), if any
    params: tuple[tuple[str, object], ...] = ()  # free scenario parameters (sorted)
    source: str = "<memory>"
    fleet: str | None = None  # the fleet file this mission is meant for, as written in it

    def subtask(self, sid: str) -> SubTask:
        for s in self.subtasks:
            if s.id == sid:
                return s
        raise KeyError(sid)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(s.id for s in self.subtasks)

    def param(self, name: str, default: object = None) -> object:
        return dict(self.params).get(name, default)
