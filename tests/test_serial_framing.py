"""Framing of the serial protocol: COBS, CRC-16, the never-raising FrameDecoder, shared vectors."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ubswarm_mesh.errors import FrameError
from ubswarm_mesh.serial.framing import (
    MAX_BODY,
    MAX_ENCODED,
    Frame,
    FrameDecoder,
    cobs_decode,
    cobs_encode,
    crc16,
    decode_frame,
    encode_frame,
)

VECTORS = Path(__file__).resolve().parent.parent / "firmware" / "test" / "vectors.txt"


def load_vectors() -> tuple[list[tuple[str, Frame, bytes]], list[tuple[str, str, bytes]]]:
    good, bad = [], []
    for line in VECTORS.read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if parts[0] == "good":
            _, name, t, s, body, wire = parts
            good.append((name, Frame(int(t, 16), int(s, 16), b"" if body == "-" else bytes.fromhex(body)),
                         bytes.fromhex(wire)))
        else:
            _, name, reason, wire = parts
            bad.append((name, reason, bytes.fromhex(wire)))
    return good, bad


GOOD, BAD = load_vectors()


def test_crc16_is_ccitt_false_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1


def test_cobs_known_encodings() -> None:
    assert cobs_encode(b"") == b"\x01"
    assert cobs_encode(b"\x00") == b"\x01\x01"
    assert cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert cobs_encode(bytes(range(1, 255))) == b"\xff" + bytes(range(1, 255)) + b"\x01"


@pytest.mark.parametrize(("name", "frame", "wire"), GOOD, ids=[g[0] for g in GOOD])
def test_shared_good_vectors_decode_and_encode_identically(name: str, frame: Frame, wire: bytes) -> None:
    assert encode_frame(frame.type, frame.seq, frame.body) == wire
    dec = FrameDecoder()
    assert dec.feed(wire) == [frame]
    assert dec.rejected == 0


@pytest.mark.parametrize(("name", "reason", "wire"), BAD, ids=[b[0] for b in BAD])
def test_shared_bad_vectors_are_rejected_for_their_reason(name: str, reason: str, wire: bytes) -> None:
    dec = FrameDecoder()
    assert dec.feed(wire) == []
    assert dec.stats[reason] == 1 and dec.rejected == 1, dec.stats


def test_vectors_cover_every_rejection_reason() -> None:
    from ubswarm_mesh.serial.framing import REASONS

    assert {reason for _, reason, _ in BAD} == set(REASONS)


def test_decode_frame_raises_frame_error_naming_the_reason() -> None:
    with pytest.raises(FrameError, match="crc"):
        decode_frame(bytes.fromhex(BAD[0][2].hex())[:-1])


def test_encode_refuses_a_body_over_the_limit() -> None:
    with pytest.raises(ValueError, match="limit"):
        encode_frame(0x0A, 1, bytes(MAX_BODY + 1))


def test_decoder_resynchronises_after_garbage_between_frames() -> None:
    a, b = encode_frame(0x01, 1), encode_frame(0x04, 2, b"\x07")
    dec = FrameDecoder()
    out = dec.feed(b"\x13\x37garbage" + b"\x00" + a + bytes(300) + b"\xff" * 500 + b"\x00" + b)
    assert out == [Frame(0x01, 1), Frame(0x04, 2, b"\x07")]
    assert dec.stats["oversized"] == 1 and dec.rejected == 2


def test_decoder_handles_frames_split_across_feeds_byte_by_byte() -> None:
    wire = encode_frame(0x80, 9, b"\x00\x01\x00") * 3
    dec = FrameDecoder()
    out = [f for byte in wire for f in dec.feed(bytes([byte]))]
    assert out == [Frame(0x80, 9, b"\x00\x01\x00")] * 3


frames_st = st.builds(
    lambda t, s, b: (t, s, b), st.integers(0, 255), st.integers(0, 255), st.binary(max_size=MAX_BODY)
)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(frames_st)
def test_roundtrip_any_frame(f: tuple[int, int, bytes]) -> None:
    t, s, body = f
    wire = encode_frame(t, s, body)
    assert 0 not in wire[:-1] and len(wire) - 1 <= MAX_ENCODED
    assert cobs_decode(wire[:-1])[3:-2] == body
    assert FrameDecoder().feed(wire) == [Frame(t, s, body)]


@settings(max_examples=500, deadline=None, derandomize=True)
@given(frames_st, st.data())
def test_any_corruption_of_a_frame_is_rejected_never_accepted_or_crashing(
    f: tuple[int, int, bytes], data: st.DataObject
) -> None:
    t, s, body = f
    wire = bytearray(encode_frame(t, s, body))
    kind = data.draw(st.sampled_from(["flip", "drop", "insert", "truncate"]))
    pos = data.draw(st.integers(0, len(wire) - 2))  # not the delimiter
    if kind == "flip":
        wire[pos] ^= data.draw(st.integers(1, 255))
    elif kind == "drop":
        del wire[pos]
    elif kind == "insert":
        wire.insert(pos, data.draw(st.integers(0, 255)))
    else:
        wire = wire[: max(pos, 1)] + b"\x00"
    dec = FrameDecoder()
    out = dec.feed(bytes(wire))
    # A corrupted frame never comes out with altered contents. CRC-16 misses a random
    # corruption with probability 2**-16, so the examples are derandomized: the run is
    # the same every time and cannot flake.
    assert all(fr == Frame(t, s, body) for fr in out)
    if kind in ("flip", "drop", "truncate"):
        assert out == [] and dec.rejected >= 1
    # and the decoder is still in step: the next good frame comes through
    assert dec.feed(encode_frame(0x01, 7)) == [Frame(0x01, 7)]


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=2000), st.integers(1, 64))
def test_random_bytes_never_raise_and_the_next_frame_decodes(noise: bytes, chunk: int) -> None:
    dec = FrameDecoder()
    for i in range(0, len(noise), chunk):
        dec.feed(noise[i : i + chunk])
    good = encode_frame(0x04, 5, b"\x07")
    assert dec.feed(b"\x00" + good)[-1:] == [Frame(0x04, 5, b"\x07")]
