"""``--secure``: mutual TLS and the fleet's access control, on real Zenoh peers over loopback.

One PKI per module (EC keys: a fraction of a second) and one secure swarm for
the attacks: an operator session listening, a real robot proxy R2, and R1
(a robot certificate) as the attacker.  Each forged message is followed by
a legitimate one from the same session at the same priority, so when that
one has arrived, the forged one had its chance (one link, one lane, in order).
"""

from __future__ import annotations

import json
import os
import stat
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest

from ubswarm_mesh.cli.main import main
from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.errors import ConfigError, MeshError
from ubswarm_mesh.hal.kinematic import KinematicHal
from ubswarm_mesh.kb import load_fleet, load_mission, parse_fleet
from ubswarm_mesh.kb.model import Fleet, GatewaySpec, Mission, SubTask, WorkType
from ubswarm_mesh.keys import Keys, unrelay
from ubswarm_mesh.mesh.control import MissionControl
from ubswarm_mesh.mesh.net import free_port
from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy
from ubswarm_mesh.mesh.session import MeshConfig, MeshSession, open_session
from ubswarm_mesh.security.acl import acl_policy
from ubswarm_mesh.security.identity import identities, pick_identity
from ubswarm_mesh.security.pki import Pki, load_pki, make_pki
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Action, Claim, Command, MissionSpec, RobotState, Status

from .meshproc import PAPER

SWARM = "sec"
K = Keys(SWARM)


def _fleet() -> Fleet:
    paper = load_fleet(PAPER)
    return Fleet("secfleet", paper.robots[:3], operators=("operator",),
                 gateways=(GatewaySpec("gw1", ("R1", "R2")),))


@pytest.fixture(scope="module")
def pkis(tmp_path_factory) -> tuple[Pki, Pki]:
    fleet = _fleet()
    root = tmp_path_factory.mktemp("pki")
    make_pki(root / "fleet", SWARM, fleet.name, identities(fleet))
    make_pki(root / "other", SWARM, fleet.name, identities(fleet))  # same names, another CA
    return load_pki(root / "fleet"), load_pki(root / "other")


class Seen:
    """Every sample a session's subscriber on the whole swarm receives."""

    def __init__(self, session: MeshSession) -> None:
        self._cond = threading.Condition()
        self.samples: list[tuple[str, bytes]] = []
        session.subscribe(K.all, self._rx)

    def _rx(self, key: str, payload: bytes) -> None:
        with self._cond:
            self.samples.append((key, payload))
            self._cond.notify_all()

    def wait_for(self, key: str, payload: bytes, timeout: float = 30.0, resend=None) -> None:
        """Until ``(key, payload)`` arrived; ``resend()`` every 0.2 s meanwhile (a new link's declarations lag)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while (key, payload) not in self.samples:
                left = deadline - time.monotonic()
                assert left > 0, f"{key} never arrived"
                self._cond.wait(min(left, 0.2))
                if resend is not None and (key, payload) not in self.samples:
                    resend()

    def keys(self) -> set[str]:
        with self._cond:
            return {k for k, _ in self.samples}


def _peer(pki: Pki, ident: str, connect: tuple[str, ...] = ()) -> tuple[MeshSession, str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    return open_session(MeshConfig(listen=(ep,), connect=connect, multicast_scouting=False, scouting_delay_s=0.0,
                                   tls=pki.tls(ident))), ep


def _wire(body, origin: str) -> bytes:
    return codec.encode(codec.envelope(body, origin, 1, time.time()))


def _status(rid: str) -> Status:
    return Status(robot=rid, state=RobotState.IDLE, x=0.0, y=0.0, theta=0.0, battery_mah=2000.0, slip=1.0)


MISSION = Mission("m1", "secure test", (SubTask("s1", frozenset({WorkType.NAVIGATION}), 5.0),))


class Swarm:
    def __init__(self, pki: Pki) -> None:
        self.pki = pki
        self.clock = ScaledClock(20.0, epoch=0.0)
        self.op, self.ep = _peer(pki, "operator")
        self.seen = Seen(self.op)
        self.r2s, _ = _peer(pki, "R2", (self.ep,))
        robot = load_fleet(PAPER).robot("R2")
        self.r2 = RobotProxy(robot, self.r2s, KinematicHal(robot, self.clock, seed=2), self.clock,
                             ProxyOptions(swarm=SWARM, status_hz=5), fleet=("R1", "R2", "R3"))
        self.r2.start()
        self.r1, _ = _peer(pki, "R1", (self.ep,))
        self.gw, _ = _peer(pki, "gw1", (self.ep,))
        self.ctl = MissionControl(self.op, K, self.clock)
        self._n = 0

    def sentinel(self, session: MeshSession, rid: str, *, resend: bool = False) -> None:
        """A legitimate status of ``rid`` from ``session``: it arrives after what ``session`` sent before."""
        self._n += 1
        payload = _wire(replace(_status(rid), battery_mah=1000.0 + self._n), rid)
        session.publish(K.status(rid), payload)
        self.seen.wait_for(K.status(rid), payload,
                           resend=(lambda: session.publish(K.status(rid), payload)) if resend else None)

    def close(self) -> None:
        self.r2.stop()
        for s in (self.gw, self.r1, self.r2s, self.op):
            s.close()


@pytest.fixture(scope="module")
def swarm(pkis) -> Iterator[Swarm]:
    s = Swarm(pkis[0])
    try:
        s.op.wait_alive(K.alive_all, {K.alive("R2")}, timeout=30.0)
        s.r1.wait_alive(K.alive_all, {K.alive("R2")}, timeout=30.0)  # R2's subscriptions came before its token
        s.sentinel(s.r1, "R1", resend=True)  # R1 and the gateway know the operator's subscription: a put
        s.sentinel(s.gw, "R1", resend=True)  # the ACL lets through now arrives, so a missing one was refused
        yield s
    finally:
        s.close()


# ------------------------------------------------------------------ who gets in
def test_a_robot_certificate_connects_and_its_own_status_arrives(swarm):
    payload = _wire(_status("R1"), "R1")
    swarm.r1.publish(K.status("R1"), payload)
    swarm.seen.wait_for(K.status("R1"), payload)


def test_a_peer_without_a_certificate_a_plain_tcp_peer_and_one_of_another_ca_cannot_connect(swarm, pkis):
    import zenoh

    # client mode: a link that cannot be made is an error at open (a peer would keep retrying quietly)
    fleet, other = pkis
    legit = open_session(MeshConfig(mode="client", connect=(swarm.ep,), tls=fleet.tls("R3")))  # the control
    legit.close()
    with pytest.raises(MeshError, match="Unable to connect"):
        open_session(MeshConfig(mode="client", connect=(swarm.ep,), tls=other.tls("R3")))
    with pytest.raises(MeshError, match="Unable to connect"):
        open_session(MeshConfig(mode="client", connect=(swarm.ep,)))  # tcp/: nothing listens in clear
    cfg = MeshConfig(mode="client", connect=(swarm.ep.replace("tcp/", "tls/"),)).to_zenoh_config()
    cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(fleet.ca)))  # trusts us, shows nothing
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(cfg)


# ------------------------------------------------------------------ what a robot may not say
def test_a_robot_certificate_cannot_announce_a_mission_command_a_robot_speak_for_another_or_claim_in_its_name(swarm):
    forged = {
        K.spec("m1"): _wire(MissionSpec(MISSION, started_at=0.0), "operator"),
        K.cmd("R2"): _wire(Command("R2", Action.ASSIGN, "m1", "s1", 1, (("holders", "R1"),)), "operator"),
        K.status("R2"): _wire(replace(_status("R2"), battery_mah=1.0), "R2"),
        K.claim("m1", "s1", "R2"): _wire(Claim("m1", "s1", ("R1",), 1.0, 2), "R2"),
        K.alive("R3"): None,  # a liveliness token in another robot's name
    }
    token = swarm.r1.declare_token(K.alive("R3"))
    for key, payload in forged.items():
        if payload is not None:
            swarm.r1.publish(key, payload)
    swarm.sentinel(swarm.r1, "R1")
    arrived = [k for k, p in forged.items() if (k, p) in swarm.seen.samples or (p is None and k in swarm.seen.keys())]
    assert not arrived, "a forged message reached the operator"
    assert K.alive("R3") not in swarm.op.alive(K.alive_all, timeout=2.0)
    assert not swarm.r2.coord.runs and not list(swarm.r2.coord.claims.all())  # R2 never heard of m1
    assert not swarm.ctl.specs(timeout=2.0)
    token.close()


def test_a_robot_certificate_answers_a_reread_on_its_own_relay_only_never_on_another_robots(swarm):
    """A first join's re-read asks a robot alone on its relay (``P/relay/R/mission/**``), which
    its ACL lets it answer.  R1's certificate answers every relay with a claim: under its own it
    arrives (the control), under R2's it is refused at the door, so a re-read of R2 hears R2 only."""
    own = _wire(Claim("m1", "s1", ("R1",), 1.0, 2), "R1")
    forged = _wire(Claim("m1", "s1", ("R2",), 1.0, 2), "R2")

    def answer(key: str, _payload: bytes | None) -> list[tuple[str, bytes]]:
        relayer = unrelay(key)[0]
        return [(K.relay(relayer, K.claim("m1", "s1", relayer)), own if relayer == "R1" else forged)]

    decl = swarm.r1.queryable(f"{K.prefix}/relay/*/mission/**", answer)
    try:
        deadline = time.monotonic() + 30.0
        while (K.relay("R1", K.claim("m1", "s1", "R1")), own) not in swarm.op.get(K.relay("R1", K.claims()), timeout=2.0):
            assert time.monotonic() < deadline, "R1's answer on its own relay never came"  # the declaration lags
        replies = swarm.op.get(K.relay("R2", K.claims()), timeout=5.0)
        assert forged not in [p for _, p in replies], "R1's certificate answered a re-read of R2"
        assert all(unrelay(k)[0] == "R2" for k, _ in replies)
    finally:
        decl.close()


def test_only_an_operator_reads_a_robots_device_over_the_remote_hal(swarm):
    from ubswarm_mesh.errors import HalTimeoutError
    from ubswarm_mesh.mesh.halclient import RemoteHal

    with RemoteHal(swarm.op, K) as hal:
        assert isinstance(hal.read("R2", "front_us"), float)  # the control: the operator is answered
    with RemoteHal(swarm.r1, K) as hal, pytest.raises(HalTimeoutError):
        hal.read("R2", "front_us")  # R1's query is denied at the door: no reply ever comes


def test_a_gateway_speaks_for_the_robots_it_lists_only(swarm):
    mine, not_mine = _wire(_status("R2"), "R2"), _wire(_status("R3"), "R3")
    swarm.gw.publish(K.status("R3"), not_mine)
    swarm.gw.publish(K.status("R2"), mine)
    swarm.seen.wait_for(K.status("R2"), mine)
    assert (K.status("R3"), not_mine) not in swarm.seen.samples


def test_the_operator_announces_a_mission_and_the_robot_takes_it(swarm):
    # the control for the refusals above: the same spec from an operator is accepted
    swarm.ctl.start(MISSION)
    deadline = time.monotonic() + 30.0
    while "m1" not in swarm.r2.coord.runs:
        assert time.monotonic() < deadline, "R2 never got the operator's mission"
        time.sleep(0.02)


def test_a_router_enforces_the_policy_for_the_clients_behind_it(pkis):
    pki = pkis[0]
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(MeshConfig(mode="router", listen=(ep,), multicast_scouting=False, tls=pki.tls("router")))
    clients = [open_session(MeshConfig(mode="client", connect=(ep,), tls=pki.tls(i))) for i in ("operator", "R1")]
    try:
        op, r1 = clients
        seen = Seen(op)
        forged, mine = _wire(MissionSpec(MISSION, started_at=0.0), "operator"), _wire(_status("R1"), "R1")
        deadline = time.monotonic() + 30.0
        while not seen.samples:  # until the operator's subscription has reached the router
            assert time.monotonic() < deadline, "R1's status never came through the router"
            r1.publish(K.spec("m9"), forged)
            r1.publish(K.status("R1"), mine)
            time.sleep(0.05)
        r1.publish(K.spec("m9"), forged)
        r1.publish(K.status("R1"), mine)
        seen.wait_for(K.status("R1"), mine)
        assert K.spec("m9") not in seen.keys()
    finally:
        for s in (*clients, router):
            s.close()


def test_a_certificate_whose_identity_left_the_fleet_file_is_denied_everything(pkis):
    from ubswarm_mesh.security.tls import TlsSettings

    pki = pkis[0]
    ids = [i for i in pki.identities if i.id != "R3"]  # the fleet file after R3 was removed, certs rerun
    def without_r3(ident: str) -> TlsSettings:
        t = pki.tls(ident)
        return TlsSettings(t.ca, t.cert, t.key, t.identity, t.role, json.dumps(acl_policy(SWARM, ids)))

    ep = f"tcp/127.0.0.1:{free_port()}"
    op = open_session(MeshConfig(listen=(ep,), multicast_scouting=False, scouting_delay_s=0.0, tls=without_r3("operator")))
    r3 = open_session(MeshConfig(mode="client", connect=(ep,), tls=pki.tls("R3")))  # its certificate still passes TLS
    r1 = open_session(MeshConfig(mode="client", connect=(ep,), tls=without_r3("R1")))
    try:
        seen, heard = Seen(op), Seen(r3)
        old, new = _wire(_status("R3"), "R3"), _wire(_status("R1"), "R1")
        r3.publish(K.status("R3"), old)
        r1.publish(K.status("R1"), new)
        seen.wait_for(K.status("R1"), new, resend=lambda: (r3.publish(K.status("R3"), old), r1.publish(K.status("R1"), new)))
        op.publish(K.status("R1"), new)  # what the operator sends does not reach R3 either
        r3.publish(K.status("R3"), old)
        r1.publish(K.status("R1"), new)
        seen.wait_for(K.status("R1"), new)
        assert (K.status("R3"), old) not in seen.samples
        assert K.status("R1") not in heard.keys()  # R3 hears only itself (a session gets its own puts)
    finally:
        for s in (r1, r3, op):
            s.close()


# ------------------------------------------------------------------ the policy and the PKI
def test_the_policy_denies_by_default_and_gives_each_robot_only_its_own_keys():
    fleet = _fleet()
    pol = acl_policy(SWARM, identities(fleet))
    assert pol["enabled"] and pol["default_permission"] == "deny"
    rules = {r["id"]: r for r in pol["rules"]}
    r1_put = rules["robot:R1:put"]["key_exprs"]
    assert K.status("R1") in r1_put and K.cmd("R1") not in r1_put
    assert not any("/R2" in k for k in r1_put)
    subjects = {p["id"]: p["subjects"] for p in pol["policies"]}
    assert subjects["writes-as:R1"] == ["robot:R1", "gateway:gw1"]
    assert subjects["writes-as:R3"] == ["robot:R3"]
    assert sorted(subjects["commands"]) == ["operator:operator", "supervisor:supervisor"]
    cns = {s["id"]: s["cert_common_names"] for s in pol["subjects"]}
    assert cns["robot:R1"] == ["R1.sec"]


def test_certificates_name_the_identity_serve_both_ends_and_keys_are_private(pkis):
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    pki = pkis[0]
    cert = x509.load_pem_x509_certificate(pki.cert("R1").read_bytes())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "R1.sec"
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"R1.sec", "localhost"} <= set(sans.get_values_for_type(x509.DNSName))
    assert "127.0.0.1" in {str(a) for a in sans.get_values_for_type(x509.IPAddress)}
    cert.verify_directly_issued_by(x509.load_pem_x509_certificate(pki.ca.read_bytes()))
    for name in ("ca.key", "R1.key", "gw1.key", "operator.key"):
        assert stat.S_IMODE(os.stat(pki.dir / name).st_mode) == 0o600


def test_making_the_pki_again_keeps_the_ca_and_adds_only_what_is_missing(tmp_path):
    fleet = _fleet()
    first = make_pki(tmp_path, SWARM, fleet.name, identities(fleet))
    assert first.ca_created and "R1" in first.created
    ca, r1 = (tmp_path / "ca.pem").read_bytes(), (tmp_path / "R1.pem").read_bytes()
    bigger = replace(fleet, robots=load_fleet(PAPER).robots[:4])
    again = make_pki(tmp_path, SWARM, fleet.name, identities(bigger), sans={"R2": ["10.0.0.12"]})
    assert not again.ca_created and again.created == ["R4"] and again.reissued == ["R2"]
    assert "R1" in again.kept
    assert (tmp_path / "ca.pem").read_bytes() == ca and (tmp_path / "R1.pem").read_bytes() == r1
    (tmp_path / "R3.key").write_bytes((tmp_path / "R1.key").read_bytes())  # a key that is not the certificate's
    assert make_pki(tmp_path, SWARM, fleet.name, identities(bigger)).reissued == ["R3"]
    with pytest.raises(ConfigError, match="swarm 'sec'"):
        make_pki(tmp_path, "another", fleet.name, identities(fleet))


def test_a_process_picks_its_own_identity_and_several_robots_need_a_gateway():
    ids = identities(_fleet())
    assert pick_identity(ids, "robot", robots=["R3"]).id == "R3"
    assert pick_identity(ids, "robot", robots=["R1", "R2"]).id == "gw1"
    assert pick_identity(ids, "operator").id == "operator"
    with pytest.raises(ConfigError, match=r"add a \[\[gateway\]\]"):
        pick_identity(ids, "robot", robots=["R1", "R3"])
    with pytest.raises(ConfigError, match="may not write as robot"):
        pick_identity(ids, "robot", explicit="gw1", robots=["R3"])
    with pytest.raises(ConfigError, match="no certificate for robot"):
        pick_identity(ids, "robot", robots=["R9"])


def test_a_fleet_file_lists_operators_and_gateways_and_refuses_a_name_used_twice():
    robot = {"id": "R1", "board": "uno", "battery_mah": 1000}
    f = parse_fleet({"fleet": {"name": "x", "operators": ["alice", "bob"]}, "robot": [robot],
                     "gateway": [{"id": "pi1", "robots": ["R1"]}]})
    assert f.operators == ("alice", "bob") and f.gateways == (GatewaySpec("pi1", ("R1",)),)
    assert [i.id for i in identities(f)] == ["R1", "pi1", "supervisor", "alice", "bob", "router"]
    with pytest.raises(ConfigError, match="operator id 'R1' is already the id of a robot"):
        parse_fleet({"fleet": {"name": "x", "operators": ["R1"]}, "robot": [robot]})
    with pytest.raises(ConfigError, match="not in this fleet"):
        parse_fleet({"fleet": {"name": "x"}, "robot": [robot], "gateway": [{"id": "g", "robots": ["R9"]}]})


# ------------------------------------------------------------------ the command line
def test_certs_command_writes_a_pki_and_prints_an_acl_zenoh_loads(tmp_path, capsys):
    import zenoh

    out = tmp_path / "pki"
    assert main(["certs", "--fleet", str(PAPER), "--out", str(out), "--swarm", "lab"]) == 0
    assert "created: R1, R2, R3, R4, R5, gateway, supervisor, operator, router" in capsys.readouterr().out
    assert main(["certs", "--print-acl", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    (tmp_path / "acl.json5").write_text(printed)
    cfg = zenoh.Config.from_file(str(tmp_path / "acl.json5"))
    enforced = zenoh.Config()
    enforced.insert_json5("access_control", json.dumps(load_pki(out).acl()))
    assert json.loads(cfg.get_json("access_control")) == json.loads(enforced.get_json("access_control"))
    assert json.loads(cfg.get_json("access_control/default_permission")) == "deny"
    assert main(["certs", "--fleet", str(PAPER), "--out", str(out)]) == 0  # the PKI's swarm, no --swarm needed
    assert "kept: R1, R2" in capsys.readouterr().out


def test_secure_commands_refuse_a_wrong_swarm_a_missing_pki_and_a_robot_starting_a_mission(tmp_path, capsys, pkis):
    pki = str(pkis[0].dir)
    assert main(["status", "--secure", pki, "--swarm", "other"]) == 2
    assert "certificates in" in capsys.readouterr().err
    assert main(["status", "--secure", str(tmp_path / "nothing")]) == 2
    assert "ubswarm certs --fleet" in capsys.readouterr().err
    mission = Path(__file__).resolve().parent.parent / "sim" / "scenarios" / "rescue.toml"
    assert main(["mission", "start", str(mission), "--secure", pki, "--identity", "R1"]) == 2
    assert "needs an operator or the supervisor" in capsys.readouterr().err


# ------------------------------------------------------------------ the rescue, secured
def test_the_simulated_rescue_runs_the_same_over_mutual_tls_under_the_fleet_policy(tmp_path):
    from ubswarm_sim.experiments.rescue import scenario as rescue
    from ubswarm_sim.run.report import timeline_lines

    root = Path(__file__).resolve().parent.parent
    fleet, mission = load_fleet(root / "deploy" / "fleets" / "paper.toml"), load_mission(root / "sim" / "scenarios" / "rescue.toml")
    make_pki(tmp_path, "demo", fleet.name, identities(fleet))
    lines = {}
    for secure in (False, True):
        with rescue.build(fleet, mission, seed=0, faults=(), pki=load_pki(tmp_path) if secure else None) as sim:
            if secure:
                assert all(s.inner.config.tls is not None for s in sim.sessions.values())
            sim.run(max_time=15.0)
            lines[secure] = timeline_lines(sim.result())
    assert any("held" in line for line in lines[False]), lines[False]
    assert lines[True] == lines[False]


def test_the_failover_bench_fleet_names_a_gateway_per_gateway_process(tmp_path):
    from ubswarm_mesh.bench.failover import fleet_toml, plan_layout

    layout = plan_layout(20)
    path = tmp_path / "fleet.toml"
    path.write_text(fleet_toml(layout, gateways=True))
    ids = identities(load_fleet(path))
    for i, robots in enumerate(layout.gateways):
        assert pick_identity(ids, "robot", robots=robots).id == f"gw{i}"
    assert pick_identity(ids, "robot", robots=[layout.holders[0]]).id == layout.holders[0]


@pytest.mark.parametrize(("argv", "identity"), [
    (["peer", "--fleet", str(PAPER)], "gateway"),
    (["peer", "--fleet", str(PAPER), "--robot", "R3"], "R3"),
    (["supervise", "--fleet", str(PAPER)], "supervisor"),
    (["status"], "operator"), (["watch"], "operator"), (["dashboard"], "operator"),
    (["mission", "status"], "operator"), (["router"], "router"),
    (["status", "--identity", "R2"], "R2"),
])
def test_every_mesh_command_takes_secure_and_runs_as_its_own_identity(tmp_path, argv, identity):
    from ubswarm_mesh.cli import peer, router, supervise
    from ubswarm_mesh.cli.common import mesh_config
    from ubswarm_mesh.cli.main import build_parser

    make_pki(tmp_path, "lab", "paper", identities(load_fleet(PAPER)))
    args = build_parser(only=argv[0]).parse_args([*argv, "--secure", str(tmp_path)])
    made = {"router": lambda: router._config(args), "peer": lambda: peer.session_config(args, load_fleet(PAPER)),
            "supervise": lambda: supervise.session_config(args)}
    cfg = made.get(argv[0], lambda: mesh_config(args))()  # the tools call mesh_config(args)
    if argv[0] != "router":
        from ubswarm_mesh.cli.common import swarm_of

        assert swarm_of(args) == "lab"  # no --swarm: the PKI's
    assert cfg.tls is not None and cfg.tls.identity == identity
    z = cfg.to_zenoh_config()
    assert json.loads(z.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(z.get_json("transport/link/tls/enable_mtls")) is True
    eps = [json.loads(z.get_json(f"{k}/endpoints")) for k in ("connect", "listen")]
    flat = [e for v in eps for e in (v if isinstance(v, list) else [x for lst in v.values() for x in lst])]
    assert all(e.startswith("tls/") for e in flat), flat
    assert json.loads(z.get_json("access_control/default_permission")) == "deny"
