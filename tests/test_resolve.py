"""One rule picks the mission and the fleet every command runs (kb.resolve)."""

from pathlib import Path

import pytest

from tests.test_kb import FLEET, MISSION
from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb import load_fleet, load_mission, resolve
from ubswarm_sim.scenarios import FOLDER

ROOT = Path(__file__).resolve().parents[1]


def test_a_shipped_scenario_by_name_runs_on_the_fleet_it_names(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # found next to the mission's folder and above, not through cwd
    r = resolve("rescue", scenarios=FOLDER)
    assert r.mission.id == "rescue" and r.mission_path == (ROOT / "sim" / "scenarios" / "rescue.toml").resolve()
    assert r.fleet_path == (ROOT / "deploy" / "fleets" / "paper.toml").resolve() and r.fleet.name == "paper"


def test_a_mission_file_finds_its_fleet_above_it_then_in_cwd_then_in_roots(tmp_path, monkeypatch):
    (tmp_path / "m" / "deep").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    mission = tmp_path / "m" / "deep" / "m.toml"
    mission.write_text(MISSION)
    (tmp_path / "elsewhere" / "lab.toml").write_text(FLEET)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match="not found next to the mission"):
        resolve(mission)
    assert resolve(mission, roots=(tmp_path / "elsewhere",)).fleet_path == tmp_path / "elsewhere" / "lab.toml"
    assert resolve(str(mission), cwd=tmp_path / "elsewhere").fleet.name == "lab"
    (tmp_path / "m" / "lab.toml").write_text(FLEET)  # above the mission: it comes first
    assert resolve(mission, roots=(tmp_path / "elsewhere",)).fleet_path == tmp_path / "m" / "lab.toml"


def test_given_values_and_files_are_taken_as_they_are_and_always_checked(tmp_path):
    (tmp_path / "lab.toml").write_text(FLEET)
    (tmp_path / "m.toml").write_text(MISSION)
    fleet, mission = load_fleet(tmp_path / "lab.toml"), load_mission(tmp_path / "m.toml")
    r = resolve(mission, fleet)
    assert (r.fleet, r.mission) == (fleet, mission) and r.mission_path == tmp_path / "m.toml"
    other = tmp_path / "other.toml"
    other.write_text(FLEET.replace('id = "R2"', 'id = "R7"'))
    with pytest.raises(ConfigError, match="R2"):
        resolve(tmp_path / "m.toml", other)


def test_an_unknown_scenario_name_lists_the_shipped_ones_and_a_bare_name_needs_a_folder():
    with pytest.raises(ConfigError, match=r"no scenario 'nosuch' in .*scenarios \(one of mapping-exp1, "
                                          r"mapping-exp2, rescue\); name a mission file"):
        resolve("nosuch", scenarios=FOLDER)
    with pytest.raises(ConfigError, match="'rescue' is not a mission file"):
        resolve("rescue")
