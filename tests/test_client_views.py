"""The client's pure views: robots folded with staleness, missions from specs, claims and records."""

from __future__ import annotations

from ubswarm_mesh.client.views import MissionInfo, RobotTable, missions_from
from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.wire.messages import (
    Claim,
    ClaimState,
    DeviceReport,
    Devices,
    DeviceState,
    HandOver,
    HeldClaim,
    MissionSpec,
    Mode,
    Outcome,
    Record,
    RobotState,
    Status,
)

from .meshproc import RESCUE


def status(rid: str, battery: float, held: tuple[HeldClaim, ...] = ()) -> Status:
    return Status(rid, RobotState.WORKING, 0.0, 0.0, 0.0, battery, 1.0, held=held, devices=(("cam", DeviceState.OK),))


def test_a_robot_silent_for_stale_s_is_stale_and_keeps_its_last_values() -> None:
    t = RobotTable(stale_s=3.0)
    t.apply(status("R1", 2000.0, (HeldClaim("m", "detect", 2),)), now=100.0)
    t.presence("R1", True)
    fresh = t.view(101.0)["R1"]
    assert not fresh.stale and fresh.battery_mah == 2000.0 and fresh.holdings == (HeldClaim("m", "detect", 2),)
    silent = t.view(103.5)["R1"]
    assert silent.stale and silent.alive is True and silent.battery_mah == 2000.0 and silent.state is RobotState.WORKING
    t.apply(status("R1", 1990.0), now=104.0)
    assert not t.view(104.5)["R1"].stale
    t.presence("R1", False)  # its liveliness token went: stale at once
    gone = t.view(104.5)["R1"]
    assert gone.stale and gone.alive is False and gone.battery_mah == 1990.0


def test_devices_come_from_the_status_else_from_the_last_inventory() -> None:
    t = RobotTable()
    t.apply(Devices("R2", (DeviceReport("sonar", 7, "ultrasonic", "HC-SR04", DeviceState.ABSENT),)), now=1.0)
    r = t.view(1.0)["R2"]
    assert r.status is None and r.state is None and r.devices == (("sonar", DeviceState.ABSENT),)
    t.apply(status("R2", 100.0), now=2.0)
    assert t.view(2.0)["R2"].devices == (("cam", DeviceState.OK),)
    assert t.view(2.0)["R2"].inventory.devices[0].name == "sonar"


def test_missions_are_running_from_specs_and_finished_from_records() -> None:
    m = load_mission(RESCUE)
    spec = MissionSpec(m, Mode.DECENTRALIZED, 10.0, 50.0)
    claims = {("rescue", "navigate"): Claim("rescue", "navigate", ("R3",), 1.0, 1, ClaimState.DONE),
              ("rescue", "detect"): Claim("rescue", "detect", ("R5",), 1.0, 2)}
    rec = Record("old", "t", Mode.CENTRALIZED, Outcome.STOPPED, 5.0, 25.0, ("a", "b"),
                 (HandOver(6.0, "a", 1, ("R1",), ClaimState.HELD), HandOver(9.0, "a", 2, ("R2",), ClaimState.DONE)))
    again = Record("rescue", "human rescue", Mode.DECENTRALIZED, Outcome.COMPLETE, 1.0, 2.0, m.ids)
    old, running = missions_from({"rescue": spec}, claims, {"old": rec, "rescue": again})  # by id
    assert isinstance(running, MissionInfo) and running.id == "rescue" and running.running and not running.complete
    assert [(s.id, s.state, s.holders) for s in running.subtasks][:3] == [
        ("navigate", "done", ("R3",)), ("detect", "held", ("R5",)), ("grip", "unassigned", ())]
    assert running.done == 1 and running.total == 4 and running.duration_s is None
    assert old.outcome == "stopped" and not old.complete and old.duration_s == 20.0 and old.handovers == 1
    assert old.to_json() == {
        "id": "old", "mode": "centralized", "task": "t", "total": 2, "done": 1, "complete": False,
        "outcome": "stopped", "started_at": 5.0, "ended_at": 25.0, "duration_s": 20.0, "handovers": 1,
        "subtasks": [{"subtask": "a", "state": "done", "epoch": 2, "holders": ["R2"]},
                     {"subtask": "b", "state": "unassigned", "epoch": 0, "holders": []}]}
    assert missions_from({}, {}, {"old": rec}, mid="rescue") == []


def test_status_watch_and_mission_commands_are_built_on_the_client() -> None:
    import inspect

    from ubswarm_mesh.cli import mission, status, watch

    for mod in (status, watch, mission):
        src = inspect.getsource(mod)
        assert "client_of(" in src, mod.__name__
        assert "MissionControl" not in src and "open_session" not in src, f"{mod.__name__} has a client of its own"
