"""``ubswarm demo`` end to end in a subprocess: the timeline, the outcome and a report with real PNGs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def ubswarm(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ubswarm_mesh.cli.main", *args],
        cwd=cwd, capture_output=True, text=True, timeout=600,
    )


def png_pixels(path: Path) -> np.ndarray:
    import matplotlib.image as mpimg

    return np.asarray(mpimg.imread(path))


@pytest.mark.slow
def test_demo_writes_its_report_and_prints_the_handover(tmp_path: Path) -> None:
    out = tmp_path / "report"
    p = ubswarm("demo", "--out", str(out), cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "hand-over: detect from R3 to R5" in p.stdout
    assert "outcome: SUCCESS" in p.stdout
    assert "[" in p.stderr and "s]" in p.stderr  # progress while it ran
    run = json.loads((out / "run.json").read_text())
    assert run["summary"]["complete"] and run["summary"]["success"]
    assert run["faults"][0]["robot"] == "R3" and run["faults"][0]["device"] == "cam"
    assert set(run["trajectories"]) >= {"R1", "R2", "R3", "R4", "R5", "dummy"}
    for name in ("trajectories.png", "utilities.png"):
        img = png_pixels(out / name)
        assert img.shape[0] > 300 and img.shape[1] > 500
        # a drawn figure, not a blank canvas: many distinct colours, much non-white area
        flat = img[..., :3].reshape(-1, 3)
        assert len(np.unique((flat * 255).astype(np.uint8), axis=0)) > 50
        assert (flat.min(axis=1) < 0.9).mean() > 0.05


def test_demo_refuses_bad_input_with_one_line(tmp_path: Path) -> None:
    p = ubswarm("demo", "--mass", "-5", "--out", str(tmp_path / "x"), cwd=ROOT)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "--mass" in p.stderr
    p = ubswarm("demo", "--mode", "sideways", cwd=ROOT)
    assert p.returncode == 2 and "invalid choice" in p.stderr


@pytest.mark.slow
def test_demo_json_centralized_without_the_fault(tmp_path: Path) -> None:
    p = ubswarm("demo", "rescue", "--mode", "centralized", "--no-fault", "--json", "--seed", "1",
                "--out", str(tmp_path / "c"), cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads(p.stdout)
    assert s["mode"] == "centralized" and s["complete"] and s["success"]
    assert s["faults"] == [] and s["handovers"] == []
    assert s["real_time_factor"] > 1.0
    assert Path(s["report"]["run"]).is_file()


@pytest.mark.slow
def test_demo_with_a_hogging_liar_names_it_suspect_and_the_others_do_its_work(tmp_path: Path) -> None:
    p = ubswarm("demo", "rescue", "--no-fault", "--mass", "300", "--liar", "R5", "--behaviour", "hog", "--json",
                "--out", str(tmp_path / "h"), cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads(p.stdout)
    assert s["complete"] and s["success"], s
    # R5 won work it never did; every sub-task it held was handed over, and nothing is R5's finish
    assert s["handovers"] and all(h["from"] == "R5" and h["to"] != "R5" for h in s["handovers"]), s["handovers"]
    for rid in ("R1", "R2", "R3", "R4"):
        assert f"{rid}: R5 overran" in p.stderr, rid


def test_demo_liar_flags_go_together_and_name_a_robot(tmp_path: Path) -> None:
    for args in (("--liar", "R5"), ("--behaviour", "veto"), ("--liar", "R9", "--behaviour", "veto")):
        p = ubswarm("demo", *args, "--out", str(tmp_path / "x"), cwd=ROOT)
        assert p.returncode == 2 and p.stderr.strip().count("\n") == 0, p.stderr
        assert "--liar" in p.stderr, p.stderr
