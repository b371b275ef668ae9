"""keys.py is the one place keys are built, parsed and matched to the message they carry."""

import pytest

from ubswarm_mesh.errors import InvalidNameError
from ubswarm_mesh.keys import (
    Keys,
    harness_key,
    key_for,
    matches_key,
    rename_swarm,
    robot_of,
    swarm_of_key,
    writer_of,
)
from ubswarm_mesh.security.acl import acl_policy
from ubswarm_mesh.security.identity import Identity
from ubswarm_mesh.wire.messages import (
    Action,
    Bid,
    Claim,
    Command,
    Progress,
    RobotState,
    Round,
    Scan,
    Status,
)

K = Keys("demo")


def _status(rid: str) -> Status:
    return Status(rid, RobotState.IDLE, 0.0, 0.0, 0.0, 1000.0, 0.0)


@pytest.mark.parametrize(
    ("key", "body", "ok"),
    [
        (K.status("R1"), _status("R1"), True),
        (K.status("R1"), _status("R2"), False),  # speaks for another robot
        (K.utility("R1"), _status("R1"), False),  # the wrong record for the topic
        (K.scan("R3"), Scan("R3", 0.0, 0.0, 0.0, 0.0), True),
        (K.cmd("R2"), Command("R2", Action.STOP), True),
        (K.cmd("R2"), Command("R1", Action.STOP), False),
        (K.claim("m", "grip", "R1"), Claim("m", "grip", ("R1",), 1.0, 1), True),
        (K.claim("m", "grip", "R1"), Claim("m", "pull", ("R1",), 1.0, 1), False),
        (K.round("m", "grip", "R1"), Round("m", "grip", "R1", "crash", (), "R2", 2), True),
        (K.round("m", "grip", "R1"), Round("m", "grip", "R2", "crash", (), "R2", 2), False),  # caller != writer
        (K.progress("m"), Progress("m", ()), True),
        (K.progress("m"), Progress("other", ()), False),
        (K.bid("m", "grip", "R4"), Bid("R4", "m", "grip", 1.0, 1.0), True),
        (K.bid("m", "grip", "R4"), Bid("R5", "m", "grip", 1.0, 1.0), False),
        (K.robots("status"), _status("R1"), False),  # a wildcard is no key a message arrives on
        ("elsewhere/demo/robot/R1/status", _status("R1"), False),
    ],
)
def test_a_message_is_taken_only_on_the_key_it_belongs_to(key, body, ok):
    assert matches_key(key, body) is ok


def test_swarm_of_a_key_and_renaming_it():
    assert swarm_of_key(K.status("R1")) == "demo"
    assert swarm_of_key("ubswarm/*/robot/R1/status") is None
    assert swarm_of_key("other/demo/x") is None
    assert rename_swarm(K.status("R1"), "copy") == Keys("copy").status("R1")
    assert rename_swarm("foreign/key/x", "copy") == "foreign/key/x"
    assert rename_swarm(K.status("R1"), None) == K.status("R1")


def test_a_users_key_expression_is_relative_to_the_swarm_unless_absolute():
    assert K.expand("robot/*/status") == K.robots("status")
    assert K.expand("ubswarm/other/**") == "ubswarm/other/**"
    for bad in ("robot//status", "", "a b", "x?y"):
        with pytest.raises(InvalidNameError):
            K.expand(bad)


def test_the_acl_allows_a_robot_exactly_its_own_keys():
    pol = acl_policy("demo", [Identity("R1", "robot"), Identity("supervisor", "supervisor")])
    rules = {r["id"]: r["key_exprs"] for r in pol["rules"]}
    assert rules["robot:R1:put"] == [
        *(K.robot("R1", t) for t in ("status", "utility", "devices", "event", "scan", "team")),
        "ubswarm/demo/mission/*/claim/*/R1", "ubswarm/demo/mission/*/round/*/R1",
        "ubswarm/demo/mission/*/progress", "ubswarm/demo/mission/*/record",
    ]
    assert rules["supervisor-claims"] == ["ubswarm/demo/mission/*/claim/*/supervisor"]
    assert rules["no-hal"] == ["ubswarm/demo/robot/*/hal/**"]
    assert rules["command"] == ["ubswarm/demo/robot/*/cmd", "ubswarm/demo/mission/*/spec"]


def test_who_a_token_stands_for_and_a_foreign_one_is_nobody():
    assert K.alive_id(K.alive("R1")) == "R1" and K.alive_id(K.alive("supervisor")) == "supervisor"
    assert K.client_id(K.client("tool-1")) == "tool-1"
    for foreign in (Keys("other").alive("R1"), K.client("R1"), "ubswarm/demo/alive/a.b", "ubswarm/demo/alive", "x"):
        assert K.alive_id(foreign) is None
    assert K.client_id(K.alive("R1")) is None


def test_wildcards_over_robots():
    assert K.robots_all == "ubswarm/demo/robot/*/*" and K.robot_all("R1") == "ubswarm/demo/robot/R1/*"
    assert K.hal_all == "ubswarm/demo/robot/*/hal/**" and K.progress_all == "ubswarm/demo/mission/*/progress"


def test_who_wrote_a_claim_and_whose_topic_a_key_is():
    assert writer_of(K.claim("m", "s", "R2")) == "R2" and writer_of(K.round("m", "s", "supervisor")) == "supervisor"
    assert robot_of(K.status("R3")) == "R3" and robot_of(K.team("R3")) == "R3"
    for other in (K.status("R1"), K.spec("m"), K.hal("R1", "cam"), "x"):
        assert writer_of(other) is None
    for other in (K.claim("m", "s", "R2"), K.hal("R1", "cam"), K.alive("R1"), "x"):
        assert robot_of(other) is None


def test_a_harness_key_is_outside_every_swarm():
    assert harness_key("sync1a", "R1") == "ubswarm/_harness/sync1a/R1"
    assert harness_key("mesh2b", "ready", "*") == "ubswarm/_harness/mesh2b/ready/*"
    for bad in ((), ("a/b",)):
        with pytest.raises(ValueError):
            harness_key(*bad)


def test_a_command_is_published_on_its_targets_key_whoever_sends_it():
    cmd = Command("R4", Action.KILL)
    assert key_for(K, cmd, "tool") == key_for(K, cmd, "supervisor") == K.cmd("R4")
    with pytest.raises(ValueError, match="no key of its own"):
        key_for(K, object(), "tool")
