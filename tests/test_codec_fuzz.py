"""Property tests of the codec: garbage is refused with WireError only; valid messages round-trip."""

from __future__ import annotations

import dataclasses

import msgpack
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ubswarm_mesh.errors import WireError
from ubswarm_mesh.kb.model import DeviceClass, Gains, Mission, SubTask, WorkType
from ubswarm_mesh.limits import FIELD_RANGES, MAX_FLOAT
from ubswarm_mesh.wire.codec import decode, encode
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

FUZZ = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --------------------------------------------------------------------------- valid records

names = st.from_regex(r"[A-Za-z0-9_-]{1,12}", fullmatch=True)
maybe_name = st.one_of(st.just(""), names)
text = st.text(max_size=20)
floats = st.floats(min_value=-MAX_FLOAT, max_value=MAX_FLOAT, allow_nan=False, allow_infinity=False, width=64)
small = st.integers(min_value=0, max_value=2**40)
anyint = st.integers(min_value=-(2**63) + 1, max_value=2**63 - 1)


def r(field):
    """Values within the wire range of ``field`` ("Record.field", limits.FIELD_RANGES)."""
    lo, hi = FIELD_RANGES[field]
    if isinstance(lo, int) and isinstance(hi, int):
        return st.integers(min_value=lo, max_value=hi)
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


def seq(strategy, max_size=4):
    return st.lists(strategy, max_size=max_size).map(tuple)


def pairs(values, max_size=4):
    return st.dictionaries(text, values, max_size=max_size).map(lambda d: tuple(d.items()))


held = st.builds(HeldClaim, names, names, r("HeldClaim.epoch"))
status = st.builds(
    Status,
    robot=names,
    state=st.sampled_from(RobotState),
    x=floats,
    y=floats,
    theta=floats,
    battery_mah=r("Status.battery_mah"),
    slip=r("Status.slip"),
    mode=st.sampled_from(Mode),
    held=seq(held),
    devices=pairs(st.sampled_from(DeviceState)),
    services=pairs(floats),
    dropped=small,
    speed=r("Status.speed"),
)
utility = st.builds(Utility, names, seq(st.builds(UtilityValue, names, names, r("UtilityValue.utility"), r("UtilityValue.fitness"))))
devices = st.builds(
    Devices,
    names,
    seq(st.builds(DeviceReport, text, r("DeviceReport.pin"), text, text, st.sampled_from(DeviceState), r("DeviceReport.current_ma"))),
    scan=small,
)
command = st.builds(
    Command, names, st.sampled_from(Action), maybe_name, maybe_name, r("Command.epoch"), pairs(text)
)
event = st.builds(Event, names, st.sampled_from(EventType), maybe_name, maybe_name, text)
bid = st.builds(Bid, names, names, names, r("Bid.utility"), r("Bid.fitness"), st.booleans(), st.booleans(),
                r("Bid.done_epoch"), seq(names))
claim = st.builds(Claim, names, names, seq(names), r("Claim.utility"), r("Claim.epoch"), st.sampled_from(ClaimState))
plain_value = st.recursive(
    st.one_of(text, anyint, floats, st.booleans()),
    lambda inner: st.lists(inner, max_size=3).map(tuple),
    max_leaves=6,
)
subtask = st.builds(
    SubTask,
    id=names,
    work=st.frozensets(st.sampled_from(WorkType)),
    duration_s=r("SubTask.duration_s"),
    rate_act_ma=st.none() | r("SubTask.rate_act_ma"),
    rate_servo_ma=st.none() | r("SubTask.rate_servo_ma"),
    rate_sens_ma=st.none() | r("SubTask.rate_sens_ma"),
    location=st.none() | st.tuples(r("SubTask.location"), r("SubTask.location")),
    after=seq(names),
    requires=st.frozensets(st.sampled_from(DeviceClass)),
    robots=r("SubTask.robots"),
    allowed=seq(names),
    announced_at=st.none() | r("SubTask.announced_at"),
)
mission = st.builds(
    Mission,
    id=names,
    task=text,
    subtasks=seq(subtask, 3),
    gains=st.builds(Gains, r("Gains.u1"), r("Gains.u2"), r("Gains.K"), r("Gains.t_out")),
    budget_s=r("Mission.budget_s"),
    robots=seq(names),
    scenario=st.none() | text,
    params=st.dictionaries(names, plain_value, max_size=3).map(lambda d: tuple(sorted(d.items()))),
    source=text,
    fleet=st.none() | text,
)
mission_spec = st.builds(MissionSpec, mission, st.sampled_from(Mode), floats, r("MissionSpec.speed"), st.booleans())
progress = st.builds(
    Progress, names, seq(st.builds(SubtaskProgress, names, r("SubtaskProgress.fraction"), st.booleans())), st.booleans()
)
round_ = st.builds(
    Round, names, names, names, text, seq(bid), maybe_name, r("Round.epoch"), seq(names), r("Round.latency_ms")
)

scan = st.builds(
    Scan, names, floats, floats, floats, floats, seq(floats, 9),
    seq(st.builds(RangeReading, text, r("RangeReading.range_m"), r("RangeReading.max_range_m"), floats, floats, floats,
                  r("RangeReading.sigma_m"))), small,
)

record = st.builds(
    Record, names, text, st.sampled_from(Mode), st.sampled_from(Outcome), floats, floats, seq(names),
    seq(st.builds(HandOver, floats, names, r("HandOver.epoch"), seq(names), st.sampled_from(ClaimState), text, maybe_name)),
    seq(st.builds(UtilitySample, floats, floats)), maybe_name, r("Record.speed"),
)

sighting = st.builds(Sighting, names, names, names, floats, floats, st.sampled_from(SightingBasis), floats)
sync = st.builds(Sync, names, names, names, st.sampled_from(SyncKind), anyint, floats, floats)
hal_attrs = st.dictionaries(text, plain_value, max_size=3).map(lambda d: tuple(d.items()))
hal_request = st.builds(HalRequest, names, names, st.sampled_from(HalOp), names, plain_value, hal_attrs, floats, floats)
hal_reply = st.builds(HalReply, names, names, st.sampled_from(HalOp), st.sampled_from(HalCode), plain_value,
                      hal_attrs, text, maybe_name, floats)

BODY_STRATEGIES = {
    Status: status,
    Utility: utility,
    Devices: devices,
    Command: command,
    Event: event,
    Bid: bid,
    Claim: claim,
    MissionSpec: mission_spec,
    Progress: progress,
    Round: round_,
    Scan: scan,
    Record: record,
    Sighting: sighting,
    Sync: sync,
    HalRequest: hal_request,
    HalReply: hal_reply,
}


@st.composite
def envelopes(draw, body=None):
    b = draw(body if body is not None else st.one_of(*BODY_STRATEGIES.values()))
    cat = draw(st.sampled_from(Category))
    return Envelope(
        body=b,
        origin=draw(names),
        seq=draw(small),
        ts=draw(floats),
        kind=draw(st.sampled_from(Kind)),
        category=cat,
        priority=draw(st.sampled_from(Priority)),
        deadline=draw(floats) if cat is Category.REALTIME else None,
        rate_hz=draw(st.floats(min_value=1e-3, max_value=1e3)) if cat is Category.STREAM else None,
    )


def test_strategies_cover_every_body_type():
    assert set(BODY_STRATEGIES) == set(BODY_TYPES.values())


@FUZZ
@given(envelopes())
def test_round_trip_of_random_valid_messages(e):
    data = encode(e)
    assert decode(data) == e
    assert isinstance(msgpack.unpackb(data), dict)


# --------------------------------------------------------------------------- garbage


@FUZZ
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_wire_error(data):
    try:
        decode(data, now=0.0)
    except WireError:
        pass


plain_garbage = st.recursive(
    st.one_of(st.none(), st.booleans(), anyint, st.floats(), text, st.binary(max_size=8)),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(text, inner, max_size=4),
    max_leaves=12,
)


@FUZZ
@given(plain_garbage)
def test_random_msgpack_values_raise_only_wire_error(value):
    try:
        decode(msgpack.packb(value), now=0.0)
    except WireError:
        pass


@FUZZ
@given(envelopes(), st.data())
def test_corrupted_encodings_raise_only_wire_error(e, data):
    raw = bytearray(encode(e))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(raw)))
    try:
        decode(bytes(raw[:cut]), now=0.0)
    except WireError:
        pass


# A value no field of any record accepts: records refuse the unknown field,
# pair maps and ``object`` values refuse a map as a value.
GARBAGE = {"\x00": {}}


def _nodes(x, path=()):
    """Every (path, value) of a plain message, containers included."""
    yield path, x
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _nodes(v, (*path, k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _nodes(v, (*path, i))


def _set(m, path, value):
    for p in path[:-1]:
        m = m[p]
    m[path[-1]] = value


def _wrong_for(value, path):
    """Replacements certain to be invalid where ``value`` stood."""
    if "params" in path or "attrs" in path or path[1:2] == ("value",):  # ``object`` values take scalars and arrays
        return [GARBAGE]
    if value is None:
        return [GARBAGE]
    return {
        bool: [1, "true", GARBAGE],
        int: [True, "1", 1.5, GARBAGE],
        float: [True, "1.0", GARBAGE],
        str: [5, True, b"x", GARBAGE],
        list: ["x", 5, GARBAGE],
        dict: ["x", [1], 7],
    }[type(value)]


@FUZZ
@given(envelopes(), st.data())
def test_retyped_fields_are_refused(e, data):
    m = msgpack.unpackb(encode(e))
    path, value = data.draw(st.sampled_from([n for n in _nodes(m) if n[0]]))
    _set(m, path, data.draw(st.sampled_from(_wrong_for(value, path))))
    try:
        decode(msgpack.packb(m))
    except WireError:
        return
    raise AssertionError(f"accepted {path} = garbage")


@FUZZ
@given(envelopes(), st.data(), text)
def test_extra_fields_are_refused(e, data, key):
    m = msgpack.unpackb(encode(e))
    maps = [(p, v) for p, v in _nodes(m) if isinstance(v, dict) and "params" not in p]
    path, node = data.draw(st.sampled_from(maps))
    node["zz-extra-" + key] = GARBAGE
    try:
        decode(msgpack.packb(m))
    except WireError:
        return
    raise AssertionError(f"accepted an extra field in {path}")


def _required(cls):
    return [
        f.name
        for f in dataclasses.fields(cls)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]


@FUZZ
@given(envelopes(), st.data())
def test_removed_required_fields_are_refused(e, data):
    m = msgpack.unpackb(encode(e))
    header = ["v", "type", "kind", "cat", "prio", "origin", "seq", "ts", "body"]
    header += ["deadline"] if e.category is Category.REALTIME else []
    header += ["rate"] if e.category is Category.STREAM else []
    choices = [("h", k) for k in header] + [("b", k) for k in _required(type(e.body))]
    where, key = data.draw(st.sampled_from(choices))
    del (m if where == "h" else m["body"])[key]
    try:
        decode(msgpack.packb(m))
    except WireError:
        return
    raise AssertionError(f"accepted a message without {key}")


ENUM_PATHS = {
    Status: [("state",), ("mode",)],
    Command: [("action",)],
    Event: [("event",)],
    Claim: [("state",)],
    MissionSpec: [("mode",)],
}


@FUZZ
@given(envelopes(st.one_of(*(BODY_STRATEGIES[c] for c in ENUM_PATHS))), st.data(), text)
def test_bad_enum_values_are_refused(e, data, bad):
    m = msgpack.unpackb(encode(e))
    target = data.draw(
        st.sampled_from([("kind",), ("cat",), *[("body", *p) for p in ENUM_PATHS[type(e.body)]]])
    )
    _set(m, target, "zz-not-a-member-" + bad)
    try:
        decode(msgpack.packb(m))
    except WireError:
        return
    raise AssertionError(f"accepted a bad enum at {target}")


@FUZZ
@given(envelopes(), plain_garbage.filter(lambda v: not isinstance(v, dict) and v is not None))
def test_nested_garbage_in_place_of_a_record_is_refused(e, garbage):
    m = msgpack.unpackb(encode(e))
    m["body"] = garbage
    try:
        decode(msgpack.packb(m))
    except WireError:
        return
    raise AssertionError("accepted garbage as a body")
