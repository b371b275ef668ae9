"""`ubswarm plan` on the shipped rescue mission and paper fleet, and its one-line errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from ubswarm_mesh.cli.main import main
from ubswarm_mesh.kb.loader import load_fleet, load_mission
from ubswarm_mesh.kb.model import DeviceClass
from ubswarm_mesh.planner import plan

ROOT = Path(__file__).resolve().parents[1]
FLEET = str(ROOT / "deploy/fleets/paper.toml")
MISSION = str(ROOT / "sim/scenarios/rescue.toml")


def test_table_shows_every_assignment(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", "--fleet", FLEET, "--mission", MISSION]) == 0
    out = capsys.readouterr().out
    expected = plan(load_fleet(FLEET), load_mission(MISSION))
    assert expected.assignments
    for a in expected.assignments:
        assert any(line.split()[:2] == [a.robot, a.subtask] for line in out.splitlines())
    assert f"team utility: {expected.team_utility:.4g}" in out
    assert f"optimal team size: {expected.team_size}" in out


def test_json_with_a_failure(capsys: pytest.CaptureFixture[str]) -> None:
    fleet, mission = load_fleet(FLEET), load_mission(MISSION)
    first = plan(fleet, mission)
    victim = first.assignments[0].robot
    at = first.assignments[0].start + 1.0
    assert main(["plan", "--fleet", FLEET, "--mission", MISSION, "--fail", victim,
                 "--at", str(at), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["failed"] == [victim] and doc["at"] == at
    assert doc["initial"]["team_utility"] == pytest.approx(first.team_utility)
    moved = {m["subtask"]: m for m in doc["reassignments"]}
    assert first.assignments[0].subtask in moved
    for m in moved.values():
        assert victim not in m["to"]
    for a in doc["assignments"]:
        assert {"robot", "subtask", "utility", "start", "end"} <= set(a)
        assert a["robot"] != victim or a["end"] <= at


def test_rescue_demo_r3_searches_and_its_work_moves_when_its_camera_fails(
        capsys: pytest.CaptureFixture[str]) -> None:
    """The shipped files make the paper's rescue: R3 (camera) searches and detects, arm robots
    grip and pull, and at the scenario's fault (R3's camera, t = 100 s) R3's unfinished work
    goes to the other camera robot and the rest of the team."""
    mission = load_mission(MISSION)
    fault = dict(mission.param("fault"))  # type: ignore[arg-type]
    victim, at = str(fault["robot"]), float(fault["at"])
    assert victim == "R3"
    assert main(["plan", "--mission", MISSION, "--fail", victim, "--at", f"{at:g}",
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    fleet = load_fleet(FLEET)
    first = doc["initial"]
    assert first["complete"] and doc["complete"]

    def holders(p: dict[str, Any], sid: str) -> set[str]:
        return {a["robot"] for a in p["assignments"] if a["subtask"] == sid}

    assert holders(first, "detect") == {victim} and holders(first, "navigate") == {victim}
    for sid in ("grip", "pull"):
        assert holders(first, sid) and victim not in holders(first, sid)
        assert all(fleet.robot(r).has(DeviceClass.ARM) for r in holders(first, sid))
    assert len(holders(first, "pull")) == mission.subtask("pull").robots == 2
    detect = next(a for a in first["assignments"] if a["subtask"] == "detect")
    assert detect["start"] < at < detect["end"]  # the camera fails mid-detection

    unfinished = {a["subtask"] for a in first["assignments"]
                  if a["robot"] == victim and a["end"] > at}
    assert "detect" in unfinished
    moved = {m["subtask"]: m for m in doc["reassignments"]}
    assert unfinished <= set(moved)
    for sid in unfinished:
        after = holders(doc, sid)
        assert after and victim not in after and moved[sid]["to"] == sorted(after)
    new_detect = holders(doc, "detect")
    assert all(fleet.robot(r).has(DeviceClass.CAMERA) for r in new_detect)
    assert new_detect == {"R5"}  # the paper's other camera robot
    for a in doc["assignments"]:
        assert a["robot"] != victim or a["end"] <= at


def test_grow_sum_is_still_available(capsys: pytest.CaptureFixture[str]) -> None:
    fleet, mission = load_fleet(FLEET), load_mission(MISSION)
    assert main(["plan", "--fleet", FLEET, "--mission", MISSION, "--grow", "sum", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["team_utility"] == pytest.approx(plan(fleet, mission, grow="sum").team_utility)
    assert main(["plan", "--fleet", FLEET, "--mission", MISSION, "--json"]) == 0
    default = json.loads(capsys.readouterr().out)
    assert default == plan(fleet, mission, grow="best").to_dict()


def test_fleet_defaults_to_the_one_the_mission_names(capsys: pytest.CaptureFixture[str]) -> None:
    mission = load_mission(MISSION)
    if mission.fleet is None:
        pytest.fail("the shipped rescue mission should name its fleet")
    assert main(["plan", "--mission", MISSION, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["team_utility"] == pytest.approx(plan(load_fleet(FLEET), mission).team_utility)


@pytest.mark.parametrize("argv, needle", [
    (["--mission", "no/such/mission.toml"], "no/such/mission.toml"),
    (["--mission", MISSION, "--fleet", FLEET, "--fail", "R99"], "R99"),
    (["--mission", MISSION, "--fleet", FLEET, "--at", "-3"], "--at"),
    (["--mission", MISSION, "--fleet", FLEET, "--at", "nan"], "--at"),
])
def test_bad_input_is_one_line_and_exit_2(argv: list[str], needle: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_bad_toml_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission\nid = 'x'\n")
    assert main(["plan", "--mission", str(bad), "--fleet", FLEET]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bad.toml" in err


def test_small_files_written_here(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fleet = tmp_path / "f.toml"
    fleet.write_text("""
[fleet]
name = "two"

[[robot]]
id = "A"
board = "uno"
battery_mah = 2000
pose = [0, 0]
  [[robot.device]]
  name = "wheels"
  kind = "servo"
  pins = [5]
  current_ma = 200

[[robot]]
id = "B"
board = "uno"
battery_mah = 1000
pose = [3, 4]
  [[robot.device]]
  name = "wheels"
  kind = "servo"
  pins = [5]
  current_ma = 200
""")
    mission = tmp_path / "m.toml"
    mission.write_text("""
[mission]
id = "go"
budget_s = 100

[[subtask]]
id = "a"
work = ["navigation"]
duration_s = 60
location = [0, 0]

[[subtask]]
id = "b"
work = ["navigation"]
duration_s = 60
location = [3, 4]
""")
    assert main(["plan", "--fleet", str(fleet), "--mission", str(mission), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["complete"] and doc["team_size"] == 2  # 60 + 60 s exceed one robot's 100 s
    assert {(a["robot"], a["subtask"]) for a in doc["assignments"]} == {("A", "a"), ("B", "b")}
