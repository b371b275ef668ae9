"""The MessagePack codec: layout, round trips of every body type, and precise refusals."""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path

import msgpack
import pytest

from ubswarm_mesh.errors import DeadlineExpired, WireError
from ubswarm_mesh.kb.model import DeviceClass, Gains, Mission, SubTask, WorkType
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.codec import BODY_DEFAULTS, decode, encode, envelope, wire_name
from ubswarm_mesh.wire.messages import (
    BODY_TYPES,
    Action,
    Bid,
    Category,
    Claim,
    ClaimState,
    Command,
    DeviceReport,
    Devices,
    DeviceState,
    Envelope,
    Event,
    EventType,
    HalCode,
    HalOp,
    HalReply,
    HalRequest,
    HandOver,
    HeldClaim,
    Kind,
    MissionSpec,
    Mode,
    Outcome,
    Priority,
    Progress,
    RangeReading,
    Record,
    RobotState,
    Round,
    Scan,
    Sighting,
    SightingBasis,
    Status,
    SubtaskProgress,
    Sync,
    SyncKind,
    Utility,
    UtilitySample,
    UtilityValue,
)

MISSION = Mission(
    id="rescue-1",
    task="human rescue",
    subtasks=(
        SubTask(
            id="nav",
            work=frozenset({WorkType.NAVIGATION}),
            duration_s=30.0,
            location=(2.5, -1.0),
        ),
        SubTask(
            id="pull",
            work=frozenset({WorkType.NAVIGATION, WorkType.MANIPULATION}),
            duration_s=60.0,
            rate_act_ma=350.0,
            after=("nav",),
            requires=frozenset({DeviceClass.ARM, DeviceClass.GRIPPER}),
            robots=2,
            allowed=("R1", "R5"),
            announced_at=12.0,
        ),
    ),
    gains=Gains(u1=0.1, u2=2.0, K=5, t_out=1.5),
    budget_s=300.0,
    robots=("R1", "R2", "R5"),
    scenario="rescue",
    params=(("dummy_g", 800), ("goal", (2.5, 0.0)), ("label", "white"), ("slow", True)),
)

BODIES = [
    Status(
        robot="R1",
        state=RobotState.WORKING,
        x=1.0,
        y=-2.0,
        theta=0.25,
        battery_mah=2400.0,
        slip=1.1,
        mode=Mode.CENTRALIZED,
        held=(HeldClaim("rescue-1", "nav", 3), HeldClaim("rescue-1", "pull", 1)),
        devices=(("cam", DeviceState.COVERED), ("us0", DeviceState.OK)),
        services=(("bid", 1.5),),
        dropped=4,
    ),
    Utility(
        "R2",
        (UtilityValue("rescue-1", "nav", 0.5, 0.7), UtilityValue("rescue-1", "pull", 0.0, 0.1)),
    ),
    Devices(
        "R3",
        (
            DeviceReport("us0", 5, "ultrasonic", "URM V3.2", DeviceState.OK),
            DeviceReport("cam", -1, "camera", "ov7670", DeviceState.FAILED),
        ),
        scan=7,
    ),
    Command("R1", Action.ASSIGN, "rescue-1", "pull", 4, (("why", "replan"),)),
    Command("R1", Action.STOP),
    Event("R4", EventType.SENSOR_FAILED, "rescue-1", "nav", "camera covered"),
    Event("R4", EventType.JOINED),
    Bid("R5", "rescue-1", "pull", 0.8, 0.9, available=False),
    Claim("rescue-1", "pull", ("R1", "R5"), 1.7, 6, ClaimState.HELD),
    MissionSpec(MISSION, Mode.CENTRALIZED, started_at=3.0),
    MissionSpec(Mission(id="m", task="t", subtasks=())),
    Progress("rescue-1", (SubtaskProgress("nav", 1.0, True), SubtaskProgress("pull", 0.25)), False),
    Round(
        "rescue-1",
        "pull",
        "R2",
        "sensor_failed",
        (Bid("R1", "rescue-1", "pull", 0.4, 0.5), Bid("R5", "rescue-1", "pull", 0.8, 0.9)),
        "R5",
        6,
        timeouts=("R3",),
        latency_ms=12.5,
    ),
    Scan("M1", 12.5, 1.0, 2.0, 0.5, (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-3),
         (RangeReading("top_us", 1.25, 5.0, angle=0.5, sigma_m=0.02), RangeReading("sonar_left", 6.45, 6.45)), 3),
    Bid("R5", "rescue-1", "pull", 0.0, 0.0, available=False, veto=True, done_epoch=3, done_holders=("R1", "R5")),
    Record("rescue-1", "rescue", Mode.DECENTRALIZED, Outcome.COMPLETE, 3.0, 250.5, ("nav", "pull"),
           (HandOver(4.0, "nav", 1, ("R3",), ClaimState.HELD, "initial", "R1"),
            HandOver(90.0, "nav", 2, ("R5",), ClaimState.HELD, "sensor_failed", "R3")),
           (UtilitySample(4.0, 2.5), UtilitySample(90.0, 2.25)), "R5", 20.0),
    Event("S1", EventType.BOARD_LOST, detail="read failed: [Errno 5] Input/output error"),
    Event("S1", EventType.BOARD_BACK, detail="uno firmware 0.1.0 id a1b2c3d4e5f60718"),
    Sighting("R3", "rescue-1", "detect", 4.212, 3.981, SightingBasis.CAMERA, 0.87),
    Sighting("R5", "rescue-1", "pull", 3.1, 4.0, SightingBasis.MOVED),
    Sync("R2", "rescue-1", "pull", SyncKind.GRIPPED, slot=1),
    Sync("R1", "rescue-1", "grip", SyncKind.PARKED, x=2.5, y=1.25),
    HalRequest("R2", "arm", HalOp.SET, "hal-1a2b", attrs=(("speed", 0.5), ("mode", "soft"))),
    HalRequest("R1", "wheels", HalOp.WRITE, "hal-1a2b", value=(0.1, 0.0), budget_ms=0.0),
    HalReply("R1", "front_us", HalOp.READ, value=1.25),
    HalReply("R1", "wheel_left", HalOp.LOCK, HalCode.BUSY, error="locked by hal-9f", holder="hal-9f", lease_s=3.5),
    Round("rescue-1", "nav", "R2", "crash", (), "", 2),  # last: test_empty_names_only_where_they_mean_none
]


def env(body, **kw) -> Envelope:
    return envelope(body, "R9", 17, 101.5, **kw)


def plain(body) -> dict:
    return msgpack.unpackb(encode(env(body)))


def mutate(body, fn) -> bytes:
    """Encode ``body``, let ``fn`` edit the plain map, pack it again."""
    m = msgpack.unpackb(encode(env(body)))
    fn(m)
    return msgpack.packb(m)


def wire_error(data: bytes, **kw) -> str:
    with pytest.raises(WireError) as info:
        decode(data, **kw)
    return str(info.value)


# --------------------------------------------------------------------------- round trips and layout


def test_every_body_type_has_a_test_case_and_defaults():
    assert {type(b) for b in BODIES} == set(BODY_TYPES.values())
    assert set(BODY_DEFAULTS) == set(BODY_TYPES.values())


@pytest.mark.parametrize("body", BODIES, ids=lambda b: type(b).__name__)
def test_round_trip_is_identity(body):
    e = env(body)
    assert decode(encode(e)) == e
    assert decode(bytearray(encode(e))) == e
    assert decode(memoryview(encode(e))) == e


@pytest.mark.parametrize("body", BODIES, ids=lambda b: type(b).__name__)
def test_plain_msgpack_reads_every_message(body):
    m = msgpack.unpackb(encode(env(body)))

    def walk(x, path="msg"):
        if isinstance(x, dict):
            for k, v in x.items():
                assert type(k) is str, path
                walk(v, f"{path}.{k}")
        elif isinstance(x, list):
            for i, v in enumerate(x):
                walk(v, f"{path}[{i}]")
        else:
            assert x is None or type(x) in (str, int, float, bool), (path, x)

    walk(m)
    assert m["type"] == wire_name(type(body))
    assert m["v"] == 1 and m["origin"] == "R9" and m["seq"] == 17 and m["ts"] == 101.5


def test_header_layout_per_category():
    status = plain(BODIES[0])
    assert status["cat"] == "stream" and status["rate"] == codec.DEFAULT_STREAM_RATE_HZ
    assert "deadline" not in status
    bid = msgpack.unpackb(encode(env(BODIES[7], deadline=103.0)))
    assert bid["cat"] == "realtime" and bid["deadline"] == 103.0 and "rate" not in bid
    claim = plain(BODIES[8])
    assert claim["cat"] == "simple" and "rate" not in claim and "deadline" not in claim
    assert claim["body"] == {
        "mission": "rescue-1",
        "subtask": "pull",
        "holders": ["R1", "R5"],
        "utility": 1.7,
        "epoch": 6,
        "state": "held",
        "by": "",
        "bids": [],
        "counted": False,
        "run": "",
    }


def test_body_wire_forms():
    status = plain(BODIES[0])["body"]
    assert status["devices"] == {"cam": "covered", "us0": "ok"}  # pairs as a map
    assert status["held"][0] == {"mission": "rescue-1", "subtask": "nav", "epoch": 3}
    spec = plain(BODIES[9])["body"]["mission"]
    pull = spec["subtasks"][1]
    assert pull["work"] == ["manipulation", "navigation"]  # frozensets sorted
    assert pull["location"] is None and spec["subtasks"][0]["location"] == [2.5, -1.0]
    assert spec["params"] == {"dummy_g": 800, "goal": [2.5, 0.0], "label": "white", "slow": True}
    assert spec["gains"] == {"u1": 0.1, "u2": 2.0, "K": 5, "t_out": 1.5}


def test_envelope_defaults_by_body_type():
    assert (env(BODIES[0]).kind, env(BODIES[0]).category) == (Kind.DOCUMENT, Category.STREAM)
    cmd = env(BODIES[3])
    assert (cmd.kind, cmd.category, cmd.priority) == (
        Kind.COMMAND,
        Category.SIMPLE,
        Priority.INTERACTIVE_HIGH,
    )
    assert env(Command("R1", Action.PING)).kind is Kind.REQUEST_REPLY
    assert env(BODIES[5]).priority is Priority.INTERACTIVE_HIGH  # urgent event raised
    assert env(Event("S1", EventType.BOARD_LOST)).priority is Priority.INTERACTIVE_HIGH  # a board loss too
    assert env(BODIES[6]).priority is Priority.DATA_HIGH
    bid = env(BODIES[7], deadline=5.0)
    assert (bid.kind, bid.category, bid.deadline) == (Kind.REQUEST_REPLY, Category.REALTIME, 5.0)
    assert env(BODIES[1], rate_hz=4.0).category is Category.STREAM
    assert env(BODIES[8], priority=Priority.REAL_TIME).priority is Priority.REAL_TIME
    with pytest.raises(WireError, match="deadline"):
        env(BODIES[7], category=Category.REALTIME)
    with pytest.raises(WireError, match="not a wire message"):
        envelope(HeldClaim("m", "s", 1), "R1", 0, 0.0)  # type: ignore[arg-type]


def test_omitted_defaulted_fields_decode_to_defaults():
    data = mutate(
        Command("R1", Action.STOP),
        lambda m: [m["body"].pop(k) for k in ("mission", "subtask", "epoch", "args")],
    )
    assert decode(data).body == Command("R1", Action.STOP)


def test_ints_accepted_for_floats():
    def edit(m):
        m["ts"] = 100
        m["body"]["x"] = 3

    e = decode(mutate(BODIES[0], edit))
    assert e.ts == 100.0 and type(e.ts) is float and e.body.x == 3.0 and type(e.body.x) is float


def test_a_new_record_type_needs_no_codec_code(monkeypatch):
    @dataclass(frozen=True, slots=True)
    class Probe:
        robot: str
        level: Priority
        marks: tuple[tuple[str, int], ...] = ()
        at: tuple[float, float] | None = None
        kinds: frozenset[DeviceClass] = frozenset()

    monkeypatch.setitem(BODY_TYPES, "probe", Probe)
    e = Envelope(
        Probe(
            "R1",
            Priority.DATA_LOW,
            (("a", 1), ("b", 2)),
            (1.0, 2.0),
            frozenset({DeviceClass.SONAR}),
        ),
        "R1",
        0,
        0.0,
    )
    assert decode(encode(e)) == e
    assert "body.robot" in wire_error(mutate_env(e, lambda m: m["body"].update(robot="a/b")))


def mutate_env(e: Envelope, fn) -> bytes:
    m = msgpack.unpackb(encode(e))
    fn(m)
    return msgpack.packb(m)


# --------------------------------------------------------------------------- refusals


@pytest.mark.parametrize(
    "data, fragment",
    [
        (b"", "empty"),
        (b"\xc1", "not a MessagePack"),
        (msgpack.packb([1, 2]), "expected a map"),
        (msgpack.packb({"v": 1}) + b"\x00", "not a MessagePack"),  # trailing bytes
        (b"\x91" * 5000 + b"\x00", "not a MessagePack"),  # nesting too deep
        (msgpack.packb({1: 2}), "not a MessagePack"),  # non-string key
        (b"\xd6\xff\x00\x00\x00\x01", "expected a map"),  # ext type (timestamp)
    ],
)
def test_not_a_message(data, fragment):
    assert fragment in wire_error(data)


def test_non_bytes_and_oversize_refused():
    assert "expected bytes" in wire_error("text")  # type: ignore[arg-type]
    big = msgpack.packb({"v": 1, "pad": "x" * codec.MAX_MESSAGE_BYTES})
    assert "exceeds the limit" in wire_error(big)
    huge = Devices(
        "R1",
        tuple(DeviceReport(f"d{i}", i, "sonar", "x" * 300, DeviceState.OK) for i in range(4000)),
    )
    with pytest.raises(WireError, match="exceeds the limit"):
        encode(env(huge))


def test_sequence_length_capped():
    n = codec.MAX_SEQUENCE + 1
    msg = wire_error(mutate(BODIES[8], lambda m: m["body"].update(holders=["R1"] * n)))
    assert "body.holders" in msg and "exceeds the limit" in msg


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda m: m.update(v=2), "unknown schema version 2"),
        (lambda m: m.update(v="1"), "v: expected int"),
        (lambda m: m.update(type="telemetry"), "unknown message type 'telemetry'"),
        (lambda m: m.pop("seq"), "missing field(s) seq"),
        (lambda m: m.update(extra=1), "unknown envelope field 'extra'"),
        (lambda m: m.update(kind="gossip"), "kind: 'gossip' is not a Kind"),
        (lambda m: m.update(prio=9), "prio: 9 is not a Priority"),
        (lambda m: m.update(prio=True), "prio: expected Priority"),
        (lambda m: m.update(origin="R1/x"), "origin: invalid origin"),
        (lambda m: m.update(seq=-1), "seq: -1 is out of range 0..2^63-1"),
        (lambda m: m.update(ts=math.nan), "ts: expected a finite float"),
        (lambda m: m.update(ts=math.inf), "ts: expected a finite float"),
        (lambda m: m.update(rate=0.0), "rate: 0.0 is out of range"),
        (lambda m: m.pop("rate"), "needs a rate"),
        (lambda m: m.update(cat="realtime"), "realtime message needs a deadline"),
        (lambda m: m.update(deadline=5.0), "deadline is only for realtime"),
        (lambda m: m.update(body=[1]), "body: expected a Status map"),
        (lambda m: m["body"].pop("robot"), "missing field(s) robot"),
        (lambda m: m["body"].update(colour="red"), "unknown field 'colour' in Status"),
        (
            lambda m: m["body"].update(state="sleeping"),
            "body.state: 'sleeping' is not a RobotState",
        ),
        (lambda m: m["body"].update(dropped=True), "body.dropped: expected int, got bool"),
        (lambda m: m["body"].update(dropped=1.0), "body.dropped: expected int, got float"),
        (lambda m: m["body"].update(x="1.0"), "body.x: expected float, got str"),
        (lambda m: m["body"].update(x=False), "body.x: expected float, got bool"),
        (lambda m: m["body"].update(slip=math.inf), "body.slip: expected a finite float"),
        (lambda m: m["body"].update(robot=""), "body.robot: invalid robot"),
        (lambda m: m["body"].update(robot="R*"), "body.robot: invalid robot"),
        (lambda m: m["body"]["held"][1].update(epoch="7"), "body.held[1].epoch: expected int"),
        (
            lambda m: m["body"]["held"][0].update(subtask="a b"),
            "body.held[0].subtask: invalid subtask",
        ),
        (
            lambda m: m["body"]["held"][0].pop("mission"),
            "body.held[0]: HeldClaim is missing field(s) mission",
        ),
        (lambda m: m["body"].update(held={"a": 1}), "body.held: expected an array"),
        (
            lambda m: m["body"]["devices"].update(cam="broken"),
            "body.devices['cam']: 'broken' is not a DeviceState",
        ),
        (lambda m: m["body"].update(devices=[["cam", "ok"]]), "body.devices: expected a map"),
        (lambda m: m["body"].update(robot=b"R1"), "body.robot: expected str, got bytes"),
        (
            lambda m: m["body"].update(services={"bid": None}),
            "body.services['bid']: expected float",
        ),
    ],
)
def test_status_refusals_name_field_and_problem(edit, fragment):
    msg = wire_error(mutate(BODIES[0], edit))
    assert fragment in msg, msg


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (
            lambda b: b["mission"]["subtasks"][1].update(work=["flying"]),
            "body.mission.subtasks[1].work[0]: 'flying' is not a WorkType",
        ),
        (lambda b: b["mission"]["subtasks"][1].update(work=["sensing", "sensing"]), "duplicate"),
        (
            lambda b: b["mission"]["subtasks"][0].update(location=[1.0]),
            "body.mission.subtasks[0].location: expected an array of 2 items",
        ),
        (
            lambda b: b["mission"]["subtasks"][0].update(location=[1.0, math.nan]),
            "location[1]: expected a finite float",
        ),
        (
            lambda b: b["mission"]["subtasks"][1].update(after=["ok", "no/pe"]),
            "body.mission.subtasks[1].after[1]: invalid after",
        ),
        (lambda b: b["mission"]["subtasks"][1].update(allowed=["R1", ""]), "allowed[1]"),
        (lambda b: b["mission"].update(id="rescue 1"), "body.mission.id: invalid id"),
        (lambda b: b["mission"]["gains"].update(K=2.5), "body.mission.gains.K: expected int"),
        (
            lambda b: b["mission"]["params"].update(bad={"x": 1}),
            "body.mission.params['bad']: expected str, int, float, bool",
        ),
        (lambda b: b["mission"]["params"].update(bad=None), "params['bad']"),
        (lambda b: b["mission"]["params"].update(deep=[[[[[1]]]]]), "nested deeper"),
        (lambda b: b.update(mode="anarchic"), "body.mode: 'anarchic' is not a Mode"),
        (lambda b: b["mission"].pop("task"), "body.mission: Mission is missing field(s) task"),
    ],
)
def test_nested_mission_refusals(edit, fragment):
    msg = wire_error(mutate(BODIES[9], lambda m: edit(m["body"])))
    assert fragment in msg, msg


def test_empty_names_only_where_they_mean_none():
    assert decode(encode(env(Event("R4", EventType.JOINED)))).body.mission == ""
    assert decode(encode(env(BODIES[-1]))).body.winner == ""
    msg = wire_error(mutate(BODIES[8], lambda m: m["body"].update(mission="")))
    assert "body.mission: invalid mission" in msg
    msg = wire_error(mutate(BODIES[12], lambda m: m["body"].update(caller="")))
    assert "body.caller" in msg
    msg = wire_error(mutate(BODIES[12], lambda m: m["body"]["bids"][1].update(robot="R 5")))
    assert "body.bids[1].robot" in msg


def test_deadline_expiry():
    data = encode(env(BODIES[7], deadline=50.0))
    assert decode(data).deadline == 50.0  # no clock given: not checked
    assert decode(data, now=50.0).deadline == 50.0
    with pytest.raises(DeadlineExpired, match="expired"):
        decode(data, now=50.001)
    assert decode(encode(env(BODIES[8])), now=1e9).body == BODIES[8]  # non-realtime never expires


@pytest.mark.parametrize(
    "e, fragment",
    [
        (lambda: env(dataclasses.replace(BODIES[8], holders=("R1", "a/b"))), "body.holders[1]"),
        (
            lambda: env(dataclasses.replace(BODIES[7], utility=math.nan)),
            "body.utility: expected a finite float",
        ),
        (
            lambda: env(dataclasses.replace(BODIES[7], utility="0.5")),
            "body.utility: expected float",
        ),
        (
            lambda: env(dataclasses.replace(BODIES[0], state="idle")),
            "body.state: expected RobotState",
        ),
        (
            lambda: env(
                dataclasses.replace(
                    BODIES[0], devices=(("a", DeviceState.OK), ("a", DeviceState.OK))
                )
            ),
            "duplicate name 'a'",
        ),
        (lambda: dataclasses.replace(env(BODIES[8]), origin="*"), "origin: invalid origin"),
        (lambda: dataclasses.replace(env(BODIES[8]), seq=-3), "seq: -3 is out of range 0..2^63-1"),
        (
            lambda: dataclasses.replace(env(BODIES[8]), deadline=3.0),
            "deadline is only for realtime",
        ),
        (lambda: dataclasses.replace(env(BODIES[0]), rate_hz=None), "needs a rate"),
        (lambda: dataclasses.replace(env(BODIES[8]), version=7), "schema version"),
        (lambda: Envelope(HeldClaim("m", "s", 0), "R1", 0, 0.0), "not a wire message"),  # type: ignore[arg-type]
    ],
)
def test_encode_refuses_what_decode_would(e, fragment):
    with pytest.raises(WireError) as info:
        encode(e())
    assert fragment in str(info.value), str(info.value)


def test_encode_takes_only_envelopes():
    with pytest.raises(WireError, match="takes an Envelope"):
        encode(BODIES[0])  # type: ignore[arg-type]


def test_wire_package_exports_what_it_lists():
    import ubswarm_mesh.wire as wire

    assert len(set(wire.__all__)) == len(wire.__all__)
    for name in wire.__all__:
        assert hasattr(wire, name), name
    assert {"encode", "decode", "envelope", "Decoder", "DropCounter", "qos_for", "Envelope"} <= set(
        wire.__all__
    )


SHIPPED_MISSIONS = sorted(
    (Path(__file__).resolve().parents[1] / "sim" / "scenarios").glob("*.toml")
)


@pytest.mark.parametrize("path", SHIPPED_MISSIONS, ids=lambda p: p.name)
def test_shipped_missions_travel_unchanged(path):
    from ubswarm_mesh.kb.loader import load_mission

    e = env(MissionSpec(load_mission(path)))
    assert decode(encode(e)) == e


def test_a_round_won_by_a_team_names_every_winner() -> None:
    r = Round("rescue-1", "pull", "R2", "help", (), "R5,R2", 3)
    assert decode(encode(env(r))).body.winner == "R5,R2"
    with pytest.raises(WireError, match="winner"):
        encode(env(Round("rescue-1", "pull", "R2", "help", (), "R5,R/2", 3)))
    with pytest.raises(WireError, match="winner"):
        encode(env(Round("rescue-1", "pull", "R2", "help", (), "R5,", 3)))


@pytest.mark.parametrize("edit, fragment", [
    (lambda m: m["body"]["mission"]["gains"].update(t_out=1e7), "t_out: 10000000.0 is out of range"),
    (lambda m: m["body"]["mission"]["gains"].update(u1=-1.0), "u1: -1.0 is out of range"),
    (lambda m: m["body"]["mission"].update(id="m" * 65), "use 1 to 64 letters"),
    (lambda m: m["body"].update(speed=0.0), "speed: 0.0 is out of range"),
    (lambda m: m["body"]["mission"]["subtasks"][0].update(location=[0.0, 1e7]), "location: 10000000.0 is out of range"),
    (lambda m: m.update(seq=2**63), "fit in 63 bits"),
    (lambda m: m.update(ts=1e300), "out of range"),
])
def test_numbers_and_names_outside_their_ranges_are_refused_at_decode(edit, fragment) -> None:
    from ubswarm_mesh.kb import load_mission

    from .meshproc import RESCUE

    m = msgpack.unpackb(encode(envelope(MissionSpec(load_mission(RESCUE)), "tool", 1, 0.0)))
    edit(m)
    with pytest.raises(WireError, match=re.escape(fragment)):
        decode(msgpack.packb(m))


def test_a_claim_epoch_of_2_to_the_64_minus_1_is_refused_at_decode() -> None:
    m = msgpack.unpackb(encode(envelope(Claim("m", "s", ("R1",), 1.0, 1), "R1", 1, 0.0)))
    m["body"]["epoch"] = 2**64 - 1
    with pytest.raises(WireError, match="epoch"):
        decode(msgpack.packb(m))
