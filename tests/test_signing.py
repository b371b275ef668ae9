"""Signed mission specs (security/signing.py) and the coordinator's rule: only the supervisor or an
operator issues a spec, anyone may relay it, every robot checks the seal against the fleet CA.
Real keys and certificates from ``make_pki`` (EC P-256), plus an Ed25519 issuer made by hand."""

from __future__ import annotations

import datetime as dt
from dataclasses import replace
from pathlib import Path

import pytest

from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.kb.model import Fleet
from ubswarm_mesh.limits import MAX_ACTIVE_SUBTASKS, MAX_SUBTASKS
from ubswarm_mesh.mesh import effects as fx
from ubswarm_mesh.mesh.coordinator import Coordinator, Params
from ubswarm_mesh.security.identity import identities
from ubswarm_mesh.security.pki import Pki, load_pki, make_pki
from ubswarm_mesh.security.signing import (
    SpecIssuers,
    SpecSigner,
    issuers_for,
    signed_bytes,
    signer_for,
)
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import MissionSpec, Mode, Seal

from .meshproc import PAPER, RESCUE

SWARM = "signed"
FLEET = load_fleet(PAPER)
IDS = frozenset(FLEET.ids)
MISSION = load_mission(RESCUE)


@pytest.fixture(scope="module")
def pkis(tmp_path_factory) -> tuple[Pki, Pki]:
    fleet = Fleet(FLEET.name, FLEET.robots, operators=("operator", "alice"))
    root = tmp_path_factory.mktemp("pki")
    make_pki(root / "fleet", SWARM, fleet.name, identities(fleet))
    make_pki(root / "other", SWARM, fleet.name, identities(fleet))  # the same names under another CA
    return load_pki(root / "fleet"), load_pki(root / "other")


def signer(pki: Pki, ident: str) -> SpecSigner:
    return SpecSigner.from_files(pki.cert(ident), pki.key(ident), pki.swarm, ident)


def trust(pki: Pki) -> SpecIssuers:
    issuers = issuers_for(pki.tls("R1"))
    assert issuers is not None
    return issuers


def spec(**kw) -> MissionSpec:
    return MissionSpec(MISSION, started_at=12.5, speed=40.0, **kw)


def test_the_operator_and_the_supervisor_sign_and_every_robot_verifies_a_relayed_copy(pkis) -> None:
    pki, _ = pkis
    t = trust(pki)
    assert t.ids == {"supervisor", "operator", "alice"}
    for ident in ("operator", "alice", "supervisor"):
        s = signer(pki, ident).sign(spec())
        assert s.seal is not None and t.check(s) is None
        # relayed: decoded and encoded again by a robot, the seal still holds
        relayed = codec.decode(codec.encode(codec.envelope(s, "R3", 7, 99.0))).body
        assert relayed == s and t.check(relayed) is None
    # one spec, one seal (deterministic); signing again replaces the seal; the bytes signed leave it out
    assert signer(pki, "operator").sign(spec()) == signer(pki, "operator").sign(spec())
    twice = signer(pki, "alice").sign(signer(pki, "operator").sign(spec()))
    assert t.check(twice) is None and signed_bytes(twice, SWARM) == signed_bytes(spec(), SWARM)


def test_unsigned_tampered_robot_signed_and_foreign_ca_specs_are_refused(pkis) -> None:
    pki, other = pkis
    t = trust(pki)
    good = signer(pki, "operator").sign(spec())
    assert "not signed" in t.check(spec())
    # tampered after signing: each field the seal covers
    for bad in (replace(good, mission=replace(MISSION, id="evil")), replace(good, started_at=13.0),
                replace(good, stopped=True), replace(good, mode=Mode.CENTRALIZED), replace(good, speed=1.0)):
        assert "does not match its content (signed by operator" in t.check(bad), bad
    # a robot's (and a gateway's) own valid certificate signs: the role is not an issuer's
    for ident in ("R5", "gateway"):
        why = t.check(signer(pki, ident).sign(spec()))
        assert f"signed by {ident}.{SWARM}, not by the supervisor or an operator" in why, why
    # an "operator" certificate of another CA, and a wrong key under the real operator's certificate
    assert "not signed by this fleet's CA" in t.check(signer(other, "operator").sign(spec()))
    forged = signer(other, "operator").sign(spec())
    assert "does not match" in t.check(replace(forged, seal=Seal(good.seal.cert, forged.seal.sig)))
    # another swarm's seal (same CA files, another swarm name) does not verify here
    elsewhere = SpecSigner.from_files(pki.cert("operator"), pki.key("operator"), "another").sign(spec())
    assert "does not match" in t.check(elsewhere)
    # junk in the seal
    assert "malformed" in t.check(replace(good, seal=Seal("***", good.seal.sig)))
    assert "malformed" in t.check(replace(good, seal=Seal(good.seal.cert, "not base64!")))
    assert "malformed" in t.check(replace(good, seal=Seal("AAAA", good.seal.sig)))


def test_an_ed25519_operator_key_signs_too(pkis, tmp_path: Path) -> None:
    """The CA may issue an Ed25519 certificate to an operator (by hand): its seals verify like ECDSA's."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519
    from cryptography.x509.oid import NameOID

    pki, _ = pkis
    ca_cert = x509.load_pem_x509_certificate(pki.ca.read_bytes())
    ca_key = serialization.load_pem_private_key((pki.dir / "ca.key").read_bytes(), password=None)
    key = ed25519.Ed25519PrivateKey.generate()
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"alice.{SWARM}")]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now).not_valid_after(now + dt.timedelta(days=1)).sign(ca_key, hashes.SHA256()))
    s = SpecSigner(key, cert.public_bytes(serialization.Encoding.DER), SWARM, "alice").sign(spec())
    assert trust(pki).check(s) is None
    assert "does not match" in trust(pki).check(replace(s, speed=2.0))


def test_only_an_issuers_tls_settings_give_a_signer(pkis) -> None:
    pki, _ = pkis
    assert signer_for(None) is None and issuers_for(None) is None
    assert signer_for(pki.tls("R1")) is None and signer_for(pki.tls("gateway")) is None
    assert signer_for(pki.tls("operator")).identity == "operator"
    assert signer_for(pki.tls("supervisor")).identity == "supervisor"


def coord(rid: str, **kw) -> Coordinator:
    c = Coordinator(FLEET.robot(rid), Params(IDS, fence_s=1.0, orphan_wait_s=5.0, **kw))
    for r in IDS:
        c.on_join(r, 0.0)
    return c


def refused(out: list) -> list[fx.Refused]:
    return [e for e in out if isinstance(e, fx.Refused)]


def test_with_issuers_a_robot_takes_only_sealed_specs_put_or_relayed_by_anyone(pkis) -> None:
    pki, other = pkis
    t = trust(pki)
    op = signer(pki, "operator")
    forged = [spec(), signer(pki, "R5").sign(spec()), signer(other, "operator").sign(spec()),
              replace(op.sign(spec()), mission=replace(MISSION, id="evil"))]
    c = coord("R2", issuers=t)
    for s in forged:
        for late, origin in ((False, "operator"), (True, "R5"), (True, "supervisor"), (False, None)):
            (r,) = refused(c.on_spec(s, 1.0, late=late, origin=origin))
            assert r.reason == fx.Refusal.SIGNATURE and not r.report, r
    assert c.runs == {}
    # the real spec, relayed late by a single robot (no witnesses needed: the seal is the proof)
    good = op.sign(spec())
    assert not refused(c.on_spec(good, 1.0, late=True, origin="R5")) and c.runs["rescue"].active
    # a stop needs a seal too: a robot's unsealed or re-sealed stop ends nothing
    for stop in (replace(good, stopped=True), signer(pki, "R5").sign(replace(good, stopped=True))):
        assert refused(c.on_spec(stop, 2.0, late=True, origin="R5"))
        assert c.runs["rescue"].active
    # nor does the operator's sealed stop of an earlier run of the same mission id
    assert not refused(c.on_spec(op.sign(replace(good, started_at=1.0, stopped=True)), 2.0, origin="operator"))
    assert c.runs["rescue"].active
    c.on_spec(op.sign(replace(good, stopped=True)), 3.0, late=True, origin="R4")  # the operator's, relayed
    assert c.runs["rescue"].phase.value == "stopped"


def test_without_issuers_a_relayed_spec_needs_liars_plus_one_relayers_and_a_relayed_stop_is_ignored() -> None:
    c = coord("R2")  # plain mode, liars = 1
    s = spec()
    assert refused(c.on_spec(s, 1.0, origin="R5")) and "rescue" not in c.runs  # a robot never puts a spec
    for name in ("tool", "supervisor", "EVIL"):  # only robots answer catch-ups: a relay in another name is made up
        (r,) = refused(c.on_spec(s, 1.0, late=True, origin=name))
        assert r.reason == fx.Refusal.ORIGIN and "rescue" not in c.runs
    assert c.on_spec(s, 1.0, late=True, origin="R5") == [] and "rescue" not in c.runs
    assert c.on_spec(s, 1.0, late=True, origin="R5") == [] and "rescue" not in c.runs  # the same relayer twice
    c.on_spec(s, 1.0, late=True, origin="R4")
    assert c.runs["rescue"].active
    # one robot relaying a stop (honest robots relay running missions only) ends nothing
    assert c.on_spec(replace(s, stopped=True), 2.0, late=True, origin="R5") == []
    assert c.runs["rescue"].active
    c.on_spec(replace(s, stopped=True), 3.0, origin="tool")
    assert c.runs["rescue"].phase.value == "stopped"


def test_specs_that_would_overflow_the_utility_message_are_refused_and_it_still_encodes() -> None:
    """Attack 5: 17 missions of 256 sub-tasks (4,352 utilities, past the codec's 4,096 items)."""
    c = coord("R2")
    st = MISSION.subtasks[0]
    taken = 0
    for i in range(17):
        big = replace(MISSION, id=f"m{i}", subtasks=tuple(replace(st, id=f"s{j}") for j in range(MAX_SUBTASKS)))
        out = c.on_spec(MissionSpec(big), 1.0, origin="tool")
        if refused(out):
            assert refused(out)[0].reason == fx.Refusal.FULL
        else:
            taken += 1
    assert taken == MAX_ACTIVE_SUBTASKS // MAX_SUBTASKS == 16
    codec.encode(codec.envelope(c.utility_message(), "R2", 1, 1.0))  # does not raise


def test_an_issuers_outbox_seals_every_spec_it_publishes_and_a_robots_relays_seals_untouched(pkis) -> None:
    """The one place specs are signed: the outbox of a session opened as the supervisor or an operator."""
    import queue

    from ubswarm_mesh.clock import ScaledClock
    from ubswarm_mesh.keys import Keys
    from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
    from ubswarm_mesh.mesh.outbox import Outbox
    from ubswarm_mesh.mesh.session import MeshConfig, open_session

    pki, _ = pkis
    keys, clock = Keys(SWARM), ScaledClock(1.0, epoch=0.0)
    got: queue.Queue[MissionSpec] = queue.Queue()
    sessions = {i: open_session(MeshConfig(listen=(loopback_endpoint(free_port()),), multicast_scouting=False,
                                           scouting_delay_s=0.0, tls=pki.tls(i))) for i in ("supervisor", "R1")}
    try:
        for s in sessions.values():
            s.subscribe(keys.spec_all, lambda _k, p: got.put(codec.decode(p).body))
        sup, robot = (Outbox(sessions[i], keys, i, clock) for i in ("supervisor", "R1"))
        assert sup.signer is not None and robot.signer is None
        sup.send(spec())
        sup.send(replace(signer(pki, "operator").sign(spec()), stopped=True))  # a stale seal: sealed anew
        first, second = got.get(timeout=30), got.get(timeout=30)
        assert trust(pki).check(first) is None and trust(pki).check(second) is None and second.stopped
        relayed = signer(pki, "operator").sign(spec())
        robot.send(relayed)
        assert got.get(timeout=30) == relayed  # a robot relays the issuer's seal as it is
        robot.send(spec())
        assert got.get(timeout=30).seal is None  # and seals nothing of its own
    finally:
        for s in sessions.values():
            s.close()


def test_with_issuers_a_late_supervisor_takes_a_relayed_spec_only_by_its_seal(pkis) -> None:
    """One robot can answer a catch-up in several robots' names: with --secure the seal is the proof."""
    from ubswarm_mesh.clock import ManualClock
    from ubswarm_mesh.mesh.supervisor import Supervisor

    pki, other = pkis
    sup = Supervisor(FLEET, None, ManualClock(), swarm=SWARM)  # not started: no session needed
    sup._issuers = trust(pki)
    central = spec(mode=Mode.CENTRALIZED, run="r1")
    for forged in (central, signer(pki, "R5").sign(central), signer(other, "operator").sign(central)):
        for rid in sorted(IDS):  # every fleet robot's name, as one liar may give them all
            sup._relayed(rid, forged)
    assert "rescue" not in sup._missions
    good = signer(pki, "operator").sign(central)
    sup._relayed("R5", good)  # one relay of a sealed spec is enough
    assert sup._missions["rescue"] == good
