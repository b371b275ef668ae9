"""Liveness is token and status (docs/design.md "Liveness: token and status"): a robot whose token
exists but whose status stopped is not live after ``silent_s``; a token that outlives its robot's
last status by ``ghost_s`` is reported as a copy; a token that goes while its status is recent is
still a close, taken over fast.  Pure coordinators, time passed in."""

from __future__ import annotations

import pytest

from ubswarm_mesh.mesh import effects as fx
from ubswarm_mesh.mesh.coordinator import Coordinator, Params
from ubswarm_mesh.wire.messages import Event, EventType

from .test_coordinator import FLEET, IDS, coord, of, planned, starts
from .test_takeover import CLOSED, crash_calls

LIVE = dict(CLOSED, silent_s=1.0, ghost_s=4.0)  # orphan wait 5 s (test_coordinator's), lease 1 s


def swarm(**kw) -> dict[str, Coordinator]:
    cs = {r: coord(r, **kw) for r in FLEET.ids}
    planned(cs)
    return cs


def hear(c: Coordinator, t: float, but: tuple[str, ...] = ()) -> None:
    """``c`` hears every other robot's status at ``t`` (but those of ``but``)."""
    for r in IDS - {c.rid, *but}:
        c.on_heard(r, t)


def lines(effects: list) -> list[str]:
    return [e.fmt % e.args for e in of(effects, fx.Log)]


def ghost_events(effects: list) -> list[Event]:
    return [e.body for e in of(effects, fx.Publish)
            if isinstance(e.body, Event) and e.body.event == EventType.ERROR and "two tokens" in e.body.detail]


def test_a_robot_whose_token_stays_but_whose_status_stops_leaves_silent_and_is_taken_over_as_a_silent_cut() -> None:
    r1 = swarm(**LIVE)["R1"]
    for t in (1.0, 5.0, 9.0):
        hear(r1, t)
        r1.tick(t)
    hear(r1, 10.0, but=("R3",))  # R3's status stops at 9.0; its token stays (a copy of it lives)
    r1.tick(9.9)
    assert "R3" in r1.live
    assert r1.next_deadline(9.9) == pytest.approx(10.0, abs=1e-6)  # the loop wakes when its silence is due
    out = r1.tick(10.05)
    assert "R3" not in r1.live and "R3" in r1.tokens
    assert r1.left["R3"] == (10.05, False)  # never a close: a silence says nothing of how it ended
    assert any("R3 left (silent): its token stays" in s for s in lines(out))
    assert of(out, fx.Journal) == [fx.Journal("declared_dead", holders=("R3",))]
    hear(r1, 14.0, but=("R3",))
    # as for a silent cut: lease + fence after its last status (14.0), and a lease (4 s of the
    # orphan wait's 5) after its silence was noticed (14.05); not the whole wait after the notice
    assert not crash_calls(r1, 14.0)
    calls = crash_calls(r1, 14.06)
    assert calls and all(c.call.dead == {"R3"} for c in calls)


def test_a_robot_that_was_frozen_itself_reports_no_copy_of_the_tokens_it_kept_seeing() -> None:
    """Tried by hand: five peers from a shell loop, one SIGSTOPped for 6 s.  As it thawed it
    reported "two tokens" for every other robot: their statuses stopped only because it was not
    listening.  Its own freeze (not ticked for stall_s) restarts the copy watch; the robots
    still silent a ghost_s after it thawed are reported, as before."""
    r1 = swarm(**LIVE, stall_s=0.5)["R1"]
    hear(r1, 9.0)
    r1.tick(9.0)
    out = r1.tick(20.0)  # frozen from 9 to 20: every other status is 11 s old
    assert not ghost_events(out) and not any(r1.ghosts.values())
    reported = []
    for i in range(1, 11):  # ticking again at its status period, hearing all but R3
        hear(r1, 20.0 + 0.5 * i, but=("R3",))
        reported += [(20.0 + 0.5 * i, e) for e in ghost_events(r1.tick(20.0 + 0.5 * i))]
    # R3 still silent a ghost_s after the thaw: a copy, reported once
    assert [(t, "two tokens for R3" in e.detail) for t, e in reported] == [(24.5, True)]


def test_a_token_that_outlives_its_robots_status_is_reported_as_a_copy_once() -> None:
    r1 = swarm(**LIVE)["R1"]
    hear(r1, 9.0)
    r1.tick(9.0)
    hear(r1, 12.0, but=("R3",))
    assert not ghost_events(r1.tick(12.0))  # silent, not yet a copy
    assert r1.ghosts["R3"] == 0
    assert r1.next_deadline(12.0) == pytest.approx(13.0, abs=1e-6)
    hear(r1, 13.0, but=("R3",))
    out = r1.tick(13.01)
    assert r1.live == set(IDS) - {"R3"}
    (ev,) = ghost_events(out)
    assert ev.robot == "R1" and "two tokens for R3" in ev.detail
    assert any("two tokens for R3" in s for s in lines(out))
    assert r1.ghosts["R3"] == 1
    assert not ghost_events(r1.tick(14.0)) and r1.ghosts["R3"] == 1  # one report per copy
    r1.on_leave("R3", 20.0)  # the copy withdrawn: nothing more to do, it had already left
    assert "R3" not in r1.tokens and r1.left["R3"][0] < 20.0


def ticking(r1: Coordinator, start: float, end: float, *, but: tuple[str, ...] = ("R3",)) -> float | None:
    """R1 hears every robot but ``but`` and ticks every 0.25 s from ``start`` to ``end``: the
    first tick at which R3 is not live (None if it stays)."""
    t = start
    while t <= end + 1e-9:
        hear(r1, t, but=but)
        r1.tick(t)
        if "R3" not in r1.live:
            return t
        t = round(t + 0.25, 6)
    return None


def test_each_false_silence_doubles_that_robots_silence_bound_up_to_eight_times_until_a_quiet_spell() -> None:
    """A robot counted silent and then heard again was there all along (a loaded machine): each
    such return doubles its bound, as each return makes every robot re-read everyone (at 200
    robots the bursts delayed statuses past the bound and returns bred returns).  Up to 8x the
    bound; back to 1x once it was heard for 16 bounds without a false silence."""
    r1 = swarm(**LIVE)["R1"]
    hear(r1, 9.0)
    r1.tick(9.0)
    last, bounds = 9.0, []
    for _ in range(5):
        gone = ticking(r1, last + 0.25, last + 20.0)
        assert gone is not None
        bounds.append(gone - 0.25 - last)  # ticks are 0.25 s apart: it left at the first one past its bound
        last = gone + 0.25
        hear(r1, last)  # R3's status again
        r1.tick(last)
        assert "R3" in r1.live
    assert bounds == pytest.approx([1.0, 2.0, 4.0, 8.0, 8.0])
    assert r1.live == set(IDS)  # the others, heard all along, never left
    assert ticking(r1, last + 0.25, last + 16.0, but=()) is None  # 16 bounds heard without a false silence
    quiet_from = last + 16.0
    assert not r1._false_silences  # forgotten: the watch wakes for it no more
    assert ticking(r1, quiet_from + 0.25, quiet_from + 20.0) == quiet_from + 1.25  # its bound is 1x again


def test_a_robot_s_false_silences_lengthen_its_own_bound_only() -> None:
    """R3 falls silent and comes back three times (its bound grows to 8x); R2, silent next, is
    still counted gone after the plain bound."""
    r1 = swarm(**LIVE)["R1"]
    hear(r1, 9.0)
    r1.tick(9.0)
    last = 9.0
    for _ in range(3):
        gone = ticking(r1, last + 0.25, last + 20.0)
        assert gone is not None
        last = gone + 0.25
        hear(r1, last)
        r1.tick(last)
    assert r1._extra_silent_s("R3", last) == pytest.approx(7.0)  # 8x the 1 s bound
    t = last
    while "R2" in r1.live:  # everyone heard but R2, from `last` on
        t = round(t + 0.25, 6)
        hear(r1, t, but=("R2",))
        r1.tick(t)
    assert t == pytest.approx(last + 1.25)


def test_the_others_silence_across_a_freeze_of_its_own_counts_from_its_thaw() -> None:
    """A robot frozen itself (not ticked for stall_s) heard nobody meanwhile: nobody is counted
    silent at its thaw; a robot still unheard a bound after the thaw is."""
    r1 = swarm(**LIVE, stall_s=0.5)["R1"]
    hear(r1, 9.0)
    r1.tick(9.0)
    r1.tick(20.0)  # frozen from 9 to 20: every status it heard is 11 s old
    assert r1.live == set(IDS)
    assert ticking(r1, 20.25, 25.0) == 21.25  # R3, unheard since, leaves a bound after the thaw


def r3_gone_silent(at: float) -> Coordinator:
    """R1 of a planned swarm, once R3's status stopped at 9.0 (its token stays) and R1 ticked at ``at``."""
    r1 = swarm(**LIVE)["R1"]
    hear(r1, 9.0)
    r1.tick(9.0)
    hear(r1, 10.0, but=("R3",))
    r1.tick(at)
    assert "R3" not in r1.live
    return r1


def test_a_robot_heard_again_is_live_again_and_its_work_stays_with_it() -> None:
    r1 = r3_gone_silent(10.5)
    hear(r1, 11.0)  # its status again (a loaded machine, a short stall)
    out = r1.tick(11.0)
    assert "R3" in r1.live
    assert fx.Journal("alive", holders=("R3",)) in of(out, fx.Journal)
    for t in (14.0, 15.6, 17.0):
        hear(r1, t)
        assert not crash_calls(r1, t)


def test_a_robot_heard_again_is_live_at_the_next_tick_though_no_other_robot_is_due() -> None:
    """``check_live`` runs its loop over every token only when it may find something (at 200
    robots that loop was most of an idle swarm's work): a status of a robot counted silent is
    such a change, so it is live again at the next tick, not at the next robot's deadline."""
    r1 = r3_gone_silent(10.05)
    r1.on_heard_from({"R3": 10.1})  # the proxy's shared table of arrivals, as it hands it over
    out = r1.tick(10.15)  # the others fall silent at 11.0 at the earliest
    assert "R3" in r1.live and fx.Journal("alive", holders=("R3",)) in of(out, fx.Journal)
    assert not of(r1.tick(10.2), fx.Journal)  # and then nothing, until a deadline


def test_a_silence_due_but_not_yet_checked_wakes_the_loop_at_once() -> None:
    """``next_deadline`` reads the liveness watch's one time (not every robot's: at 200 robots that
    scan, at every wake-up of every proxy, was the largest part of an idle gateway's work): a
    watch whose time passed with no tick since asks for a tick now, not at the next timer."""
    r1 = swarm(**LIVE)["R1"]
    hear(r1, 9.0)
    r1.tick(9.0)
    assert r1.next_deadline(9.5) == pytest.approx(10.0, abs=1e-6)  # every robot falls silent at 10.0
    assert r1.next_deadline(10.4) == pytest.approx(10.4, abs=1e-6)  # due, not yet checked: at once
    epoch = 1.8e9  # a live proxy's clock reads epoch seconds: "at once" must still be after now
    assert r1.next_deadline(epoch) > epoch
    out = r1.tick(10.4)
    assert r1.live == {"R1"} and len(of(out, fx.Journal)) == 4


def test_a_robot_that_joins_after_the_first_tick_still_leaves_silent() -> None:
    """A proxy ticks before any peer's token has come: its liveness watch had no deadline then,
    and a token that appears must give it one (found by the real-process copy-of-a-token tests:
    a killed robot whose token a stranger copied was never counted silent)."""
    r1 = coord("R1", live=(), **LIVE)
    r1.tick(0.5)  # no token yet
    r1.on_join("R3", 1.0)
    r1.on_heard("R3", 1.2)
    r1.tick(1.5)
    assert "R3" in r1.live
    out = r1.tick(1.2 + LIVE["silent_s"] + 0.05)  # its status stopped at 1.2; its token stays
    assert "R3" not in r1.live and any("R3 left (silent)" in s for s in lines(out))


def test_a_killed_process_without_a_copy_of_its_token_is_still_taken_over_fast() -> None:
    r1 = swarm(**LIVE)["R1"]
    hear(r1, 9.8)
    r1.tick(9.8)
    r1.on_leave("R3", 10.0)  # its token went 0.2 s after its last status: its links closed
    assert r1.left["R3"] == (10.0, True)
    hear(r1, 10.05, but=("R3",))
    assert not crash_calls(r1, 10.05)
    calls = crash_calls(r1, 10.1)
    assert calls and all(c.call.dead == {"R3"} for c in calls)


def test_a_token_that_appears_gives_its_robot_the_bound_to_send_a_status() -> None:
    c = Coordinator(FLEET.robot("R1"), Params(IDS, fence_s=1.0, orphan_wait_s=5.0, **LIVE))
    for r in IDS:
        c.on_join(r, 100.0)
    c.tick(100.5)
    assert c.live == set(IDS)  # no status yet, but the tokens are new
    hear(c, 100.8, but=("R5",))
    c.tick(101.2)
    assert c.live == set(IDS) - {"R5"}  # a token that never came with a status is not life


def test_a_robot_that_stops_hearing_every_status_counts_itself_cut_off_and_pauses() -> None:
    r3 = swarm(**LIVE)["R3"]
    hear(r3, 1.0)
    (start,) = starts(r3, 1.0)
    assert r3.stepping
    out = r3.tick(2.5)  # nothing heard from anyone since 1.0 (its subscriber, its links...)
    assert r3.cut_off and r3.paused and not r3.stepping
    assert of(out, fx.StopWheels)


def test_with_the_bound_off_a_token_alone_is_life_as_before() -> None:
    r1 = swarm(**CLOSED)["R1"]
    for t in (5.0, 50.0, 500.0):
        assert not ghost_events(r1.tick(t))
    assert r1.live == set(IDS)


@pytest.mark.parametrize("kw, match", [
    (dict(ghost_s=4.0), "ghost_s .* needs silent_s"),
    (dict(silent_s=2.0, ghost_s=2.0), "must exceed"),
    (dict(silent_s=-1.0), "silent_s must be zero"),
])
def test_bad_liveness_bounds_are_one_clear_error(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Params(IDS, **kw)


def test_a_proxy_s_stall_bound_outlasts_an_idle_loop_s_status_period_and_never_a_lease() -> None:
    """An idle proxy steps at its statuses: a gap of one status period is no freeze (else every job
    an idle robot starts would wait for a re-read), and a freeze of a lease could have lost work."""
    from ubswarm_mesh.mesh.options import ProxyOptions, coordinator_params

    def stall(lease: float, hz: float) -> float:
        return coordinator_params(ProxyOptions(lease_s=lease, status_hz=hz), IDS, IDS, 1.0, None).stall_s

    assert stall(1.0, 2.0) == pytest.approx(0.75)  # the loopback default: above the 0.5 s status period
    assert stall(4.0, 2.0) == pytest.approx(2.0)  # half a lease
    assert stall(1.0, 0.1) == pytest.approx(1.0)  # never more than a lease
