"""`ubswarm bench hal` end to end on a small load (figures are the bench's job, not asserted here)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from .meshproc import ROOT


def test_bench_hal_reports_both_round_trips_their_ratio_and_reads_per_second_as_json() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "hal", "--inproc", "--rounds", "20",
         "--seconds", "0.3", "--budget", "5000", "--json"],  # a loaded machine is slow, not late
        capture_output=True, text=True, timeout=180, cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["rounds"] == 20 and rep["robots"] == 5 and rep["processes"] is False
    assert 0 < rep["raw_p50_ms"] <= rep["raw_p99_ms"] and 0 < rep["hal_p50_ms"] <= rep["hal_p99_ms"]
    assert rep["ratio_p50"] == pytest.approx(rep["hal_p50_ms"] / rep["raw_p50_ms"], abs=0.002)
    assert rep["seq_reads_per_s"] > 0 and rep["par_reads_per_s"] > 0
    assert rep["failed_reads"] == 0 and rep["late_client"] == 0 and rep["late_robots"] == 0
    assert "alternating" in out.stderr  # progress on stderr


def test_bench_hal_refuses_bad_arguments() -> None:
    out = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "hal", "--rounds", "5"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "--rounds must be >= 10" in out.stderr
