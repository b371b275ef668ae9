"""Call reasons are one enum (wire.messages.CallReason); on the wire they are its plain values."""

from ubswarm_mesh.kb.model import Mission
from ubswarm_mesh.mesh.records import RunRecord
from ubswarm_mesh.wire.codec import decode, encode, envelope
from ubswarm_mesh.wire.messages import CallReason, Claim, ClaimState, MissionSpec, Round


def test_every_reason_travels_in_a_round_and_reads_back_as_the_enum():
    for reason in CallReason:
        env = envelope(Round("m", "s", "R1", reason.value, (), "R2", 2), "R1", 1, 0.0)
        back = decode(encode(env)).body
        assert CallReason(back.reason) is reason and back.reason == reason


def test_a_first_claim_without_a_round_is_the_initial_hand_over():
    rec = RunRecord(MissionSpec(Mission(id="m", task="t", subtasks=())))
    rec.on_claim(1.0, Claim("m", "s", ("R1",), 1.0, 1, ClaimState.HELD), "R1", {})
    (h,) = rec.handovers
    assert h.reason == CallReason.INITIAL and type(h.reason) is str  # a plain str, as the codec wants
