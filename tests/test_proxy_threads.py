"""The proxy's threading contract, on a real loopback mesh: Zenoh's callbacks only decode,
check and enqueue, and its queryables answer from immutable values, so neither ever waits
for the loop thread (a long step, a slow HAL) nor reads the coordinator behind its back."""

from __future__ import annotations

from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh import effects as fx
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Action, Bid, Command, Status, Utility

from .test_mesh_mission import run  # noqa: F401  (the fixture)


def test_callbacks_and_queryables_never_wait_for_the_loop(run) -> None:  # noqa: F811
    r = run(["R1", "R2", "R3"])
    p = r.proxies["R1"]
    k = Keys(r.swarm)
    s = r.ctl.session
    r.wait(lambda: p._last_sent[0] is not None and p.coord.live == {"R1", "R2", "R3"}, what="R1's first status")
    with p._lock:  # the loop is stuck inside a step (a slow HAL call, say): it handles nothing
        # the queryables still answer: status and utility from what the loop last built
        got = {codec.decode(payload).body.__class__ for _, payload in s.get(f"{k.prefix}/robot/R1/*", timeout=10.0)}
        assert {Status, Utility} <= got
        bids = [codec.decode(payload).body for _, payload in
                s.get(k.call_for_bids("m", "s"), fx.Call("help", "R2").encode(), timeout=10.0, expected=3)]
        assert "R1" in {b.robot for b in bids if isinstance(b, Bid)}
        # commands are decoded and queued, not handled: the coordinator is untouched meanwhile (the
        # loop thread may hold the first, waiting for the lock; the second waits in the queue)
        for _ in range(2):
            r.command(Command("R1", Action.REMOVE, args=(("reassign", "0"),)))
        r.wait(lambda: p._q.qsize() >= 1, what="the commands queued")
        assert not p.coord.removed
    r.wait(lambda: p.coord.removed, what="the loop to handle the queued command")


def test_a_loop_flooded_with_inputs_still_ticks_and_sends_its_statuses(run) -> None:  # noqa: F811
    """A step handles what was queued when it began, then ticks.  Inputs that outpace the loop
    (here a thread keeps at least 20,000 token changes waiting) must not keep it from its
    statuses: a drain until the queue is empty never returned under such a flood."""
    import threading

    from ubswarm_mesh.mesh import inputs

    r = run(["R1", "R2", "R3"])
    p = r.proxies["R1"]
    r.wait(lambda: p._last_sent[0] is not None, what="R1's first status")
    stop = threading.Event()

    def flood() -> None:
        while not stop.is_set():
            if p._q.qsize() < 20_000:
                for _ in range(2000):
                    p._q.put(inputs.Left("R2"))
                    p._q.put(inputs.Joined("R2"))
            else:
                stop.wait(0.001)

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    try:
        r.wait(lambda: p._q.qsize() >= 20_000, what="the flood ahead of the loop")
        sent = p._last_sent[0]
        r.wait(lambda: p._last_sent[0] is not sent, what="a status of R1 during the flood")
        assert p._q.qsize() > 0  # (still flooded: the status came between two drains)
    finally:
        stop.set()
        t.join()


def test_a_flood_of_near_limit_claims_waits_within_the_inbox_byte_bound(run) -> None:  # noqa: F811
    """A writer may send well-formed claims of half a megabyte faster than a loop takes them
    (here the loop is held): what waits stays within MAX_INBOX_BYTES, the rest is dropped and
    counted, and the proxy takes up its work again once the loop runs."""
    from ubswarm_mesh.limits import MAX_INBOX_BYTES
    from ubswarm_mesh.wire.messages import Claim, ClaimState

    r = run(["R1", "R2", "R3"])
    p = r.proxies["R1"]
    k = Keys(r.swarm)
    r.wait(lambda: p._last_sent[0] is not None, what="R1's first status")
    bids = tuple(Bid(f"R{j % 5 + 1}", "flood", "s", 1e9, 1.0) for j in range(4000))
    claim = Claim("flood", "s", ("R5",), 1e9, 1, ClaimState.HELD, "R5", bids=bids)
    payloads = [codec.encode(codec.envelope(claim, "R5", 1 + i, 1.0, boot=5)) for i in range(80)]
    size = len(payloads[0])
    assert 80 * size > 2 * MAX_INBOX_BYTES  # enough to fill it twice over
    peak = 0
    with p._lock:
        for data in payloads:
            r.ctl.session.publish(k.claim("flood", "s", "R5"), data)
            peak = max(peak, p._q.bytes)
        r.wait(lambda: sum(n for src, n in p.drops.snapshot().by_source if "inbox full" in src) > 0,
               what="the flood dropped at the inbox")
        peak = max(peak, p._q.bytes)
        assert peak <= MAX_INBOX_BYTES
    r.wait(lambda: p._q.bytes == 0, what="the loop to take what waited")
    sent = p._last_sent[0]
    r.wait(lambda: p._last_sent[0] is not sent, what="R1's next status after the flood")


def test_a_catch_up_whose_second_get_fails_says_it_caught_up_once(run, monkeypatch) -> None:  # noqa: F811
    import threading

    import pytest

    from ubswarm_mesh.errors import UbswarmError
    from ubswarm_mesh.mesh import inputs

    r = run(["R1", "R2", "R3"])
    p = r.proxies["R1"]
    real_get, asked, said = p.session.get, [], []
    me = threading.get_ident()  # the proxy's own workers get and catch up too: only this thread's count

    def get(selector, *args, **kw):  # type: ignore[no-untyped-def]
        if threading.get_ident() == me:
            asked.append(selector)
            if len(asked) == 2:
                raise UbswarmError("the session closed")
        return real_get(selector, *args, **kw)

    put = p._q.put

    def spy(item) -> None:  # type: ignore[no-untyped-def]
        if isinstance(item, inputs.CaughtUp) and threading.get_ident() == me:
            said.append(item)
        put(item)

    monkeypatch.setattr(p.session, "get", get)
    monkeypatch.setattr(p._q, "put", spy)
    with pytest.raises(UbswarmError, match="closed"):
        p._catch_up("")  # three gets, one after another: specs, claims, records
    assert len(asked) == 2 and len(said) == 1, (asked, said)


def test_a_holder_vouched_dead_gets_no_claims_from_the_voucher_until_the_vouch_lapses(run) -> None:  # noqa: F811
    """The claims queryable of a robot that answered a crash auction without a veto gives the
    holders it named no claims (the get's payload names its reader), while others read them as
    before; once the vouch lapses the holder reads them too."""
    from ubswarm_mesh.kb import load_mission
    from ubswarm_mesh.wire.messages import Claim

    from .meshproc import RESCUE

    r = run(["R1", "R2", "R3", "R4", "R5"])
    r.ctl.start(load_mission(RESCUE))
    p = r.proxies["R1"]
    r.wait(lambda: p.claims.get("rescue", "detect") is not None, what="the initial plan at R1")
    holder = p.claims.get("rescue", "detect").holders[0]
    k = Keys(r.swarm)

    def claims_from_r1(reader: str) -> list[Claim]:
        replies = r.ctl.session.get(k.claims("rescue"), reader.encode(), timeout=10.0)
        return [codec.decode(payload).body for key, payload in replies if key.endswith("/R1")]

    # nothing vouched: the holder reads R1's claims (once R1's answers hold the plan: under load a
    # first get may come before)
    r.wait(lambda: claims_from_r1(holder), timeout=120.0, what="R1 to answer the holder's read")
    with p._lock:
        now = p.clock.now()
        p._apply(p.coord.on_answered("rescue", "detect", fx.Call(fx.CallReason.CRASH, "R2", dead=frozenset({holder})), now))
        p._refresh_answers()
    assert claims_from_r1(holder) == []
    assert claims_from_r1("R4")  # another reader is answered as before
    r.wait(lambda: claims_from_r1(holder), timeout=120.0, what="the vouch to lapse (t_out + resync_s)")
