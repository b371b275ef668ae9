"""A first join's re-read, on a real loopback mesh: the robots already live ask the robot that
came for the first time (its relay queryable, ``relay/<rid>/mission/...``), not every robot again.  Each live robot
asking all N at each of N joins made a start-up of N robots cost N^3 answers (docs/design.md
"Re-reads").  The robot that came is a plain Zenoh session here, so what it is asked, and
what it answers, is the test's to see and to forge."""

from __future__ import annotations

import threading
from collections import Counter
from dataclasses import replace

from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.exchange import Exchange
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Claim, ClaimState

from .test_mesh_mission import run  # noqa: F401  (the fixture)

LIVE = ("R1", "R2", "R3")


def test_a_join_s_reread_asks_the_robot_that_came_alone_and_drops_what_it_relays_in_another_writer_s_name(run, monkeypatch) -> None:  # noqa: F811
    full: Counter[str] = Counter()  # catch-ups of everything each proxy ran (asking every robot)
    each: Counter[str] = Counter()  # and of one mission, too (claims of a mission unknown here)
    catch_up = Exchange._catch_up

    def counted(self, mission, records=None, only=None):
        if only is None:
            each[self.rid] += 1
            full[self.rid] += not mission
        return catch_up(self, mission, records, only)

    monkeypatch.setattr(Exchange, "_catch_up", counted)
    r = run([])
    k = Keys(r.swarm)
    spy = r.mesh[len(r.fleet.robots) + 1]
    lock = threading.Lock()
    asked_all: Counter[str] = Counter()  # claims gets to every robot, by the reader they name
    asked_r4: Counter[str] = Counter()  # claims gets to R4 alone, by reader
    forged = k.relay("R4", k.claim("m", "s", "R2"))  # R2's claim, as R4 could answer it on its relay
    own = Claim("m", "s", ("R4",), 1.0, 1, ClaimState.HELD, by="R4")
    genuine = k.relay("R4", k.claim("m", "s", "R4"))

    def on_all(key: str, payload: bytes | None) -> list:
        with lock:
            asked_all[(payload or b"").decode()] += 1
        return []

    def on_relay(key: str, payload: bytes | None) -> list:
        if "/claim/" not in key:
            return []
        with lock:
            asked_r4[(payload or b"").decode()] += 1
        env = codec.encode(codec.envelope(own, "R4", 1, r.clock.now()))
        return [(forged, codec.encode(codec.envelope(replace_by(own, "R2"), "R4", 2, r.clock.now()))), (genuine, env)]

    spy.queryable(k.claims(), on_all)
    spy.queryable(k.relays_of("R4"), on_relay)
    for rid in LIVE:
        r.add(rid)
    r.ctl.wait_for_peers(30, n=len(LIVE))

    def settled() -> bool:
        with lock:
            reached = all(asked_all[rid] == each[rid] for rid in LIVE)  # none to every robot in flight
        return reached and all(
            (c := r.proxies[rid].coord).live == set(LIVE) and c.has_quorum() and not c._resyncing
            and c._resync_at is None for rid in LIVE)

    r.wait(settled, what="R1..R3 up, every re-read of theirs done")
    with lock:
        before_full = Counter(full)
    assert all(before_full[rid] >= 1 for rid in LIVE)  # the spy does see a catch-up of all (each start's)
    spy.declare_token(k.alive("R4"))
    r.wait(lambda: all(asked_r4[rid] >= 1 for rid in LIVE), what="R1..R3 to ask R4's relay for its claims")
    r.wait(settled, what="the re-reads of R4's join done")
    with lock:
        # no one asked everyone for everything again (R4's claim of a mission unknown here may make
        # each ask everyone for that one mission: what any claim of an unknown mission costs)
        assert full == before_full, (full, before_full)
    for rid in LIVE:  # R2's claim under R4's relay: dropped and counted, never R2's word; R4's own passes
        dropped = r.proxies[rid].drops.snapshot()
        assert dropped.count(forged) == 1 and dropped.count(genuine) == 0, (rid, dropped)


def replace_by(c: Claim, by: str) -> Claim:
    return replace(c, by=by, holders=(by,))
