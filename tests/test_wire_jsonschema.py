"""The JSON Schemas read off the codec: every message the codec writes fits its type's schema, goes to a
recording's JSON losslessly (packing its decoded map again gives its bytes), and the schemas refuse what the codec refuses."""

from __future__ import annotations

import json

import jsonschema
import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.test_codec_fuzz import BODY_STRATEGIES, envelopes
from ubswarm_mesh.wire import encode
from ubswarm_mesh.wire.jsonschema import envelope_schema, schema_bytes
from ubswarm_mesh.wire.messages import BODY_TYPES

VALIDATORS = {t: jsonschema.Draft202012Validator(json.loads(schema_bytes(t))) for t in BODY_TYPES}


def test_every_message_type_has_a_valid_draft_2020_12_schema() -> None:
    for t in BODY_TYPES:
        jsonschema.Draft202012Validator.check_schema(envelope_schema(t))
        assert envelope_schema(t)["properties"]["type"] == {"const": t}


@pytest.mark.parametrize("type_name", sorted(BODY_TYPES))
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_encoded_message_fits_its_schema_and_transcodes_to_json_losslessly(type_name: str, data) -> None:  # type: ignore[no-untyped-def]
    wire = encode(data.draw(envelopes(BODY_STRATEGIES[BODY_TYPES[type_name]])))
    m = msgpack.unpackb(wire)
    assert msgpack.packb(m, use_bin_type=True) == wire  # what the recorder checks before writing JSON
    j = json.loads(json.dumps(m, allow_nan=False))
    VALIDATORS[type_name].validate(j)
    assert msgpack.packb(j, use_bin_type=True) == wire  # what replay puts back


def test_the_schemas_refuse_what_the_codec_refuses() -> None:
    from ubswarm_mesh.clock import ManualClock
    from ubswarm_mesh.keys import Keys
    from ubswarm_mesh.mesh.outbox import Outbox
    from ubswarm_mesh.wire.messages import RobotState, Status

    out = Outbox(None, Keys("s"), "R1", ManualClock(1.0))
    good = msgpack.unpackb(encode(out.envelope(Status("R1", RobotState.IDLE, 0.0, 0.0, 0.0, 10.0, 0.1))))
    VALIDATORS["status"].validate(good)
    for bad in ({**good, "extra": 1},
                {**good, "body": {**good["body"], "robot": "no/slash"}},
                {**good, "body": {**good["body"], "state": "dancing"}},
                {**good, "body": {k: v for k, v in good["body"].items() if k != "battery_mah"}},
                {**good, "seq": -1}):
        with pytest.raises(jsonschema.ValidationError):
            VALIDATORS["status"].validate(bad)
