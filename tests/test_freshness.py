"""Freshness, pure: a run's nonce scopes every message about its mission, and a writer's
(boot, seq) only moves forward (mesh/freshness.py and the coordinator's runs)."""

from __future__ import annotations

from dataclasses import replace

import msgpack
import pytest

from ubswarm_mesh.mesh.freshness import (
    WINDOW,
    Streams,
    foreign_run,
    new_boot_id,
    new_run_id,
    stamp,
    strip,
)
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import (
    Action,
    Bid,
    Claim,
    ClaimState,
    Command,
    Event,
    EventType,
    MissionSpec,
    Mode,
    Outcome,
    Progress,
    Record,
    Round,
    Utility,
    UtilityValue,
)

from .test_coordinator import IDS, MISSION, coord, decided, planned

MID = "rescue"
K = "ubswarm/t/mission/rescue/claim/grip/R2"


# -- streams -----------------------------------------------------------------------------------

def test_a_publication_counts_once_and_a_late_one_within_the_window_still_counts() -> None:
    s = Streams()
    assert [s.admit(K, "R2", 7, q) for q in (1, 2, 5)] == [None, None, None]
    assert "taken already" in s.admit(K, "R2", 7, 5)  # the same bytes again
    assert "taken already" in s.admit(K, "R2", 7, 2)
    assert s.admit(K, "R2", 7, 4) is None  # overtaken by 5 (another priority): still counts, once
    assert s.admit(K, "R2", 7, 4) is not None
    assert s.admit(K, "R2", 7, 3) is None
    s.admit(K, "R2", 7, 5 + WINDOW)
    assert "too old" in s.admit(K, "R2", 7, 5)
    assert s.replayed == {"R2": 4}


def test_a_new_boot_is_a_new_stream_and_boot_zero_is_never_checked() -> None:
    s = Streams()
    assert s.admit(K, "R2", 7, 100) is None
    assert s.admit(K, "R2", 8, 1) is None  # the writer restarted: its new stream starts at 1
    assert s.admit(K, "R2", 7, 100) is not None  # the old stream's publication is still a replay
    assert s.admit(K, "tool", 0, 1) is None and s.admit(K, "tool", 0, 1) is None  # an older, unnumbered writer
    fleet = Streams(numbered=frozenset({"R2"}))
    assert "without its boot id" in fleet.admit(K, "R2", 0, 1)  # a fleet robot's proxy numbers everything


def test_a_forged_origin_poisons_only_the_keys_its_writer_could_write() -> None:
    s = Streams()
    other = "ubswarm/t/mission/rescue/claim/grip/R5"
    assert s.admit(other, "R2", 7, 10**9) is None  # R5's key, R2's origin and boot, a huge seq
    assert s.admit(K, "R2", 7, 1) is None  # R2's own key is untouched


def test_streams_are_bounded() -> None:
    s = Streams(max_streams=3)
    for i in range(10):
        s.admit(f"k{i}", "R1", 1, 1)
    assert len(s._streams) == 3 and s.evicted == 7
    with pytest.raises(ValueError):
        Streams(window=0)


def test_ids_are_random_and_boots_never_zero() -> None:
    assert len({new_run_id() for _ in range(100)}) == 100
    assert all(new_boot_id() > 0 for _ in range(100))


def test_the_boot_travels_in_the_header_and_an_old_writer_without_one_still_decodes() -> None:
    env = codec.envelope(Claim(MID, "grip", ("R1",), 1.0, 1, run="ab12"), "R1", 3, 1.0, boot=12345)
    data = codec.encode(env)
    assert msgpack.unpackb(data)["boot"] == 12345 and codec.decode(data) == env
    old = codec.envelope(Claim(MID, "grip", ("R1",), 1.0, 1), "R1", 3, 1.0)
    m = msgpack.unpackb(codec.encode(old))
    assert "boot" not in m and m["body"]["run"] == ""
    del m["body"]["run"]  # what an older writer sent
    assert codec.decode(msgpack.packb(m)) == old
    bad = dict(m, boot=-1)
    with pytest.raises(Exception, match="boot"):
        codec.decode(msgpack.packb(bad))


# -- runs --------------------------------------------------------------------------------------

def test_every_run_scoped_body_of_another_run_is_foreign_and_stamping_puts_this_ones_on() -> None:
    known = {MID: "r2"}.get
    bodies = [
        Claim(MID, "grip", ("R1",), 1.0, 1, ClaimState.DONE),
        Round(MID, "grip", "R1", "crash", (), "R2", 2),
        Bid("R2", MID, "grip", 1.0, 1.0),
        Event("R2", EventType.SUBTASK_DONE, MID, "grip"),
        Progress(MID, ()),
        Record(MID, "rescue", Mode.DECENTRALIZED, Outcome.COMPLETE, 0.0, 1.0, ("grip",)),
    ]
    for b in bodies:
        old = replace(b, run="r1")
        assert "another run" in foreign_run(old, known), b
        assert foreign_run(replace(b, run=""), known) is not None  # no run at all is not this run either
        stamped = stamp(b, known)
        assert stamped.run == "r2" and foreign_run(stamped, known) is None
        assert strip(stamped) == b
        assert foreign_run(old, {}.get) is None  # no run known yet: the spec's arrival sorts it out
    assert foreign_run(Event("R2", EventType.JOINED), known) is None  # about no mission
    u = Utility("R2", (UtilityValue(MID, "grip", 1.0, 1.0), UtilityValue("other", "x", 1.0, 1.0)))
    su = stamp(u, known)
    assert [v.run for v in su.values] == ["r2", ""] and foreign_run(su, known) is None and strip(su) == u
    assert foreign_run(replace(su, values=(replace(su.values[0], run="r1"),)), known) is not None
    assert foreign_run(MissionSpec(MISSION, run="r1"), known) is None  # a spec is its own run


def spec(run: str, at: float = 0.0, **kw) -> MissionSpec:
    return MissionSpec(MISSION, started_at=at, run=run, **kw)


def test_a_replayed_stop_or_spec_of_an_earlier_run_changes_nothing() -> None:
    c = coord("R2")
    c.on_spec(spec("r1"), 0.0)
    assert c.run_nonce(MID) == "r1"
    c.on_spec(spec("r1", stopped=True), 1.0)
    assert c.runs[MID].phase.value == "stopped"
    c.on_spec(spec("r1"), 2.0)  # the earlier run's spec, replayed after its end: not a new run
    assert c.runs[MID].phase.value == "stopped"
    c.on_spec(spec("r2", at=3.0), 3.0)  # `mission start` again: a new run
    assert c.run_nonce(MID) == "r2" and c.runs[MID].active
    c.on_spec(spec("r1", stopped=True), 4.0)  # the earlier run's stop, replayed
    assert c.runs[MID].active
    c.on_spec(spec("r2", stopped=True), 5.0)
    c.on_spec(spec("r1"), 6.0)  # the replaced run's spec, replayed once the newer one ended: no new run
    assert c.run_nonce(MID) == "r2" and not c.runs[MID].active
    c.on_spec(spec("r3", at=7.0), 7.0)
    assert c.run_nonce(MID) == "r3" and c.runs[MID].active


def test_a_new_run_keeps_nothing_of_the_last_one_acceptances_included() -> None:
    cs = {r: coord(r) for r in IDS}
    planned(cs)
    c = cs["R2"]
    for sid in MISSION.ids:  # every holder's DONE of run 1, as heard
        cur = c.claims.get(MID, sid)
        for h in cur.holders:
            c.on_claim(replace(cur, state=ClaimState.DONE), h, 1.0)
    c.on_command(Command("R2", Action.STOP, MID), 2.0, "supervisor")
    assert not c.runs[MID].active
    c.on_spec(spec("r2", at=3.0), 3.0)
    assert c.claims.mission(MID) == {} and not any(k[0] == MID for k in c._acks)


def test_claims_heard_before_the_spec_of_another_run_are_dropped_when_it_comes() -> None:
    c = coord("R2")
    old = decided(Claim(MID, "grip", ("R4",), 1.0, 1, run="r1"), "R1")
    new = decided(Claim(MID, "navigate", ("R3",), 1.0, 1, run="r2"), "R1")
    c.on_claim(old, "R1", 0.5)
    c.on_claim(new, "R1", 0.5)
    c.on_claim(replace(old, state=ClaimState.DONE), "R4", 0.6)  # run 1's finish, heard as an acceptance
    # kept until the spec says which run is this one
    assert c.claims.get(MID, "grip") is not None and c.claims.get(MID, "navigate") == new
    assert any(k[0] == MID for k in c._acks)
    c.on_spec(spec("r2"), 1.0)
    assert c.claims.get(MID, "grip") is None  # of the other run: gone
    assert c.claims.get(MID, "navigate") == replace(new, run="")  # of this run: kept, run-free inside
    assert not any(k[0] == MID for k in c._acks)
    assert c.evicted["other_run"] == 1
