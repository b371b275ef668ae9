"""JSON Schemas of the wire messages, read off the codec's own converters (one source of truth).

The codec builds one converter per message record from its type hints
(:mod:`ubswarm_mesh.wire.codec`); this module walks that converter tree, so a
field added to a record appears in its schema with no code here.  A message
decoded from MessagePack (``msgpack.unpackb``) and written as JSON is an
instance of :func:`envelope_schema` of its ``type``: recordings use these as
their ``jsonschema`` schemas (``ubswarm record``), so Foxglove and other tools
read the fields by name.
"""

from __future__ import annotations

import json
import math
from functools import cache
from typing import Any

from ..names import NAME_RE
from . import codec
from .messages import BODY_TYPES, SCHEMA_VERSION, Category, Kind, Priority

__all__ = ["body_schema", "envelope_schema", "schema_bytes"]

_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_NAME = "^" + NAME_RE.pattern + "$"
_NAMES = "^" + NAME_RE.pattern + "(," + NAME_RE.pattern + ")*$"


def _of(conv: Any) -> dict[str, Any]:
    """The JSON Schema of one codec converter (what its ``dec`` accepts)."""
    c = codec
    if isinstance(conv, c._Str):
        out: dict[str, Any] = {"type": "string", "maxLength": c.MAX_STRING}
        if conv.name is not None:
            pattern = _NAMES if conv.listed else _NAME
            out["pattern"] = f"^$|{pattern}" if conv.empty_ok else pattern
        return out
    if isinstance(conv, c._Bool):
        return {"type": "boolean"}
    if isinstance(conv, c._Int):
        return {"type": "integer", "minimum": -(1 << c.MAX_INT_BITS) + 1, "maximum": (1 << c.MAX_INT_BITS) - 1}
    if isinstance(conv, c._Float):
        return {"type": "number", "minimum": -c.MAX_FLOAT, "maximum": c.MAX_FLOAT}
    if isinstance(conv, c._Range):  # a field's own range, on the number or on each item of an array
        inner = _of(conv.inner)
        target = inner.get("items", inner) if inner.get("type") == "array" else inner
        for t in target.get("anyOf", [target]):
            if t.get("type") in ("integer", "number"):
                t.update({k: v for k, v in (("minimum", conv.lo), ("maximum", conv.hi)) if math.isfinite(v)})
        return inner
    if isinstance(conv, c._Enum):
        values = [m.value for m in conv.cls]  # type: ignore[attr-defined]
        return {"type": "string" if conv.raw is str else "integer", "enum": values, "title": conv.cls.__name__}
    if isinstance(conv, c._Tuple):
        return {"type": "array", "items": _of(conv.item), "maxItems": c.MAX_SEQUENCE}
    if isinstance(conv, c._Fixed):
        n = len(conv.items)
        items = [_of(i) for i in conv.items]
        same = all(i == items[0] for i in items)
        # one item schema when they agree (what most viewers understand), else the tuple form
        return {"type": "array", "minItems": n, "maxItems": n, **({"items": items[0]} if same else {"prefixItems": items})}
    if isinstance(conv, c._Pairs):
        return {"type": "object", "additionalProperties": _of(conv.value), "maxProperties": c.MAX_SEQUENCE}
    if isinstance(conv, c._EnumSet):
        return {"type": "array", "items": _of(conv.item), "uniqueItems": True}
    if isinstance(conv, c._Optional):
        return {"anyOf": [_of(conv.inner), {"type": "null"}]}
    if isinstance(conv, c._Plain):
        scalar = [{"type": "string"}, {"type": "number"}, {"type": "boolean"}]
        return {"anyOf": [*scalar, {"type": "array"}], "description": "a scalar, or arrays of scalars"}
    if isinstance(conv, c._Record):
        return {
            "type": "object",
            "title": conv.cls.__name__,
            "properties": {f.name: _of(f.conv) for f in conv.fields},
            "required": list(conv.required),
            "additionalProperties": False,
        }
    raise TypeError(f"no JSON Schema for codec converter {type(conv).__name__}")  # a new converter kind


@cache
def body_schema(type_name: str) -> dict[str, Any]:
    """The schema of one message body (``"status"``, ``"claim"``, ...: the envelope's ``type``)."""
    cls = BODY_TYPES.get(type_name)
    if cls is None:
        raise ValueError(f"unknown message type {type_name!r}; one of {', '.join(BODY_TYPES)}")
    return _of(codec._schema(cls))


@cache
def envelope_schema(type_name: str) -> dict[str, Any]:
    """The schema of a whole message of ``type_name``: the envelope's header fields around its body."""
    body = body_schema(type_name)
    props: dict[str, Any] = {
        "v": {"const": SCHEMA_VERSION},
        "type": {"const": type_name},
        "kind": {"type": "string", "enum": [k.value for k in Kind]},
        "cat": {"type": "string", "enum": [k.value for k in Category]},
        "prio": {"type": "integer", "enum": [int(p) for p in Priority]},
        "origin": {"type": "string", "pattern": _NAME},
        "seq": {"type": "integer", "minimum": 0},
        "ts": {"type": "number", "description": "mission-clock seconds at publication"},
        "deadline": {"type": "number", "description": "realtime messages only"},
        "rate": {"type": "number", "exclusiveMinimum": 0, "description": "stream messages only (Hz)"},
        "boot": {"type": "integer", "minimum": 0,
                 "description": "the writer's stream, drawn when its outbox starts; (boot, seq) only moves forward"},
        "body": body,
    }
    assert set(props) == set(codec._HEADER_KEYS), "envelope fields changed: update this schema"
    return {
        "$schema": _DRAFT,
        "$id": f"ubswarm/{type_name}",
        "title": f"ubswarm {type_name} message (wire schema version {SCHEMA_VERSION})",
        "type": "object",
        "properties": props,
        "required": ["v", "type", "kind", "cat", "prio", "origin", "seq", "ts", "body"],
        "additionalProperties": False,
    }


@cache
def schema_bytes(type_name: str) -> bytes:
    """:func:`envelope_schema` as compact UTF-8 JSON (what a recording stores)."""
    return json.dumps(envelope_schema(type_name), separators=(",", ":"), sort_keys=True).encode()
