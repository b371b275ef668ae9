"""Attack 5, "missions from a robot", against real processes in ``--secure`` mode.

R1-R4 run as one ``ubswarm peer`` process (the fleet's gateway certificate); the
liar holds only R5's own valid certificate, on a session of its own, and does what
its ACL allows: it declares ``alive/R5``, drops and re-declares it (every robot
then re-reads the specs from R5's relay) and answers those catch-ups with forged missions: 17 of
256 sub-tasks each (unsigned, in the tool's name), one sealed with R5's own
key, and copies of the real rescue spec, sealed by the operator, edited (another
mission id, and a stop).  Nothing forged is believed, the drops are counted and
logged at a bounded rate, and the operator's own rescue completes with its work done.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path

from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.keys import Keys, mission_topic, unrelay
from ubswarm_mesh.limits import MAX_SUBTASKS
from ubswarm_mesh.mesh.control import MissionControl
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
from ubswarm_mesh.mesh.session import MeshConfig, open_session
from ubswarm_mesh.security.identity import identities
from ubswarm_mesh.security.pki import load_pki, make_pki
from ubswarm_mesh.security.signing import SpecSigner
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import MissionSpec

from .meshproc import PAPER, RESCUE, Proc

SPEED = 40.0
ROBOTS = ("R1", "R2", "R3", "R4")
FLOOD = 17


def answer_specs(session, keys: Keys, rid: str, answer) -> None:
    """Answer spec gets as ``rid``'s proxy would be asked them: on every robot's ``mission/*/spec``
    and on its own relay (where a join's re-read asks it), each reply under that relay there."""
    session.queryable(keys.spec_all, answer)

    def relayed(key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        asked = unrelay(key)
        if asked is None or mission_topic(asked[1]) != "spec":
            return []
        return [(keys.relay(rid, k), v) for k, v in answer(asked[1], payload)]

    session.queryable(keys.relays_of(rid), relayed)


def flap_token(session, key: str, token, stop: threading.Event) -> threading.Thread:
    """Drop and re-declare the liveliness ``token`` on ``key`` every second until ``stop``."""
    def flap() -> None:
        tok = token
        while not stop.wait(1.0):
            tok.close()
            time.sleep(0.2)
            tok = session.declare_token(key)

    t = threading.Thread(target=flap, daemon=True)
    t.start()
    return t


def test_a_robot_certificate_answering_catch_ups_with_forged_missions_is_believed_by_nobody(tmp_path: Path) -> None:
    fleet, rescue = load_fleet(PAPER), load_mission(RESCUE)
    swarm = "sgn" + tmp_path.name[-8:].replace("_", "")
    make_pki(tmp_path / "pki", swarm, fleet.name, identities(fleet))
    pki = load_pki(tmp_path / "pki")
    keys = Keys(swarm)
    port, op_port, liar_port = free_port(), free_port(), free_port()
    argv = ["-v", "peer", "--fleet", str(PAPER), *(a for r in ROBOTS for a in ("--robot", r)), "--secure", str(pki.dir),
            "--swarm", swarm, "--speed", str(SPEED), "--lease", "1", "--status-hz", "4",
            "--listen", loopback_endpoint(port), "--connect", loopback_endpoint(op_port),
            "--connect", loopback_endpoint(liar_port)]
    peer = Proc("peer", argv, tmp_path / "peer.log")

    def session(ident: str, listen: int, connect: tuple[int, ...]):
        return open_session(MeshConfig(listen=(loopback_endpoint(listen),),
                                       connect=tuple(loopback_endpoint(p) for p in connect),
                                       multicast_scouting=False, scouting_delay_s=0.0, lease_s=1.0,
                                       tls=pki.tls(ident)))

    op = session("operator", op_port, (port,))
    liar = session("R5", liar_port, (port, op_port))
    ctl = MissionControl(op, keys, ScaledClock(SPEED, epoch=0.0))
    assert ctl.outbox.signer is not None and ctl.issuers is not None  # the operator's session signs what it starts
    stop = threading.Event()
    answered: list[int] = []
    flapper: threading.Thread | None = None
    try:
        assert ctl.wait_for_peers(120, n=len(ROBOTS)), (tmp_path / "peer.log").read_text()[-3000:]
        # the forged missions (the flood first: 17 x 256 sub-tasks overflowed every robot's utility message)
        st = rescue.subtasks[0]
        flood = [MissionSpec(replace(rescue, id=f"flood{i}", subtasks=tuple(replace(st, id=f"s{j}")
                                                                          for j in range(MAX_SUBTASKS))),
                             started_at=0.0, speed=SPEED) for i in range(FLOOD)]
        own = SpecSigner.from_files(pki.cert("R5"), pki.key("R5"), swarm, "R5").sign(
            MissionSpec(replace(rescue, id="robotsigned"), speed=SPEED))
        forged: list[tuple[str, bytes]] = []  # encoded once: the answers go out at once
        lock = threading.Lock()

        def forge(*specs: MissionSpec) -> None:
            with lock:
                forged.extend((keys.spec(s.mission.id), codec.encode(codec.envelope(s, "tool", 1, 0.0))) for s in specs)

        forge(*flood, own)

        def answer(_key: str, _payload: bytes | None) -> list[tuple[str, bytes]]:
            with lock:  # a rotating order: each kind of forgery comes first now and then (and is logged)
                k = len(answered) % len(forged)
                answered.append(len(forged))
                return forged[k:] + forged[:k]

        answer_specs(liar, keys, "R5", answer)
        token = liar.declare_token(keys.alive("R5"))
        spec = ctl.start(rescue)
        assert spec.seal is not None
        # what R5 makes of the real, sealed spec: another mission under the operator's seal, and a stop
        forge(replace(spec, mission=replace(rescue, id="stolenseal")), replace(spec, stopped=True))

        flapper = flap_token(liar, keys.alive("R5"), token, stop)  # every robot re-reads the specs of R5
        summary = ctl.follow(rescue.id, timeout=240, started_at=spec.started_at)
        assert summary["complete"] and summary["outcome"] == "complete", summary
        # the work was really done: the mission took at least its longest sub-task
        assert summary["mission_s"] >= max(s.duration_s for s in rescue.subtasks), summary
        assert {mid for mid, _ in ctl.claims(timeout=2.0)} == {rescue.id}  # no robot claimed a forged mission
        # R5 was asked (and answered) again and again; every robot counted drops for what it sent, and
        # logged each kind of forgery (refused by its seal) now and then
        reasons = ("it is not signed", f"signed by R5.{swarm}, not by the supervisor or an operator",
                   "does not match its content (signed by operator")
        deadline = time.monotonic() + 120
        while True:
            dropped = {r: s.dropped for r, s in ctl.statuses(timeout=2.0).items() if r in ROBOTS}
            log = (tmp_path / "peer.log").read_text()
            if (len(answered) >= 3 and len(dropped) == len(ROBOTS) and min(dropped.values()) >= FLOOD + 1
                    and all(why in log for why in reasons)):
                break
            assert time.monotonic() < deadline, (answered, dropped, [why in log for why in reasons])
            time.sleep(0.2)
    finally:
        stop.set()
        if flapper is not None:
            flapper.join(timeout=30)
        liar.close()
        op.close()
        peer.stop()
    log = (tmp_path / "peer.log").read_text()
    # nobody ran a forged mission: no claim, plan or record of one (the tool's claims come from the robots)
    for mid in ("flood0", "robotsigned", "stolenseal"):
        assert f"mission {mid} complete" not in log and f"initial plan of {mid}" not in log, mid
    assert "initial plan of rescue" in log and "mission rescue stopped" not in log
    assert "exceeds" not in log and "cannot encode" not in log  # the utility message always encoded
    # logged at a bounded rate: far fewer lines than drops (one line a second for all forged specs)
    lines = [ln for ln in log.splitlines() if "mission spec" in ln and "refused" in ln]
    assert len(lines) < min(dropped.values()), (len(lines), dropped)


def test_in_plain_mode_one_robot_s_flood_of_relayed_missions_is_not_taken_and_the_rescue_completes() -> None:
    """The same attack without ``--secure`` (nothing authenticates a name): R5's token, flapped by a
    plain ``zenoh.open``-like session of the test, answers every re-read with the 17 x 256-sub-task
    missions in R5's own name and in the tool's.  One robot's relay is not enough (``liars + 1``
    relayers), a relay in a tool's name is refused and counted; the rescue completes."""
    from ubswarm_mesh.hal.kinematic import KinematicHal
    from ubswarm_mesh.mesh.net import open_loopback_mesh
    from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy

    fleet, rescue = load_fleet(PAPER), load_mission(RESCUE)
    clock = ScaledClock(SPEED, epoch=0.0)
    mesh = open_loopback_mesh(len(ROBOTS) + 2)
    keys = Keys("plainflood")
    proxies = []
    stop = threading.Event()
    flapper: threading.Thread | None = None
    try:
        for i, rid in enumerate(ROBOTS):
            r = fleet.robot(rid)
            p = RobotProxy(r, mesh[i], KinematicHal(r, clock, seed=i), clock,
                           ProxyOptions(swarm="plainflood", status_hz=5, lease_s=1.0), fleet=fleet)
            p.start()
            proxies.append(p)
        ctl, liar = MissionControl(mesh[len(ROBOTS)], keys, clock), mesh[len(ROBOTS) + 1]
        assert ctl.wait_for_peers(30, n=len(ROBOTS))
        st = rescue.subtasks[0]
        flood = [MissionSpec(replace(rescue, id=f"flood{i}", subtasks=tuple(replace(st, id=f"s{j}")
                                                                          for j in range(MAX_SUBTASKS))),
                             started_at=0.0, speed=SPEED) for i in range(FLOOD)]
        answered: list[int] = []
        replies = [(keys.spec(s.mission.id), codec.encode(codec.envelope(s, origin, 1, 0.0)))
                   for s in flood for origin in ("R5", "tool")]  # encoded once: the answers go out at once

        def answer(_key: str, _payload: bytes | None) -> list[tuple[str, bytes]]:
            answered.append(1)
            return replies

        answer_specs(liar, keys, "R5", answer)
        token = liar.declare_token(keys.alive("R5"))
        spec = ctl.start(rescue)

        flapper = flap_token(liar, keys.alive("R5"), token, stop)  # every robot re-reads the specs of R5
        summary = ctl.follow(rescue.id, timeout=240, started_at=spec.started_at)
        assert summary["complete"] and summary["outcome"] == "complete", summary
        assert summary["mission_s"] >= max(s.duration_s for s in rescue.subtasks), summary
        deadline = time.monotonic() + 60
        while not (len(answered) >= 3 and all(p.refusals["origin"] >= FLOOD for p in proxies)):
            assert time.monotonic() < deadline, (len(answered), [p.refusals for p in proxies], proxies[0].drops.snapshot())
            time.sleep(0.1)
        for p in proxies:
            assert set(p.coord.runs) == {rescue.id}, sorted(p.coord.runs)  # no flood mission taken
            assert p.drops.snapshot().count(source=keys.spec_all) >= FLOOD  # counted under one source
            p.coord.utility_message()  # and it encodes
    finally:
        stop.set()
        if flapper is not None:
            flapper.join(timeout=30)
        for p in proxies:
            p.stop()
        mesh.close()
