"""``ubswarm bench soak``: its pure parts, and a small real run through the CLI.

The run (13 proxies: three one-proxy processes and one gateway of 10, for
10 s) checks that the report has every mark and figure with sane values and
that --tracemalloc lists what grew in the gateway; whether the targets are met
belongs to the benchmark, not to tests.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ubswarm_mesh.bench.failover import read_memory, read_shares
from ubswarm_mesh.bench.soak import checkpoints, growth
from ubswarm_mesh.cli.main import main

ROOT = Path(__file__).resolve().parents[1]


def test_checkpoints_are_the_minute_marks_the_run_reaches_and_its_end() -> None:
    assert checkpoints(600) == (60.0, 300.0, 600.0)
    assert checkpoints(120) == (60.0, 120.0)
    assert checkpoints(30) == (30.0,)
    assert checkpoints(900) == (60.0, 300.0, 600.0, 900.0)


def test_growth_is_relative_from_the_sample_nearest_the_start_to_the_last() -> None:
    samples = [(0.0, 50.0), (55.0, 60.0), (60.0, 80.0), (120.0, 88.0)]
    assert growth(samples, 60.0) == pytest.approx(0.10)
    assert growth(samples, 0.0) == pytest.approx(0.76)
    assert growth([(60.0, 80.0)], 60.0) is None  # one sample tells nothing


def test_a_process_memory_splits_into_its_own_pages_and_the_shared_ones() -> None:
    shares, rss = read_shares(os.getpid()), read_memory(os.getpid())["VmRSS"]
    assert 0 < shares["private"] <= shares["pss"] <= shares["private"] + shares["shared"]
    assert shares["shared"] > 0  # the interpreter's own library pages, mapped by every Python process
    assert abs(shares["private"] + shares["shared"] - rss) < 8.0  # the same resident pages, read twice


def test_bad_options_are_one_line_and_exit_2(capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["bench", "soak", "--seconds", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--seconds must be >= 10" in err[0]


@pytest.mark.slow
def test_small_soak_reports_every_mark_and_what_grew() -> None:
    argv = [sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "soak", "--peers", "13", "--seconds", "10",
            "--status-hz", "5", "--tracemalloc", "--json"]
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    rep = json.loads(done.stdout)
    assert rep["bench"] == "soak" and rep["params"]["gateways"] == 1
    [mark] = rep["marks"]
    assert mark["t_s"] >= 10 and 10 < mark["one_proxy_mib"] < 1000 and 10 < mark["gateway_mib"] < 1000
    assert len(rep["samples"]["gateway"]) >= 2
    names = {f["name"] for f in rep["figures"]}
    assert {"10-proxy gateway RSS at the end", "one-proxy RSS at the end", "one-proxy private memory at the end",
            "10-proxy gateway private memory at the end"} <= names
    fig = {f["name"]: f for f in rep["figures"]}
    assert 0 < fig["one-proxy private memory at the end"]["value"] < fig["one-proxy RSS at the end"]["value"]
    assert "PSS" in fig["one-proxy private memory at the end"]["note"]
    st = rep["status"]
    assert st["robots"] == 13 and st["received"] > 13  # every robot's status counted, for gaps
    assert rep["growth_sites"] and all(r["where"] for r in rep["growth_sites"])
