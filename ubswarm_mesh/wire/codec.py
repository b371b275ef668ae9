"""MessagePack codec for :class:`~ubswarm_mesh.wire.messages.Envelope` (docs/design.md "Wire format").

One Zenoh sample carries one MessagePack map with string keys::

    {"v": 1, "type": "status", "kind": "document", "cat": "stream", "prio": 5,
     "origin": "R1", "seq": 42, "ts": 12.5, "rate": 2.0, "boot": 7140..., "body": {...}}

``deadline`` is present for realtime messages only, ``rate`` for stream messages
only, ``boot`` (the writer's stream, see ``Envelope.boot``) when it is not 0.  ``body`` is the message record as a map of its fields.  Everything is
plain MessagePack (str, int, float, bool, nil, arrays, maps), so
``msgpack.unpackb(data)`` in any tool reads every message.

Bodies are (de)serialised generically from the dataclass type hints, so a new
message record needs no codec code (a specialised encoder and decoder per type,
compiled from the same converters, takes the common case; see below).  Supported field types and their wire form:

==============================  ==============================================
``str`` ``int`` ``float`` ``bool``  the same (ints are accepted for floats; bool
                                is never an int; NaN and infinities are refused)
``StrEnum`` / ``IntEnum``       the member's value
nested dataclass record         a map of its fields
``tuple[X, ...]``               an array
``tuple[X, Y]`` (fixed)         an array of that length
``tuple[tuple[str, X], ...]``   a map ``{name: X}`` (order kept, names unique)
``frozenset[Enum]``             an array of values, sorted, no duplicates
``X | None``                    nil or X
``object``                      a plain scalar (str/int/float/bool) or an array
                                of those (decoded as a tuple)
==============================  ==============================================

A field with a default may be left out of a map (it decodes to the default),
so adding a defaulted field stays readable by older senders; unknown fields
are refused.  String fields that go into key expressions (robot, mission and
sub-task ids: see ``NAME_FIELDS``) must pass :func:`ubswarm_mesh.names.check_name`;
they may be empty only where the record's default is ``""`` (e.g.
``Command.mission``) or where empty means "nobody" (``Round.winner``, which
names several robots joined by commas when a team won).

:func:`decode` raises :class:`~ubswarm_mesh.errors.WireError` naming the field
and the problem (``body.held[1].epoch: expected int, got str``) and never any
other exception nor a half-built object.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from enum import Enum
from functools import cache
from typing import Any

import msgpack

from ..errors import DeadlineExpired, InvalidNameError, WireError
from ..limits import (
    FIELD_RANGES,
    KEPT_MAX_BYTES,
    MAX_FLOAT,
    MAX_INT_BITS,
    MAX_MESSAGE_BYTES,
    MAX_SEQUENCE,
    MAX_STRING,
)
from ..names import check_name
from .messages import (
    BODY_TYPES,
    SCHEMA_VERSION,
    Action,
    Bid,
    Body,
    Category,
    Claim,
    Command,
    Devices,
    Envelope,
    Event,
    EventType,
    HalReply,
    HalRequest,
    Kind,
    MissionSpec,
    Priority,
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
    "MAX_MESSAGE_BYTES",
    "MAX_SEQUENCE",
    "MAX_STRING",
    "NAME_FIELDS",
    "DEFAULT_STREAM_RATE_HZ",
    "BODY_DEFAULTS",
    "encode",
    "decode",
    "envelope",
    "wire_name",
]

MAX_PLAIN_DEPTH = 4  # nesting of arrays inside an ``object`` value

# Fields whose strings become key-expression segments (str or tuple[str, ...] fields).
NAME_FIELDS = frozenset(
    "id robot mission subtask target origin holders caller winner timeouts after allowed robots device client holder".split()
)
_EMPTY_MEANS_NOBODY = frozenset({"winner"})
_COMMA_LISTS = frozenset({"winner"})  # several names joined by commas (a team won the round)

DEFAULT_STREAM_RATE_HZ = 1.0

# Header defaults per body type, used by :func:`envelope`:
# (kind, category, priority).  Commands, claims and bids are raised to
# INTERACTIVE_HIGH because the allocation depends on them arriving first;
# periodic data (status, utility, devices, progress) stays at DATA.
BODY_DEFAULTS: dict[type, tuple[Kind, Category, Priority]] = {
    Status: (Kind.DOCUMENT, Category.STREAM, Priority.DATA),
    Utility: (Kind.DOCUMENT, Category.SIMPLE, Priority.DATA),
    Devices: (Kind.DOCUMENT, Category.SIMPLE, Priority.DATA),
    Command: (Kind.COMMAND, Category.SIMPLE, Priority.INTERACTIVE_HIGH),
    Event: (Kind.EVENT, Category.SIMPLE, Priority.DATA_HIGH),
    Bid: (Kind.REQUEST_REPLY, Category.SIMPLE, Priority.INTERACTIVE_HIGH),
    Claim: (Kind.EVENT, Category.SIMPLE, Priority.INTERACTIVE_HIGH),
    MissionSpec: (Kind.DOCUMENT, Category.SIMPLE, Priority.DATA),
    Progress: (Kind.DOCUMENT, Category.SIMPLE, Priority.DATA),
    Round: (Kind.DOCUMENT, Category.SIMPLE, Priority.DATA_HIGH),
    Scan: (Kind.DOCUMENT, Category.STREAM, Priority.DATA),
    Record: (Kind.DOCUMENT, Category.SIMPLE, Priority.DATA),
    # co-workers wait on each other's syncs (a pull starts when every puller gripped)
    Sighting: (Kind.EVENT, Category.SIMPLE, Priority.INTERACTIVE_HIGH),
    Sync: (Kind.EVENT, Category.SIMPLE, Priority.INTERACTIVE_HIGH),
    # an operator's request to one device: ahead of data; reads are realtime (a deadline)
    HalRequest: (Kind.REQUEST_REPLY, Category.SIMPLE, Priority.INTERACTIVE_HIGH),
    HalReply: (Kind.REQUEST_REPLY, Category.SIMPLE, Priority.INTERACTIVE_HIGH),
}
# Events that change the allocation are raised like commands.
_URGENT_EVENTS = frozenset(
    {EventType.SENSOR_FAILED, EventType.STUCK, EventType.HELP, EventType.LEFT, EventType.LOST_CLAIM,
     EventType.BOARD_LOST}
)

_TYPE_NAMES: dict[type, str] = {cls: name for name, cls in BODY_TYPES.items()}
_HEADER_KEYS = (
    "v",
    "type",
    "kind",
    "cat",
    "prio",
    "origin",
    "seq",
    "ts",
    "deadline",
    "rate",
    "boot",
    "body",
)


class _Invalid(Exception):
    """Internal: a value failed validation; ``path`` is filled in innermost first."""

    def __init__(self, problem: str) -> None:
        super().__init__(problem)
        self.problem = problem
        self.path: list[str] = []

    def where(self, *prefix: str) -> str:
        out = ""
        for seg in [*prefix, *reversed(self.path)]:
            out += seg if seg.startswith("[") or not out else "." + seg
        return out or "message"


def _show(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _got(value: object) -> str:
    return f"got {type(value).__name__} {_show(value)}"


# --------------------------------------------------------------------------- converters
# Each converter has ``enc(value) -> plain`` and ``dec(plain) -> value``; both validate.


class _Conv:
    __slots__ = ()

    def enc(self, v: Any) -> Any:
        raise NotImplementedError

    def dec(self, v: Any) -> Any:
        raise NotImplementedError


class _Str(_Conv):
    __slots__ = ("name", "empty_ok", "listed")

    def __init__(self, name: str | None, empty_ok: bool, listed: bool = False) -> None:
        self.name = name  # what the string names, when it goes into keys
        self.empty_ok = empty_ok
        self.listed = listed  # comma-separated names

    def _check(self, v: Any) -> str:
        if type(v) is not str:
            raise _Invalid(f"expected str, {_got(v)}")
        if len(v) > MAX_STRING:
            raise _Invalid(f"string of {len(v)} characters exceeds the limit of {MAX_STRING}")
        if self.name is not None and not (self.empty_ok and v == ""):
            try:
                for part in v.split(",") if self.listed else (v,):
                    check_name(part, self.name)
            except InvalidNameError as e:
                raise _Invalid(str(e)) from None
        return v

    enc = dec = _check


class _Int(_Conv):
    __slots__ = ()

    def _check(self, v: Any) -> int:
        if type(v) is not int:  # bool and IntEnum are not plain ints on the wire
            if isinstance(v, int) and not isinstance(v, bool):
                return int(v)
            raise _Invalid(f"expected int, {_got(v)}")
        if not -(1 << MAX_INT_BITS) < v < (1 << MAX_INT_BITS):
            raise _Invalid(f"int {v} does not fit in {MAX_INT_BITS} bits")
        return v

    enc = dec = _check


class _Float(_Conv):
    __slots__ = ()

    def _check(self, v: Any) -> float:
        if type(v) is float:
            f = v
        elif isinstance(v, int) and not isinstance(v, bool):
            f = float(v)
        else:
            raise _Invalid(f"expected float, {_got(v)}")
        if not math.isfinite(f):
            raise _Invalid(f"expected a finite float, got {f!r}")
        if abs(f) > MAX_FLOAT:
            raise _Invalid(f"float {f!r} is out of range (|x| <= {MAX_FLOAT:g})")
        return f

    enc = dec = _check


class _Bool(_Conv):
    __slots__ = ()

    def _check(self, v: Any) -> bool:
        if type(v) is not bool:
            raise _Invalid(f"expected bool, {_got(v)}")
        return v

    enc = dec = _check


class _Enum(_Conv):
    __slots__ = ("cls", "by_value", "raw")

    def __init__(self, cls: type[Enum]) -> None:
        self.cls = cls
        self.by_value = {m.value: m for m in cls}  # type: ignore[var-annotated]
        self.raw = str if all(type(m.value) is str for m in cls) else int

    def _allowed(self) -> str:
        return ", ".join(repr(m.value) for m in self.cls)  # type: ignore[var-annotated]

    def enc(self, v: Any) -> Any:
        if isinstance(v, self.cls):
            return v.value
        raise _Invalid(f"expected {self.cls.__name__}, {_got(v)}")

    def dec(self, v: Any) -> Any:
        if type(v) is not self.raw:
            raise _Invalid(f"expected {self.cls.__name__} ({self.raw.__name__}), {_got(v)}")
        try:
            return self.by_value[v]
        except KeyError:
            raise _Invalid(
                f"{_show(v)} is not a {self.cls.__name__}; one of {self._allowed()}"
            ) from None


def _seq(v: Any, what: str) -> Any:
    if len(v) > MAX_SEQUENCE:
        raise _Invalid(f"{what} of {len(v)} items exceeds the limit of {MAX_SEQUENCE}")
    return v


class _Tuple(_Conv):
    __slots__ = ("item",)

    def __init__(self, item: _Conv) -> None:
        self.item = item

    def _map(self, v: Any, fn: Callable[[Any], Any], accept: tuple[type, ...]) -> tuple[Any, ...]:
        if type(v) not in accept:
            raise _Invalid(f"expected an array, {_got(v)}")
        _seq(v, "array")
        out = []
        for i, x in enumerate(v):
            try:
                out.append(fn(x))
            except _Invalid as e:
                e.path.append(f"[{i}]")
                raise
        return tuple(out)

    def enc(self, v: Any) -> Any:
        return list(self._map(v, self.item.enc, (tuple, list)))

    def dec(self, v: Any) -> Any:
        return self._map(v, self.item.dec, (list,))


class _Fixed(_Conv):
    __slots__ = ("items",)

    def __init__(self, items: tuple[_Conv, ...]) -> None:
        self.items = items

    def _map(self, v: Any, enc: bool, accept: tuple[type, ...]) -> tuple[Any, ...]:
        if type(v) not in accept:
            raise _Invalid(f"expected an array of {len(self.items)}, {_got(v)}")
        if len(v) != len(self.items):
            raise _Invalid(f"expected an array of {len(self.items)} items, got {len(v)}")
        out = []
        for i, (conv, x) in enumerate(zip(self.items, v, strict=True)):
            try:
                out.append(conv.enc(x) if enc else conv.dec(x))
            except _Invalid as e:
                e.path.append(f"[{i}]")
                raise
        return tuple(out)

    def enc(self, v: Any) -> Any:
        return list(self._map(v, True, (tuple, list)))

    def dec(self, v: Any) -> Any:
        return self._map(v, False, (list,))


class _Pairs(_Conv):
    """``tuple[tuple[str, X], ...]`` on the wire as a map ``{name: X}``."""

    __slots__ = ("key", "value")

    def __init__(self, key: _Conv, value: _Conv) -> None:
        self.key = key
        self.value = value

    def enc(self, v: Any) -> Any:
        if type(v) not in (tuple, list):
            raise _Invalid(f"expected a tuple of (name, value) pairs, {_got(v)}")
        _seq(v, "map")
        out: dict[str, Any] = {}
        for i, pair in enumerate(v):
            try:
                if type(pair) not in (tuple, list) or len(pair) != 2:
                    raise _Invalid(f"expected a (name, value) pair, {_got(pair)}")
                k = self.key.enc(pair[0])
                if k in out:
                    raise _Invalid(f"duplicate name {k!r}")
                out[k] = self.value.enc(pair[1])
            except _Invalid as e:
                e.path.append(f"[{i}]")
                raise
        return out

    def dec(self, v: Any) -> Any:
        if type(v) is not dict:
            raise _Invalid(f"expected a map, {_got(v)}")
        _seq(v, "map")
        out = []
        for k, x in v.items():
            try:
                out.append((self.key.dec(k), self.value.dec(x)))
            except _Invalid as e:
                e.path.append(f"[{_show(k)}]")
                raise
        return tuple(out)


class _EnumSet(_Conv):
    __slots__ = ("item",)

    def __init__(self, item: _Enum) -> None:
        self.item = item

    def enc(self, v: Any) -> Any:
        if not isinstance(v, (frozenset, set)):
            raise _Invalid(f"expected a frozenset, {_got(v)}")
        _seq(v, "set")
        return sorted(self.item.enc(x) for x in v)

    def dec(self, v: Any) -> Any:
        if type(v) is not list:
            raise _Invalid(f"expected an array, {_got(v)}")
        _seq(v, "array")
        out = set()
        for i, x in enumerate(v):
            try:
                m = self.item.dec(x)
                if m in out:
                    raise _Invalid(f"duplicate {x!r}")
                out.add(m)
            except _Invalid as e:
                e.path.append(f"[{i}]")
                raise
        return frozenset(out)


class _Optional(_Conv):
    __slots__ = ("inner",)

    def __init__(self, inner: _Conv) -> None:
        self.inner = inner

    def enc(self, v: Any) -> Any:
        return None if v is None else self.inner.enc(v)

    def dec(self, v: Any) -> Any:
        return None if v is None else self.inner.dec(v)


class _Plain(_Conv):
    """An ``object`` field: str, int, float or bool, or arrays of them (as tuples)."""

    __slots__ = ()
    _scalars = (_Str(None, True), _Int(), _Float())

    def _walk(self, v: Any, depth: int, enc: bool) -> Any:
        t = type(v)
        if t is bool:
            return v
        if t is str:
            return self._scalars[0].enc(v)
        if t is int or (enc and isinstance(v, int)):
            return self._scalars[1].enc(v)
        if t is float:
            return self._scalars[2].enc(v)
        if t is list or (enc and t is tuple):
            if depth >= MAX_PLAIN_DEPTH:
                raise _Invalid(f"arrays nested deeper than {MAX_PLAIN_DEPTH}")
            _seq(v, "array")
            out = []
            for i, x in enumerate(v):
                try:
                    out.append(self._walk(x, depth + 1, enc))
                except _Invalid as e:
                    e.path.append(f"[{i}]")
                    raise
            return out if enc else tuple(out)
        raise _Invalid(f"expected str, int, float, bool or an array of them, {_got(v)}")

    def enc(self, v: Any) -> Any:
        return self._walk(v, 0, True)

    def dec(self, v: Any) -> Any:
        return self._walk(v, 0, False)


def _bound(x: float) -> str:
    return str(x) if isinstance(x, int) and abs(x) < 1e6 else f"{x:g}" if not isinstance(x, int) else f"2^{x.bit_length()}-1" if x & (x + 1) == 0 else f"2^{x.bit_length() - 1}"


class _Range(_Conv):
    """A numeric field with a range of its own (``limits.FIELD_RANGES``); arrays of numbers
    (a location) are checked item by item."""

    __slots__ = ("inner", "lo", "hi")

    def __init__(self, inner: _Conv, lo: float, hi: float) -> None:
        self.inner = inner
        self.lo = lo
        self.hi = hi

    def _check(self, v: Any) -> Any:
        for x in v if isinstance(v, tuple | list) else (v,):
            if x is not None and not self.lo <= x <= self.hi:
                raise _Invalid(f"{_show(x)} is out of range {_bound(self.lo)}..{_bound(self.hi)}")
        return v

    def enc(self, v: Any) -> Any:
        return self._check(self.inner.enc(v))

    def dec(self, v: Any) -> Any:
        return self._check(self.inner.dec(v))


@dataclasses.dataclass(frozen=True, slots=True)
class _Field:
    name: str
    conv: _Conv
    required: bool


class _Record(_Conv):
    __slots__ = ("cls", "fields", "by_name", "required")

    def __init__(self, cls: type, fields: tuple[_Field, ...]) -> None:
        self.cls = cls
        self.fields = fields
        self.by_name = {f.name: f for f in fields}
        self.required = tuple(f.name for f in fields if f.required)

    def enc(self, v: Any) -> Any:
        if type(v) is not self.cls:
            raise _Invalid(f"expected {self.cls.__name__}, {_got(v)}")
        out = {}
        for f in self.fields:
            try:
                out[f.name] = f.conv.enc(getattr(v, f.name))
            except _Invalid as e:
                e.path.append(f.name)
                raise
        return out

    def dec(self, v: Any) -> Any:
        if type(v) is not dict:
            raise _Invalid(f"expected a {self.cls.__name__} map, {_got(v)}")
        kwargs = {}
        for k, x in v.items():
            f = self.by_name.get(k)
            if f is None:
                raise _Invalid(
                    f"unknown field {_show(k)} in {self.cls.__name__}; "
                    f"fields are {', '.join(self.by_name)}"
                )
            try:
                kwargs[k] = f.conv.dec(x)
            except _Invalid as e:
                e.path.append(k)
                raise
        missing = [n for n in self.required if n not in kwargs]
        if missing:
            raise _Invalid(f"{self.cls.__name__} is missing field(s) {', '.join(missing)}")
        try:
            return self.cls(**kwargs)
        except (TypeError, ValueError) as e:  # a record's own validation, if it has any
            raise _Invalid(f"invalid {self.cls.__name__}: {e}") from None


# --------------------------------------------------------------------------- schema building


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _conv_for(tp: Any, field_name: str, empty_ok: bool) -> _Conv:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if _is_union(tp):
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1 and len(args) == 2:
            return _Optional(_conv_for(rest[0], field_name, empty_ok))
        raise TypeError(f"codec supports only 'X | None' unions, not {tp!r} ({field_name})")
    if tp is str:
        name = field_name if field_name in NAME_FIELDS else None
        return _Str(name, empty_ok or field_name in _EMPTY_MEANS_NOBODY, field_name in _COMMA_LISTS)
    if tp is bool:
        return _Bool()
    if tp is int:
        return _Int()
    if tp is float:
        return _Float()
    if tp is object:
        return _Plain()
    if isinstance(tp, type) and issubclass(tp, Enum):
        return _Enum(tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _schema(tp)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            item = args[0]
            if typing.get_origin(item) is tuple:
                pair = typing.get_args(item)
                if len(pair) == 2 and pair[0] is str and pair[1] is not Ellipsis:
                    return _Pairs(_Str(None, False), _conv_for(pair[1], field_name, False))
            return _Tuple(_conv_for(item, field_name, False))
        if args and Ellipsis not in args:
            return _Fixed(tuple(_conv_for(a, field_name, False) for a in args))
    if origin in (frozenset, set) and len(args) == 1:
        item = _conv_for(args[0], field_name, False)
        if isinstance(item, _Enum):
            return _EnumSet(item)
    raise TypeError(f"codec cannot (de)serialise field {field_name!r} of type {tp!r}")


@cache
def _schema(cls: type) -> _Record:
    """The per-type converter, built once from the dataclass type hints."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        has_default = (
            f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        )
        conv = _conv_for(hints[f.name], f.name, empty_ok=f.default == "")
        bounds = FIELD_RANGES.get(f"{cls.__name__}.{f.name}")
        if bounds is not None:
            conv = _Range(conv, *bounds)
        fields.append(_Field(f.name, conv, required=not has_default))
    return _Record(cls, tuple(fields))


# --------------------------------------------------------------------------- specialised converters
# Each record type also gets a straight-line encoder and decoder, compiled once from its
# converters above (so from the same type hints).  They only *accept*: any value they are
# not sure of raises _Slow, and the caller then runs the generic converters on the whole
# message, which give the one error message or the same result.  Scalars, enums, names
# and nested records are inlined; every other field calls its generic converter.


class _Slow(Exception):
    """Internal: the specialised path declines; the generic converters decide."""


_MISSING = object()
_NAMES_KEPT = 1024  # valid names remembered per name field (check_name is a regex)


def _check_src(conv: _Conv, x: str, a: str, ns: dict[str, Any], enc: bool, pad: str) -> list[str]:
    """Lines that check ``x`` against ``conv`` and assign its wire (enc) or record (dec) form to ``a``."""
    i = len(ns)
    t = type(conv)
    if t is _Str:
        ns[f"c{i}"] = conv
        lines = [f"if {x}.__class__ is not str or len({x}) > {MAX_STRING}: raise _Slow"]
        if conv.name is not None:
            ns[f"ok{i}"] = ok = set()
            lines += [f"if {x} not in ok{i}:", f"    c{i}._check({x})",
                      f"    if len(ok{i}) < {_NAMES_KEPT}: ok{i}.add({x})"]
            del ok
        lines.append(f"{a} = {x}")
    elif t is _Int:
        lines = [f"if {x}.__class__ is not int or not {-(1 << MAX_INT_BITS)} < {x} < {1 << MAX_INT_BITS}: raise _Slow",
                 f"{a} = {x}"]
    elif t is _Float:
        lines = [f"if {x}.__class__ is not float:", f"    if {x}.__class__ is not int: raise _Slow",
                 f"    {x} = float({x})", f"if not -{MAX_FLOAT!r} <= {x} <= {MAX_FLOAT!r}: raise _Slow", f"{a} = {x}"]
    elif t is _Bool:
        lines = [f"if {x}.__class__ is not bool: raise _Slow", f"{a} = {x}"]
    elif t is _Enum and enc:
        ns[f"e{i}"] = conv.cls
        lines = [f"if {x}.__class__ is not e{i}: raise _Slow", f"{a} = {x}._value_"]
    elif t is _Enum:
        ns[f"e{i}"], ns[f"r{i}"] = conv.by_value, conv.raw
        lines = [f"{a} = e{i}.get({x}) if {x}.__class__ is r{i} else None", f"if {a} is None: raise _Slow"]
    elif t is _Optional:
        inner = _check_src(conv.inner, x, a, ns, enc, "")
        lines = [f"if {x} is None: {a} = None", "else:", *("    " + s for s in inner)]
    elif t is _Record:
        ns[f"f{i}"] = _compiled(conv.cls)[0 if enc else 1]
        lines = [f"{a} = f{i}({x})"]
    else:
        ns[f"c{i}"] = conv
        lines = [f"{a} = c{i}.{'enc' if enc else 'dec'}({x})"]
    return [pad + s for s in lines]


@cache
def _compiled(cls: type) -> tuple[Callable[[Any], Any], Callable[[Any], Any]]:
    """``cls``'s specialised (encoder, decoder): record -> map, map -> record; both raise _Slow."""
    rec = _schema(cls)
    dc = {f.name: f for f in dataclasses.fields(cls)}
    ns: dict[str, Any] = {"_Slow": _Slow, "isfinite": math.isfinite, "_MISSING": _MISSING, "cls": cls,
                          "names": frozenset(rec.by_name)}
    enc = ["def enc(v):", "    if v.__class__ is not cls: raise _Slow"]
    dec = ["def dec(v):", "    if v.__class__ is not dict or not v.keys() <= names: raise _Slow"]
    positional = all(f.init and not f.kw_only for f in dc.values())
    args = []
    for k, f in enumerate(rec.fields):
        enc.append(f"    x = v.{f.name}")
        enc += _check_src(f.conv, "x", f"a{k}", ns, True, "    ")
        dec.append(f"    x = v.get({f.name!r}, _MISSING)")
        body = _check_src(f.conv, "x", f"a{k}", ns, False, "        ")
        if f.required:
            dec += ["    if x is _MISSING: raise _Slow", *(s[4:] for s in body)]
        else:
            d = dc[f.name]
            ns[f"d{k}"] = d.default if d.default is not dataclasses.MISSING else d.default_factory
            call = "" if d.default is not dataclasses.MISSING else "()"
            dec += [f"    if x is _MISSING: a{k} = d{k}{call}", "    else:", *body]
        args.append(f"a{k}" if positional else f"{f.name}=a{k}")
    enc.append("    return {" + ", ".join(f"{f.name!r}: a{k}" for k, f in enumerate(rec.fields)) + "}")
    dec.append(f"    return cls({', '.join(args)})")
    exec("\n".join(enc + dec), ns)  # noqa: S102 - source built above from the record's converters
    return ns["enc"], ns["dec"]


# --------------------------------------------------------------------------- envelope

_STR = _Str(None, False)
_ORIGIN = _Str("origin", False)
_INT = _Int()
_FLOAT = _Float()
_KIND = _Enum(Kind)
_CAT = _Enum(Category)
_PRIO = _Enum(Priority)
_SEQ = _Range(_INT, *FIELD_RANGES["Envelope.seq"])
_RATE = _Range(_FLOAT, *FIELD_RANGES["Envelope.rate"])
_SEQ_LO, _SEQ_HI = FIELD_RANGES["Envelope.seq"]
_BOOT = _Range(_INT, *FIELD_RANGES["Envelope.boot"])
_BOOT_LO, _BOOT_HI = FIELD_RANGES["Envelope.boot"]
_RATE_LO, _RATE_HI = FIELD_RANGES["Envelope.rate"]


def wire_name(body_type: type) -> str:
    """The envelope ``type`` of a body record class (``Status`` -> ``"status"``)."""
    name = _TYPE_NAMES.get(body_type)
    if name is not None:
        return name
    for name, cls in BODY_TYPES.items():  # a type registered after import
        if cls is body_type:
            return name
    raise WireError(f"{body_type.__name__} is not a wire message; one of {', '.join(BODY_TYPES)}")


def _header_field(name: str, conv: _Conv, v: Any, enc: bool) -> Any:
    try:
        return conv.enc(v) if enc else conv.dec(v)
    except _Invalid as e:
        e.path.append(name)
        raise


def _check_timing(cat: Category, deadline: Any, rate: Any) -> None:
    if cat is Category.REALTIME:
        if deadline is None:
            raise _Invalid("a realtime message needs a deadline")
    elif deadline is not None:
        raise _Invalid(f"deadline is only for realtime messages, not {cat.value}")
    if cat is Category.STREAM:
        if rate is None:
            raise _Invalid("a stream message needs a rate")
        if rate <= 0:
            raise _Invalid(f"rate must be > 0 Hz, got {rate!r}")
    elif rate is not None:
        raise _Invalid(f"rate is only for stream messages, not {cat.value}")


_KINDS = {m.value: m for m in Kind}
_CATS = {m.value: m for m in Category}
_PRIOS = {m.value: m for m in Priority}
_ORIGINS_OK: set[str] = set()
_HEADER_SET = frozenset(_HEADER_KEYS)
_HEADER_REQUIRED = frozenset(("v", "type", "kind", "cat", "prio", "origin", "seq", "ts", "body"))


def _fast_origin(origin: Any) -> str:
    if origin.__class__ is not str:
        raise _Slow
    if origin not in _ORIGINS_OK:  # a str of a valid name once it is in the set
        _ORIGIN._check(origin)
        if len(_ORIGINS_OK) < _NAMES_KEPT:
            _ORIGINS_OK.add(origin)
    return origin


def _fast_float(x: Any) -> float:
    if x.__class__ is not float:
        if x.__class__ is not int:
            raise _Slow
        x = float(x)
    if not -MAX_FLOAT <= x <= MAX_FLOAT:  # NaN fails too
        raise _Slow
    return x


class _Memo:
    """The converted bodies of the last few claims, rounds, records and specs, in each direction.

    A holder republishes its claims every few seconds, every peer answers each catch-up with
    every claim it keeps, and a claim carries its round's bids (one per fleet robot): the same
    bodies are converted again and again, at ~0.2 ms each for 20 bids.  Encoding is keyed by
    the (frozen, hashable) body, decoding by the body's packed bytes, so an entry is only ever
    a conversion that succeeded for exactly that input.  Bounded: cleared when full, and a body
    decoded from more than ``KEPT_MAX_BYTES`` is not kept.
    """

    TYPES = frozenset({Claim, Round, Record, MissionSpec})
    KEPT = 128

    def __init__(self) -> None:
        self.enc: dict[Any, Any] = {}
        self.dec: dict[tuple[type, bytes], Any] = {}
        # the very objects last encoded (a held claim is republished as the same object): found by
        # identity, without hashing 50 bids; each entry holds its body, so its id is not reused
        self.same: dict[int, tuple[Any, Any]] = {}

    def encoded(self, body: Any) -> Any:
        cls = body.__class__
        if cls not in self.TYPES:
            return _compiled(cls)[0](body)
        hit = self.same.get(id(body))
        if hit is not None and hit[0] is body:
            return hit[1]
        try:
            out = self.enc.get(body)
        except TypeError:  # a field that does not hash (a mission's free-form parameters)
            return _compiled(cls)[0](body)
        if out is None:
            out = _compiled(cls)[0](body)
            if len(self.enc) >= self.KEPT:
                self.enc.clear()
            self.enc[body] = out
        if len(self.same) >= self.KEPT:
            self.same.clear()
        self.same[id(body)] = (body, out)
        return out

    def decoded(self, cls: type, raw: Any) -> Any:
        if cls not in self.TYPES:
            return _compiled(cls)[1](raw)
        key = (cls, msgpack.packb(raw, use_bin_type=True))
        out = self.dec.get(key)
        if out is None:
            out = _compiled(cls)[1](raw)
            if len(key[1]) > KEPT_MAX_BYTES:
                return out  # a writer of near-limit messages must not grow a peer by 128 of them
            if len(self.dec) >= self.KEPT:
                self.dec.clear()
            self.dec[key] = out
        return out


_MEMO = _Memo()


def _fast_encode(env: Envelope) -> dict[str, Any]:
    """The map :func:`encode` packs, by the specialised path (raises _Slow or _Invalid to decline)."""
    body, cat = env.body, env.category
    name = _TYPE_NAMES.get(body.__class__)
    seq, deadline, rate = env.seq, env.deadline, env.rate_hz
    if (name is None or env.version != SCHEMA_VERSION or env.kind.__class__ is not Kind or cat.__class__ is not Category
            or env.priority.__class__ is not Priority or seq.__class__ is not int or not _SEQ_LO <= seq <= _SEQ_HI):
        raise _Slow
    out = {"v": SCHEMA_VERSION, "type": name, "kind": env.kind._value_, "cat": cat._value_,
           "prio": env.priority._value_, "origin": _fast_origin(env.origin), "seq": seq, "ts": _fast_float(env.ts)}
    if deadline is not None:
        out["deadline"] = deadline = _fast_float(deadline)
    if rate is not None:
        out["rate"] = rate = _fast_float(rate)
        if not _RATE_LO <= rate <= _RATE_HI:
            raise _Slow
    _check_timing(cat, deadline, rate)
    boot = env.boot
    if boot:
        if boot.__class__ is not int or not _BOOT_LO <= boot <= _BOOT_HI:
            raise _Slow
        out["boot"] = boot
    out["body"] = _MEMO.encoded(body)
    return out


def _fast_decode(m: Any, now: float | None) -> Envelope:
    """The envelope of an unpacked message, by the specialised path (raises _Slow or _Invalid to decline)."""
    if m.__class__ is not dict or not _HEADER_REQUIRED <= m.keys() <= _HEADER_SET:
        raise _Slow
    tname, seq = m["type"], m["seq"]
    body_cls = BODY_TYPES.get(tname) if tname.__class__ is str else None
    kind, cat, prio = _KINDS.get(m["kind"]), _CATS.get(m["cat"]), _PRIOS.get(m["prio"])
    if (body_cls is None or m["v"].__class__ is not int or m["v"] != SCHEMA_VERSION or kind is None or cat is None
            or prio is None or m["kind"].__class__ is not str or m["cat"].__class__ is not str
            or m["prio"].__class__ is not int or seq.__class__ is not int or not _SEQ_LO <= seq <= _SEQ_HI):
        raise _Slow
    deadline, rate = m.get("deadline"), m.get("rate")
    if deadline is not None:
        deadline = _fast_float(deadline)
        if now is not None and deadline < now:
            raise _Slow  # expired: the generic path raises DeadlineExpired
    if rate is not None:
        rate = _fast_float(rate)
        if not _RATE_LO <= rate <= _RATE_HI:
            raise _Slow
    _check_timing(cat, deadline, rate)
    boot = m.get("boot", 0)
    if boot.__class__ is not int or not _BOOT_LO <= boot <= _BOOT_HI:
        raise _Slow
    return Envelope(body=_MEMO.decoded(body_cls, m["body"]), origin=_fast_origin(m["origin"]), seq=seq, ts=_fast_float(m["ts"]),
                    kind=kind, category=cat, priority=prio, deadline=deadline, rate_hz=rate, version=SCHEMA_VERSION,
                    boot=boot)


def encode(env: Envelope) -> bytes:
    """Validate ``env`` and pack it; WireError says what is wrong with it."""
    if type(env) is not Envelope:
        raise WireError(f"encode takes an Envelope, {_got(env)}")
    try:
        try:
            out = _fast_encode(env)
        except Exception:  # declined: the generic converters decide (and word any error)
            out = _encode_map(env)
        data = msgpack.packb(out, use_bin_type=True)
    except _Invalid as e:
        raise WireError(f"cannot encode message: {e.where()}: {e.problem}") from None
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(
            f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}; "
            "split it or send less"
        )
    return data


def _encode_map(env: Envelope) -> dict[str, Any]:
    """The map :func:`encode` packs, by the generic converters; raises _Invalid."""
    name = wire_name(type(env.body))
    if env.version != SCHEMA_VERSION:
        raise _Invalid(
            f"this codec writes schema version {SCHEMA_VERSION}, not {env.version!r}"
        )
    out: dict[str, Any] = {
        "v": SCHEMA_VERSION,
        "type": name,
        "kind": _header_field("kind", _KIND, env.kind, True),
        "cat": _header_field("cat", _CAT, env.category, True),
        "prio": _header_field("prio", _PRIO, env.priority, True),
        "origin": _header_field("origin", _ORIGIN, env.origin, True),
        "seq": _header_field("seq", _SEQ, env.seq, True),
        "ts": _header_field("ts", _FLOAT, env.ts, True),
    }
    if out["seq"] < 0:
        raise _Invalid(f"seq: must be >= 0, got {env.seq}")
    deadline = (
        None if env.deadline is None else _header_field("deadline", _FLOAT, env.deadline, True)
    )
    rate = None if env.rate_hz is None else _header_field("rate", _RATE, env.rate_hz, True)
    _check_timing(env.category, deadline, rate)
    if deadline is not None:
        out["deadline"] = deadline
    if rate is not None:
        out["rate"] = rate
    if env.boot != 0:
        out["boot"] = _header_field("boot", _BOOT, env.boot, True)
    out["body"] = _header_field("body", _schema(type(env.body)), env.body, True)
    return out


def _unpack(data: Any) -> Any:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected bytes, {_got(data)}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}")
    if len(data) == 0:
        raise WireError("empty message")
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            timestamp=0,
        )
    except Exception as e:  # msgpack raises several unrelated types; translate them once, here
        raise WireError(f"not a MessagePack message: {type(e).__name__}: {e}") from e


def decode(data: bytes | bytearray | memoryview, *, now: float | None = None) -> Envelope:
    """Unpack and validate one message.

    Raises WireError on anything wrong, and DeadlineExpired (a WireError) for a
    realtime message whose deadline is before ``now`` (when ``now`` is given);
    the header is validated first, the body of an expired message is not.
    """
    m = _unpack(data)
    try:
        return _fast_decode(m, now)
    except Exception:  # declined: the generic converters decide (and word any error)
        return _decode_map(m, now)


def _decode_map(m: Any, now: float | None) -> Envelope:
    """The envelope of an unpacked message, by the generic converters; raises WireError."""
    if type(m) is not dict:
        raise WireError(f"message: expected a map, {_got(m)}")
    try:
        for k in m:
            if k not in _HEADER_KEYS:
                raise _Invalid(
                    f"unknown envelope field {_show(k)}; fields are {', '.join(_HEADER_KEYS)}"
                )
        missing = [
            k
            for k in ("v", "type", "kind", "cat", "prio", "origin", "seq", "ts", "body")
            if k not in m
        ]
        if missing:
            raise _Invalid(f"envelope is missing field(s) {', '.join(missing)}")
        v = _header_field("v", _INT, m["v"], False)
        if v != SCHEMA_VERSION:
            raise _Invalid(
                f"v: unknown schema version {v}; this peer reads version {SCHEMA_VERSION}"
            )
        tname = _header_field("type", _STR, m["type"], False)
        body_cls = BODY_TYPES.get(tname)
        if body_cls is None:
            raise _Invalid(
                f"type: unknown message type {_show(tname)}; one of {', '.join(BODY_TYPES)}"
            )
        kind = _header_field("kind", _KIND, m["kind"], False)
        cat = _header_field("cat", _CAT, m["cat"], False)
        prio = _header_field("prio", _PRIO, m["prio"], False)
        origin = _header_field("origin", _ORIGIN, m["origin"], False)
        seq = _header_field("seq", _SEQ, m["seq"], False)
        ts = _header_field("ts", _FLOAT, m["ts"], False)
        deadline = m.get("deadline")
        if deadline is not None:
            deadline = _header_field("deadline", _FLOAT, deadline, False)
        rate = m.get("rate")
        if rate is not None:
            rate = _header_field("rate", _RATE, rate, False)
        _check_timing(cat, deadline, rate)
        boot = _header_field("boot", _BOOT, m.get("boot", 0), False)
        if deadline is not None and now is not None and deadline < now:
            raise DeadlineExpired(
                f"realtime {tname} from {origin} seq {seq} expired: deadline {deadline} < now {now}"
            )
        body = _header_field("body", _schema(body_cls), m["body"], False)
    except _Invalid as e:
        raise WireError(e.where() + ": " + e.problem if e.path else e.problem) from None
    return Envelope(
        body=body,
        origin=origin,
        seq=seq,
        ts=ts,
        kind=kind,
        category=cat,
        priority=prio,
        deadline=deadline,
        rate_hz=rate,
        version=v,
        boot=boot,
    )


def envelope(
    body: Body,
    origin: str,
    seq: int,
    ts: float,
    *,
    kind: Kind | None = None,
    category: Category | None = None,
    priority: Priority | None = None,
    deadline: float | None = None,
    rate_hz: float | None = None,
    boot: int = 0,
) -> Envelope:
    """Wrap ``body`` with the header defaults of its type (see ``BODY_DEFAULTS``).

    Giving a ``deadline`` makes the message realtime, giving a ``rate_hz`` makes
    it a stream, unless ``category`` says otherwise.  A stream with no rate gets
    ``DEFAULT_STREAM_RATE_HZ``.  ``Command(PING)`` is a request-reply, and urgent
    events (sensor failed, stuck, help, left, lost claim) are raised to
    INTERACTIVE_HIGH.  The result is validated by :func:`encode`, not here.
    """
    try:
        d_kind, d_cat, d_prio = BODY_DEFAULTS[type(body)]
    except KeyError:
        raise WireError(f"{type(body).__name__} is not a wire message body") from None
    if isinstance(body, Command) and body.action is Action.PING:
        d_kind = Kind.REQUEST_REPLY
    if isinstance(body, Event) and body.event in _URGENT_EVENTS:
        d_prio = Priority.INTERACTIVE_HIGH
    if category is None:
        category = (
            Category.REALTIME
            if deadline is not None
            else Category.STREAM
            if rate_hz is not None
            else d_cat
        )
    if category is Category.STREAM and rate_hz is None:
        rate_hz = DEFAULT_STREAM_RATE_HZ
    if category is Category.REALTIME and deadline is None:
        raise WireError("a realtime message needs a deadline (mission-clock seconds)")
    return Envelope(
        body=body,
        origin=origin,
        seq=seq,
        ts=ts,
        kind=d_kind if kind is None else kind,
        category=category,
        priority=d_prio if priority is None else priority,
        deadline=deadline,
        rate_hz=rate_hz,
        boot=boot,
    )
