"""Dead process or silent cut (docs/design.md): a holder whose links closed is taken over after a
pause time, one cut silently after lease + fence; a live holder that loses its quorum by a close
pauses in that very call; a stalled one re-reads before working.  Pure coordinators, and the
deterministic simulation with both fault kinds."""

from __future__ import annotations

import logging
from dataclasses import replace

from ubswarm_mesh.chaos import Fault, Schedule, World, random_schedule, run_schedule, run_seed
from ubswarm_mesh.mesh import effects as fx
from ubswarm_mesh.mesh.claims import supersedes
from ubswarm_mesh.mesh.coordinator import Coordinator
from ubswarm_mesh.wire.messages import ClaimState

from .test_coordinator import (
    FLEET,
    PLAN_STARTS,
    coord,
    decided,
    of,
    planned,
    published_claims,
    refused,
    starts,
)

CLOSED = dict(closed_s=0.75, closed_wait_s=0.1)  # lease 1 s; orphan wait 5 s (test_coordinator's)


def crash_calls(c: Coordinator, t: float) -> list[fx.CallForBids]:
    return [e for e in of(c.tick(t), fx.CallForBids) if e.call.reason == "crash"]


def test_a_holder_whose_links_closed_is_reauctioned_after_the_pause_time() -> None:
    cs = {r: coord(r, **CLOSED) for r in FLEET.ids}
    planned(cs)
    r1 = cs["R1"]
    r1.on_heard("R3", 9.8)  # its last status, 0.2 s before its token went: a close
    assert r1.closed("R3", 10.0)
    r1.on_leave("R3", 10.0)
    assert r1.left["R3"] == (10.0, True)
    assert not crash_calls(r1, 10.05)
    assert r1.next_deadline(10.05) == 10.1
    calls = crash_calls(r1, 10.1)
    assert calls and all(c.call.dead == {"R3"} for c in calls)


def test_a_silent_cut_waits_lease_and_fence_after_the_last_sign_and_a_lease_after_the_notice() -> None:
    """Lease 4 s, fence 1 s, the silence noticed at 10 s (the wait before: lease + fence after the
    notice, 15 s).  Last heard at 6 s: a lease after the notice (14 s), as the cut came before the
    notice and the holder notices within a lease of it; last heard at 9.5 s: lease + fence after
    that (14.5 s)."""
    for heard, due in ((6.0, 14.0), (9.5, 14.5)):
        cs = {r: coord(r, closed_s=0.3, closed_wait_s=0.1) for r in FLEET.ids}
        planned(cs)
        r1 = cs["R1"]
        r1.on_heard("R3", heard)
        r1.on_leave("R3", 10.0)
        assert r1.left["R3"] == (10.0, False)
        r1.tick(10.0)
        assert not crash_calls(r1, due - 0.05), heard
        assert crash_calls(r1, due), heard


def test_a_departure_never_heard_from_or_with_the_rule_off_is_silent() -> None:
    cs = {r: coord(r, **CLOSED) for r in FLEET.ids}
    planned(cs)
    cs["R1"].on_leave("R3", 10.0)  # no status ever heard
    assert cs["R1"].left["R3"] == (10.0, False)
    off = {r: coord(r) for r in FLEET.ids}
    planned(off)
    off["R1"].on_heard("R3", 9.99)
    off["R1"].on_leave("R3", 10.0)
    assert off["R1"].left["R3"] == (10.0, False)
    off["R1"].tick(10.0)
    assert not crash_calls(off["R1"], 14.9)


def test_a_holder_that_loses_its_quorum_by_a_close_pauses_in_that_call() -> None:
    cs = {r: coord(r, **CLOSED) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    (start,) = starts(r3, 1.0)
    assert not r3.paused and r3.stepping
    out: list = []
    for r in ("R1", "R2", "R4"):
        out += r3.on_leave(r, 2.0)  # no tick in between: the jobs must already stand still
    assert r3.paused and not r3.stepping
    assert of(out, fx.StopWheels)


def test_losing_every_transport_pauses_at_once() -> None:
    cs = {r: coord(r, **CLOSED) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    starts(r3, 1.0)
    out = r3.on_transport(True, 2.0)
    assert r3.paused and of(out, fx.StopWheels)


def test_a_robot_not_ticked_for_stall_s_rereads_before_working() -> None:
    cs = {r: coord(r, stall_s=0.5) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    starts(r3, 1.0)
    r3.tick(1.1)
    assert not r3.paused
    out = r3.tick(3.0)  # frozen for 1.9 s
    assert r3.paused and of(out, fx.CatchUp) and not r3.stepping
    r3.on_caught_up(3.1)
    r3.tick(3.2)
    assert r3.stepping


def test_a_job_started_from_a_claim_queued_while_frozen_waits_for_the_re_read() -> None:
    """A holder frozen before its claim reached it (idle, no job to tick) thawed, applied the
    queued claim and stepped its new job once before it handled the departures queued after
    it, which gave that work away (a thawed holder working under the old epoch)."""
    cs = {r: coord(r, stall_s=0.5) for r in FLEET.ids}
    r3 = cs["R3"]
    r3.tick(0.2)  # idle: nothing to step
    planned(cs, t=2.0)  # frozen from 0.2 to 2.0: the plan is applied as it thaws, in the drain
    assert PLAN_STARTS.get(id(r3))  # its job started
    out = r3.tick(2.0)
    assert r3.paused and of(out, fx.CatchUp) and not r3.stepping


def test_both_fault_kinds_keep_every_invariant() -> None:
    logging.getLogger("ubswarm_mesh.mesh.coordinator").setLevel(logging.ERROR)
    seen = set()
    for seed in range(40):
        o = run_seed(seed)
        assert o.ok, (seed, [str(v) for v in o.violations])
        seen |= {f.kind for f in o.schedule.faults}
    assert {"close", "kill", "partition", "cut", "freeze"} <= seen


def _isolated_holder_with_a_short_lease() -> Schedule:
    """Seed 8's fleet of five: R05, holding s0, is cut off silently from the four others, and it
    announces a lease of 0.5 s against their 2 s: they notice its silence well before it notices
    theirs (and pauses).  Lease + fence of the longest lease covers that; a pause time does not."""
    base = random_schedule(8, 5)
    ids = [r.id for r in base.robots]
    return replace(base, faults=(Fault(1.0, "partition", groups=(("R05",), tuple(i for i in ids if i != "R05")), d=10.0),),
                   net=replace(base.net, leases=(("R05", 0.5),)))


def test_the_checker_catches_the_fast_wait_applied_to_silent_cuts() -> None:
    sched = _isolated_holder_with_a_short_lease()
    assert run_schedule(sched).ok  # the real rule: a silent cut waits lease + fence
    every_departure_a_close = replace(World(sched).params, closed_s=1e6)
    kinds = {v.kind for v in run_schedule(sched, params=every_departure_a_close).violations}
    assert "overlap" in kinds, kinds


def test_a_step_frozen_for_longer_than_stall_s_after_its_tick_is_stalled() -> None:
    """A SIGSTOP in the middle of a proxy's step: the tick's time was taken before the freeze, the
    jobs' step and the status after it (a thawed holder's status said it worked under the old
    epoch).  The coordinator tells the host the step was stalled; the next tick re-reads."""
    c = coord("R3", stall_s=0.5)
    assert not c.stalled(10.0, 10.4) and c.stalled(10.0, 10.6)
    assert not coord("R3").stalled(10.0, 99.0)  # no stall_s (a driven proxy): never


def _split_takeover(frozen_for: float):
    """R3 (holding navigate and detect) is frozen; R1, the auctioneer, saw it leave silently and
    took navigate over at the next epoch; R2 saw R3 come back first and refused that claim (a live
    holder), as most of a 100-robot mesh did in `bench failover --peers 100`.  Then R3 thaws."""
    cs = {r: coord(r, stall_s=0.5) for r in FLEET.ids}
    planned(cs)
    r3 = cs["R3"]
    starts(r3, 1.0)
    r3.tick(1.0)
    nav = r3.claims.get("rescue", "navigate")
    assert nav.holders == ("R3",) and ("rescue", "navigate") in r3.jobs
    take = decided(replace(nav, holders=("R1",), epoch=nav.epoch + 1), "R1")
    refused(cs["R2"].on_claim(take, "R1", 3.0), "live and not suspect")
    return cs, r3, nav, take, r3.tick(1.0 + frozen_for)


def test_a_holder_frozen_within_stall_s_of_the_orphan_wait_gives_up_its_work_and_takes_the_take_over() -> None:
    """Orphan wait 5 s, stall_s 0.5 s: frozen 4.6 s, R3 releases all it held at the next epoch
    (a re-read would find no quorum for R1's take-over, and R3 would work beside R1).  The
    take-over at that epoch outranks the release wherever both are seen; R2, which refused the
    take-over, takes the release, then the take-over."""
    cs, r3, nav, take, out = _split_takeover(4.6)
    released = {(c.subtask, c.epoch) for c in published_claims(out) if c.state == ClaimState.RELEASED}
    assert ("navigate", nav.epoch + 1) in released and ("detect", 2) in released, released
    assert not r3.jobs and {e.subtask for e in of(out, fx.StopJob)} == {"navigate"}
    assert not r3.held()
    rel = next(c for c in published_claims(out) if c.subtask == "navigate")
    assert not of(r3.on_claim(take, "R1", 5.7), fx.Refused)  # the dropped holder takes the take-over
    assert r3.claims.get("rescue", "navigate") == take
    r2 = cs["R2"]
    r2.on_claim(rel, "R3", 5.7)
    assert r2.claims.get("rescue", "navigate") == rel
    assert not of(r2.on_claim(take, "R1", 5.8), fx.Refused)
    assert r2.claims.get("rescue", "navigate") == take
    assert supersedes(take, rel) and not supersedes(rel, take)  # where the take-over is held (R1), it stays


def test_a_holder_frozen_for_less_than_the_orphan_wait_less_stall_s_keeps_its_work_and_re_reads() -> None:
    _cs, r3, nav, _take, out = _split_takeover(4.4)
    assert not [c for c in published_claims(out) if c.state == ClaimState.RELEASED]
    assert r3.held() and of(out, fx.CatchUp) and not r3.stepping
