"""The key-expression schema (docs/design.md "Key expressions"): one place builds and parses keys.

Every key lives under ``ubswarm/<swarm>/``.  Names are ``[A-Za-z0-9_-]+``, at most
:data:`~ubswarm_mesh.limits.MAX_NAME` characters.  ``supervisor`` and the operator
identities (:data:`OPERATOR_IDS`) are reserved: they are not robots.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import InvalidNameError
from .limits import MAX_NAME

__all__ = [
    "ROOT",
    "NAME_RE",
    "check_name",
    "Keys",
    "ParsedKey",
    "parse_key",
    "matches_key",
    "mission_of_claim_or_round",
    "last_segment",
    "SUPERVISOR_ID",
    "OPERATOR_IDS",
]

ROOT = "ubswarm"
NAME_RE = re.compile(rf"[A-Za-z0-9_-]{{1,{MAX_NAME}}}")

SUPERVISOR_ID = "supervisor"  # alive/supervisor is the supervisor's token; its commands' origin
# Origins of the tools people drive (``ubswarm mission``/``watch``/``demo`` and the dashboard).
# Commands and mission specs are taken only from these and the supervisor.
OPERATOR_IDS = frozenset({"tool", "dashboard"})

ROBOT_TOPICS = ("status", "utility", "devices", "cmd", "event", "scan", "team")


def _short(name: object) -> str:
    text = repr(name)
    return text if len(text) <= 80 else f"{text[:60]}... ({len(name) if isinstance(name, str) else '?'} characters)"


def check_name(name: object, what: str = "name") -> str:
    """Return ``name`` if it is a valid key segment, else raise InvalidNameError."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise InvalidNameError(
            f"invalid {what} {_short(name)}: use 1 to {MAX_NAME} letters, digits, '_' and '-' "
            "(no '/', '*', '$', '?', '#', spaces or empty names)"
        )
    return name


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

    def robot_any(self, rid: str) -> str:
        """Every topic of one robot (its status, utility and devices queryable)."""
        return f"{self.prefix}/robot/{check_name(rid, 'robot id')}/*"

    def robots(self, topic: str) -> str:
        """Wildcard over every robot's ``topic``."""
        if topic not in ROBOT_TOPICS:
            raise ValueError(f"unknown robot topic {topic!r}")
        return f"{self.prefix}/robot/*/{topic}"

    # robot/<rid>/hal/<device>: the remote HAL (request-reply)
    def hal(self, rid: str, device: str) -> str:
        """Where a client asks one device of ``rid`` (a get; the robot's proxy answers)."""
        return f"{self.prefix}/robot/{check_name(rid, 'robot id')}/hal/{check_name(device, 'device name')}"

    def hal_queryable(self, rid: str) -> str:
        """What one proxy declares: every device of its robot."""
        return f"{self.prefix}/robot/{check_name(rid, 'robot id')}/hal/*"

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

    # mission/<mid>/...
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


def matches_key(key: str, body: object) -> bool:
    """Does a message belong on ``key``?  A claim only on its own claim key (written by its
    writer segment), a spec on its mission's spec key, a command on its target's cmd key,
    a robot's news on that robot's keys, a bid on its bidder's auction key."""
    from .wire import messages as m  # the messages import this module (names): late, once

    try:
        pk = parse_key(key)
    except ValueError:
        return False
    if pk.kind == "spec":
        return isinstance(body, m.MissionSpec) and body.mission.id == pk.mission
    if pk.kind == "claim":
        return isinstance(body, m.Claim) and (body.mission, body.subtask) == (pk.mission, pk.subtask)
    if pk.kind == "robot" and pk.topic == "cmd":
        return isinstance(body, m.Command) and body.target == pk.robot
    if pk.kind == "robot":
        expected = {"status": m.Status, "utility": m.Utility, "devices": m.Devices, "event": m.Event, "scan": m.Scan,
                    "team": (m.Sighting, m.Sync)}.get(pk.topic or "")
        return expected is not None and isinstance(body, expected) and getattr(body, "robot", None) == pk.robot
    if pk.kind == "round":
        return isinstance(body, m.Round) and (body.mission, body.subtask, body.caller) == (pk.mission, pk.subtask, pk.writer)
    if pk.kind == "progress":
        return isinstance(body, m.Progress) and body.mission == pk.mission
    if pk.kind == "record":
        return isinstance(body, m.Record) and body.mission == pk.mission
    if pk.kind == "auction":
        return isinstance(body, m.Bid) and (body.mission, body.subtask, body.robot) == (pk.mission, pk.subtask, pk.robot)
    return False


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
