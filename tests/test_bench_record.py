"""`ubswarm bench record` runs end to end at a tiny size: every phase delivers every message and the table says so."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ubswarm_mesh.bench.record import TARGET_RATE, RecordBenchReport, paced_met

ROOT = Path(__file__).resolve().parent.parent


def test_bench_record_small_run_loses_nothing_and_reports_the_target() -> None:
    p = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "record", "--messages", "2000",
                        "--max-time", "5", "--json"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout)
    z = r["zenoh"]
    for phase in ("raw", "recorder_json", "recorder_json_paced", "recorder_raw"):
        assert z[phase]["lost"] == 0 and z[phase]["rate"] > 0, (phase, z[phase])
    assert z["recorder_json"]["in_file"] == 2000
    pub = z["recorder_json_paced"]["publisher"]  # held to the target rate: 2000 messages take 40 ms at least
    assert pub["seconds"] >= 2000 / 50_000
    mix = r["mix"]
    assert mix["robots"] == 5 and mix["by_type"]["status"] > 0 and mix["mb_per_robot_hour"] > 0
    assert mix["raw_bytes"] < mix["wire_bytes"]  # compressed chunks
    assert r["writer"]["json"]["rate"] > 0 and r["writer"]["raw"]["rate"] > 0
    # the table a person reads states the target and its verdict on the paced phase
    rep = RecordBenchReport(r["params"], {k: v for k, v in r.items() if k not in ("bench", "params")})
    verdict = "met" if paced_met(z["recorder_json_paced"]) else "MISSED"
    assert f"target {TARGET_RATE} msg/s on one core without loss (JSON recorder, paced): {verdict}" in rep.table()


def test_the_paced_target_needs_nothing_lost_and_a_rate_within_two_percent_of_it() -> None:
    assert paced_met({"lost": 0, "rate": 0.98 * TARGET_RATE})
    assert not paced_met({"lost": 0, "rate": 0.97 * TARGET_RATE})
    assert not paced_met({"lost": 1, "rate": TARGET_RATE})
