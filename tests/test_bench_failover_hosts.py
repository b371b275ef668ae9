"""``ubswarm bench failover --hosts H``: the rounds over namespaced hosts beside one host's, in one run.

The small run needs root (network namespaces): skipped outside CI without it,
failed in CI.  The refusal without root runs the command as user ``nobody``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from ubswarm_mesh.bench.failover import plan_layout
from ubswarm_mesh.bench.failover_hosts import placement

from .meshproc import ROOT
from .netns import require_netns

CMD = [sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "failover"]


def test_placement_deals_holders_and_gateways_over_the_hosts() -> None:
    layout = plan_layout(20, 3, 10)
    place = placement(layout, 3)
    assert [place[h] for h in layout.holders] == [0, 1, 2]
    assert {place[r] for r in layout.gateways[0]} == {0} and {place[r] for r in layout.gateways[1]} == {1}
    small = plan_layout(4, 3, 10)  # two holders and one gateway: a process on each of three hosts
    assert sorted(placement(small, 3).items()) == [("g00", 2), ("g01", 2), ("h00", 0), ("h01", 1)]


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None, reason="needs root to drop to nobody")
def test_hosts_without_root_is_one_clear_line_and_exit_2() -> None:
    done = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", *CMD, "--hosts", "3"],
                          capture_output=True, text=True, cwd="/tmp", timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    err = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(err) == 1, done.stderr
    assert "--hosts 3 makes network namespaces and needs root" in err[0] and "not running as root" in err[0]


def test_hosts_out_of_range_is_exit_2() -> None:
    done = subprocess.run([*CMD, "--hosts", "12"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2 and "--hosts must be 1 (this host only) or 2..9" in done.stderr, done.stderr


@pytest.mark.parametrize("flag", ["--secure", "--router"])
def test_hosts_with_secure_or_router_is_refused_with_exit_2(flag: str) -> None:
    done = subprocess.run([*CMD, "--hosts", "3", flag], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2 and f"--hosts and {flag} do not run together yet" in done.stderr, done.stderr


def test_router_with_secure_is_refused_with_exit_2() -> None:
    done = subprocess.run([*CMD, "--router", "--secure"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2 and "--router and --secure do not run together yet" in done.stderr, done.stderr


@pytest.mark.slow
def test_small_hosts_run_reports_one_host_and_three_hosts_side_by_side() -> None:
    require_netns()
    argv = [*CMD, "--hosts", "3", "--peers", "4", "--rounds", "1", "--warmup", "0", "--crash-rounds", "1",
            "--stop-rounds", "0", "--fanout-s", "1", "--rt-rounds", "20", "--timeout", "60", "--json"]
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "-- 3 namespaced hosts --" in done.stderr and "crash round 1/1" in done.stderr
    rep = json.loads(done.stdout)
    assert rep["hosts"] == 3 and rep["single"]["peers"] == 4
    assert sorted(set(rep["placement"].values())) == [0, 1, 2]  # every host ran some of the swarm
    rows = {r["figure"]: r for r in rep["side_by_side"]}
    assert set(rows) == {"sensor takeover p50", "sensor takeover p99", "crash takeover p50", "crash takeover p99"}
    for r in rows.values():
        assert 0 < r["one_host_ms"] < 60_000 and 0 < r["hosts_ms"] < 60_000, r
    # a kill -9 closes its links, so it is taken over after a pause rather than lease + fence; how fast is
    # the bench's figure, not this test's (tests/test_takeover_procs.py checks which wait a kill takes)
    assert rep["crash"]["winners"] == ["g00"] and rep["sensor"]["winners"] == ["g00"]
    assert not any(line.startswith("ub") for line in subprocess.run(["ip", "netns", "list"], capture_output=True,
                                                                   text=True).stdout.splitlines()
                   if "h1" in line or "obs" in line), "the run left namespaces behind"
