"""``ubswarm bench sim`` smoke run: small, but every figure is produced by real runs over the mesh.

A benchmark, not a timed test: the targets' pass/fail is printed, never asserted.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def ubswarm(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_bench_sim_smoke_produces_every_figure() -> None:
    p = ubswarm("bench", "sim", "--max-time", "30", "--trials", "1", "--teams", "R1,R2,R3", "R2,R3,R5",
                "--sweep", "2", "--json")
    assert p.returncode == 0, p.stderr[-3000:]
    doc = json.loads(p.stdout)
    rtf, grid, targets = doc["rtf"], doc["grid"], doc["targets"]
    assert rtf["robots"] == 5 and rtf["sim_time_s"] == pytest.approx(30.0, abs=0.11)
    assert rtf["rtf"] > 0 and rtf["physics_only_rtf"] > 0 and rtf["overhead_x"] > 0
    assert rtf["rtf"] == pytest.approx(rtf["sim_time_s"] / rtf["wall_s"], rel=0.02)
    assert len(rtf["cpus"].split(",")) == 1  # pinned to one CPU
    assert rtf["cpu_s"] > 0 and rtf["cpu_rtf"] == pytest.approx(rtf["sim_time_s"] / rtf["cpu_s"], rel=0.02)
    assert set(rtf["split_s"]) >= {"physics_s", "robots_s", "barrier_s"}
    assert (grid["teams"], grid["modes"], grid["trials"], grid["runs"]) == (2, 2, 1, 4)
    assert grid["wall_s"] > 0 and grid["errors"] == 0 and grid["run_wall_mean_s"] > 0
    assert set(targets) == {"real-time factor", "4-run grid wall time"}
    for t in targets.values():
        assert isinstance(t["pass"], bool) and t["value"] > 0
    sweep = doc["sweep"]  # the first 2 of the sweep's runs (2 teams x 2 modes x {none, camera} per seed)
    assert (sweep["runs"], sweep["seeds"], sweep["faults"], sweep["errors"]) == (2, "0-0", "none", 0)
    assert sweep["wall_s"] > 0 and "seed sweep of 2 runs" in p.stderr
    # both teams can pull their mass (two or more pullers); 30 s is too short for any to succeed
    assert (sweep["able_runs"], sweep["able_successes"], sweep["in_goal"]) == (2, 0, 0)
    assert len(sweep["failed"]) == sweep["runs"] - sweep["successes"] == 2
    assert targets["real-time factor"]["target"] == 150 and targets["4-run grid wall time"]["target"] == 60
    assert "five-robot rescue" in p.stderr  # progress


@pytest.mark.parametrize("flag", ["--trials", "--sweep"])
def test_bench_sim_refuses_bad_input(flag: str) -> None:
    p = ubswarm("bench", "sim", flag, "0")
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0 and flag in p.stderr, p.stderr


def test_bench_sim_help_describes_the_shipped_grid_as_its_file_says() -> None:
    import tomllib

    from ubswarm_mesh.bench.sim import describe, grid_summary, sweep_summary

    path = Path(__file__).resolve().parents[1] / "sim" / "grids" / "compare-rescue.toml"
    g = tomllib.loads(path.read_text())["compare"]
    summary = grid_summary()
    runs = len(g["teams"]) * len(g["modes"]) * g["trials"] * len(g["masses"]) * len(g["faults"])
    assert summary.startswith(f"{len(g['teams'])} teams x {len(g['modes'])} modes x {g['trials']} trials")
    assert f"= {runs} runs" in summary and f"floor {g['floor']}" in summary
    assert summary in describe() and "{" not in describe().replace("{none, plus camera when the grid lists it}", "")
    two = grid_summary({"teams": ["R1", "R2"], "modes": ["centralized"], "trials": 2, "masses": [300, 800],
                        "faults": ["none", "camera"]})
    assert two == "2 teams x 1 modes x 2 trials x 2 masses x 2 faults = 16 runs, fault: none, camera"
    sweep = "faults none, camera" if "camera" in g["faults"] else "faults none ="
    assert sweep in sweep_summary() and sweep_summary() in describe()
    assert sweep_summary({"teams": ["R1"], "modes": ["centralized", "decentralized"], "faults": ["supervisor"]}) == (
        "1 teams x 2 modes x faults none = 2 runs a seed")  # the sweep takes no fault but the camera's
