"""The codec's specialised path agrees with its generic converters: same maps, same envelopes, no extra acceptance."""

from __future__ import annotations

import copy

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.test_codec_fuzz import FUZZ, GARBAGE, _nodes, _set, envelopes
from ubswarm_mesh.errors import WireError
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import HalOp, HalReply, HalRequest, Kind

# values a field may be swapped for: wrong types, out-of-range numbers, bad names, enum look-alikes
SWAPS = [None, True, False, 0, -1, 1, 2, 1 << 64, -(1 << 63) - 1, 1.5, float("nan"), float("inf"), "", "x", "a b",
         "R1", "ok", "read", "simple", "realtime", "stream", "x" * (codec.MAX_STRING + 1), b"x", [], [1], {}, {"x": 1},
         GARBAGE]


@FUZZ
@given(envelopes())
def test_specialised_path_takes_every_valid_message_and_matches_the_generic_one(e):
    fast = codec._fast_encode(e)
    assert list(fast.items()) == list(codec._encode_map(e).items())  # same map, same key order, so same bytes
    m = msgpack.unpackb(msgpack.packb(fast, use_bin_type=True), raw=False)
    assert codec._fast_decode(m, None) == codec._decode_map(m, None) == e


@FUZZ
@given(envelopes(), st.data())
def test_specialised_decoder_accepts_nothing_the_generic_one_refuses(e, data):
    m = msgpack.unpackb(codec.encode(e), raw=False)
    path, _ = data.draw(st.sampled_from([n for n in _nodes(m) if n[0]]))
    swap = data.draw(st.sampled_from(SWAPS))
    _set(m, path, copy.deepcopy(swap))
    now = data.draw(st.sampled_from([None, -1e300, 1e300]))
    try:
        generic = codec._decode_map(copy.deepcopy(m), now)
    except WireError:
        generic = None
    try:
        fast = codec._fast_decode(m, now)
    except Exception:  # noqa: BLE001 - any refusal of the specialised path sends the message to the generic one
        fast = None
    if fast is not None:
        assert generic == fast, f"{path} = {swap!r}"


@FUZZ
@given(envelopes(), st.sampled_from(SWAPS), st.data())
def test_specialised_encoder_accepts_nothing_the_generic_one_refuses(e, swap, data):
    field = data.draw(st.sampled_from([f for f in e.body.__slots__]))
    body = copy.copy(e.body)
    object.__setattr__(body, field, swap)  # a record built around its type hints
    bad = copy.copy(e)
    object.__setattr__(bad, "body", body)
    try:
        generic = codec._encode_map(bad)
    except (codec._Invalid, WireError):
        generic = None
    try:
        fast = codec._fast_encode(bad)
    except Exception:  # noqa: BLE001 - as above
        fast = None
    if fast is not None:
        assert generic is not None and list(fast.items()) == list(generic.items()), f"{field} = {swap!r}"


@pytest.mark.parametrize("deadline", [None, 5.0])
def test_the_remote_hal_messages_take_the_specialised_path(deadline):
    for body in (HalRequest("R1", "front_us", HalOp.READ, "hal-1", budget_ms=500.0),
                 HalReply("R1", "front_us", HalOp.READ, value=(1.5, 2))):
        e = codec.envelope(body, "R1", 3, 1.0, kind=Kind.REQUEST_REPLY, deadline=deadline)
        m = codec._fast_encode(e)  # raises when it declines
        assert codec._fast_decode(msgpack.unpackb(msgpack.packb(m), raw=False), 0.0) == e
