"""The key-expression schema (docs/design.md "Key expressions"): one place builds and parses keys.

Every key lives under ``ubswarm/<swarm>/``.  Names are ``[A-Za-z0-9_-]+``, at most
:data:`~ubswarm_mesh.limits.MAX_NAME` characters.  ``supervisor`` and the operator
identities (:data:`OPERATOR_IDS`) are reserved: they are not robots.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from .errors import InvalidNameError
from .names import NAME_RE, OPERATOR_IDS, SUPERVISOR_ID, check_name
from .wire.messages import (
    Bid,
    Claim,
    Command,
    Devices,
    Event,
    MissionSpec,
    Progress,
    Record,
    Round,
    Scan,
    Sighting,
    Status,
    Sync,
    Utility,
)

__all__ = [
    "ROOT",
    "HARNESS_PREFIX",
    "HARNESS_ALL",
    "ALL_SWARMS",
    "bench_key",
    "harness_key",
    "NAME_RE",
    "check_name",
    "Keys",
    "ParsedKey",
    "parse_key",
    "matches_key",
    "key_for",
    "writer_of",
    "robot_of",
    "swarm_of_key",
    "rename_swarm",
    "mission_of_claim_or_round",
    "last_segment",
    "unrelay",
    "mission_topic",
    "SUPERVISOR_ID",
    "OPERATOR_IDS",
]

ROOT = "ubswarm"
# Outside every swarm: the readiness tokens of the simulator's lockstep barrier and the loopback
# meshes (a secure harness's ACL allows liveliness tokens under it and nothing else there).
HARNESS_PREFIX = f"{ROOT}/_harness"
HARNESS_ALL = f"{HARNESS_PREFIX}/**"
ALL_SWARMS = f"{ROOT}/**"  # every key of every swarm (a recording's default when it names none)

ROBOT_TOPICS = ("status", "utility", "devices", "cmd", "event", "scan", "team")


@dataclass(frozen=True, slots=True)
class Keys:
    """Key builder for one swarm."""

    swarm: str

    def __post_init__(self) -> None:
        check_name(self.swarm, "swarm name")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.swarm}"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    def expand(self, keyexpr: str) -> str:
        """A key expression as given by a user: absolute (``ubswarm/...``) as it is, else
        relative to this swarm (``robot/*/status`` -> ``ubswarm/<swarm>/robot/*/status``).
        InvalidNameError if it cannot be one."""
        if not isinstance(keyexpr, str) or not keyexpr.strip():
            raise InvalidNameError(f"a key expression is a non-empty string like 'robot/*/status', got {keyexpr!r}")
        sel = keyexpr if keyexpr == ROOT or keyexpr.startswith(f"{ROOT}/") else f"{self.prefix}/{keyexpr}"
        if any(not p for p in sel.split("/")) or any(c in sel for c in " ?#"):
            raise InvalidNameError(f"invalid key expression {keyexpr!r}: no empty segments, spaces, '?' or '#' "
                                   "(e.g. 'robot/*/status', 'mission/rescue/**')")
        return sel

    def bench(self, *segments: str) -> str:
        """A benchmark's own key in this swarm, beside the schema: ``_bench/<segment>/...``
        (each a name, or ``*``); no robot reads it."""
        return f"{self.prefix}/_bench/{_segments(segments)}"

    # robot/<rid>/...
    def robot(self, rid: str, topic: str) -> str:
        if topic not in ROBOT_TOPICS:
            raise ValueError(f"unknown robot topic {topic!r}; one of {', '.join(ROBOT_TOPICS)}")
        return f"{self.prefix}/robot/{check_name(rid, 'robot id')}/{topic}"

    def status(self, rid: str) -> str:
        return self.robot(rid, "status")

    def utility(self, rid: str) -> str:
        return self.robot(rid, "utility")

    def devices(self, rid: str) -> str:
        return self.robot(rid, "devices")

    def cmd(self, rid: str) -> str:
        return self.robot(rid, "cmd")

    def event(self, rid: str) -> str:
        return self.robot(rid, "event")

    def scan(self, rid: str) -> str:
        return self.robot(rid, "scan")

    def team(self, rid: str) -> str:
        """What ``rid`` tells the co-workers of its mission (typed sightings and syncs)."""
        return self.robot(rid, "team")

    def robots(self, topic: str) -> str:
        """Wildcard over every robot's ``topic``."""
        if topic not in ROBOT_TOPICS:
            raise ValueError(f"unknown robot topic {topic!r}")
        return f"{self.prefix}/robot/*/{topic}"

    @property
    def robots_all(self) -> str:
        """Every topic of every robot (not their HALs)."""
        return f"{self.prefix}/robot/*/*"

    def robot_all(self, rid: str) -> str:
        """Every topic of one robot (not its HAL: one segment only)."""
        return f"{self.prefix}/robot/{check_name(rid, 'robot id')}/*"

    robot_any = robot_all  # the name the proxy's status, utility and devices queryable uses

    # robot/<rid>/hal/<device>: the remote HAL (request-reply)
    def hal(self, rid: str, device: str) -> str:
        """Where a client asks one device of ``rid`` (a get; the robot's proxy answers)."""
        return f"{self.prefix}/robot/{check_name(rid, 'robot id')}/hal/{check_name(device, 'device name')}"

    def hal_queryable(self, rid: str) -> str:
        """What one proxy declares: every device of its robot."""
        return f"{self.prefix}/robot/{check_name(rid, 'robot id')}/hal/*"

    @property
    def hal_all(self) -> str:
        """Every device of every robot (what an ACL keeps from all but operators)."""
        return f"{self.prefix}/robot/*/hal/**"

    def parse_hal(self, key: str) -> tuple[str, str] | None:
        """(robot, device) of a concrete remote-HAL key of this swarm, else None."""
        parts = str(key).split("/")
        if len(parts) != 6 or parts[0] != ROOT or parts[1] != self.swarm or parts[2] != "robot" or parts[4] != "hal":
            return None
        rid, device = parts[3], parts[5]
        if not (NAME_RE.fullmatch(rid) and NAME_RE.fullmatch(device)):
            return None
        return rid, device

    # client/<cid>: a tool's liveliness token (remote-HAL locks end with it)
    def client(self, cid: str) -> str:
        return f"{self.prefix}/client/{check_name(cid, 'client id')}"

    @property
    def clients_all(self) -> str:
        return f"{self.prefix}/client/*"

    # alive/<rid>
    def alive(self, rid: str) -> str:
        return f"{self.prefix}/alive/{check_name(rid, 'robot id')}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/*"

    def alive_id(self, key: str) -> str | None:
        """Who a liveliness token of this swarm stands for (a robot, ``supervisor``); None if
        ``key`` is no such token (a foreign or malformed one is ignored, never an error)."""
        parts = str(key).split("/")
        if len(parts) != 4 or parts[0] != ROOT or parts[1] != self.swarm or parts[2] != "alive":
            return None
        return parts[3] if NAME_RE.fullmatch(parts[3]) else None

    def client_id(self, key: str) -> str | None:
        """The tool a ``client/<cid>`` token of this swarm stands for; None if it is no such token."""
        parts = str(key).split("/")
        if len(parts) != 4 or parts[0] != ROOT or parts[1] != self.swarm or parts[2] != "client":
            return None
        return parts[3] if NAME_RE.fullmatch(parts[3]) else None

    # mission/<mid>/...
    @property
    def missions(self) -> str:
        """``mission/*``: one segment for any mission (what a drop counter names messages of missions by)."""
        return f"{self.prefix}/mission/*"

    def queried(self, key: str) -> tuple[str | None, str | None]:
        """The mission and sub-task a query's key expression names literally (``None``: any, a
        wildcard or no such segment).  A queryable answers only with those: a reply whose key
        does not match the query's is refused by Zenoh, each one an error and wasted work."""
        if not key.startswith(self.prefix + "/mission/"):
            return None, None
        seg = key[len(self.prefix) + 1:].split("/")

        def literal(i: int) -> str | None:
            return seg[i] if len(seg) > i and not any(c in seg[i] for c in "*$") else None

        return literal(1), (literal(3) if len(seg) > 3 and seg[2] == "claim" else None)

    def spec(self, mid: str) -> str:
        return f"{self.prefix}/mission/{check_name(mid, 'mission id')}/spec"

    @property
    def spec_all(self) -> str:
        return f"{self.prefix}/mission/*/spec"

    def claim(self, mid: str, sid: str, writer: str) -> str:
        """Where ``writer`` publishes its claim on (mid, sid): the writer segment lets every
        reader (and an ACL) check who wrote it."""
        return (
            f"{self.prefix}/mission/{check_name(mid, 'mission id')}"
            f"/claim/{check_name(sid, 'sub-task id')}/{check_name(writer, 'writer id')}"
        )

    def claims(self, mid: str = "*", sid: str = "*") -> str:
        """Every writer's claims of one mission (or all: ``*``), optionally of one sub-task."""
        m = mid if mid == "*" else check_name(mid, "mission id")
        s = sid if sid == "*" else check_name(sid, "sub-task id")
        return f"{self.prefix}/mission/{m}/claim/{s}/*"

    def progress(self, mid: str) -> str:
        return f"{self.prefix}/mission/{check_name(mid, 'mission id')}/progress"

    @property
    def progress_all(self) -> str:
        return f"{self.prefix}/mission/*/progress"

    def claims_by(self, writer: str) -> str:
        """Every claim ``writer`` may write, of any mission and sub-task."""
        return f"{self.prefix}/mission/*/claim/*/{check_name(writer, 'writer id')}"

    def rounds_by(self, writer: str) -> str:
        """Every auction round ``writer`` may publish, of any mission and sub-task."""
        return f"{self.prefix}/mission/*/round/*/{check_name(writer, 'writer id')}"

    def round(self, mid: str, sid: str, writer: str) -> str:
        return (
            f"{self.prefix}/mission/{check_name(mid, 'mission id')}"
            f"/round/{check_name(sid, 'sub-task id')}/{check_name(writer, 'writer id')}"
        )

    def rounds(self, mid: str = "*") -> str:
        m = mid if mid == "*" else check_name(mid, "mission id")
        return f"{self.prefix}/mission/{m}/round/*/*"

    def record(self, mid: str) -> str:
        """A finished or stopped mission's record (answered as a query until deleted)."""
        return f"{self.prefix}/mission/{check_name(mid, 'mission id')}/record"

    @property
    def records(self) -> str:
        return f"{self.prefix}/mission/*/record"

    # relay/<rid>/mission/...: what one robot knows of missions, asked of that robot alone
    def relay(self, rid: str, key: str) -> str:
        """``key`` (a mission key or selector of this swarm) as asked of ``rid`` alone: a get on
        it reaches ``rid``'s relay queryable only, where the same get on ``key`` reaches every
        proxy's.  A first join's re-read asks the robots that came, not the whole fleet again."""
        head = self.prefix + "/mission/"
        if not key.startswith(head):
            raise ValueError(f"only mission keys are relayed, got {key!r}")
        return f"{self.prefix}/relay/{check_name(rid, 'robot id')}/{key[len(self.prefix) + 1:]}"

    def relays_of(self, rid: str) -> str:
        """What one proxy declares (and its ACL lets it answer): its relay of every mission key."""
        return f"{self.prefix}/relay/{check_name(rid, 'robot id')}/mission/**"

    # auction/<mid>/<sid>/<rid>
    def bid(self, mid: str, sid: str, rid: str) -> str:
        return (
            f"{self.prefix}/auction/{check_name(mid, 'mission id')}/"
            f"{check_name(sid, 'sub-task id')}/{check_name(rid, 'robot id')}"
        )

    def call_for_bids(self, mid: str, sid: str) -> str:
        """The selector a get uses: every proxy's bid key for (mid, sid)."""
        return (
            f"{self.prefix}/auction/{check_name(mid, 'mission id')}/"
            f"{check_name(sid, 'sub-task id')}/*"
        )

    def auction_queryable(self, rid: str) -> str:
        """What one proxy declares: its bid key for every (mission, sub-task)."""
        return f"{self.prefix}/auction/*/*/{check_name(rid, 'robot id')}"

    def parse_call_for_bids(self, selector: str, rid: str) -> tuple[str, str] | None:
        """(mission, sub-task) of a call for bids that reaches ``rid``'s queryable, else None.

        A call asks on ``auction/<mid>/<sid>/*`` (a wildcard, so :func:`parse_key`
        refuses it) or on ``rid``'s own bid key.
        """
        parts = str(selector).split("/")
        if len(parts) != 6 or "/".join(parts[:3]) != f"{self.prefix}/auction" or parts[5] not in ("*", "**", rid):
            return None
        mid, sid = parts[3], parts[4]
        if not (NAME_RE.fullmatch(mid) and NAME_RE.fullmatch(sid)):
            return None
        return mid, sid


@dataclass(frozen=True, slots=True)
class ParsedKey:
    swarm: str
    kind: str  # "robot", "hal", "alive", "client", "spec", "claim", "progress", "round", "record", "auction"
    robot: str | None = None
    topic: str | None = None
    mission: str | None = None
    subtask: str | None = None
    writer: str | None = None  # claim and round keys: who wrote it
    device: str | None = None  # hal keys
    client: str | None = None  # client keys


def parse_key(key: str) -> ParsedKey:
    """Parse a concrete key of the schema; ValueError if it is not one."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"not a ubswarm key: {key!r}")
    for p in parts[1:]:
        if not NAME_RE.fullmatch(p):
            raise ValueError(f"not a concrete ubswarm key (segment {p!r}): {key!r}")
    swarm, rest = parts[1], parts[2:]
    match rest:
        case ["robot", rid, topic] if topic in ROBOT_TOPICS:
            return ParsedKey(swarm, "robot", robot=rid, topic=topic)
        case ["robot", rid, "hal", device]:
            return ParsedKey(swarm, "hal", robot=rid, topic="hal", device=device)
        case ["alive", rid]:
            return ParsedKey(swarm, "alive", robot=rid)
        case ["client", cid]:
            return ParsedKey(swarm, "client", client=cid)
        case ["mission", mid, "spec"]:
            return ParsedKey(swarm, "spec", mission=mid)
        case ["mission", mid, "progress"]:
            return ParsedKey(swarm, "progress", mission=mid)
        case ["mission", mid, "claim", sid, writer]:
            return ParsedKey(swarm, "claim", mission=mid, subtask=sid, writer=writer)
        case ["mission", mid, "round", sid, writer]:
            return ParsedKey(swarm, "round", mission=mid, subtask=sid, writer=writer)
        case ["mission", mid, "record"]:
            return ParsedKey(swarm, "record", mission=mid)
        case ["auction", mid, sid, rid]:
            return ParsedKey(swarm, "auction", robot=rid, mission=mid, subtask=sid)
    raise ValueError(f"not a key of the ubswarm schema: {key!r}")


def _segments(segments: tuple[str, ...]) -> str:
    if not segments:
        raise ValueError("a benchmark or harness key needs at least one segment")
    return "/".join(s if s == "*" else check_name(s, "key segment") for s in segments)


def bench_key(*segments: str) -> str:
    """A benchmark's key outside every swarm: ``ubswarm/_bench/<segment>/...`` (each a name, or ``*``)."""
    return f"{ROOT}/_bench/{_segments(segments)}"


def harness_key(*segments: str) -> str:
    """A test or simulation harness's key outside every swarm: ``ubswarm/_harness/<segment>/...``
    (each a name, or ``*``): the readiness tokens of a loopback mesh or a lockstep barrier."""
    return f"{HARNESS_PREFIX}/{_segments(segments)}"


# Where each message belongs, from its body alone (a claim's writer excepted: it is the key's last
# segment).  The one table both the publishers (:func:`key_for`, every Outbox) and the readers
# (:func:`matches_key`) read, so a message is taken exactly on the key it is published on.
_PLACES: dict[type, Callable[[Keys, Any, str], str]] = {
    Status: lambda k, b, w: k.status(b.robot),
    Utility: lambda k, b, w: k.utility(b.robot),
    Devices: lambda k, b, w: k.devices(b.robot),
    Event: lambda k, b, w: k.event(b.robot),
    Scan: lambda k, b, w: k.scan(b.robot),
    Sighting: lambda k, b, w: k.team(b.robot),
    Sync: lambda k, b, w: k.team(b.robot),
    Command: lambda k, b, w: k.cmd(b.target),
    Claim: lambda k, b, w: k.claim(b.mission, b.subtask, w),
    Round: lambda k, b, w: k.round(b.mission, b.subtask, b.caller),
    MissionSpec: lambda k, b, w: k.spec(b.mission.id),
    Progress: lambda k, b, w: k.progress(b.mission),
    Record: lambda k, b, w: k.record(b.mission),
    Bid: lambda k, b, w: k.bid(b.mission, b.subtask, b.robot),
}


def _place(body: Any) -> Callable[[Keys, Any, str], str] | None:
    for t in type(body).__mro__:
        place = _PLACES.get(t)
        if place is not None:
            return place
    return None


def key_for(keys: Keys, body: Any, writer: str) -> str:
    """The key ``writer``'s message ``body`` is published on (a claim names its writer; a round
    its caller).  ValueError for a body that has no key (a call for bids, an envelope)."""
    place = _place(body)
    if place is None:
        raise ValueError(f"{type(body).__name__} has no key of its own")
    return place(keys, body, writer)


_swarm_keys = lru_cache(maxsize=64)(Keys)


def matches_key(key: str, body: Any) -> bool:
    """A message is only taken on the key it belongs to (:func:`key_for`'s): a claim on its own
    (mission, sub-task) claim key, a spec on its mission's spec key, a command on its target's cmd
    key, a robot's own records on that robot's keys, a round on its caller's round key, a bid on
    its bidder's auction key.  Who wrote a claim (its writer segment) is for the reader to weigh;
    it is not checked here."""
    place = _place(body)
    swarm = swarm_of_key(key)
    if place is None or swarm is None:
        return False
    try:
        return place(_swarm_keys(swarm), body, last_segment(key)) == key
    except (ValueError, AttributeError, TypeError):  # a name that is none (InvalidNameError), a bad body
        return False


def writer_of(key: str) -> str | None:
    """Who wrote a claim or round key (its last segment); None for any other key."""
    parts = str(key).split("/")
    if len(parts) != 7 or parts[0] != ROOT or parts[2] != "mission" or parts[4] not in ("claim", "round"):
        return None
    return parts[6]


def unrelay(key: str) -> tuple[str, str] | None:
    """(relayer, the mission key it relays) of a :meth:`Keys.relay` key; None for any other key."""
    parts = str(key).split("/")
    if len(parts) < 6 or parts[0] != ROOT or parts[2] != "relay" or parts[4] != "mission" or not NAME_RE.fullmatch(parts[3]):
        return None
    return parts[3], "/".join((*parts[:2], *parts[4:]))


def mission_topic(key: str) -> str | None:
    """What a mission key or selector of any swarm names: ``spec``, ``record``, ``progress``
    (``mission/<m>/<topic>``), ``claim`` or ``round`` (``mission/<m>/<topic>/<s>/<w>``); else None."""
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[2] == "mission" and parts[4] in ("spec", "record", "progress"):
        return parts[4]
    if len(parts) == 7 and parts[0] == ROOT and parts[2] == "mission" and parts[4] in ("claim", "round"):
        return parts[4]
    return None


def robot_of(key: str) -> str | None:
    """The robot a ``robot/<rid>/<topic>`` key names, without parsing it whole (a cheap test
    before decoding, or instead of it); None for any other key."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "robot":
        return None
    return parts[3]


def swarm_of_key(keyexpr: str) -> str | None:
    """The swarm a key (or key expression) is under, if it names one literally, else None."""
    parts = str(keyexpr).split("/")
    if len(parts) < 2 or parts[0] != ROOT or not NAME_RE.fullmatch(parts[1]):
        return None
    return parts[1]


def rename_swarm(key: str, swarm: str | None) -> str:
    """``key`` with its swarm segment replaced by ``swarm`` (unchanged when None or not a ubswarm key)."""
    if swarm is None:
        return key
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        return key
    return f"{ROOT}/{check_name(swarm, 'swarm name')}/{parts[2]}"


def mission_of_claim_or_round(key: str) -> str | None:
    """The mission a claim or round key names (None for any other key), without parsing it
    whole: a cheap test before decoding."""
    parts = key.split("/")
    if len(parts) != 7 or parts[2] != "mission" or parts[4] not in ("claim", "round"):
        return None
    return parts[3]


def last_segment(key: str) -> str:
    """A key's last segment: the robot of an alive key, the client of a client key, the topic of
    a robot key."""
    return key.rsplit("/", 1)[-1]
