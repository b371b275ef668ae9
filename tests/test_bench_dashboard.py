"""`ubswarm bench dashboard` end to end on a small load (figures are the bench's job, not asserted here)."""

from __future__ import annotations

import json
import subprocess
import sys

from .meshproc import ROOT


def test_bench_dashboard_reports_latency_events_and_server_cpu_as_json() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "dashboard", "--robots", "4", "--rate", "5",
         "--clients", "2", "--duration", "2", "--warmup", "0.5", "--json"],
        capture_output=True, text=True, timeout=180, cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["bench"] == "dashboard" and rep["params"]["robots"] == 4
    lat = rep["latency_ms"]
    assert lat["n"] > 0 and 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert len(rep["events_per_client"]) == 2 and min(rep["events_per_client"]) > 0
    assert rep["published"] > 0 and rep["resyncs"] == 0
    # the server did work while measured (status in, SSE out), and no more than the machine's cores allow
    assert 0 < rep["server_cpu_share"] <= rep["cpus"] and "measuring" in out.stderr


def test_bench_dashboard_refuses_bad_arguments() -> None:
    out = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "dashboard", "--clients", "0"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "clients must be >= 1" in out.stderr
