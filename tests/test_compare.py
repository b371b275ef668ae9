"""``ubswarm compare``: grid files, feasibility, aggregation, and the command end to end in a subprocess.

The end-to-end tests run real rescues (every proxy a Zenoh peer on loopback,
pymunk robots behind the VirtualHal), each in its own spawned process.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_sim.run import compare as cmp

ROOT = Path(__file__).resolve().parent.parent
FLEET = ROOT / "deploy/fleets/paper.toml"
MISSION = ROOT / "sim/scenarios/rescue.toml"


def ubswarm(*args: str, cwd: Path = ROOT, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", *args],
                          cwd=cwd, capture_output=True, text=True, timeout=timeout)


def drawn(path: Path) -> bool:
    """A real figure: big enough, many colours, much non-white area."""
    import matplotlib.image as mpimg

    img = np.asarray(mpimg.imread(path))
    flat = img[..., :3].reshape(-1, 3)
    return (img.shape[0] > 300 and img.shape[1] > 500
            and len(np.unique((flat * 255).astype(np.uint8), axis=0)) > 30
            and (flat.min(axis=1) < 0.9).mean() > 0.03)


# --------------------------------------------------------------------------- pure parts
def test_the_shipped_grid_is_teams_of_one_to_five_starting_the_pull_with_one_robot() -> None:
    g = cmp.default_grid("rescue")
    fleet, mission, mpath, fpath = cmp.resolve(g)
    specs, notes = cmp.expand(g, fleet, mpath, fpath)
    assert sorted(len(t) for t in g.teams) == [1, 2, 3, 4, 5] and g.floor == 1
    assert all(cmp.infeasible_reason(fleet, mission, t, g.floor) is None for t in g.teams)
    assert cmp.infeasible_reason(fleet, mission, ("R5",)) is not None  # the mission's own floor: two pullers
    assert set(g.modes) == {"centralized", "decentralized"} and g.trials == 3
    assert len(specs) == 30 and not notes
    assert [s.seed for s in specs[:3]] == [0, 1, 2]  # trial k: seed + k, the same in every setting
    assert {s.seed for s in specs if s.trial == 1} == {1}


def test_feasibility_needs_a_camera_and_two_arms_for_the_pull() -> None:
    fleet, mission = load_fleet(FLEET), load_mission(MISSION)
    assert cmp.infeasible_reason(fleet, mission, ("R1", "R2", "R3")) is None
    why = cmp.infeasible_reason(fleet, mission, ("R1", "R2"))
    assert why is not None and "camera" in why
    why = cmp.infeasible_reason(fleet, mission, ("R3", "R5"))
    assert why is not None and why.startswith("pull needs 2") and "only R5" in why


def test_grid_file_errors_name_the_file_and_the_entry(tmp_path: Path) -> None:
    bad = tmp_path / "g.toml"
    bad.write_text('[compare]\nteams = ["R1,R2,R3"]\ntrials = "three"\n')
    with pytest.raises(ConfigError, match=r"g\.toml: \[compare\] trials"):
        cmp.load_grid(bad)
    bad.write_text('[compare]\nteams = ["R1,R2,R3"]\nfaults = ["flood"]\n')
    with pytest.raises(ConfigError, match="flood"):
        cmp.load_grid(bad)
    bad.write_text('[compare]\nteams = ["R1,,R3"]\n')
    with pytest.raises(ValueError, match="empty robot name"):
        cmp.load_grid(bad)
    bad.write_text("[compare\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        cmp.load_grid(bad)
    bad.write_text('[compare]\nscenario = "mapping"\nteams = ["M1"]\n')
    with pytest.raises(ConfigError, match="ubswarm compare mapping"):
        cmp.load_grid(bad, "rescue")


def test_supervisor_fault_only_in_centralized_runs() -> None:
    plans = (cmp.FaultPlan("none"), cmp.FaultPlan("supervisor"), cmp.FaultPlan("supervisor+camera"))
    g = cmp.Grid("rescue", teams=(("R1", "R2", "R3"),), faults=plans, trials=2)
    fleet = load_fleet(FLEET)
    specs, notes = cmp.expand(g, fleet, str(MISSION), str(FLEET))
    assert sorted({(s.mode, s.fault.name) for s in specs}) == [
        ("centralized", "none"), ("centralized", "supervisor"), ("centralized", "supervisor+camera"),
        ("decentralized", "none")]
    assert len(specs) == 8 and len(notes) == 1 and "centralized" in notes[0]
    mission = load_mission(MISSION)
    both, note = cmp.faults_for(plans[2], fleet, mission, ("R1", "R2", "R3"))
    assert [(f.t, f.robot, f.kind, f.device) for f in both] == [
        (60.0, "supervisor", "kill", ""), (100.0, "R3", "cover", "cam")] and not note
    moved, _ = cmp.faults_for(cmp.FaultPlan("camera"), fleet, mission, ("R1", "R2", "R5"))
    assert [(f.robot, f.device) for f in moved] == [("R5", "cam")]  # R3 not in the team: its camera robot
    none, note = cmp.faults_for(cmp.FaultPlan("camera"), fleet, mission, ("R1", "R2"))
    assert none == [] and "no camera" in note
    with pytest.raises(ValueError, match="no robot 'R9'"):
        cmp.expand(cmp.Grid("rescue", teams=(("R1", "R9"),)), fleet, str(MISSION), str(FLEET))


def test_team_utility_is_a_time_weighted_mean() -> None:
    pts = [{"t": 0.0, "team": 2.0}, {"t": 10.0, "team": 4.0}]
    assert cmp.team_utility_mean(pts, 20.0) == pytest.approx(3.0)
    assert cmp.team_utility_mean(pts, 10.0) == pytest.approx(2.0)
    assert cmp.team_utility_mean([], 5.0) == 0.0


def test_aggregate_counts_successes_and_keeps_infeasible_rows() -> None:
    def rec(team: str, trial: int, ok: bool, t: float | None) -> dict[str, object]:
        return {"team": team, "mode": "centralized", "fault": "camera", "mass_g": 800.0, "trial": trial,
                "status": "ok", "success": ok, "completion_time_s": t, "pulled_m": 2.5 if ok else 0.4,
                "team_utility_mean": 10.0 + trial, "wall_s": 3.0}

    records = [rec("A", 1, True, 200.0), rec("A", 2, True, 220.0), rec("A", 3, False, None),
               {"team": "B", "mode": "centralized", "fault": "camera", "mass_g": 800.0, "trial": 1,
                "status": "infeasible", "reason": "pull needs 2 robots", "success": False,
                "completion_time_s": None}]
    rows = cmp.aggregate(records)
    a, b = rows
    assert (a["successes"], a["trials"], a["completed"]) == (2, 3, 2)
    assert a["completion_time_mean_s"] == pytest.approx(210.0)
    assert a["completion_time_sd_s"] == pytest.approx(14.1421, abs=1e-3)
    assert a["team_utility_mean"] == pytest.approx(12.0)
    assert b["status"] == "infeasible" and b["successes"] == 0
    lines = cmp.table_lines(rows, "rescue")
    assert lines[0].split()[:3] == ["team", "mode", "fault"]
    assert any("210.0 ± 14.1" in ln and "2/3" in ln for ln in lines)
    assert any("infeasible [1]" in ln for ln in lines) and lines[-1].startswith("[1] B: infeasible")


def test_mode_difference_is_paired_by_seed_with_a_95_percent_interval() -> None:
    def rec(mode: str, seed: int, t: float | None) -> dict[str, object]:
        return {"team": "A", "mode": mode, "fault": "none", "mass_g": 300.0, "seed": seed, "status": "ok",
                "success": t is not None, "completion_time_s": t}

    records = [rec("centralized", 0, 200.0), rec("decentralized", 0, 210.0),
               rec("centralized", 1, 250.0), rec("decentralized", 1, 270.0),
               rec("centralized", 2, 300.0), rec("decentralized", 2, None),  # unpaired: left out
               rec("decentralized", 3, 999.0)]
    (d,) = cmp.mode_differences(records)
    assert d["pairs"] == 2 and d["diff_mean_s"] == pytest.approx(15.0)
    assert d["diff_ci95_s"] == pytest.approx(12.706 * 7.0711 / 2 ** 0.5, rel=1e-3)  # t(1) * sd / sqrt(n)
    (line,) = cmp.difference_lines([d])
    assert "+15.0 ± 63.5 s" in line and "2 seeds" in line


# --------------------------------------------------------------------------- the command
@pytest.mark.parametrize("args, words", [
    (["--teams", "R1,R9"], "R9"),
    (["--teams", ""], "empty team"),
    (["--teams", "R1,,R2"], "empty robot name"),
    (["--trials", "0"], "--trials"),
    (["--floor", "-1"], "--floor"),
    (["--faults", "flood"], "flood"),
    (["--supervisor-at", "-1"], "--supervisor-at"),
    (["--modes", "sideways"], "sideways"),
    (["--masses", "800,-3"], "--masses"),
    (["--jobs", "0"], "--jobs"),
    (["--grid", "/nonexistent/grid.toml"], "grid.toml"),
])
def test_compare_refuses_bad_input_with_one_line(args: list[str], words: str, tmp_path: Path) -> None:
    p = ubswarm("compare", "rescue", *args, "--out", str(tmp_path / "x"), timeout=120)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert p.stderr.strip().count("\n") == 0 and words in p.stderr, p.stderr
    assert not (tmp_path / "x").exists()


def test_compare_refuses_a_broken_grid_file(tmp_path: Path) -> None:
    g = tmp_path / "grid.toml"
    g.write_text('[compare]\nteams = ["R1,R2,R3"]\ntrials = -1\n')
    p = ubswarm("compare", "rescue", "--grid", str(g), timeout=120)
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0 and "trials" in p.stderr, p.stderr


@pytest.mark.slow
def test_compare_rescue_tiny_grid_prints_the_table_and_writes_json_and_pngs(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    grid = tmp_path / "tiny.toml"
    grid.write_text(f'[compare]\nmission = "{MISSION}"\nteams = ["R1,R2,R5", "R2,R3,R5", "R3,R5"]\n'
                    'modes = ["centralized", "decentralized"]\ntrials = 1\nfaults = ["none"]\nseed = 0\n')
    p = ubswarm("compare", "rescue", "--grid", str(grid), "--jobs", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    lines = p.stdout.splitlines()
    assert lines[0].split()[:4] == ["team", "mode", "fault", "mass"] and "completion" in lines[0]
    rows = [ln for ln in lines if ln.startswith(("R1,R2,R5 ", "R2,R3,R5 ", "R3,R5 "))]
    assert len(rows) == 6
    assert sum("infeasible" in r for r in rows) == 2  # R3,R5 has one arm robot: not run
    assert "[6/6]" in p.stderr and "ETA" in p.stderr  # progress
    doc = json.loads((out / "compare.json").read_text())
    runs = doc["runs"]
    assert len(runs) == 6 and len(doc["groups"]) == 6
    ran = [r for r in runs if r["status"] == "ok"]
    assert len(ran) == 4 and len({r["pid"] for r in ran}) == 4  # every run in its own process
    for r in ran:  # the table says what the runs did
        row = next(x for x in rows if x.startswith(r["team"] + " ") and f" {r['mode']} " in x)
        assert row.split()[-2:] == [f"{int(r['success'])}/1", "1"]
        group = next(g for g in doc["groups"] if (g["team"], g["mode"]) == (r["team"], r["mode"]))
        assert group["pulled_m_mean"] == pytest.approx(r["pulled_m"], abs=1e-3)
        assert f"{group['pulled_m_mean']:.2f} ± 0.00" in row and f"{r['team_utility_mean']:.2f}" in row
        if r["success"]:  # a real rescue: the dummy was pulled its 2.5 m (or into the goal) after search, detection and grip
            assert (r["pulled_m"] >= 2.5 or r["dummy_in_goal"]) and r["pulled_m"] > 2.0 and r["completion_time_s"] > 100
            assert f"{r['completion_time_s']:.1f} ± 0.0" in row
            assert r["pullers"] >= 2 and group["pullers_mean"] == r["pullers"]  # the mission's floor: two
        else:
            assert r["completion_time_s"] is None
    assert any(r["success"] for r in ran)
    assert drawn(out / "time.png") and drawn(out / "success.png") and drawn(out / "pullers.png")


@pytest.mark.slow
def test_compare_rescue_supervisor_dies_then_the_proxies_auction_the_camera_fault(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    p = ubswarm("compare", "rescue", "--teams", "R1,R2,R3,R4,R5", "--modes", "centralized,decentralized",
                "--trials", "1", "--seed", "1", "--faults", "camera,supervisor+camera", "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr[-3000:]
    doc = json.loads(p.stdout)
    assert any("centralized" in n for n in doc["notes"])  # supervisor+camera skipped in decentralized mode
    runs = {(r["mode"], r["fault"]): r for r in doc["runs"]}
    assert set(runs) == {("centralized", "camera"), ("decentralized", "camera"), ("centralized", "supervisor+camera")}
    dead = runs[("centralized", "supervisor+camera")]
    assert [(round(f["t"]), f["robot"], f["action"]) for f in dead["faults_applied"]] == [
        (60, "supervisor", "kill"), (100, "R3", "cover")]
    # with the supervisor alive it re-plans (no auction); once it is dead the proxies auction detect
    assert runs[("centralized", "camera")]["auctions"] == 0
    assert dead["auctions"] >= 1
    assert any(h["subtask"] == "detect" and h["from"] == "R3" for h in dead["handovers"])
    assert dead["success"] and dead["pulled_m"] >= 2.5 and dead["completion_time_s"] > 100.0


@pytest.mark.slow
def test_compare_mapping_prints_coverage_and_wall_error(tmp_path: Path) -> None:
    out = tmp_path / "map"
    p = ubswarm("compare", "mapping", "--teams", "M1,M2,M3", "M1,M9", "--modes", "decentralized", "--trials", "1",
                "--max-time", "60", "--out", str(out))
    assert p.returncode == 2 and "M9" in p.stderr  # a robot the mapping fleet lacks
    p = ubswarm("compare", "mapping", "--teams", "M1,M2,M3", "--modes", "decentralized", "--trials", "1",
                "--max-time", "60", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    assert "time to 90 %" in p.stdout and "wall error" in p.stdout
    (run,) = json.loads((out / "compare.json").read_text())["runs"]
    assert run["sim_time_s"] == pytest.approx(60.0, abs=0.11) and 0 < run["coverage"] < 1
    row = next(ln for ln in p.stdout.splitlines() if ln.startswith("M1,M2,M3 "))
    assert f"{run['coverage']:.0%}" in row and f"{run['wall_error_mean_m'] * 100:.1f}" in row
    assert drawn(out / "wall-error.png")
    assert (out / "time.png").stat().st_size > 10_000  # no bar in 60 s: 90 % was not reached
