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
from ubswarm_mesh.wire.messages import Bid, Claim, Envelope, HalOp, HalReply, HalRequest, Kind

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


# --- the memo of converted bodies (claims, rounds, records, specs) --------------------------------

def _claim_env(utility: float = 3.0, seq: int = 1) -> Envelope:
    bids = tuple(Bid(f"R{i}", "m", "s0", float(i), 1.0) for i in range(1, 21))
    return codec.envelope(Claim("m", "s0", ("R1",), utility, 2, by="R1", bids=bids), "R1", seq, 10.0 + seq, boot=7)


def test_a_remembered_claim_encodes_to_the_bytes_a_fresh_conversion_gives(monkeypatch: pytest.MonkeyPatch) -> None:
    env = _claim_env()
    first, same, equal = codec.encode(env), codec.encode(env), codec.encode(_claim_env())  # by identity, by equality
    monkeypatch.setattr(codec, "_MEMO", codec._Memo())
    assert first == same == equal == codec.encode(_claim_env())


def test_a_remembered_decoding_serves_only_the_very_same_body_bytes() -> None:
    env = codec.decode(codec.encode(_claim_env(seq=1)))
    assert codec.decode(codec.encode(_claim_env(seq=2))).body == env.body  # a republication: other header, same body
    m = msgpack.unpackb(codec.encode(_claim_env(seq=3)), raw=False)
    m["body"]["bids"][4]["utility"] = 99.0  # one bid changed, the rest as remembered
    changed = codec.decode(msgpack.packb(m, use_bin_type=True))
    assert changed.body.bids[4].utility == 99.0 and changed.body != env.body


def test_a_body_that_does_not_decode_is_not_remembered(monkeypatch: pytest.MonkeyPatch) -> None:
    memo = codec._Memo()
    monkeypatch.setattr(codec, "_MEMO", memo)
    m = msgpack.unpackb(codec.encode(_claim_env()), raw=False)
    m["body"]["epoch"] = "two"
    bad = msgpack.packb(m, use_bin_type=True)
    for _ in range(2):
        with pytest.raises(WireError, match="epoch"):
            codec.decode(bad)
    assert memo.dec == {}


def test_the_memo_of_converted_bodies_stays_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    memo = codec._Memo()
    monkeypatch.setattr(codec, "_MEMO", memo)
    for u in range(3 * codec._Memo.KEPT):
        codec.decode(codec.encode(_claim_env(utility=float(u))))
        assert max(len(memo.enc), len(memo.same), len(memo.dec)) <= codec._Memo.KEPT
    assert memo.enc and memo.dec


def test_a_large_body_is_decoded_but_not_remembered(monkeypatch: pytest.MonkeyPatch) -> None:
    from ubswarm_mesh.limits import KEPT_MAX_BYTES

    memo = codec._Memo()
    monkeypatch.setattr(codec, "_MEMO", memo)
    bids = tuple(Bid(f"R{i}", "m", "s0", 1.0, 1.0, done_holders=tuple(f"Holder{k:04d}" for k in range(60))) for i in range(200))
    env = codec.envelope(Claim("m", "s0", ("R1",), 1.0, 2, by="R1", bids=bids), "R1", 1, 1.0, boot=7)
    data = codec.encode(env)
    assert len(data) > KEPT_MAX_BYTES
    assert codec.decode(data).body == env.body
    assert memo.dec == {}
