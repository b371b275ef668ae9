"""The layout of a recording: an MCAP file (https://mcap.dev) that Foxglove and the ``mcap`` tools open.

* **One channel per key**, the Zenoh key as its topic (``ubswarm/<swarm>/robot/R1/status``).
* **Messages as JSON** (message encoding ``json``), each the wire message exactly as
  ``msgpack.unpackb`` reads it (envelope and body), with a **``jsonschema`` schema per
  message type** (``ubswarm.status``, ``ubswarm.claim``, ...) derived from the codec
  (:mod:`ubswarm_mesh.wire.jsonschema`).
* **Lossless**: a message goes to JSON only when packing the decoded map again
  gives back its exact bytes (true of everything the codec writes); anything else
  (a foreign encoder's float32, bytes, an undecodable payload) is kept verbatim on
  a channel of that key with message encoding ``msgpack`` and no schema.  Replay
  republishes the very bytes that were on the wire either way.
* **Liveliness tokens** (``alive/<rid>``) as JSON ``{"alive": true|false}`` on a
  channel of the token's key (schema ``ubswarm.liveliness``): when a robot appeared
  and vanished.
* A ``ubswarm`` **metadata** record: format version, the recorded key expression,
  and which clock the log times are on (``wall``: receive time, ns since the Unix
  epoch; ``mission``: a simulated run's mission clock, from the wall time of its start).

Data is written in zstd-compressed chunks of at most :data:`CHUNK_SIZE` bytes or
:data:`CHUNK_SPAN_S` recorded seconds, so a recorder killed outright leaves every
finished chunk readable (:func:`read` stops at the
torn end and says so); a clean close adds the summary and index.
"""

from __future__ import annotations

import json
import logging
import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import IO, Any

import msgpack

from ..errors import RecordingError
from ..wire.jsonschema import schema_bytes
from ..wire.messages import BODY_TYPES

__all__ = ["CHUNK_SIZE", "CHUNK_SPAN_S", "FORMAT", "FORMAT_VERSION", "LIVELINESS_SCHEMA", "Item", "Recording", "RecordingStats",
           "RecordingWriter", "read"]

log = logging.getLogger(__name__)

FORMAT = "ubswarm-recording"
FORMAT_VERSION = "1"
CHUNK_SIZE = 256 * 1024  # bytes of messages per chunk at most
CHUNK_SPAN_S = 5.0  # recorded seconds per chunk at most: with CHUNK_SIZE, what a kill -9 can lose
LIVELINESS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "ubswarm liveliness token",
    "type": "object",
    "properties": {"alive": {"type": "boolean", "description": "the token appeared (true) or vanished (false)"}},
    "required": ["alive"],
    "additionalProperties": False,
}
_STD_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
# a float64 NaN or infinity in msgpack (0xcb, then exponent all ones): orjson would write it as null
_NON_FINITE = re.compile(rb"\xcb[\x7f\xff][\xf0-\xff]")


def _encode_json(obj: Any, payload: bytes) -> bytes:
    """``obj`` (decoded from ``payload``) as compact JSON bytes; raises as ``json`` would on NaN or a non-str key.

    orjson is about 10x the stdlib here; a payload that may hold a NaN or
    infinity (orjson writes null for those), or anything orjson refuses, goes
    through the stdlib encoder, which raises, so such a message is kept raw.
    """
    if _orjson_dumps is not None and _NON_FINITE.search(payload) is None:
        try:
            return _orjson_dumps(obj)
        except TypeError:
            pass
    return _STD_JSON(obj).encode()


def _as_json(payload: bytes, pack: Any) -> tuple[dict[str, Any], bytes] | None:
    """(the message, its JSON) when ``payload`` is a wire message that JSON holds exactly
    (packing the decoded map again gives back ``payload``), else None: it is kept raw."""
    if _fast_codec is not None and _orjson_dumps is not None and _NON_FINITE.search(payload) is None:
        # msgspec decodes and packs again in about half msgpack's time.  It reads more than
        # unpackb(strict_map_key=True) does (int keys; timestamps as datetimes), and orjson
        # refuses each of those (a non-str key; a datetime passed through): whatever it
        # refuses, or a payload it would keep raw, takes the reference path below: both write the same file.
        decode, encode = _fast_codec
        try:
            obj = decode(payload)
            if type(obj) is dict and obj.get("type") in BODY_TYPES and encode(obj) == payload:
                return obj, _orjson_dumps(obj, option=_PASSTHROUGH)
        except Exception:  # noqa: BLE001 - decided by the reference path
            pass
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        if type(obj) is dict and obj.get("type") in BODY_TYPES and pack(obj) == payload:
            return obj, _encode_json(obj, payload)
    except Exception:  # noqa: BLE001 - msgpack and json raise several types; the bytes are kept verbatim
        pass
    return None


try:
    from orjson import OPT_PASSTHROUGH_DATETIME as _PASSTHROUGH
    from orjson import dumps as _orjson_dumps
except ImportError:  # pragma: no cover - a dependency; the stdlib still writes the same JSON, slower
    _orjson_dumps, _PASSTHROUGH = None, 0
try:
    import msgspec as _msgspec

    _fast_codec: tuple[Any, Any] | None = (_msgspec.msgpack.Decoder().decode, _msgspec.msgpack.Encoder().encode)
except ImportError:  # optional (no wheel for every board): msgpack reads and packs the same, slower
    _fast_codec = None
_ALIVE = (b'{"alive":false}', b'{"alive":true}')
_MAGIC = b"\x89MCAP0\r\n"


@dataclass(slots=True)
class RecordingStats:
    """What went into a recording so far."""

    samples: int = 0  # messages (puts) recorded
    tokens: int = 0  # liveliness changes recorded
    raw: int = 0  # samples kept verbatim (msgpack channel) instead of as JSON
    bytes_in: int = 0  # payload bytes received
    by_type: Counter[str] = field(default_factory=Counter)
    first_ns: int | None = None
    last_ns: int | None = None

    def as_dict(self) -> dict[str, Any]:
        span = 0.0 if self.first_ns is None or self.last_ns is None else (self.last_ns - self.first_ns) / 1e9
        return {"samples": self.samples, "tokens": self.tokens, "raw": self.raw, "bytes_in": self.bytes_in,
                "by_type": dict(sorted(self.by_type.items())), "span_s": round(span, 3)}


class RecordingWriter:
    """Write samples and liveliness changes into an MCAP file (see the module docstring).

    ``raw=True`` keeps every sample verbatim (msgpack channels only): cheaper to
    write and still replayed byte for byte, but viewers that need JSON see no fields.
    Not thread-safe: one writer thread.
    """

    def __init__(self, out: str | Path | IO[bytes], *, keyexpr: str, clock: str = "wall", raw: bool = False,
                 chunk_size: int = CHUNK_SIZE, chunk_span_s: float = CHUNK_SPAN_S,
                 info: dict[str, str] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        if clock not in ("wall", "mission"):
            raise ValueError(f"clock must be 'wall' or 'mission', not {clock!r}")
        if isinstance(out, (str, Path)):
            try:
                self._file: IO[bytes] | None = open(out, "wb")  # noqa: SIM115 - closed in close()
            except OSError as exc:
                raise RecordingError(f"cannot write the recording {out}: {exc.strerror or exc}") from exc
            stream: IO[bytes] = self._file
        else:
            self._file, stream = None, out
        self._stream = stream
        self._w = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="ubswarm-mesh")
        self._w.add_metadata("ubswarm", {"format": FORMAT, "version": FORMAT_VERSION, "keyexpr": keyexpr,
                                         "clock": clock, "encoding": "raw" if raw else "json", **(info or {})})
        self._raw = raw
        # mcap ends a chunk by size only; this ends one after chunk_span_s of recorded time too
        self._cut = getattr(self._w, "_Writer__finalize_chunk", None)
        self._add = _fast_add_message(self._w) or (lambda cid, t, data, seq: self._w.add_message(cid, t, data, t, seq))
        if self._cut is None:
            log.warning("this mcap version cannot end a chunk early; a killed recorder may lose up to %d bytes", chunk_size)
        self._span_ns = int(chunk_span_s * 1e9)
        self._chunk_t0: int | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._other_schemas: dict[tuple[str, str, bytes], int] = {}
        self._pack = msgpack.Packer(use_bin_type=True).pack
        self.stats = RecordingStats()
        self._closed = False

    # ---------------------------------------------------------------- channels
    def _schema(self, name: str) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            if name == "liveliness":
                data = json.dumps(LIVELINESS_SCHEMA, separators=(",", ":")).encode()
            else:
                data = schema_bytes(name)
            sid = self._schemas[name] = self._w.register_schema(f"ubswarm.{name}", "jsonschema", data)
        return sid

    def _channel(self, key: str, what: str) -> int:
        cid = self._channels.get((key, what))
        if cid is None:
            if what == "raw":
                cid = self._w.register_channel(key, "msgpack", 0, {"ubswarm": "raw"})
            else:
                kind = "liveliness" if what == "liveliness" else "message"
                cid = self._w.register_channel(key, "json", self._schema(what), {"ubswarm": kind})
            self._channels[(key, what)] = cid
        return cid

    # ---------------------------------------------------------------- writing
    def _time(self, t_ns: int) -> None:
        st = self.stats
        if st.first_ns is None:
            st.first_ns = t_ns
        st.last_ns = t_ns
        t0 = self._chunk_t0
        if t0 is None:
            self._chunk_t0 = t_ns
        elif t_ns - t0 >= self._span_ns and self._cut is not None:
            self._cut()  # this item opens the next chunk
            self._chunk_t0 = t_ns

    def sample(self, key: str, payload: bytes, t_ns: int) -> None:
        """One message put on ``key``, received at ``t_ns``."""
        st = self.stats
        self._time(t_ns)
        st.samples += 1
        st.bytes_in += len(payload)
        data, what, seq = payload, "raw", 0
        if not self._raw:
            js = _as_json(payload, self._pack)
            if js is not None:
                obj, data = js
                what = obj["type"]
                s = obj.get("seq")
                seq = s if type(s) is int and 0 <= s < 1 << 32 else 0
        if what == "raw":
            st.raw += 1
            st.by_type["raw"] += 1
        else:
            st.by_type[what] += 1
        self._add(self._channel(key, what), t_ns, data, seq)

    def token(self, key: str, alive: bool, t_ns: int) -> None:
        """A liveliness token on ``key`` appeared (``alive``) or vanished."""
        self._time(t_ns)
        self.stats.tokens += 1
        self._add(self._channel(key, "liveliness"), t_ns, _ALIVE[bool(alive)], 0)

    # ---------------------------------------------------------------- other channels
    def add_channel(self, topic: str, schema: tuple[str, str, bytes], message_encoding: str,
                    metadata: dict[str, str]) -> int:
        """A channel that is not a mesh key (e.g. the Foxglove ones, :mod:`ubswarm_mesh.foxglove.record`):
        ``schema`` is (name, encoding, data); give ``metadata`` a ``ubswarm`` kind other than the
        reader's own ("message", "liveliness", "raw"), so :meth:`Recording.items` leaves it out."""
        sid = self._other_schemas.get(schema)
        if sid is None:
            sid = self._other_schemas[schema] = self._w.register_schema(*schema)
        return self._w.register_channel(topic, message_encoding, sid, metadata)

    def add_message(self, channel_id: int, data: bytes, t_ns: int) -> None:
        """One message on a channel of :meth:`add_channel` (not counted in :attr:`stats`)."""
        self._time(t_ns)
        self._w.add_message(channel_id, t_ns, data, t_ns, 0)

    def flush(self) -> None:
        """Push what finished chunks are buffered to the OS (a killed process keeps them)."""
        try:
            self._stream.flush()
        except (OSError, ValueError) as exc:
            log.debug("flushing the recording: %s", exc)

    def close(self) -> None:
        """Finish the file: last chunk, summary, index, footer.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._w.finish()
        finally:
            if self._file is not None:
                self._file.close()


def _fast_add_message(w: Any) -> Any:
    """``add(channel, t_ns, data, seq)``: ``w.add_message(channel, t_ns, data, t_ns, seq)`` in one struct pack.

    mcap's own add_message builds a Message and writes it field by field (about
    half the JSON recorder's time); this writes the very same bytes, statistics
    and chunk index.  None when this mcap's internals are not the ones it
    knows (then add_message is used): the tests compare both files byte for byte.
    """
    import struct
    from itertools import chain

    from mcap.opcode import Opcode
    from mcap.records import MessageIndex

    st = getattr(w, "_Writer__statistics", None)
    cb = getattr(w, "_Writer__chunk_builder", None)
    fin = getattr(w, "_Writer__maybe_finalize_chunk", None)
    rw = getattr(cb, "record_writer", None)
    size = getattr(w, "_Writer__chunk_size", None)
    if st is None or fin is None or type(size) is not int or not hasattr(cb, "message_indices") or not isinstance(getattr(rw, "_buffer", None), BytesIO):
        return None
    head, opcode = struct.Struct("<BQHIQQ").pack, int(Opcode.MESSAGE)
    counts, indices = st.channel_message_counts, cb.message_indices
    index_head, index_op = struct.Struct("<BQHI").pack, int(Opcode.MESSAGE_INDEX)

    class PackedIndex(MessageIndex):
        """A chunk's message index written in one pack (mcap writes 8 bytes at a time: a fifth of the writer)."""

        def write(self, stream: Any) -> None:
            r = self.records
            stream.write(index_head(index_op, 6 + 16 * len(r), self.channel_id, 16 * len(r)))
            stream.write(struct.pack(f"<{2 * len(r)}Q", *chain.from_iterable(r)))

    def add(cid: int, t: int, data: bytes, seq: int) -> None:
        if st.message_count == 0 or t < st.message_start_time:
            st.message_start_time = t
        if t > st.message_end_time:
            st.message_end_time = t
        counts[cid] += 1
        st.message_count += 1
        if cb.num_messages == 0 or t < cb.message_start_time:
            cb.message_start_time = t
        if t > cb.message_end_time:
            cb.message_end_time = t
        buf = rw._buffer  # replaced when a chunk ends
        idx = indices.get(cid)
        if idx is None:
            idx = indices[cid] = PackedIndex(channel_id=cid, records=[])
        at = buf.tell()
        idx.records.append((t, at))
        cb.num_messages += 1
        buf.write(head(opcode, 22 + len(data), cid, seq, t, t))
        buf.write(data)
        if at + 31 + len(data) > size:  # the chunk's size after it (mcap's own test, without its calls)
            fin()

    return add


# -------------------------------------------------------------------- reading


@dataclass(frozen=True, slots=True)
class Item:
    """One recorded thing: a sample (``payload``, the exact wire bytes) or a token change (``alive``)."""

    t_ns: int
    key: str
    payload: bytes | None = None
    alive: bool | None = None


class Recording:
    """An open recording: its metadata now, its items streamed by :meth:`items` (see :func:`read`)."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self.complete = False  # set by items(): False when the file ends mid-way (a killed recorder)
        self.problem = ""  # why it is incomplete
        self.info = self._info()

    def _open(self) -> IO[bytes]:
        try:
            return open(self.path, "rb")  # noqa: SIM115 - the callers close it
        except OSError as exc:
            raise RecordingError(f"cannot read the recording {self.path}: {exc.strerror or exc}") from exc

    def _info(self) -> dict[str, str]:
        from mcap.records import Header, Metadata

        p = self.path
        info: dict[str, str] | None = None
        with self._open() as f:
            for rec in self._records(f):
                if isinstance(rec, Metadata) and rec.name == "ubswarm":
                    info = dict(rec.metadata)
                    break
                if not isinstance(rec, Header):
                    break  # the recorder writes its metadata right after the header
        if info is None or info.get("format") != FORMAT:
            raise RecordingError(f"{p} is an MCAP file but not a ubswarm recording (no 'ubswarm' metadata "
                                 "after its header); record one with `ubswarm record`")
        if info.get("version") != FORMAT_VERSION:
            raise RecordingError(f"{p} is a ubswarm recording of format version {info.get('version')!r}; "
                                 f"this version reads {FORMAT_VERSION!r}")
        return info

    def _records(self, f: IO[bytes]) -> Iterator[Any]:
        from mcap.exceptions import InvalidMagic, McapError
        from mcap.stream_reader import StreamReader

        p, n = self.path, 0
        if f.read(len(_MAGIC)) != _MAGIC:
            raise RecordingError(f"{p} is not an MCAP file (no MCAP magic at its start); "
                                 "give a file written by `ubswarm record`")
        f.seek(0)
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                n += 1
                yield rec
        except InvalidMagic:
            raise RecordingError(f"{p} is not an MCAP file (no MCAP magic at its start); "
                                 "give a file written by `ubswarm record`") from None
        except RecordingError:
            raise
        except Exception as exc:  # noqa: BLE001 - EndOfFile, zstd, struct: a torn or damaged end
            if n == 0:
                raise RecordingError(f"{p} is not a readable MCAP file ({type(exc).__name__}: {exc})") from None
            kind = "ends early" if isinstance(exc, McapError) else "is damaged"
            self.problem = f"the file {kind} after {n} records ({type(exc).__name__}); it was not closed (a killed recorder?)"

    def items(self) -> Iterator[Item]:
        """Every sample and token change in file order (the order they were received)."""
        from mcap.records import Channel, Footer, Message

        p = self.path
        channels: dict[int, tuple[str, str]] = {}
        self.complete, self.problem = False, ""
        with self._open() as f:
            for rec in self._records(f):
                if isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue  # a channel of an encoding we skip
                    key, kind = ch
                    if kind == "liveliness":
                        try:
                            alive = json.loads(rec.data)["alive"]
                        except (ValueError, KeyError, TypeError):
                            raise RecordingError(f"{p}: a liveliness record on {key} is not {{\"alive\": bool}}") from None
                        yield Item(rec.log_time, key, alive=bool(alive))
                    elif kind == "json":
                        try:
                            payload = msgpack.packb(json.loads(rec.data), use_bin_type=True)
                        except ValueError as exc:
                            raise RecordingError(f"{p}: a message on {key} is not JSON: {exc}") from None
                        yield Item(rec.log_time, key, payload=payload)
                    else:
                        yield Item(rec.log_time, key, payload=bytes(rec.data))
                elif isinstance(rec, Channel):
                    if rec.metadata.get("ubswarm") not in (None, "message", "liveliness", "raw"):
                        continue  # a channel made from the mesh (Foxglove's): not replayed
                    if rec.metadata.get("ubswarm") == "liveliness":
                        channels[rec.id] = (rec.topic, "liveliness")
                    elif rec.message_encoding in ("json", "msgpack"):
                        channels[rec.id] = (rec.topic, rec.message_encoding)
                    else:
                        log.warning("%s: skipping channel %s (message encoding %r)", p, rec.topic, rec.message_encoding)
                elif isinstance(rec, Footer):
                    self.complete = True
        if not self.complete and not self.problem:
            self.problem = "the file has no footer; it was not closed (a killed recorder?)"


def read(path: str | Path) -> Recording:
    """Open a recording written by :class:`RecordingWriter`; iterate ``.items()``, which tolerates a torn end.

    Raises RecordingError naming the file and the problem when it is not an MCAP
    file or not a ubswarm recording.
    """
    return Recording(path)
