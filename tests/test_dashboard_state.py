"""The dashboard's pure parts: folding messages into a swarm view, coalescing, bounded fan-out."""

from __future__ import annotations

import json

import pytest

from ubswarm_mesh.client.views import DEFAULT_STALE_S, RobotTable
from ubswarm_mesh.dashboard.fanout import ClientQueue, Coalescer, Fanout
from ubswarm_mesh.dashboard.state import Change, SwarmState
from ubswarm_mesh.kb.model import Mission, SubTask, WorkType
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import (
    Bid,
    Claim,
    ClaimState,
    DeviceReport,
    Devices,
    DeviceState,
    Event,
    EventType,
    HandOver,
    MissionSpec,
    Mode,
    Outcome,
    Progress,
    Record,
    RobotState,
    Round,
    Sighting,
    SightingBasis,
    Status,
    SubtaskProgress,
    Utility,
    UtilitySample,
    UtilityValue,
)

K = "ubswarm/s/x"  # keys are not parsed past the sub-task; bodies carry what is folded


def env(body, ts: float = 10.0, origin: str = "R1"):
    return codec.envelope(body, origin, 1, ts)


def status(rid: str = "R1", x: float = 1.0, y: float = 2.0, devices=(("cam", DeviceState.OK),), speed=1.0) -> Status:
    return Status(rid, RobotState.NAVIGATING, x, y, 0.5, 1500.0, 1.0, Mode.DECENTRALIZED, (), devices, (), 0, speed)


def mission() -> Mission:
    subs = (SubTask("navigate", frozenset({WorkType.NAVIGATION}), 60.0),
            SubTask("detect", frozenset({WorkType.SENSING}), 90.0, after=("navigate",), location=(4.2, 4.0)))
    return Mission("rescue", "human rescue", subs, params=(("arena_m", (6.0, 6.0)),))


def test_status_creates_a_robot_with_its_pose_and_a_trail() -> None:
    st = SwarmState("s")
    ch = st.apply(f"{K}/status", env(status(x=1.0)), now=100.0)
    assert [c.kind for c in ch] == ["robot", "meta"]  # the first message also flips the swarm to live
    st.apply(f"{K}/status", env(status(x=1.01)), now=100.1)  # under the trail step: no new point
    st.apply(f"{K}/status", env(status(x=1.5)), now=100.2)
    snap = st.snapshot(100.3)
    r = snap["robots"]["R1"]
    assert r["status"]["x"] == 1.5 and r["status"]["state"] == "navigating"
    assert r["trail"] == [[1.0, 2.0], [1.5, 2.0]]
    assert snap["meta"]["live"] is True and snap["meta"]["clock"] == 10.0


def test_silent_robot_turns_silent_and_keeps_its_last_values() -> None:
    st = SwarmState("s", stale_s=3.0)
    st.apply(f"{K}/status", env(status()), now=100.0)
    assert st.expire(102.0) == []
    ch = st.expire(103.5)
    assert [c.kind for c in ch] == ["robot"] and ch[0].data["silent"] is True
    assert ch[0].data["status"]["battery_mah"] == 1500.0  # kept
    assert st.expire(104.0) == []  # reported once
    assert st.snapshot(104.0)["meta"]["live"] is False
    st.apply(f"{K}/status", env(status()), now=105.0)
    assert st.snapshot(105.0)["robots"]["R1"]["silent"] is False


def test_liveliness_leave_marks_a_robot_silent_at_once() -> None:
    st = SwarmState("s")
    st.apply(f"{K}/status", env(status()), now=100.0)
    ch = st.alive("R1", False, now=100.1)
    assert ch[0].data["silent"] is True and ch[-1].kind == "event" and "gone" in ch[-1].data["text"]
    st.alive("R1", True, now=101.0)
    st.apply(f"{K}/status", env(status()), now=101.0)
    assert st.snapshot(101.0)["robots"]["R1"]["silent"] is False


def test_a_robot_is_silent_by_the_clients_fold_with_the_clients_timeout() -> None:
    """One stale-robot rule for every tool: the dashboard's rows are the client's RobotTable."""
    st = SwarmState("s")
    assert st.stale_s == DEFAULT_STALE_S == RobotTable().stale_s
    st.alive("R1", True, now=100.0)  # a token is presence, not a message: silent until R1 says something
    assert st.snapshot(100.0)["robots"]["R1"]["silent"] is True
    assert st.table.robot("R1", 100.0).stale
    st.apply(f"{K}/utility", env(Utility("R1", ())), now=100.5)  # any message of its own is heard
    assert st.snapshot(100.5)["robots"]["R1"]["silent"] is False
    assert st.expire(100.5 + DEFAULT_STALE_S - 0.1) == []
    ch = st.expire(100.5 + DEFAULT_STALE_S + 0.1)
    assert ch[0].data["silent"] is True and st.table.robot("R1", 100.5 + DEFAULT_STALE_S + 0.1).stale


def test_devices_utilities_and_faults_fold_into_the_robot() -> None:
    st = SwarmState("s")
    st.apply(f"{K}/devices", env(Devices("R3", (DeviceReport("cam", -1, "camera", "cmucam", DeviceState.OK),
                                                DeviceReport("sonar", 7, "ultrasonic", "urm37", DeviceState.OK)), 4)), 1.0)
    st.apply(f"{K}/utility", env(Utility("R3", (UtilityValue("rescue", "detect", 0.8, 0.8),))), 1.0)
    st.apply(f"{K}/status", env(status("R3", devices=(("cam", DeviceState.COVERED), ("sonar", DeviceState.OK)))), 1.0)
    r = st.snapshot(1.0)["robots"]["R3"]
    assert r["devices"][1]["pin"] == 7 and r["scan"] == 4
    assert r["type"] == "camera+ultrasonic"  # wheels, encoders and buttons: every robot has them
    assert r["utilities"] == {"rescue/detect": 0.8}
    assert r["faults"] == {"cam": "covered"}
    st.apply(f"{K}/status", env(status("R3", devices=(("cam", DeviceState.OK),))), 2.0)
    assert st.snapshot(2.0)["robots"]["R3"]["faults"] == {}


def test_claims_make_swimlanes_with_a_handover_labelled_by_its_round() -> None:
    st = SwarmState("s")
    st.apply(f"{K}/spec", env(MissionSpec(mission(), started_at=100.0)), 1.0)
    st.apply(f"{K}/claim", env(Claim("rescue", "navigate", ("R3",), 0.9, 1), ts=101.0), 1.0)
    st.apply(f"{K}/claim", env(Claim("rescue", "navigate", ("R3",), 0.9, 1), ts=102.0), 1.0)  # republished
    # the hand-over claim comes before its round summary
    st.apply(f"{K}/claim", env(Claim("rescue", "navigate", ("R5",), 0.7, 2), ts=110.0), 1.0)
    ch = st.apply(f"{K}/round", env(Round("rescue", "navigate", "R3", "sensor_failed",
                                          (Bid("R5", "rescue", "navigate", 0.7, 0.7), Bid("R3", "rescue", "navigate", 0, 0, False)),
                                          "R5", 2, (), 12.5), ts=110.1), 1.0)
    assert [c.kind for c in ch] == ["round", "mission"]
    m = st.snapshot(1.0)["missions"]["rescue"]
    lane = m["lanes"]["navigate"]
    assert [s["holders"] for s in lane] == [["R3"], ["R5"]]
    assert lane[0]["handover"] is False
    assert lane[1]["handover"] is True and lane[1]["from"] == ["R3"] and lane[1]["reason"] == "sensor_failed"
    assert m["claims"]["navigate"]["epoch"] == 2
    rnd = st.snapshot(1.0)["rounds"][0]
    assert rnd["winner"] == "R5" and rnd["latency_ms"] == 12.5 and rnd["bids"][1]["available"] is False
    # an older epoch arriving late changes nothing
    assert st.apply(f"{K}/claim", env(Claim("rescue", "navigate", ("R3",), 0.9, 1), ts=111.0), 1.0) == []


def test_claims_are_ordered_as_the_robots_order_them_done_is_final() -> None:
    """The dashboard believes what ``claims.supersedes`` says: a DONE claim is never replaced, not even by a
    later epoch's hold; at one epoch a higher-utility claim wins."""
    from ubswarm_mesh.mesh.claims import supersedes

    st = SwarmState("s")
    st.apply(f"{K}/spec", env(MissionSpec(mission(), started_at=100.0)), 1.0)
    done = Claim("rescue", "navigate", ("R3",), 0.9, 1, ClaimState.DONE)
    later = Claim("rescue", "navigate", ("R5",), 0.7, 2)
    assert not supersedes(later, done)  # the rule itself
    st.apply(f"{K}/claim", env(done, ts=101.0), 1.0)
    assert st.apply(f"{K}/claim", env(later, ts=102.0), 1.0) == []
    assert st.snapshot(1.0)["missions"]["rescue"]["claims"]["navigate"] == {
        "holders": ["R3"], "epoch": 1, "state": "done", "utility": 0.9}
    a, b = Claim("rescue", "detect", ("R2",), 0.5, 3), Claim("rescue", "detect", ("R4",), 0.8, 3)
    st.apply(f"{K}/claim", env(a, ts=103.0), 1.0)
    st.apply(f"{K}/claim", env(b, ts=104.0), 1.0)
    assert st.apply(f"{K}/claim", env(a, ts=105.0), 1.0) == []  # the lower one again: no change
    assert st.snapshot(1.0)["missions"]["rescue"]["claims"]["detect"]["holders"] == (
        ["R4"] if supersedes(b, a) else ["R2"])


def test_mission_done_when_every_subtask_is_done_and_asks_for_its_record() -> None:
    st = SwarmState("s")
    st.apply(f"{K}/spec", env(MissionSpec(mission(), started_at=0.0)), 1.0)
    st.apply(f"{K}/claim", env(Claim("rescue", "navigate", ("R3",), 0.9, 1, ClaimState.DONE)), 1.0)
    assert st.pop_ended() == []
    st.apply(f"{K}/claim", env(Claim("rescue", "detect", ("R3",), 0.9, 1, ClaimState.DONE), ts=50.0), 1.0)
    assert st.snapshot(1.0)["missions"]["rescue"]["status"] == "done"
    assert st.pop_ended() == ["rescue"] and st.pop_ended() == []


def test_stopped_spec_marks_the_mission_stopped() -> None:
    st = SwarmState("s")
    st.apply(f"{K}/spec", env(MissionSpec(mission())), 1.0)
    st.apply(f"{K}/spec", env(MissionSpec(mission(), stopped=True)), 2.0)
    assert st.snapshot(2.0)["missions"]["rescue"]["status"] == "stopped"
    assert st.pop_ended() == ["rescue"]


def test_progress_folds_fractions_and_completion() -> None:
    st = SwarmState("s")
    st.apply(f"{K}/progress", env(Progress("rescue", (SubtaskProgress("navigate", 0.25),))), 1.0)
    assert st.snapshot(1.0)["missions"]["rescue"]["progress"] == {"navigate": 0.25}
    st.apply(f"{K}/progress", env(Progress("rescue", (SubtaskProgress("navigate", 1.0, True),), True)), 1.0)
    assert st.snapshot(1.0)["missions"]["rescue"]["status"] == "done"


def test_record_of_an_unseen_mission_draws_its_lanes_once() -> None:
    st = SwarmState("s")
    rec = Record("m9", "rescue", Mode.CENTRALIZED, Outcome.COMPLETE, 200.0, 400.0, ("navigate", "detect"),
                 (HandOver(1.0, "navigate", 1, ("R3",), ClaimState.HELD, "initial", "R1"),
                  HandOver(90.0, "navigate", 2, ("R5",), ClaimState.HELD, "sensor_failed", "R3"),
                  HandOver(150.0, "navigate", 2, ("R5",), ClaimState.DONE, "", "R5")),
                 (UtilitySample(0.0, 1.2), UtilitySample(90.0, 1.0)), writer="R1")
    ch = st.apply(f"{K}/record", env(rec), 1.0)
    m = ch[0].data
    assert m["status"] == "done" and m["record"] is True and m["mode"] == "centralized"
    lane = m["lanes"]["navigate"]
    assert [s["ts"] for s in lane] == [201.0, 290.0, 350.0]
    assert lane[1]["handover"] and lane[1]["from"] == ["R3"] and not lane[2]["handover"]
    assert m["utility"] == [[0.0, 1.2], [90.0, 1.0]]
    assert st.apply(f"{K}/record", env(rec, origin="R2"), 1.0) == []  # another writer, same outcome


def test_events_go_to_a_bounded_ring_with_severities() -> None:
    st = SwarmState("s", max_events=3)
    st.apply(f"{K}/event", env(Event("R1", EventType.JOINED)), 1.0)
    st.apply(f"{K}/event", env(Event("R3", EventType.SENSOR_FAILED, "rescue", "detect", "cam")), 1.0)
    st.apply(f"{K}/event", env(Event("R2", EventType.ERROR, detail="boom")), 1.0)
    st.apply(f"{K}/event", env(Event("R2", EventType.DETECTED, "rescue", "detect", "x=4.1 y=3.9 final")), 1.0)
    evs = st.snapshot(1.0)["events"]
    assert [e["n"] for e in evs] == [2, 3, 4]
    assert [e["severity"] for e in evs] == ["warn", "error", "info"]
    assert evs[0]["text"] == "R3: sensor_failed rescue/detect (cam)"
    assert st.snapshot(1.0)["missions"]["rescue"]["detections"] == [{"robot": "R2", "x": 4.1, "y": 3.9, "final": True}]
    with pytest.raises(ValueError, match="severity"):
        st.log(1.0, "fatal", "x")


def test_typed_sightings_mark_the_map_with_their_basis() -> None:
    st = SwarmState("s")
    st.apply(f"{K}/team", env(Sighting("R3", "rescue", "detect", 4.2, 3.9, SightingBasis.CAMERA, 0.8)), 1.0)
    st.apply(f"{K}/team", env(Sighting("R3", "rescue", "detect", 4.1, 4.0, SightingBasis.ESTIMATE)), 1.0)
    assert st.snapshot(1.0)["missions"]["rescue"]["detections"] == [
        {"robot": "R3", "x": 4.2, "y": 3.9, "final": False}, {"robot": "R3", "x": 4.1, "y": 4.0, "final": True}]


def test_spec_carries_targets_and_scenario_to_the_map() -> None:
    st = SwarmState("s")
    st.apply(f"{K}/spec", env(MissionSpec(mission())), 1.0)
    m = st.snapshot(1.0)["missions"]["rescue"]
    assert m["subtasks"][1]["location"] == [4.2, 4.0] and m["scenario"] == {"arena_m": [6.0, 6.0]}
    json.dumps(st.snapshot(1.0))  # the whole snapshot is JSON


def test_mode_and_speeds_come_from_the_robots() -> None:
    st = SwarmState("s")
    st.apply(f"{K}/status", env(status("R1", speed=10.0)), 1.0)
    assert st.mode() == "decentralized" and st.speeds() == {10.0}


def test_coalescer_holds_a_fast_source_to_the_cap_and_keeps_the_latest() -> None:
    c = Coalescer(0.1, burst=2)
    sent, flushed = [], []
    for i in range(100):  # 100 Hz for 1 s; the server's flush timer runs due() when next_due() comes
        t = i * 0.01
        while (due := c.next_due()) is not None and due <= t:
            flushed += [ch.data["v"] for ch in c.due(due)]
        if c.offer(Change("robot", "R1", {"v": i}), t) is not None:
            sent.append(i)
    while (due := c.next_due()) is not None:
        t = max(t, due)
        flushed += [ch.data["v"] for ch in c.due(t)]
    assert sent[:2] == [0, 1]  # the burst
    assert 10 <= len(sent) + len(flushed) <= 13  # about 10 per second, plus the burst
    assert flushed[-1] == 99  # the page ends on the latest value
    assert c.offer(Change("robot", "R2", {}), 0.5) is not None  # other keys are independent


def test_coalescer_lets_a_jittery_source_at_the_cap_through_at_once() -> None:
    import random

    rng = random.Random(1)
    c = Coalescer(0.1, burst=2)
    held = 0
    for i in range(1000):  # 10 Hz with +-20 ms of jitter: never early on average
        t = i * 0.1 + rng.uniform(-0.02, 0.02)
        if c.offer(Change("robot", "R1", {"v": i}), t) is None:
            held += 1
            c.due(c.next_due() or t)
    assert held == 0


def test_client_queue_drops_the_oldest_and_asks_for_a_resync() -> None:
    woken = []
    q = ClientQueue(2, wake=lambda: woken.append(1))
    f = Fanout(coalesce_s=0.0)
    f.clients.add(q)
    for i in range(5):
        f.submit(Change("event", str(i), {"i": i}), float(i))
    resync, msgs = q.take()
    assert resync and q.dropped == 3 and [m.id for m in msgs] == [4, 5]
    assert json.loads(msgs[-1].payload) == {"i": 4} and len(woken) == 5
    assert q.take() == (False, [])


def test_fanout_ids_strictly_increase_and_robots_coalesce() -> None:
    f = Fanout(coalesce_s=0.1)
    q = ClientQueue(100)
    f.clients.add(q)
    sent = [f.submit(Change("robot", "R1", {"i": i}), i * 0.01) for i in range(10)]  # 10 in 90 ms
    assert sum(m is not None for m in sent) == 2  # the burst
    f.submit(Change("event", "1", {}), 0.05)  # events are never held back
    later = f.flush(0.2)
    assert [json.loads(m.payload)["i"] for m in later] == [9]
    ids = [m.id for m in q.take()[1]]
    assert ids == sorted(ids) == [1, 2, 3, 4]
