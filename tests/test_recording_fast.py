"""The recorder's fast paths write exactly what the plain ones do.

orjson replaces the stdlib encoder, msgspec reads and packs again in place of
msgpack, and one struct pack replaces mcap's ``add_message`` (and each chunk's
message index); each is checked against the slow path byte for byte, on many
message shapes and on payloads only one of the two decoders reads the same way,
and a NaN still sends its message to the raw channel rather than becoming ``null``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgpack
import pytest

from ubswarm_mesh.recording import format as fmt
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import DeviceState, Envelope, RobotState, Status

pytest.importorskip("orjson")


def _mix() -> list[tuple[str, bytes]]:
    """Messages of many shapes: every body type the codec's own tests build, plus edge values."""
    out = []
    for i in range(600):
        st = Status(f"R{i % 7}", list(RobotState)[i % 6], 0.5 * i, 1.0 / (i + 1), -2.5e-7 * i, 1e8 + i / 3, 3.0,
                    devices=(("camera", DeviceState.OK),) if i % 2 else (), services=(("nav", 0.1 * i),), dropped=i)
        out.append((f"ubswarm/s/robot/R{i % 7}/status", codec.encode(Envelope(st, f"R{i % 7}", i, 12.25 * i))))
    return out


def _write(path: Path, items: list[tuple[str, bytes]], *, fast: bool, orjson: bool, monkeypatch,  # type: ignore[no-untyped-def]
           msgspec: bool = False) -> bytes:
    with monkeypatch.context() as m:
        if not orjson:
            m.setattr(fmt, "_orjson_dumps", None)
        if not msgspec:
            m.setattr(fmt, "_fast_codec", None)
        if not fast:
            m.setattr(fmt, "_fast_add_message", lambda w: None)
        w = fmt.RecordingWriter(path, keyexpr="ubswarm/**", chunk_size=4096, chunk_span_s=0.5)
        for i, (k, p) in enumerate(items):
            w.sample(k, p, 1_000_000 * i + (7 if i % 5 == 0 else 0))
            if i % 50 == 0:
                w.token(f"ubswarm/s/alive/R{i % 3}", i % 100 == 0, 1_000_000 * i + 1)
        w.close()
    return path.read_bytes()


def test_the_fast_add_message_writes_the_same_file_byte_for_byte(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    items = _mix()
    slow = _write(tmp_path / "slow.mcap", items, fast=False, orjson=False, monkeypatch=monkeypatch)
    assert _write(tmp_path / "fast.mcap", items, fast=True, orjson=False, monkeypatch=monkeypatch) == slow


def test_orjson_writes_the_same_json_values_and_replays_the_same_bytes(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from mcap.reader import make_reader

    items = _mix()
    _write(tmp_path / "std.mcap", items, fast=True, orjson=False, monkeypatch=monkeypatch)
    _write(tmp_path / "orjson.mcap", items, fast=True, orjson=True, monkeypatch=monkeypatch)

    def messages(path: Path) -> list[tuple[str, str, object]]:
        with open(path, "rb") as f:
            return [(ch.topic, ch.message_encoding, json.loads(m.data) if ch.message_encoding == "json" else m.data)
                    for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]

    std, fast = messages(tmp_path / "std.mcap"), messages(tmp_path / "orjson.mcap")
    assert len(std) == len(items) + 12 and fast == std
    assert all(enc == "json" for _, enc, _ in fast)
    back = [it.payload for it in fmt.read(tmp_path / "orjson.mcap").items() if it.payload is not None]
    assert back == [p for _, p in items]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_float_keeps_its_message_raw(tmp_path: Path, bad: float) -> None:
    obj = msgpack.unpackb(codec.encode(Envelope(Status("R1", RobotState.IDLE, 0.5, 0.0, 0.0, 0.0, 0.0), "R1", 1, 1.0)))
    body = obj["body"]
    body[next(k for k, v in body.items() if v == 0.5)] = bad
    payload = msgpack.packb(obj, use_bin_type=True)
    w = fmt.RecordingWriter(tmp_path / "nan.mcap", keyexpr="ubswarm/**")
    w.sample("ubswarm/s/robot/R1/status", payload, 1)
    w.close()
    assert w.stats.raw == 1
    [it] = list(fmt.read(tmp_path / "nan.mcap").items())
    assert it.payload == payload


def _odd() -> list[tuple[str, bytes]]:
    """Payloads msgspec reads otherwise than ``unpackb(strict_map_key=True)``, or that must stay raw."""
    import datetime

    env = msgpack.unpackb(codec.encode(Envelope(Status("R1", RobotState.IDLE, 0.5, 0.0, 0.0, 0.0, 0.0), "R1", 1, 1.0)))

    def with_body(**extra: object) -> bytes:
        return msgpack.packb({**env, "body": {**env["body"], **extra}}, use_bin_type=True, datetime=True)

    when = datetime.datetime(2026, 12, 25, tzinfo=datetime.UTC)
    payloads = [
        msgpack.packb({**env, "body": {**env["body"], 7: "an int key"}}, use_bin_type=True),  # msgspec reads it
        with_body(nested={1: 2}),
        with_body(at=when),  # a timestamp: msgspec reads a datetime, which orjson would write
        with_body(blob=b"\x00\x01"),  # bytes
        with_body(x=msgpack.ExtType(5, b"ext")),
        with_body(t=[1, {"k": 1.5}, None, True, -(2**63), 2**64 - 1]),  # plain JSON: both read it alike
        msgpack.packb({**env, "body": env["body"]}, use_bin_type=True, use_single_float=True),  # float32
        msgpack.packb(env, use_bin_type=True) + b"\x00",  # a trailing byte
        b"\x81\xa4type\xa6status",  # a map with no envelope
        b"\xc1",  # never used in msgpack
        msgpack.packb([1, 2, 3]),
    ]
    return [(f"ubswarm/s/robot/R1/x{i}", p) for i, p in enumerate(payloads)]


@pytest.mark.parametrize("which", ["mix", "odd"])
def test_msgspec_writes_the_same_file_byte_for_byte_as_msgpack(tmp_path: Path, monkeypatch, which: str) -> None:  # type: ignore[no-untyped-def]
    if fmt._fast_codec is None:
        pytest.skip("msgspec is not installed")
    items = _mix() + _odd() if which == "odd" else _mix()
    ref = _write(tmp_path / "ref.mcap", items, fast=True, orjson=True, monkeypatch=monkeypatch)
    assert _write(tmp_path / "msgspec.mcap", items, fast=True, orjson=True, monkeypatch=monkeypatch, msgspec=True) == ref
    back = [it.payload for it in fmt.read(tmp_path / "msgspec.mcap").items() if it.payload is not None]
    assert back == [p for _, p in items]
