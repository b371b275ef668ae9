"""The bad-message guard: counts per source and reason, rate-limited logs, a decoder that never raises."""

from __future__ import annotations

import logging
import threading

import msgpack
import pytest

from ubswarm_mesh.clock import ManualClock
from ubswarm_mesh.wire.codec import encode, envelope
from ubswarm_mesh.wire.guard import OVERFLOW_SOURCE, Decoder, DropCounter, DropReason
from ubswarm_mesh.wire.messages import Bid, Claim, RobotState, Status

LOGGER = "test.guard"


@pytest.fixture
def clock():
    return ManualClock(100.0)


@pytest.fixture
def counter(clock):
    return DropCounter(clock.now, logger=logging.getLogger(LOGGER))


def lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER]


def test_counts_per_source_and_reason(counter):
    counter.drop("R1", DropReason.MALFORMED, "x")
    counter.drop("R1", DropReason.EXPIRED, "y")
    counter.drop("R2", DropReason.MALFORMED, "z")
    snap = counter.snapshot()
    assert snap.total == counter.total == 3
    assert snap.by_source == (("R1", 2), ("R2", 1))
    assert snap.by_reason == ((DropReason.EXPIRED, 1), (DropReason.MALFORMED, 2))
    assert snap.count("R1") == 2 and snap.count(reason=DropReason.MALFORMED) == 2
    assert snap.count("nobody") == 0 and snap.count() == 3


def test_logs_at_most_once_a_second_per_source(counter, clock, caplog):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    for _ in range(5):
        counter.drop("R1", DropReason.MALFORMED, "bad map")
    counter.drop("R2", DropReason.EXPIRED, "late")
    assert len(lines(caplog)) == 2  # first of R1, first of R2
    assert "R1" in lines(caplog)[0] and "bad map" in lines(caplog)[0]
    clock.advance(0.5)
    counter.drop("R1", DropReason.MALFORMED, "again")
    assert len(lines(caplog)) == 2
    clock.advance(0.5)
    counter.drop("R1", DropReason.UNEXPECTED, "a bid on a status key")
    assert len(lines(caplog)) == 3
    assert "+5 more dropped" in lines(caplog)[2]  # 4 of the burst + the one at 0.5 s
    assert counter.snapshot().count("R1") == 7


def test_thread_safe_counting(counter):
    def hammer(src: str) -> None:
        for _ in range(2000):
            counter.drop(src, DropReason.MALFORMED)

    threads = [threading.Thread(target=hammer, args=(f"R{i % 3}",)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    snap = counter.snapshot()
    assert snap.total == 12000 and sum(n for _, n in snap.by_source) == 12000


def test_sources_beyond_the_cap_share_one_bucket(clock):
    c = DropCounter(clock.now, max_sources=2, logger=logging.getLogger(LOGGER))
    for src in ("a", "b", "c", "d", "a"):
        c.drop(src, DropReason.MALFORMED)
    assert dict(c.snapshot().by_source) == {"a": 2, "b": 1, OVERFLOW_SOURCE: 2}


@pytest.mark.parametrize("kw", [{"interval": 0}, {"max_sources": 0}])
def test_bad_settings_refused(clock, kw):
    with pytest.raises(ValueError):
        DropCounter(clock.now, **kw)


def test_decoder_passes_valid_and_drops_bad(counter):
    dec = Decoder(counter)
    good = envelope(Claim("m", "s", ("R1",), 1.0, 2), "R1", 5, 1.0)
    assert dec.decode_or_drop(encode(good), "ubswarm/x/mission/m/claim/s", 2.0) == good
    for junk in (b"", b"\xc1", msgpack.packb({"v": 1}), None, "text", 12, object()):
        assert dec.decode_or_drop(junk, "R9", 2.0) is None
    snap = counter.snapshot()
    assert snap.count("R9") == 7 and snap.count(reason=DropReason.MALFORMED) == 7


def test_decoder_drops_expired_and_unexpected(counter):
    dec = Decoder(counter, expect={Bid})
    bid = encode(envelope(Bid("R2", "m", "s", 0.5, 0.6), "R2", 1, 1.0, deadline=3.0))
    assert dec.decode_or_drop(bid, "R2", 2.5) is not None
    assert dec.decode_or_drop(bid, "R2", 3.5) is None
    status = encode(envelope(Status("R2", RobotState.IDLE, 0, 0, 0, 1, 1), "R2", 2, 1.0))
    assert dec.decode_or_drop(status, "R2", 1.0) is None
    snap = counter.snapshot()
    assert (
        snap.count(reason=DropReason.EXPIRED) == 1 and snap.count(reason=DropReason.UNEXPECTED) == 1
    )


def test_a_large_payload_decodes_once_per_process_and_still_expires_on_time() -> None:
    """The envelopes of large payloads are kept by their exact bytes: a second decoder
    (another proxy of the gateway) gets the very envelope; a payload that does not decode is
    refused each time; a realtime message past its deadline is refused on a hit too."""
    from ubswarm_mesh.wire import codec, guard
    from ubswarm_mesh.wire.messages import Category, ClaimState, HalOp, HalRequest

    def counter() -> DropCounter:
        return DropCounter(ManualClock(0.0).now, logger=logging.getLogger(LOGGER))

    bids = tuple(Bid(f"R{k}", "m", "s", 0.5, 0.5) for k in range(40))
    data = encode(envelope(Claim("m", "s", ("R1",), 0.5, 3, ClaimState.HELD, "R1", bids), "R1", 7, 1.0))
    assert len(data) >= guard.RECENT_MIN_BYTES
    first = Decoder(counter()).decode_or_drop(data, source="k", now=None)
    again = Decoder(counter()).decode_or_drop(bytearray(data), source="k", now=None)
    assert first is not None and again is first  # decoded once
    assert first == codec.decode(data)

    bad = data[:-3] + b"\xc1\xc1\xc1"  # the same size, not MessagePack at its end
    for _ in range(2):
        c = counter()
        assert Decoder(c).decode_or_drop(bad, source="k", now=None) is None
        assert c.snapshot().by_reason == ((DropReason.MALFORMED, 1),)

    req = HalRequest("R1", "cam", HalOp.READ, "tool", value="p" * 2000)
    live = encode(envelope(req, "tool", 1, 1.0, category=Category.REALTIME, deadline=5.0))
    assert len(live) >= guard.RECENT_MIN_BYTES
    assert Decoder(counter()).decode_or_drop(live, source="k", now=4.0) is not None
    late = counter()
    assert Decoder(late).decode_or_drop(live, source="k", now=6.0) is None  # a hit, but expired
    assert late.snapshot().by_reason == ((DropReason.EXPIRED, 1),)


def test_a_payload_past_the_kept_size_is_decoded_each_time_and_not_kept() -> None:
    """Near-limit messages (a writer may send them at will) are not kept: memory stays bounded."""
    from ubswarm_mesh.wire import guard
    from ubswarm_mesh.wire.messages import ClaimState

    bids = tuple(Bid(f"R{k}", "m", "s", 0.5, 0.5) for k in range(1500))
    data = encode(envelope(Claim("m", "s", ("R1",), 0.5, 3, ClaimState.HELD, "R1", bids), "R1", 9, 1.0))
    assert len(data) > guard.RECENT_MAX_BYTES
    counter = DropCounter(ManualClock(0.0).now, logger=logging.getLogger(LOGGER))
    first = Decoder(counter).decode_or_drop(data, source="k", now=None)
    again = Decoder(counter).decode_or_drop(data, source="k", now=None)
    assert first is not None and again == first and again is not first
    assert bytes(data) not in guard._RECENT._env
