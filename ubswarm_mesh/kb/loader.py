"""Load and validate knowledge-base files (TOML) into :mod:`ubswarm_mesh.kb.model` values.

Every problem is a :class:`~ubswarm_mesh.errors.ConfigError` whose one-line
message reads ``<file>: <entry>: <what is wrong>; <how to fix it>``.  Unknown
keys are errors (a typo never passes silently).  Numbers may be written as
integers or floats; booleans are never numbers.

Fleet file
----------
::

    [fleet]
    name = "paper"                 # [A-Za-z0-9_-]+
    operators = ["operator"]       # who may start/stop missions and send commands
                                   #    (ubswarm mission, dashboard; default ["operator"])
    routers = ["router"]           # ubswarm router identities            (default ["router"])
    liars = 1                      # lying robots tolerated: what a robot cannot check itself
                                   #    needs liars + 1 relayers; 0 <= liars < robots
                                   #    (default (robots - 1) // 3: 1 for 4-6 robots)

    [[gateway]]                    # optional: one process running several robots on one
    id = "gw1"                     #    session (ubswarm peer --robot G1 --robot G2 ...);
    robots = ["G1", "G2"]          #    none listed = one gateway "gateway" of every robot

    [[robot]]
    id = "R1"                      # [A-Za-z0-9_-]+, unique in the fleet
    board = "uno"                  # a key of kb.boards.BOARDS: uno, mega2560, due, max32, paper
    url = "virtual"                # or "/dev/ttyACM0", "COM3", "socket://host:port",
                                   #    "rfc2217://host:port", "loop://"   (default "virtual")
    slip = 1.1                     # w_i > 0, 1.0 = no slip                (default 1.0)
    battery_mah = 2400             # Prem_i, 0 <= battery_mah <= capacity_mah
    capacity_mah = 2500            # > 0                                   (default battery_mah)
    pose = [0.5, 0.5, 0.0]         # x m, y m[, theta rad]                 (default origin)
    speed_mps = 0.2                # > 0                                   (default 0.2)

    [[robot.device]]               # one table per component
    name = "wheel_left"            # unique on the robot
    kind = "servo"                 # a DeviceClass: ultrasonic sonar infrared encoder camera
                                   #    servo arm gripper button
    model = "FS90R"                # free text                             (default "")
    pins = [5]                     # numbers or labels ("D5", "A0"); [] or absent for a camera
    current_ma = 150               # >= 0, drawn while in use
    dof = 1                        # arms only: one pin per joint          (default 1)

Pins are checked against the board (see :mod:`ubswarm_mesh.kb.boards`): on the
board, not the serial pins, a class allowed on that pin, one device per pin.

Mission file
------------
::

    [mission]
    id = "rescue"                  # [A-Za-z0-9_-]+
    task = "human rescue"          # free text                             (default: id)
    budget_s = 600                 # t'_m > 0                              (default 600)
    robots = ["R1", "R3"]          # robot ids taking part                 (default: whole fleet)
    fleet = "deploy/fleets/paper.toml"  # the fleet file it is meant for    (optional)

    [mission.gains]                # all optional
    u1 = 0.05                      # >= 0
    u2 = 1.0                       # > 0
    K = 10                         # integer >= 1
    t_out = 2.0                    # > 0, seconds of mission time

    [[subtask]]
    id = "grip"                    # [A-Za-z0-9_-]+, unique in the mission
    work = ["manipulation"]        # one or more of navigation, manipulation, sensing
    duration_s = 30                # ts_j > 0
    rate_act_ma = 400              # optional, > 0; only with "manipulation" work
    rate_servo_ma = 300            # optional, > 0; only with "navigation" work
    rate_sens_ma = 120             # optional, > 0; only with "sensing" work
    location = [4.0, 4.0]          # optional, metres
    after = ["detect"]             # sub-tasks that must finish first (no cycles)
    requires = ["arm", "gripper"]  # device classes a robot must have
    robots = 1                     # robots needed at once, >= 1
    allowed = ["R1", "R5"]         # robot ids allowed                     (default: any)
    announced_at = 12.5            # t_j, optional: absent = initial plan (priority 1)
    behaviour = "mypkg.mod:patrol" # who carries it out: a name of the process's table, an
                                   #    entry point of ubswarm.behaviours, or "module:function"
                                   #    (default: [scenario] behaviours, else "generic")

    [subtask.params]               # free parameters of the behaviour (optional)
    waypoints = [[1.0, 1.0], [2.0, 1.0]]

    [scenario]                     # free simulator parameters
    world = "arena"                # becomes Mission.scenario
    goal = [1.0, 4.0]
    fault = { at = 100, robot = "R3", device = "cam" }

``[subtask.params]`` is stored like ``[scenario]`` (below) in ``SubTask.params``.
A behaviour named in ``behaviour`` or in ``[scenario] behaviours = { <sid> =
"<name>" }`` must resolve in this process (its package installed) when the
file is loaded, and passes its factory's ``check(subtask)`` if it has one; a
sub-task may not be named in both.

``[scenario]`` values are stored sorted by key in ``Mission.params`` with lists
turned into tuples and tables into tuples of ``(key, value)`` pairs sorted by
key (so a Mission stays immutable and hashable; ``dict(mission.param("fault"))``
gives the table back).  Dates and times are refused.

The ``fleet`` path is written relative to the repository root; it is looked
up in the mission file's folder and each folder above it, then in the current
directory (:func:`fleet_path`).  An absolute path is used as is.
"""

from __future__ import annotations

import difflib
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

from ..errors import ConfigError, InvalidNameError
from ..names import NAME_RE, OPERATOR_IDS, SUPERVISOR_ID, check_name
from .boards import Board, check_devices, get_board
from .model import (
    Device,
    DeviceClass,
    Fleet,
    Gains,
    GatewaySpec,
    Mission,
    Pose,
    Robot,
    SubTask,
    WorkType,
)

__all__ = [
    "load_fleet",
    "load_mission",
    "parse_fleet",
    "parse_mission",
    "check_mission_against_fleet",
    "fleet_path",
    "load_fleet_for",
    "resolve",
    "Resolved",
    "IMPLIED_GATEWAY",
]

_MISSING: Any = object()
IMPLIED_GATEWAY = "gateway"  # the gateway of every robot a fleet without [[gateway]] tables implies
_SERIAL_SCHEMES = ("loop", "socket", "rfc2217", "spy", "hwgrep", "alt")
_RATE_WORK = {
    "rate_act_ma": WorkType.MANIPULATION,
    "rate_servo_ma": WorkType.NAVIGATION,
    "rate_sens_ma": WorkType.SENSING,
}


def _type_name(value: object) -> str:
    match value:
        case bool():
            return "a boolean"
        case int() | float():
            return "a number"
        case str():
            return "a string"
        case list() | tuple():
            return "a list"
        case dict():
            return "a table"
    return f"a {type(value).__name__}"


def _choices(values: Iterable[str]) -> str:
    return ", ".join(sorted(values))


class _Table:
    """One TOML table being read, with the file and entry every error must name."""

    def __init__(self, source: str, entry: str, data: object) -> None:
        self.source = source
        self.entry = entry
        if not isinstance(data, dict):
            self.fail(f"expected a table, got {_type_name(data)}; write it as [table] or {{ ... }}")
        self.data: dict[str, Any] = data

    def fail(self, message: str, key: str | None = None) -> NoReturn:
        entry = " > ".join(p for p in (self.entry, key) if p)
        raise ConfigError(message, file=self.source, entry=entry or None)

    def rewrap(self, err: ConfigError | InvalidNameError, key: str | None = None) -> NoReturn:
        """Re-raise an error from a helper that does not know the file or entry."""
        if isinstance(err, ConfigError):
            reason = err.reason
            inner = err.entry
        else:
            reason, inner = str(err), None
        parts = [p for p in (self.entry, key, inner) if p]
        raise ConfigError(reason, file=self.source, entry=" > ".join(parts)) from err

    def label(self, key: str, word: str) -> None:
        """Name the entry by its id as soon as the id is readable (``robot #2`` -> ``robot R2``)."""
        value = self.data.get(key)
        if isinstance(value, str) and NAME_RE.fullmatch(value):
            head, _, _ = self.entry.rpartition(" > ")
            self.entry = " > ".join(p for p in (head, f"{word} {value}") if p)

    def check_keys(self, required: Iterable[str], optional: Iterable[str] = ()) -> None:
        required = tuple(required)
        allowed = set(required) | set(optional)
        for key in self.data:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                self.fail(f"unknown key {key!r}; {hint}allowed keys: {_choices(allowed)}")
        for key in required:
            if key not in self.data:
                if not self.entry:
                    self.fail(
                        f"missing table [{key}]; add a [{key}] table (see the documented format)"
                    )
                self.fail(
                    f"missing key {key!r}; add {key} = ... (required keys: {_choices(required)})"
                )

    def get(self, key: str, default: Any) -> Any:
        value = self.data.get(key, _MISSING)
        if value is _MISSING:
            if default is _MISSING:
                self.fail(f"missing key {key!r}; add {key} = ...")
            return default
        return value

    def string(self, key: str, default: Any = _MISSING) -> str:
        value = self.get(key, default)
        if not isinstance(value, str):
            self.fail(
                f'expected a string, got {_type_name(value)} {value!r}; write {key} = "..."', key
            )
        return value

    def name(self, key: str, what: str, default: Any = _MISSING) -> str:
        value = self.get(key, default)
        try:
            return check_name(value, what)
        except InvalidNameError as err:
            self.rewrap(err, key)

    def number(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        minimum: float | None = None,
        positive: bool = False,
    ) -> float:
        value = self.get(key, default)
        return self.as_number(value, key, minimum=minimum, positive=positive)

    def as_number(
        self, value: object, key: str, *, minimum: float | None = None, positive: bool = False
    ) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(
                f"expected a number, got {_type_name(value)} {value!r}; write e.g. {key} = 1.5", key
            )
        number = float(value)
        if number != number or number in (float("inf"), float("-inf")):
            self.fail(f"{key} = {value} is not a finite number; give a finite value", key)
        if positive and number <= 0:
            self.fail(f"{key} = {value} must be greater than 0; give a positive value", key)
        if minimum is not None and number < minimum:
            self.fail(f"{key} = {value} is below {minimum:g}; give a value >= {minimum:g}", key)
        return number

    def integer(self, key: str, default: Any = _MISSING, *, minimum: int | None = None) -> int:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(
                f"expected a whole number, got {_type_name(value)} {value!r}; write e.g. {key} = 2",
                key,
            )
        if minimum is not None and value < minimum:
            self.fail(f"{key} = {value} is below {minimum}; give a whole number >= {minimum}", key)
        return value

    def items(self, key: str, default: Any = _MISSING) -> list[Any]:
        value = self.get(key, default)
        if not isinstance(value, list | tuple):
            self.fail(
                f"expected a list, got {_type_name(value)} {value!r}; write {key} = [ ... ]", key
            )
        return list(value)

    def names(self, key: str, what: str) -> tuple[str, ...]:
        out: list[str] = []
        for item in self.items(key, ()):
            try:
                check_name(item, what)
            except InvalidNameError as err:
                self.rewrap(err, key)
            if item in out:
                self.fail(f"{item!r} is listed twice; list it once", key)
            out.append(item)
        return tuple(out)

    def vector(
        self, key: str, lengths: tuple[int, ...], default: Any = _MISSING
    ) -> tuple[float, ...]:
        items = self.items(key, default)
        if len(items) not in lengths:
            want = " or ".join(str(n) for n in lengths)
            self.fail(
                f"expected {want} numbers, got {len(items)}; write e.g. {key} = [1.0, 2.0]", key
            )
        return tuple(self.as_number(v, key) for v in items)

    def table(self, key: str) -> _Table | None:
        if key not in self.data:
            return None
        return _Table(self.source, " > ".join(p for p in (self.entry, key) if p), self.data[key])

    def tables(self, key: str, label: str) -> list[dict[str, Any]]:
        value = self.data.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(f"expected an array of tables; write each entry as [[{label}]]", key)
        return value


def _read_toml(path: str | Path) -> tuple[str, dict[str, Any]]:
    source = str(path)
    try:
        with open(path, "rb") as fh:
            return source, tomllib.load(fh)
    except FileNotFoundError as err:
        raise ConfigError(
            f"file not found (working directory {Path.cwd()}); check the path", file=source
        ) from err
    except IsADirectoryError as err:
        raise ConfigError(
            "is a folder, not a file; give the path of a .toml file", file=source
        ) from err
    except OSError as err:
        raise ConfigError(
            f"cannot read it ({err.strerror}); check the path and its permissions", file=source
        ) from err
    except UnicodeDecodeError as err:
        raise ConfigError("is not UTF-8 text; save it as UTF-8 TOML", file=source) from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(
            f"bad TOML syntax: {err}; fix the file at that place", file=source
        ) from err


# ---------------------------------------------------------------- fleets


def load_fleet(path: str | Path) -> Fleet:
    """Read and validate a fleet file."""
    source, data = _read_toml(path)
    return parse_fleet(data, source)


def parse_fleet(data: Mapping[str, Any], source: str = "<memory>") -> Fleet:
    """Validate an already-parsed fleet document (as tomllib returns it)."""
    top = _Table(source, "", data)
    top.check_keys(("fleet",), ("robot", "gateway"))
    head = top.table("fleet")
    assert head is not None
    head.entry = "[fleet]"
    head.check_keys(("name",), ("operators", "routers", "liars"))
    name = head.name("name", "fleet name")
    operators = head.names("operators", "operator id") if "operators" in head.data else ("operator",)
    routers = head.names("routers", "router id") if "routers" in head.data else ("router",)
    if not operators:
        head.fail("operators is empty; list at least one operator id (or remove the key for the default)", "operators")
    robots: list[Robot] = []
    for i, raw in enumerate(top.tables("robot", "robot"), start=1):
        robot = _parse_robot(_Table(source, f"robot #{i}", raw))
        if robot.id in {r.id for r in robots}:
            top.fail(
                f"robot id {robot.id!r} is used twice; give each robot its own id",
                f"robot {robot.id}",
            )
        robots.append(robot)
    if not robots:
        top.fail("the fleet has no robot; add at least one [[robot]] table", "robot")
    ids = {r.id for r in robots}
    gateways: list[GatewaySpec] = []
    for i, raw in enumerate(top.tables("gateway", "gateway"), start=1):
        t = _Table(source, f"gateway #{i}", raw)
        t.label("id", "gateway")
        t.check_keys(("id", "robots"))
        gid = t.name("id", "gateway id")
        members = t.names("robots", "robot id")
        if not members:
            t.fail("robots is empty; list the robots this gateway runs", "robots")
        unknown = [r for r in members if r not in ids]
        if unknown:
            t.fail(f"robot(s) {', '.join(unknown)} not in this fleet; known: {_choices(ids)}", "robots")
        gateways.append(GatewaySpec(gid, members))
    seen: dict[str, str] = {"supervisor": "the supervisor"}
    if not gateways:
        seen[IMPLIED_GATEWAY] = "the gateway a fleet without [[gateway]] tables implies"
    for what, names in (("robot", [r.id for r in robots]), ("gateway", [g.id for g in gateways]),
                        ("operator", operators), ("router", routers)):
        for n in names:
            if n in seen:
                top.fail(f"{what} id {n!r} is already the id of {seen[n]}; every robot, gateway, operator and router "
                         "needs its own id (it becomes a certificate's name)", what)
            seen[n] = f"a {what}"
    liars = head.integer("liars", None, minimum=0) if "liars" in head.data else None
    if liars is not None and liars >= len(robots):
        head.fail(f"liars = {liars} but the fleet has {len(robots)} robot(s); tolerate fewer liars than robots "
                  f"(at most {len(robots) - 1})", "liars")
    return Fleet(name=name, robots=tuple(robots), source=source, operators=operators, routers=routers,
                 gateways=tuple(gateways), liars=liars)


def _parse_robot(t: _Table) -> Robot:
    t.label("id", "robot")
    t.check_keys(
        ("id", "board", "battery_mah"),
        ("url", "slip", "capacity_mah", "pose", "speed_mps", "device"),
    )
    rid = t.name("id", "robot id")
    if rid == SUPERVISOR_ID or rid in OPERATOR_IDS:
        t.fail(f"robot id {rid!r} is reserved for the supervisor and the operators' tools; rename the robot", "id")
    board_name = t.string("board")
    try:
        board = get_board(board_name)
    except ConfigError as err:
        t.rewrap(err, "board")
    url = _check_url(t, t.string("url", "virtual"))
    battery = t.number("battery_mah", minimum=0.0)
    capacity = t.number("capacity_mah", battery, positive=True)
    if battery > capacity:
        t.fail(
            f"battery_mah = {battery:g} is more than capacity_mah = {capacity:g}; "
            "lower battery_mah or raise capacity_mah",
            "battery_mah",
        )
    pose = t.vector("pose", (2, 3), (0.0, 0.0, 0.0))
    devices = tuple(
        _parse_device(_Table(t.source, f"{t.entry} > device #{i}", raw), board)
        for i, raw in enumerate(t.tables("device", "robot.device"), start=1)
    )
    try:
        check_devices(board, devices)
    except ConfigError as err:
        t.rewrap(err)
    return Robot(
        id=rid,
        board=board.name,
        url=url,
        slip=t.number("slip", 1.0, positive=True),
        battery_mah=battery,
        capacity_mah=capacity,
        devices=devices,
        pose=Pose(*pose),
        speed_mps=t.number("speed_mps", 0.2, positive=True),
    )


def _check_url(t: _Table, url: str) -> str:
    fix = 'use "virtual", a port such as "/dev/ttyACM0" or "COM3", "socket://host:port", "rfc2217://host:port" or "loop://"'
    if (
        url == "virtual"
        or url.startswith("/")
        or (url.upper().startswith("COM") and url[3:].isdecimal())
    ):
        return url
    scheme, sep, rest = url.partition("://")
    if not sep:
        t.fail(f"url {url!r} is not a serial port or URL; {fix}", "url")
    if scheme not in _SERIAL_SCHEMES:
        t.fail(f"url scheme {scheme!r} is unknown; {fix}", "url")
    if scheme in ("socket", "rfc2217"):
        host, _, port = rest.split("/", 1)[0].rpartition(":")
        if not host or not port.isdecimal() or not 0 < int(port) < 65536:
            t.fail(f"url {url!r} needs a host and a port; write {scheme}://host:port", "url")
    return url


def _parse_device(t: _Table, board: Board) -> Device:
    t.label("name", "device")
    t.check_keys(("name", "kind", "current_ma"), ("model", "pins", "dof"))
    name = t.name("name", "device name")
    kind_text = t.string("kind")
    try:
        kind = DeviceClass(kind_text)
    except ValueError:
        t.fail(f"unknown device class {kind_text!r}; use one of {_choices(DeviceClass)}", "kind")
    pins: list[int] = []
    for label in t.items("pins", ()):
        if isinstance(label, bool) or not isinstance(label, int | str):
            t.fail(
                f"pin {label!r} is {_type_name(label)}; write a number such as 9 or a label such as 'A0'",
                "pins",
            )
        try:
            pins.append(board.pin_number(label))
        except ConfigError as err:
            t.rewrap(err, "pins")
    return Device(
        name=name,
        kind=kind,
        model=t.string("model", ""),
        pins=tuple(pins),
        current_ma=t.number("current_ma", minimum=0.0),
        dof=t.integer("dof", 1, minimum=1),
    )


# ---------------------------------------------------------------- missions


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file."""
    source, data = _read_toml(path)
    return parse_mission(data, source)


def parse_mission(data: Mapping[str, Any], source: str = "<memory>") -> Mission:
    """Validate an already-parsed mission document (as tomllib returns it)."""
    top = _Table(source, "", data)
    top.check_keys(("mission",), ("subtask", "scenario"))
    head = top.table("mission")
    assert head is not None
    head.entry = "[mission]"
    head.check_keys(("id",), ("task", "budget_s", "robots", "fleet", "gains"))
    mid = head.name("id", "mission id")
    team = head.names("robots", "robot id")
    gains = _parse_gains(head.table("gains"))
    fleet = head.string("fleet", None) if "fleet" in head.data else None
    if fleet is not None and not fleet.strip():
        head.fail("fleet is empty; give the path of a fleet file or remove the key", "fleet")

    subtasks: list[SubTask] = []
    for i, raw in enumerate(top.tables("subtask", "subtask"), start=1):
        sub = _parse_subtask(_Table(source, f"subtask #{i}", raw), team)
        if sub.id in {s.id for s in subtasks}:
            top.fail(
                f"sub-task id {sub.id!r} is used twice; give each sub-task its own id",
                f"subtask {sub.id}",
            )
        subtasks.append(sub)
    if not subtasks:
        top.fail("the mission has no sub-task; add at least one [[subtask]] table", "subtask")
    _check_ordering(source, subtasks)

    params: tuple[tuple[str, object], ...] = ()
    scenario: str | None = None
    table = top.table("scenario")
    if table is not None:
        table.entry = "[scenario]"
        params = _freeze_table(table, table.data)
        if "world" in table.data:
            scenario = table.name("world", "scenario world")
    _check_behaviours(source, subtasks, table)
    return Mission(
        id=mid,
        task=head.string("task", mid),
        subtasks=tuple(subtasks),
        gains=gains,
        budget_s=head.number("budget_s", 600.0, positive=True),
        robots=team,
        scenario=scenario,
        params=params,
        source=source,
        fleet=fleet,
    )


def _parse_gains(t: _Table | None) -> Gains:
    if t is None:
        return Gains()
    t.entry = "[mission.gains]"
    t.check_keys((), ("u1", "u2", "K", "t_out"))
    d = Gains()
    return Gains(
        u1=t.number("u1", d.u1, minimum=0.0),
        u2=t.number("u2", d.u2, positive=True),
        K=t.integer("K", d.K, minimum=1),
        t_out=t.number("t_out", d.t_out, positive=True),
    )


def _parse_subtask(t: _Table, team: tuple[str, ...]) -> SubTask:
    t.label("id", "subtask")
    t.check_keys(
        ("id", "work", "duration_s"),
        ("location", "after", "requires", "robots", "allowed", "announced_at", "behaviour", "params",
         *_RATE_WORK),
    )
    sid = t.name("id", "sub-task id")
    work: set[WorkType] = set()
    for item in t.items("work"):
        try:
            work.add(WorkType(item))
        except ValueError:
            t.fail(
                f"unknown kind of work {item!r}; use one or more of {_choices(WorkType)}", "work"
            )
    if not work:
        t.fail(f"work is empty; list one or more of {_choices(WorkType)}", "work")
    rates: dict[str, float | None] = {}
    for key, kind in _RATE_WORK.items():
        rates[key] = t.number(key, positive=True) if key in t.data else None
        if rates[key] is not None and kind not in work:
            t.fail(
                f"{key} is the current for {kind} work, which this sub-task lacks; "
                f'add "{kind}" to work or remove {key}',
                key,
            )
    requires: set[DeviceClass] = set()
    for item in t.items("requires", ()):
        try:
            requires.add(DeviceClass(item))
        except ValueError:
            t.fail(f"unknown device class {item!r}; use one of {_choices(DeviceClass)}", "requires")
    after = t.names("after", "sub-task id")
    if sid in after:
        t.fail(f"sub-task {sid!r} cannot come after itself; remove it from after", "after")
    allowed = t.names("allowed", "robot id")
    if team:
        for rid in allowed:
            if rid not in team:
                t.fail(
                    f"robot {rid!r} is not in [mission] robots ({', '.join(team)}); "
                    "add it there or remove it from allowed",
                    "allowed",
                )
    robots = t.integer("robots", 1, minimum=1)
    pool = allowed or team
    if pool and robots > len(pool):
        t.fail(
            f"robots = {robots} but only {len(pool)} robots ({', '.join(pool)}) may take it; "
            "lower robots or allow more robots",
            "robots",
        )
    location = t.vector("location", (2,)) if "location" in t.data else None
    announced = t.number("announced_at", minimum=0.0) if "announced_at" in t.data else None
    behaviour = t.string("behaviour").strip() if "behaviour" in t.data else None
    if behaviour == "":
        t.fail('behaviour is empty; name one (e.g. behaviour = "generic") or remove the key', "behaviour")
    table = t.table("params")
    params = _freeze_table(table, table.data) if table is not None else ()
    return SubTask(
        id=sid,
        work=frozenset(work),
        duration_s=t.number("duration_s", positive=True),
        rate_act_ma=rates["rate_act_ma"],
        rate_servo_ma=rates["rate_servo_ma"],
        rate_sens_ma=rates["rate_sens_ma"],
        location=(location[0], location[1]) if location else None,
        after=after,
        requires=frozenset(requires),
        robots=robots,
        allowed=allowed,
        announced_at=announced,
        behaviour=behaviour,
        params=params,
    )


def _check_ordering(source: str, subtasks: list[SubTask]) -> None:
    known = {s.id: s for s in subtasks}
    for s in subtasks:
        for dep in s.after:
            if dep not in known:
                raise ConfigError(
                    f"unknown sub-task {dep!r}; use one of {_choices(known)} or remove it",
                    file=source,
                    entry=f"subtask {s.id} > after",
                )
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(sid: str) -> None:
        state[sid] = 1
        path.append(sid)
        for dep in known[sid].after:
            if state.get(dep) == 1:
                cycle = [*path[path.index(dep) :], dep]
                raise ConfigError(
                    f"ordering cycle {' -> '.join(cycle)} (each must come after the next); "
                    "remove one of these 'after' links",
                    file=source,
                    entry=f"subtask {sid} > after",
                )
            if dep not in state:
                visit(dep)
        path.pop()
        state[sid] = 2

    for s in subtasks:
        if s.id not in state:
            visit(s.id)


def _check_behaviours(source: str, subtasks: list[SubTask], scenario: _Table | None) -> None:
    """Every behaviour the mission names resolves here (its package is installed)."""
    from ..errors import BehaviourError
    from ..mesh.behaviours import factory_named

    named = {s.id: (s.behaviour, f"subtask {s.id} > behaviour") for s in subtasks if s.behaviour}
    table = scenario.data.get("behaviours") if scenario is not None else None
    if table is not None:
        assert scenario is not None
        if not isinstance(table, dict) or not all(isinstance(v, str) for v in table.values()):
            scenario.fail('behaviours must be a table of sub-task id = "behaviour name"', "behaviours")
        for sid, name in table.items():
            if sid not in {s.id for s in subtasks}:
                scenario.fail(f"no sub-task {sid!r}; use one of {_choices(s.id for s in subtasks)}",
                              f"behaviours > {sid}")
            if sid in named:
                scenario.fail(f"sub-task {sid} names its behaviour already ({named[sid][0]!r}); "
                              "name it in one place", f"behaviours > {sid}")
            named[sid] = (name, f"[scenario] > behaviours > {sid}")
    for sub in subtasks:
        if sub.id not in named:
            continue
        name, entry = named[sub.id]
        try:
            factory = factory_named(name)
        except BehaviourError as err:
            raise ConfigError(str(err), file=source, entry=entry) from err
        check = getattr(factory, "check", None)  # a factory may check its sub-task's parameters
        if callable(check):
            try:
                check(sub)
            except BehaviourError as err:
                raise ConfigError(f"behaviour {name!r}: {err}", file=source, entry=f"subtask {sub.id} > params") from err


def _freeze(t: _Table, key: str, value: object) -> object:
    if isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list):
        return tuple(_freeze(t, key, v) for v in value)
    if isinstance(value, dict):
        return _freeze_table(t, value, key)
    t.fail(f"{key} is {_type_name(value)}; use numbers, strings, booleans, lists or tables", key)


def _freeze_table(
    t: _Table, table: dict[str, Any], prefix: str = ""
) -> tuple[tuple[str, object], ...]:
    return tuple(
        (k, _freeze(t, f"{prefix}.{k}" if prefix else k, v)) for k, v in sorted(table.items())
    )


# ---------------------------------------------------------------- cross-checks


def check_mission_against_fleet(mission: Mission, fleet: Fleet) -> None:
    """Raise ConfigError if ``mission`` names robots ``fleet`` lacks or has undoable sub-tasks."""
    ids = fleet.ids
    where = f"fleet {fleet.name!r} ({fleet.source})"

    def unknown(rid: str, entry: str, listed_in: str) -> NoReturn:
        raise ConfigError(
            f"robot {rid!r} is not in {where}; use one of {', '.join(ids)}, "
            f"or add it to the fleet, or remove it from {listed_in}",
            file=mission.source,
            entry=entry,
        )

    for rid in mission.robots:
        if rid not in ids:
            unknown(rid, "[mission] > robots", "robots")
    team = [r for r in fleet.robots if not mission.robots or r.id in mission.robots]
    for s in mission.subtasks:
        for rid in s.allowed:
            if rid not in ids:
                unknown(rid, f"subtask {s.id} > allowed", "allowed")
        pool = [r for r in team if not s.allowed or r.id in s.allowed]
        able = [r.id for r in pool if s.requires <= r.device_kinds()]
        if len(able) >= s.robots:
            continue
        needs = f"requires {_choices(s.requires)}" if s.requires else "has no device needs"
        if not able:
            lacking = ", ".join(
                f"{r.id} lacks {_choices(s.requires - r.device_kinds())}" for r in pool
            )
            reason = (
                f"no robot of {where} can do it: it {needs} ({lacking or 'no robot may take it'})"
            )
        else:
            reason = (
                f"it needs {s.robots} robots at once but only {', '.join(able)} of {where} "
                f"can do it (it {needs})"
            )
        raise ConfigError(
            f"{reason}; add robots with those devices, or change requires/allowed/robots",
            file=mission.source,
            entry=f"subtask {s.id}",
        )


def fleet_path(mission: Mission, cwd: str | Path | None = None, roots: Sequence[str | Path] = ()) -> Path | None:
    """The fleet file ``mission`` names, resolved (see the module docstring), else in ``roots``
    in turn; None if it names none.

    Raises ConfigError if it names a file that cannot be found.
    """
    if mission.fleet is None:
        return None
    wanted = Path(mission.fleet).expanduser()
    if wanted.is_absolute():
        candidates = [wanted]
    else:
        here = Path(mission.source).resolve().parent if mission.source != "<memory>" else None
        bases = [here, *here.parents] if here is not None else []
        candidates = [b / wanted for b in [*bases, Path(cwd) if cwd else Path.cwd(), *map(Path, roots)]]
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(
        f"fleet file {mission.fleet!r} not found next to the mission, in a folder above it or in "
        f"the working directory; give a path relative to the repository root",
        file=mission.source,
        entry="[mission] > fleet",
    )


def load_fleet_for(mission: Mission, cwd: str | Path | None = None) -> Fleet:
    """Load the fleet ``mission`` names and check the mission against it."""
    path = fleet_path(mission, cwd)
    if path is None:
        raise ConfigError(
            'the mission names no fleet; add fleet = "deploy/fleets/<name>.toml" or give a fleet file',
            file=mission.source,
            entry="[mission]",
        )
    fleet = load_fleet(path)
    check_mission_against_fleet(mission, fleet)
    return fleet


@dataclass(frozen=True, slots=True)
class Resolved:
    """A mission and the fleet it runs on, checked against each other, and where each was read."""

    fleet: Fleet
    mission: Mission
    mission_path: Path | None  # absolute; None: an in-memory mission
    fleet_path: Path | None  # absolute; None: an in-memory fleet


def _named(name: str, scenarios: str | Path | None) -> Path:
    if scenarios is None:
        raise ConfigError(f"{name!r} is not a mission file; name one (a path ending in .toml)")
    folder = Path(scenarios)
    path = folder / f"{name}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in folder.glob("*.toml"))
        raise ConfigError(f"no scenario {name!r} in {folder} (one of {', '.join(known)}); "
                          "name a mission file (a path ending in .toml)")
    return path.resolve()


def resolve(
    mission: Mission | str | Path,
    fleet: Fleet | str | Path | None = None,
    *,
    cwd: str | Path | None = None,
    roots: Sequence[str | Path] = (),
    scenarios: str | Path | None = None,
) -> Resolved:
    """The one rule for which mission runs on which fleet (every command that takes both).

    ``mission``: a Mission, a mission file (a Path, or a string with a ``/`` or ending in
    ``.toml``) or the name of a mission in the folder ``scenarios`` (the simulator's commands
    pass its own, ``ubswarm_sim.scenarios.FOLDER``: ``rescue``, ``mapping-exp1``, ...).
    ``fleet``: a Fleet, a fleet file, or None: the fleet file the mission names, looked for next
    to the mission and in every folder above it, then in ``cwd`` (default: the working
    directory), then in ``roots``.  The mission is always checked against the fleet.
    """
    if isinstance(mission, Mission):
        mpath = None if mission.source == "<memory>" else Path(mission.source).resolve()
    elif isinstance(mission, Path) or mission.endswith(".toml") or "/" in mission:
        mpath = Path(mission).resolve()
        mission = load_mission(mpath)
    else:
        mpath = _named(mission, scenarios)
        mission = load_mission(mpath)
    if isinstance(fleet, Fleet):
        fpath = None if fleet.source == "<memory>" else Path(fleet.source).resolve()
    else:
        if fleet is not None:
            fpath = Path(fleet).resolve()
        else:
            found = fleet_path(mission, cwd, roots)
            if found is None:
                raise ConfigError('the mission names no fleet; add fleet = "deploy/fleets/<name>.toml" or give a fleet file',
                                  file=mission.source, entry="[mission]")
            fpath = found.resolve()
        fleet = load_fleet(fpath)
    check_mission_against_fleet(mission, fleet)
    return Resolved(fleet, mission, mpath, fpath)
