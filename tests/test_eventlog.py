"""Claims event log: writing, crash-safe reading, merging, and the four invariant checkers."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from ubswarm_mesh.errors import EventLogError
from ubswarm_mesh.mesh.eventlog import (
    ClaimAction,
    ClaimEvent,
    EventLogWriter,
    Fault,
    FaultKind,
    ViolationKind,
    check_all,
    check_exclusive,
    check_no_false_death,
    check_not_lost,
    check_settled,
    merge_logs,
    read_log,
)

A = ClaimAction
MISSIONS = {"m": ("nav", "pull")}


def ev(t, proxy, action, mission="", subtask="", epoch=0, holders=(), robot=None):
    return ClaimEvent(t, proxy, A(action), robot or proxy, mission, subtask, epoch, tuple(holders))


def claim(t, r, s, epoch, holders=None):
    return ev(t, r, "claim", "m", s, epoch, holders or (r,))


# A good run: R1 takes nav, R2+R3 pull together; R1 crashes at 20, R2 declares it
# dead, R3 wins nav at epoch 2 (the pull holder set changes: a new epoch), nav done.
GOOD = [
    claim(0, "R1", "nav", 1),
    claim(0, "R2", "pull", 1, ("R2", "R3")),
    claim(0.1, "R3", "pull", 1, ("R3", "R2")),
    ev(21, "R2", "declared_dead", robot="R1"),
    ev(21.5, "R3", "lost", "m", "pull", 1),
    ev(21.5, "R2", "release", "m", "pull", 1),
    claim(22, "R3", "nav", 2),
    claim(22.5, "R2", "pull", 2),
    ev(40, "R3", "done", "m", "nav", 2),
]
GOOD_FAULTS = [Fault(20, "R1", FaultKind.CRASH), Fault(5, "R3", FaultKind.DEVICE, detail="camera covered")]


def test_good_log_passes_every_check():
    report = check_all(GOOD, GOOD_FAULTS, bound=5.0, missions=MISSIONS)
    assert report.ok, str(report)
    assert set(report.checks) == {"exclusive", "settled", "not_lost", "no_false_death"}


# --------------------------------------------------------------------------- (a)


def test_two_robots_in_one_epoch_detected():
    log = [claim(0, "R1", "nav", 3), claim(1, "R2", "nav", 3), ev(4, "R2", "lost", "m", "nav", 3)]
    r = check_exclusive(log)
    assert not r.ok
    (v,) = r.of(ViolationKind.DOUBLE_HOLD)
    assert (v.mission, v.subtask, v.epoch, v.robots, v.t) == ("m", "nav", 3, ("R1", "R2"), 1.0)
    assert "{R1} and {R2}" in v.detail and "to t=4" in v.detail


def test_same_holder_set_shared_by_a_team_is_fine():
    log = [claim(0, "R1", "pull", 1, ("R1", "R2")), claim(0.2, "R2", "pull", 1, ("R2", "R1"))]
    assert check_exclusive(log).ok


def test_team_members_disagreeing_on_the_set_detected():
    log = [claim(0, "R1", "pull", 1, ("R1", "R2")), claim(0.2, "R2", "pull", 1, ("R2", "R3"))]
    (v,) = check_exclusive(log).violations
    assert v.robots == ("R1", "R2", "R3")


def test_sequential_holders_are_fine():
    log = [
        claim(0, "R1", "nav", 1),
        ev(0.5, "R1", "release", "m", "nav", 1),
        claim(1, "R2", "nav", 2),
        claim(3, "R1", "pull", 4),
        ev(4, "R1", "release", "m", "pull", 4),
        claim(5, "R2", "pull", 4),
    ]  # same epoch, no overlap
    assert check_exclusive(log).ok


def test_an_old_epoch_still_held_beside_a_newer_one_is_two_holder_sets():
    # R1 never let go of epoch 1 while R2 worked epoch 2: a higher epoch does not make it one holder
    log = [claim(0, "R1", "nav", 1), claim(1, "R2", "nav", 2), ev(6, "R1", "lost", "m", "nav", 1)]
    (v,) = check_exclusive(log).violations
    assert (v.t, v.epoch, v.robots) == (1.0, 2, ("R1", "R2"))
    assert "epoch 1" in v.detail and "5 s" in v.detail
    assert check_exclusive(log, tolerance=5.5).ok  # shorter than the fencing tolerance: allowed


def test_a_co_holder_kept_by_the_next_epoch_is_the_same_team():
    # R2 was kept when R1's half of the pull was handed to R3 (crash or call for help)
    log = [claim(0, "R1", "pull", 1, ("R1", "R2")), claim(0, "R2", "pull", 1, ("R1", "R2")),
           ev(1, "R1", "release", "m", "pull", 1), claim(2, "R3", "pull", 2, ("R2", "R3"))]
    assert check_exclusive(log).ok


def test_crash_ends_a_hold_and_tolerance_allows_short_races():
    log = [claim(0, "R1", "nav", 1), claim(10, "R2", "nav", 1)]
    assert check_exclusive(log, [Fault(5, "R1", FaultKind.CRASH)]).ok
    raced = [
        claim(0, "R1", "nav", 1),
        claim(0.1, "R2", "nav", 1),
        ev(0.3, "R2", "lost", "m", "nav", 1),
    ]
    assert not check_exclusive(raced).ok
    assert check_exclusive(raced, tolerance=0.5).ok
    assert not check_exclusive(raced, tolerance=0.1).ok


# --------------------------------------------------------------------------- (b)


def test_unheld_subtask_after_faults_detected():
    log = [claim(0, "R1", "nav", 1), claim(0, "R2", "pull", 1)]
    faults = [Fault(10, "R1", FaultKind.CRASH)]
    (v,) = check_settled(log, faults, bound=5.0, missions=MISSIONS).violations
    assert (v.kind, v.subtask, v.t) == (ViolationKind.UNSETTLED, "nav", 15.0)
    assert "no live proxy" in v.detail


def test_settled_in_time_passes_and_late_settling_fails():
    log = [claim(0, "R1", "nav", 1), claim(0, "R2", "pull", 1), claim(18, "R2", "nav", 2)]
    faults = [Fault(10, "R1", FaultKind.CRASH)]
    assert check_settled(log, faults, bound=10.0, missions=MISSIONS).ok
    assert not check_settled(log, faults, bound=5.0, missions=MISSIONS).ok


def test_two_live_holder_sets_after_faults_detected():
    # R1 was partitioned, kept its claim; R2 took over at epoch 2; R1 never yielded.
    log = [claim(0, "R1", "nav", 1), claim(0, "R3", "pull", 1), claim(12, "R2", "nav", 2)]
    faults = [Fault(10, "R1", FaultKind.PARTITION), Fault(15, "R1", FaultKind.HEAL)]
    (v,) = check_settled(log, faults, bound=5.0, missions=MISSIONS).violations
    assert "2 holder sets" in v.detail and "epoch 1 {R1}" in v.detail and "epoch 2 {R2}" in v.detail
    fixed = [*log, ev(16, "R1", "lost", "m", "nav", 1)]
    assert check_settled(fixed, faults, bound=5.0, missions=MISSIONS).ok


def test_incomplete_team_detected():
    log = [claim(0, "R1", "nav", 1), claim(0, "R2", "pull", 1, ("R2", "R4"))]
    (v,) = check_settled(log, [], bound=1.0, missions=MISSIONS).violations
    assert "{R2, R4} incomplete: R4 does not hold it" in v.detail
    both = [*log, claim(0.5, "R4", "pull", 1, ("R2", "R4"))]
    assert check_settled(both, [], bound=1.0, missions=MISSIONS).ok
    down = [Fault(3, "R4", FaultKind.CRASH)]
    (v,) = check_settled(both, down, bound=1.0, missions=MISSIONS).violations
    assert "incomplete: R4 is down" in v.detail
    back = [*down, Fault(3.5, "R4", FaultKind.RESTART)]
    (v,) = check_settled(both, back, bound=1.0, missions=MISSIONS).violations
    assert "R4 does not hold it" in v.detail  # a crashed proxy holds nothing once back


def test_finished_missions_are_not_checked():
    log = [
        claim(0, "R1", "nav", 1),
        ev(1, "R1", "done", "m", "nav", 1),
        claim(0, "R2", "pull", 1),
        ev(2, "R2", "done", "m", "pull", 1),
    ]
    assert check_settled(log, [Fault(5, "R1", FaultKind.CRASH)], bound=1.0, missions=MISSIONS).ok


# --------------------------------------------------------------------------- (c)


def test_lost_subtask_detected():
    log = [
        claim(0, "R1", "nav", 1),
        claim(0, "R2", "pull", 1),
        ev(3, "R2", "release", "m", "pull", 1),
    ]
    (v,) = check_not_lost(log, missions=MISSIONS).violations
    assert (v.kind, v.subtask, v.epoch) == (ViolationKind.LOST, "pull", 1)
    assert "last seen: release by R2 at t=3" in v.detail


def test_subtask_of_a_dead_holder_is_lost_and_never_claimed_is_lost():
    log = [claim(0, "R1", "nav", 1)]
    r = check_not_lost(log, [Fault(2, "R1", FaultKind.CRASH)], missions=MISSIONS)
    assert {v.subtask for v in r.violations} == {"nav", "pull"}
    assert any("never claimed" in v.detail for v in r.violations)
    back = check_not_lost(
        [*log, claim(9, "R1", "nav", 2), claim(9, "R1", "pull", 1)],
        [Fault(2, "R1", FaultKind.CRASH), Fault(8, "R1", FaultKind.RESTART)],
        missions=MISSIONS,
    )
    assert back.ok


# --------------------------------------------------------------------------- (d)


def test_false_death_detected():
    log = [ev(10, "R2", "declared_dead", robot="R1")]
    (v,) = check_no_false_death(log, []).violations
    assert (v.kind, v.robots, v.t) == (ViolationKind.FALSE_DEATH, ("R1",), 10.0)
    assert "R2 declared R1 dead" in v.detail
    assert not check_no_false_death(
        log, [Fault(9, "R1", FaultKind.DEVICE)]
    ).ok  # a sensor is not a death
    assert not check_no_false_death(log, [Fault(1, "R3", FaultKind.CRASH)]).ok  # someone else died


def test_deaths_explained_by_crash_partition_or_recent_recovery():
    log = [ev(10, "R2", "declared_dead", robot="R1")]
    assert check_no_false_death(log, [Fault(9, "R1", FaultKind.CRASH)]).ok
    assert check_no_false_death(
        log, [Fault(9, "R2", FaultKind.PARTITION)]
    ).ok  # the observer was cut off
    recovered = [Fault(1, "R1", FaultKind.CRASH), Fault(8, "R1", FaultKind.RESTART)]
    assert check_no_false_death(log, recovered, grace=5.0).ok
    assert not check_no_false_death(log, recovered, grace=1.0).ok


def test_report_lists_every_violation():
    bad = [
        claim(0, "R1", "nav", 1),
        claim(0.5, "R2", "nav", 1),
        ev(3, "R3", "declared_dead", robot="R2"),
    ]
    r = check_all(bad, [], bound=1.0, missions=MISSIONS)
    kinds = {v.kind for v in r.violations}
    assert kinds == {
        ViolationKind.DOUBLE_HOLD,
        ViolationKind.UNSETTLED,
        ViolationKind.LOST,
        ViolationKind.FALSE_DEATH,
    }
    text = str(r)
    assert text.startswith(f"{len(r.violations)} violation(s)") and "[false_death] t=3" in text


# --------------------------------------------------------------------------- records and files


@pytest.mark.parametrize(
    "kw, fragment",
    [
        ({"action": "claim", "holders": ("R2",)}, "not among holders"),
        ({"action": "claim", "robot": "R2", "holders": ("R2",)}, "about the writer"),
        ({"action": "steal"}, "unknown action"),
        ({"action": "release", "subtask": ""}, "invalid sub-task id"),
        ({"action": "declared_dead", "robot": "R2"}, "names a proxy only"),
        ({"action": "release", "epoch": -1}, "epoch"),
        ({"action": "release", "t": float("nan")}, "finite"),
        ({"action": "release", "proxy": "R/1", "robot": "R/1"}, "invalid proxy id"),
    ],
)
def test_bad_records_refused(kw, fragment):
    base = {"t": 1.0, "proxy": "R1", "robot": "R1", "mission": "m", "subtask": "s", "epoch": 1}
    base.update(kw)
    with pytest.raises(EventLogError, match=fragment):
        ClaimEvent(**base)


def test_write_read_and_merge(tmp_path):
    with (
        EventLogWriter(tmp_path / "R1.jsonl", "R1") as w1,
        EventLogWriter(tmp_path / "R2.jsonl", "R2") as w2,
    ):
        e1 = w1.claim(1.0, "m", "nav", 1)
        e2 = w2.claim(0.5, "m", "pull", 1, holders=("R2", "R3"))
        e3 = w2.declared_dead(1.0, "R1")
        e4 = w1.done(2.0, "m", "nav", 1)
        e5 = w1.alive(2.5, "R2")
        w2.release(3.0, "m", "pull", 1)
        w2.lost(3.5, "m", "pull", 1)
    assert read_log(tmp_path / "R1.jsonl") == (e1, e4, e5)
    merged = merge_logs([tmp_path / "R1.jsonl", tmp_path / "R2.jsonl"])
    assert merged[:4] == (e2, e1, e3, e4)  # by time; ties in the order of the files
    assert [e.action for e in merged[4:]] == [A.ALIVE, A.RELEASE, A.LOST]
    assert e2.holders == ("R2", "R3")
    with pytest.raises(EventLogError, match="closed"):
        w1.claim(9.0, "m", "nav", 2)


def test_truncated_last_line_skipped_but_corrupt_middle_refused(tmp_path):
    p = tmp_path / "R1.jsonl"
    good = claim(1, "R1", "nav", 1)
    p.write_text(good.to_json() + "\n" + good.to_json()[:17])
    assert read_log(p) == (good,)
    p.write_text(good.to_json() + "\n{oops\n" + good.to_json() + "\n")
    with pytest.raises(EventLogError, match=r"R1.jsonl: line 2: not JSON"):
        read_log(p)
    p.write_text('{"t": 1, "proxy": "R1", "action": "claim", "robot": "R1", "colour": 1}\n')
    with pytest.raises(EventLogError, match="line 1: unknown field"):
        read_log(p)


WRITER = textwrap.dedent(
    """
    import sys
    from ubswarm_mesh.mesh.eventlog import EventLogWriter
    w = EventLogWriter(sys.argv[1], "R7")
    i = 0
    while True:
        w.claim(float(i), "m", "s%d" % (i % 50), i)
        i += 1
    """
)


def test_kill_9_loses_at_most_the_line_in_flight(tmp_path):
    p = tmp_path / "R7.jsonl"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(p)])
    try:
        give_up = time.monotonic() + 60
        while time.monotonic() < give_up:
            if p.exists() and p.stat().st_size > 50_000:
                break
            time.sleep(0.05)  # polling the file size, not waiting for an outcome
        seen = p.read_bytes().count(b"\n")
        assert seen > 100, "writer did not start"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    events = read_log(p)
    assert len(events) >= seen
    assert [e.epoch for e in events] == list(range(len(events)))  # no hole, no garbage
