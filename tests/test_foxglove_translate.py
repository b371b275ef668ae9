"""The translation of mesh messages into Foxglove's schemas, as pure functions: real codec bytes in,
Foxglove messages out, decoded with the protobuf schema the SDK ships."""

from __future__ import annotations

import json
import math
from typing import Any

import jsonschema
import pytest

from ubswarm_mesh.foxglove.translate import (
    JSON_SCHEMAS,
    STATE_COLOURS,
    TOPICS,
    Translator,
    schema_of,
)
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import (
    Claim,
    Envelope,
    Event,
    EventType,
    HeldClaim,
    RangeReading,
    RobotState,
    Scan,
    Status,
    Utility,
    UtilityValue,
)

T = 1_700_000_000_123_456_789


def wire(body: Any, origin: str = "R1") -> bytes:
    return codec.encode(Envelope(body=body, origin=origin, seq=1, ts=12.5))


def decode(topic: str, data: bytes) -> dict[str, Any]:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from google.protobuf.json_format import MessageToDict

    name, enc, schema = schema_of(topic)
    if enc == "jsonschema":
        obj = json.loads(data)
        jsonschema.Draft202012Validator(json.loads(schema)).validate(obj)
        return obj
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema).file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    return MessageToDict(cls.FromString(data), preserving_proto_field_name=True)


def by_topic(outs: list[Any]) -> dict[str, list[dict[str, Any]]]:
    got: dict[str, list[dict[str, Any]]] = {}
    for o in outs:
        assert o.topic in TOPICS and o.t_ns == T
        got.setdefault(o.topic, []).append(decode(o.topic, o.data))
    return got


def status(rid: str = "R1", state: RobotState = RobotState.NAVIGATING, x: float = 1.5, y: float = 2.0,
           theta: float = math.pi / 2, battery: float = 2100.0) -> Status:
    return Status(rid, state, x, y, theta, battery, 1.0, held=(HeldClaim("rescue", "search", 3),))


def test_a_status_is_a_box_at_its_estimated_pose_coloured_by_state_its_frame_and_its_battery() -> None:
    tr = Translator()
    got = by_topic(tr.sample("ubswarm/s/robot/R1/status", wire(status()), T))
    (ent,) = got["/robots"][0]["entities"]
    assert ent["id"] == "R1" and ent["frame_id"] == "world"
    cube = ent["cubes"][0]
    assert cube["pose"]["position"]["x"] == 1.5 and cube["pose"]["position"]["y"] == 2.0
    assert cube["pose"]["orientation"]["z"] == pytest.approx(math.sin(math.pi / 4))
    r, g, b = STATE_COLOURS["navigating"]
    assert (cube["color"]["r"], cube["color"]["g"], cube["color"]["b"]) == pytest.approx((r, g, b))
    assert ent["texts"][0]["text"] == "R1 navigating [search]"
    assert {kv["key"]: kv["value"] for kv in ent["metadata"]}["state"] == "navigating"
    (tf,) = got["/tf"]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "R1")
    assert tf["translation"] == {"x": 1.5, "y": 2.0} and tf["timestamp"] == "2023-11-14T22:13:20.123456789Z"
    assert got["/battery"] == [{"R1": 2100.0}]
    # a second robot: the battery map holds both, for one Plot path per robot
    got = by_topic(tr.sample("ubswarm/s/robot/R2/status", wire(status("R2", battery=900.0), "R2"), T))
    assert got["/battery"] == [{"R1": 2100.0, "R2": 900.0}]


def test_a_vanished_token_greys_the_robot_and_logs_it_and_a_late_viewer_gets_every_robot_again() -> None:
    tr = Translator()
    tr.sample("k", wire(status("R1")), T)
    tr.sample("k", wire(status("R2", RobotState.WORKING), "R2"), T)
    got = by_topic(tr.token("ubswarm/s/alive/R1", False, T))
    (ent,) = got["/robots"][0]["entities"]
    assert ent["id"] == "R1" and ent["texts"][0]["text"].startswith("R1 gone")
    assert got["/log"][0]["message"] == "R1 left the mesh" and got["/log"][0]["level"] == "WARNING"
    again = by_topic(tr.refresh(T))["/robots"][0]["entities"]
    assert {e["id"]: e["texts"][0]["text"].split()[1] for e in again} == {"R1": "gone", "R2": "working"}


def test_events_claims_and_utilities_become_log_lines_and_json_topics_with_their_schemas() -> None:
    tr = Translator()
    got = by_topic(tr.sample("k", wire(Event("R3", EventType.SENSOR_FAILED, "rescue", "detect", "camera covered"), "R3"), T))
    assert got["/log"][0]["message"] == "R3: sensor_failed rescue/detect (camera covered)"
    assert got["/log"][0]["level"] == "WARNING" and got["/log"][0]["name"] == "R3"
    assert got["/events"][0]["body"]["event"] == "sensor_failed"  # the raw channel's JSON, with its schema
    got = by_topic(tr.sample("k", wire(Claim("rescue", "pull", ("R1", "R4"), 7.5, 2), "R1"), T))
    assert got["/log"][0]["message"].startswith("claim rescue/pull: held epoch 2 by R1,R4")
    assert got["/claims"][0]["body"]["holders"] == ["R1", "R4"]
    # the same holding written again (by another holder): on /claims, not in the log again
    again = by_topic(tr.sample("k", wire(Claim("rescue", "pull", ("R1", "R4"), 7.5, 2), "R4"), T))
    assert "/log" not in again and again["/claims"][0]["origin"] == "R4"
    moved = by_topic(tr.sample("k", wire(Claim("rescue", "pull", ("R2", "R4"), 7.0, 3), "R2"), T))
    assert moved["/log"][0]["message"].startswith("claim rescue/pull: held epoch 3 by R2,R4")
    got = by_topic(tr.sample("k", wire(Utility("R2", (UtilityValue("rescue", "search", 3.5, 1.0),)), "R2"), T))
    assert got["/utilities"] == [{"R2": {"search": 3.5}}]
    assert set(JSON_SCHEMAS) == {t.schema for t in TOPICS.values() if t.schema.startswith("ubswarm.foxglove.")}


def test_a_scan_is_lines_from_each_sensor_to_its_echo() -> None:
    tr = Translator()
    sc = Scan("R2", 3.0, 1.0, 1.0, 0.0, readings=(RangeReading("urm", 0.5, 2.0, x=0.1, angle=math.pi / 2),
                                                  RangeReading("ir", 5.0, 0.8)))
    (ent,) = by_topic(tr.sample("k", wire(sc, "R2"), T))["/ranges"][0]["entities"]
    pts = [(p.get("x", 0.0), p.get("y", 0.0)) for p in ent["lines"][0]["points"]]
    assert pts[0] == pytest.approx((1.1, 1.0)) and pts[1] == pytest.approx((1.1, 1.5))
    assert pts[2] == pytest.approx((1.0, 1.0)) and pts[3] == pytest.approx((1.8, 1.0))  # no echo: max range


def test_truth_is_only_on_the_simulator_s_topics_and_the_arena_has_walls_obstacles_and_goal() -> None:
    from ubswarm_sim.world.world import load_layout

    tr = Translator()
    got = by_topic(tr.truth(T, {"R1": (1.0, 2.0, 0.0)}, [(3.0, 3.0, 0.5)]))
    assert set(got) == {"/sim/truth/tf", "/sim/truth/scene"}
    assert got["/sim/truth/tf"][0]["child_frame_id"] == "R1/true"
    assert {e["id"] for e in got["/sim/truth/scene"][0]["entities"]} == {"R1/true", "dummy"}
    assert TOPICS["/sim/truth/tf"].source == TOPICS["/sim/truth/scene"].source == "simulator"
    assert all(t.source != "simulator" for k, t in TOPICS.items() if not k.startswith("/sim/"))
    layout = load_layout("arena")
    ents = by_topic(tr.arena(layout, T))["/arena"][0]["entities"]
    kinds = {e["id"].split("/")[0] for e in ents}
    assert "wall" in kinds and ("goal" in kinds) == (layout.goal is not None)
    assert sum(e["id"].startswith("wall/") for e in ents) == len(layout.walls)
    assert sum(e["id"].startswith("obstacle/") for e in ents) == len(layout.obstacles)


def test_undecodable_samples_are_skipped_and_counted() -> None:
    tr = Translator()
    assert tr.sample("k", b"\xc1not msgpack", T) == []
    assert tr.sample("k", b"\x81\xa1a\x01", T) == []  # msgpack, but no ubswarm envelope
    assert tr.stats.skipped == 2 and tr.stats.out == 0


def test_the_layout_has_the_four_panels_and_names_only_topics_and_paths_the_translator_makes() -> None:
    from pathlib import Path

    from ubswarm_mesh.kb import load_mission

    root = Path(__file__).resolve().parent.parent
    layout = json.loads((root / "docs" / "foxglove-layout.json").read_text())
    conf = layout["configById"]

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(conf)
    assert {k.split("!")[0] for k in conf} == {"3D", "Log", "Plot", "RawMessages"}
    three_d = conf["3D!ubswarm"]
    assert set(three_d["topics"]) <= set(TOPICS) and three_d["followTf"] == "world"
    assert conf["Log!ubswarm"]["topicToRender"] == "/log"
    assert conf["RawMessages!ubswarm"]["topicPath"] in TOPICS
    # every Plot path resolves in what the translator publishes for the shipped rescue mission's robots
    subtasks = [s.id for s in load_mission(root / "sim" / "scenarios" / "rescue.toml").subtasks]
    tr = Translator()
    last: dict[str, Any] = {}
    for rid in ("R1", "R2", "R3", "R4", "R5"):
        util = Utility(rid, tuple(UtilityValue("rescue", s, 1.0, 1.0) for s in subtasks))
        for o in tr.sample("k", wire(status(rid), rid), T) + tr.sample("k", wire(util, rid), T):
            if TOPICS[o.topic].encoding == "json":
                last[o.topic] = json.loads(o.data)
    plots = [p["value"] for k, c in conf.items() if k.startswith("Plot!") for p in c["paths"]]
    assert any(p.startswith("/battery.") for p in plots) and any(p.startswith("/utilities.") for p in plots)
    for path in plots:
        topic, *fields = path.split(".")
        value: Any = last[topic]
        for f in fields:
            value = value[f]
        assert isinstance(value, float), path
