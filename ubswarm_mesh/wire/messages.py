"""Typed, immutable wire messages (docs/design.md "Wire format").

One Zenoh sample carries one :class:`Envelope` whose ``body`` is one of the
message records below.  The codec (:mod:`ubswarm_mesh.wire.codec`) turns them
into plain MessagePack maps (``msgpack.unpackb`` in any tool decodes them) and
validates everything on the way back.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum, StrEnum

from ..kb.model import Mission

__all__ = [
    "SCHEMA_VERSION",
    "Kind",
    "Category",
    "Priority",
    "RobotState",
    "DeviceState",
    "Mode",
    "CallReason",
    "Envelope",
    "HeldClaim",
    "Status",
    "UtilityValue",
    "Utility",
    "DeviceReport",
    "Devices",
    "Action",
    "Command",
    "EventType",
    "Event",
    "Bid",
    "ClaimState",
    "Claim",
    "Seal",
    "MissionSpec",
    "SubtaskProgress",
    "Progress",
    "Round",
    "RangeReading",
    "Scan",
    "SightingBasis",
    "Sighting",
    "SyncKind",
    "Sync",
    "Outcome",
    "HandOver",
    "UtilitySample",
    "Record",
    "HalOp",
    "HalCode",
    "HalRequest",
    "HalReply",
    "Body",
    "BODY_TYPES",
    "RUN_SCOPED",
]

SCHEMA_VERSION = 1


class Kind(StrEnum):
    """Message kinds: command, document, event, request-reply (as in the UBSwarm paper)."""

    COMMAND = "command"
    DOCUMENT = "document"
    EVENT = "event"
    REQUEST_REPLY = "request_reply"


class Category(StrEnum):
    """Message categories: simple (small, low delay), realtime (deadline), stream (rate)."""

    SIMPLE = "simple"
    REALTIME = "realtime"
    STREAM = "stream"


class Priority(IntEnum):
    """Zenoh's priorities (1 highest .. 7 lowest); raise a message's priority to deliver it first."""

    REAL_TIME = 1
    INTERACTIVE_HIGH = 2
    INTERACTIVE_LOW = 3
    DATA_HIGH = 4
    DATA = 5
    DATA_LOW = 6
    BACKGROUND = 7


class RobotState(StrEnum):
    IDLE = "idle"
    REASONING = "reasoning"
    AUCTIONING = "auctioning"
    NAVIGATING = "navigating"
    WORKING = "working"
    FAILED = "failed"


class DeviceState(StrEnum):
    OK = "ok"
    FAILED = "failed"
    COVERED = "covered"
    ABSENT = "absent"


class Mode(StrEnum):
    DECENTRALIZED = "decentralized"
    CENTRALIZED = "centralized"


@dataclass(frozen=True, slots=True)
class HeldClaim:
    mission: str
    subtask: str
    epoch: int


@dataclass(frozen=True, slots=True)
class Status:
    robot: str
    state: RobotState
    x: float
    y: float
    theta: float
    battery_mah: float
    slip: float
    mode: Mode = Mode.DECENTRALIZED
    held: tuple[HeldClaim, ...] = ()
    devices: tuple[tuple[str, DeviceState], ...] = ()  # (device name, state)
    services: tuple[tuple[str, float], ...] = ()  # (service, mean response ms)
    dropped: int = 0  # malformed messages this proxy dropped so far
    speed: float = 1.0  # this proxy's clock speed-up (mission time / wall time)
    suspects: tuple[str, ...] = ()  # robots this one leaves out of auctions (they overran a sub-task)


@dataclass(frozen=True, slots=True)
class UtilityValue:
    mission: str
    subtask: str
    utility: float  # eq. 6
    fitness: float  # eq. 6 with priority 1: the tie-break when priorities are equal
    run: str = ""  # the run of its mission (MissionSpec.run): a message of another run does not count


@dataclass(frozen=True, slots=True)
class Utility:
    robot: str
    values: tuple[UtilityValue, ...]


@dataclass(frozen=True, slots=True)
class DeviceReport:
    name: str
    pin: int  # -1 for devices not on a pin (bus camera)
    kind: str  # DeviceClass value
    model: str
    state: DeviceState
    current_ma: float = 0.0


@dataclass(frozen=True, slots=True)
class Devices:
    robot: str
    devices: tuple[DeviceReport, ...]
    scan: int = 0  # scan counter of the polling routine


class Action(StrEnum):
    ASSIGN = "assign"  # supervisor -> robot: take (mission, subtask) at epoch
    RELEASE = "release"  # stop working on (mission, subtask)
    FAIL_DEVICE = "fail_device"  # fault injection: args {"device": name}
    COVER_DEVICE = "cover_device"
    RESTORE_DEVICE = "restore_device"
    STOP = "stop"  # stop the mission on this robot
    KILL = "kill"  # fault injection: the proxy crashes (stops at once, says nothing)
    DRAIN_BATTERY = "drain_battery"  # fault injection: args {"mah": remaining charge, default 0}
    REMOVE = "remove"  # the operator takes the robot out of service: args {"reassign": "1"|"0"}
    ADD = "add"  # back in service after a remove
    RESTORE = "restore"  # the operator clears a suspect: args {"robot": id} (sent to every robot)
    FORGET = "forget"  # delete a finished mission's record (`ubswarm mission rm`)
    PING = "ping"  # request-reply liveness / response-time probe


@dataclass(frozen=True, slots=True)
class Command:
    target: str
    action: Action
    mission: str = ""
    subtask: str = ""
    epoch: int = 0
    args: tuple[tuple[str, str], ...] = ()


class EventType(StrEnum):
    SENSOR_FAILED = "sensor_failed"
    SUBTASK_DONE = "subtask_done"
    STUCK = "stuck"
    HELP = "help"  # a holder calls for an extra robot
    JOINED = "joined"
    LEFT = "left"
    LOST_CLAIM = "lost_claim"  # a returning proxy learned its claim moved on
    ERROR = "error"
    # older peers' free-text coordination ("x=<m> y=<m> [final]", "gripped slot=k"), still decoded;
    # the shipped behaviours send the typed Sighting and Sync on robot/<rid>/team instead
    DETECTED = "detected"
    SYNC = "sync"
    BOARD_LOST = "board_lost"  # the robot's board went away (unplugged, powered off); detail: why
    BOARD_BACK = "board_back"  # it answered again; detail: "<board> firmware <version> id <uid>"
    SUSPECT = "suspect"  # a holder overran a sub-task: left out of auctions until restored; detail: its id


@dataclass(frozen=True, slots=True)
class Event:
    robot: str
    event: EventType
    mission: str = ""
    subtask: str = ""
    detail: str = ""
    run: str = ""  # the run of its mission (MissionSpec.run): a message of another run does not count


@dataclass(frozen=True, slots=True)
class Bid:
    robot: str
    mission: str
    subtask: str
    utility: float
    fitness: float
    available: bool = True  # False: the robot declines (busy, lacks devices, failed)
    veto: bool = False  # the bidder refuses the call (see coordinator.bid_from)
    done_epoch: int = 0  # the bidder accepted a finish of this sub-task at this epoch
    done_holders: tuple[str, ...] = ()  # ... by these holders
    held_epoch: int = 0  # the epoch of the claim the bidder knows (a veto of a finish: the caller re-reads it)
    run: str = ""  # the run of its mission (MissionSpec.run): a message of another run does not count


class ClaimState(StrEnum):
    HELD = "held"
    RELEASED = "released"  # no holder; an auction follows
    DONE = "done"


@dataclass(frozen=True, slots=True)
class Claim:
    mission: str
    subtask: str
    holders: tuple[str, ...]  # several for multi-robot sub-tasks (pull)
    utility: float
    epoch: int  # strictly increases at every hand-over of this sub-task
    state: ClaimState = ClaimState.HELD
    by: str = ""  # the robot that decided this holder set (its round's caller); "" for the supervisor's
    bids: tuple[Bid, ...] = ()  # that round's bids: every receiver checks the holders follow from them
    counted: bool = False  # a DONE whose writer counted a majority's acceptances (else: its own acceptance)
    run: str = ""  # the run of its mission (MissionSpec.run): a message of another run does not count


@dataclass(frozen=True, slots=True)
class Seal:
    """The issuer's signature of a mission spec (security/signing.py): whoever relays the spec
    relays the seal, and every robot checks it against the fleet CA."""

    cert: str  # the issuer's certificate (DER, base64): signed by the fleet CA, CN <id>.<swarm>
    sig: str  # its key's signature (base64) of the spec without the seal


@dataclass(frozen=True, slots=True)
class MissionSpec:
    mission: Mission
    mode: Mode = Mode.DECENTRALIZED
    started_at: float = 0.0  # mission clock time at which the task began (t = 0)
    speed: float = 1.0  # the run's clock speed-up; proxies on another speed refuse the mission
    stopped: bool = False  # `ubswarm mission stop` republishes the spec with this set
    # the run's identity, a nonce drawn at `mission start` (freshness.new_run_id): every message about
    # the mission carries it, so nothing from an earlier run of the same mission id counts ("": none)
    run: str = ""
    seal: Seal | None = None  # with --secure: the supervisor's or an operator's signature (None: plain mode)


@dataclass(frozen=True, slots=True)
class SubtaskProgress:
    subtask: str
    fraction: float  # 0..1
    done: bool = False


@dataclass(frozen=True, slots=True)
class Progress:
    mission: str
    subtasks: tuple[SubtaskProgress, ...]
    complete: bool = False
    run: str = ""  # the run of its mission (MissionSpec.run): a message of another run does not count


class CallReason(StrEnum):
    """Why a call for bids (an auction round) is made: a Call, a Round and a HandOver carry it."""

    CRASH = "crash"  # the auctioneer: a sub-task's holders died
    UNASSIGNED = "unassigned"  # the auctioneer: nobody holds a sub-task that is due
    PLAN = "plan"  # the auctioneer gathers every robot's bids for the first plan
    DONE = "done"  # a holder asks the others to confirm its finish
    HELP = "help"  # a holder calls for an extra robot
    SENSOR_FAILED = "sensor_failed"  # a holder hands over: a device its sub-task needs failed
    BEHAVIOUR_MISSING = "behaviour_missing"  # a holder hands over: it cannot load the behaviour
    RELEASED = "released"  # an operator released it
    REMOVED = "removed"  # the operator took the holder out of service
    INITIAL = "initial"  # a HandOver only: the first claim of a sub-task, made by the plan
    OVERRUN = "overrun"  # the auctioneer: a holder kept a sub-task far past its duration, unfinished


@dataclass(frozen=True, slots=True)
class Round:
    mission: str
    subtask: str
    caller: str
    reason: str  # a CallReason's value (a plain str on the wire: a newer peer's reason still decodes)
    bids: tuple[Bid, ...]
    winner: str  # "" when nobody was fit
    epoch: int
    timeouts: tuple[str, ...] = ()  # live peers that did not answer in t_out
    latency_ms: float = 0.0
    run: str = ""  # the run of its mission (MissionSpec.run): a message of another run does not count


@dataclass(frozen=True, slots=True)
class RangeReading:
    """One range reading of a robot's sensor, with where the sensor pointed (robot frame)."""

    sensor: str  # device name
    range_m: float  # >= max_range_m: no echo
    max_range_m: float
    x: float = 0.0  # mount: metres ahead of the robot's centre
    y: float = 0.0  # metres to its left
    angle: float = 0.0  # beam direction relative to the heading (rad)
    sigma_m: float = 0.0  # the sender's noise estimate (0: unknown)
    half_cone: float = 0.0  # half the beam width (rad); a wide beam reads the nearest echo in it


@dataclass(frozen=True, slots=True)
class Scan:
    """A robot's range readings of one control tick at its *estimated* pose (mapping stream)."""

    robot: str
    t: float  # mission-clock time of the readings
    x: float
    y: float
    theta: float
    cov: tuple[float, ...] = ()  # pose covariance, 3 x 3 row-major (x, y, theta), or empty
    readings: tuple[RangeReading, ...] = ()
    zeros: int = 0  # zero readings (the URM fault) refused by the robot so far


class SightingBasis(StrEnum):
    """What a :class:`Sighting`'s position rests on."""

    CAMERA = "camera"  # one frame's detection
    ESTIMATE = "estimate"  # the robot's estimate from its own sightings (a detect sub-task's result)
    GRIP = "grip"  # measured by the robot's gripper as it took hold
    MOVED = "moved"  # where the robots pulling it have moved it, by their encoders


@dataclass(frozen=True, slots=True)
class Sighting:
    """Where a robot saw (or measured) its mission's target, in world metres by its own pose estimate."""

    robot: str
    mission: str
    subtask: str
    x: float
    y: float
    basis: SightingBasis = SightingBasis.CAMERA
    confidence: float = 0.0  # the detector's, for camera sightings
    run: str = ""  # the run of its mission (MissionSpec.run): a message of another run does not count

    @property
    def final(self) -> bool:
        """An estimate of where the target is now, not one frame's detection."""
        return self.basis is not SightingBasis.CAMERA


class SyncKind(StrEnum):
    """Where a robot is in work shared with co-workers (the rescue's grip and pull)."""

    MOVING = "moving"  # it started a sub-task: it no longer stands where it said
    PARKED = "parked"  # it stopped and stands at (x, y)
    GRIPPED = "gripped"  # it holds the target at ``slot``
    RELEASED = "released"  # it let go (to take hold again elsewhere)
    PULLED = "pulled"  # its encoders show the sub-task's distance pulled


@dataclass(frozen=True, slots=True)
class Sync:
    """One robot's step in work shared with its co-workers of a mission."""

    robot: str
    mission: str
    subtask: str
    kind: SyncKind
    slot: int = -1  # GRIPPED: the place around the target it holds (-1: none)
    x: float = 0.0  # PARKED: where it stands, by its own estimate (m)
    y: float = 0.0
    run: str = ""  # the run of its mission (MissionSpec.run): a message of another run does not count


class Outcome(StrEnum):
    COMPLETE = "complete"  # every sub-task done
    STOPPED = "stopped"  # `ubswarm mission stop` (or a stop command) ended it first


@dataclass(frozen=True, slots=True)
class HandOver:
    """One change of a sub-task's holders, as the recording proxy saw it."""

    t: float  # mission time
    subtask: str
    epoch: int
    holders: tuple[str, ...]
    state: ClaimState
    reason: str = ""  # the round's CallReason when an auction made it (INITIAL for the first plan)
    caller: str = ""  # who ran that round (or wrote the claim)


@dataclass(frozen=True, slots=True)
class UtilitySample:
    t: float  # mission time
    utility: float  # team utility: the sum of the current holders' claimed utilities


@dataclass(frozen=True, slots=True)
class Record:
    """A finished or stopped mission, answered on ``mission/<mid>/record`` until deleted."""

    mission: str
    task: str
    mode: Mode
    outcome: Outcome
    started_at: float  # mission clock at t = 0
    ended_at: float  # mission clock at the end
    subtasks: tuple[str, ...]
    handovers: tuple[HandOver, ...] = ()
    utility: tuple[UtilitySample, ...] = ()
    writer: str = ""  # the proxy that answers with this record
    speed: float = 1.0
    run: str = ""  # the run of its mission (MissionSpec.run): a message of another run does not count


class HalOp(StrEnum):
    """The remote HAL's operations (the HAL's seven, with lock split into lock and unlock)."""

    OPEN = "open"  # the device is there and usable: answers its scan entry
    CLOSE = "close"  # the caller is done with it: a drive stops, a sensor powers off, its lock ends
    READ = "read"
    WRITE = "write"
    GET = "get"  # get attributes
    SET = "set"  # set attributes
    LOCK = "lock"  # take or renew the device's lock for lease_s seconds
    UNLOCK = "unlock"


class HalCode(StrEnum):
    """A remote HAL reply's outcome; each error names a class of the HAL's error tree."""

    OK = "ok"
    HAL_ERROR = "hal_error"  # HalError
    DEVICE_FAILED = "device_failed"  # DeviceFailed
    NO_DEVICE = "no_device"  # NoSuchDevice
    BUSY = "busy"  # DeviceBusy: in use by the current sub-task, or locked by another client
    TIMEOUT = "timeout"  # HalTimeoutError
    BAD_REQUEST = "bad_request"  # InvalidHalRequest: the request itself is wrong (value, attributes, lease)


@dataclass(frozen=True, slots=True)
class HalRequest:
    """A get on ``robot/<robot>/hal/<device>``; reads travel realtime, with a deadline."""

    robot: str
    device: str
    op: HalOp
    client: str  # who asks: its liveliness token is client/<client>, and it owns the locks it takes
    value: object = ""  # write: the value (wheels: [v, omega])
    attrs: tuple[tuple[str, object], ...] = ()  # set: the attributes
    lease_s: float = 0.0  # lock: seconds the lock lasts unless renewed
    budget_ms: float = 0.0  # realtime: wall milliseconds the asker waits (the robot drops a later reply)


@dataclass(frozen=True, slots=True)
class HalReply:
    """The robot's answer: a value (read), attributes (get, open), or an error code and message."""

    robot: str
    device: str
    op: HalOp
    code: HalCode = HalCode.OK
    value: object = ""
    attrs: tuple[tuple[str, object], ...] = ()
    error: str = ""  # what went wrong and how to fix it
    holder: str = ""  # the lock's owner (lock replies; a busy refusal by a lock)
    lease_s: float = 0.0  # seconds left on that lock


Body = (
    Status | Utility | Devices | Command | Event | Bid | Claim | MissionSpec | Progress | Round | Scan | Record
    | Sighting | Sync
    | HalRequest | HalReply
)

# Wire name of each body type (the envelope's "type" field).
BODY_TYPES: dict[str, type] = {
    "status": Status,
    "utility": Utility,
    "devices": Devices,
    "command": Command,
    "event": Event,
    "bid": Bid,
    "claim": Claim,
    "mission_spec": MissionSpec,
    "progress": Progress,
    "round": Round,
    "scan": Scan,
    "record": Record,
    "sighting": Sighting,
    "sync": Sync,
    "hal_request": HalRequest,
    "hal_reply": HalReply,
}


# Bodies about one mission's run: each carries ``mission`` and ``run`` (a Utility carries them per value).
RUN_SCOPED: tuple[type, ...] = (Claim, Round, Bid, Event, Progress, Record, Sighting, Sync)


@dataclass(frozen=True, slots=True)
class Envelope:
    """Header + body.  ``deadline`` (mission-clock seconds) only for realtime, ``rate_hz`` only for stream."""

    body: Body
    origin: str
    seq: int
    ts: float
    kind: Kind = Kind.DOCUMENT
    category: Category = Category.SIMPLE
    priority: Priority = Priority.DATA
    deadline: float | None = None
    rate_hz: float | None = None
    version: int = field(default=SCHEMA_VERSION)
    # the writer's stream: drawn when its outbox starts (once per process for a robot); (boot, seq)
    # only moves forward, so a subscriber drops a publication it has seen (0: an older writer's, unnumbered)
    boot: int = 0
