"""``ubswarm bench failover``: its pure parts, and a small real run through the CLI.

The run (3 proxies: one holder process, one gateway process) checks that the
report has every figure with sane values, not that targets are met: timings
belong to the benchmark, not to tests.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ubswarm_mesh.bench.failover import (
    MISSION_TOML,
    fleet_toml,
    latency_stats,
    plan_layout,
    read_memory,
    round_mission,
    seq_losses,
)
from ubswarm_mesh.cli.main import main
from ubswarm_mesh.kb import load_fleet, load_mission
from ubswarm_mesh.kb.model import DeviceClass
from ubswarm_mesh.ruta import fitness

ROOT = Path(__file__).resolve().parents[1]


def test_layout_puts_holders_alone_and_the_rest_in_gateways() -> None:
    lay = plan_layout(20)
    assert lay.holders == ("h00", "h01", "h02")
    assert [len(g) for g in lay.gateways] == [10, 7]
    assert len(set(lay.ids)) == 20
    assert [len(g) for g in plan_layout(50).gateways] == [10, 10, 10, 10, 7]
    small = plan_layout(3)
    assert len(small.holders) == 1 and len(small.bidders) == 2
    for bad in (2, 201):
        with pytest.raises(ValueError, match="--peers"):
            plan_layout(bad)


def test_generated_fleet_and_mission_load_and_make_the_holder_fittest(tmp_path: Path) -> None:
    lay = plan_layout(12)
    (tmp_path / "fleet.toml").write_text(fleet_toml(lay))
    (tmp_path / "mission.toml").write_text(MISSION_TOML)
    fleet = load_fleet(tmp_path / "fleet.toml")
    base = load_mission(tmp_path / "mission.toml")
    assert fleet.ids == lay.ids
    assert all(r.has(DeviceClass.CAMERA) for r in fleet.robots)
    m = round_mission(base, "s001", "h01", lay)
    st = m.subtask("watch")
    assert m.id == "s001" and DeviceClass.CAMERA in st.requires
    fit = {r.id: fitness(r, st, m) for r in fleet.robots}
    assert fit["h00"] == 0.0 and fit["h02"] == 0.0  # other holders are not allowed
    assert max(fit, key=fit.__getitem__) == "h01"
    bidders = sorted(lay.bidders, key=lambda r: -fit[r])
    assert bidders[0] == "g00" and fit["g00"] > fit["g01"] > 0


def test_seq_losses_and_stats() -> None:
    assert seq_losses({"a": [3, 4, 5], "b": [1, 2, 5, 7], "c": []}) == {"a": 0, "b": 3, "c": 0}
    s = latency_stats([5.0, 1.0, 3.0])
    assert (s["n"], s["min_ms"], s["p50_ms"], s["max_ms"]) == (3, 1.0, 3.0, 5.0)
    assert 3.0 < s["p99_ms"] <= 5.0
    assert latency_stats([]) == {"n": 0}
    mem = read_memory(__import__("os").getpid())
    assert mem["VmHWM"] >= mem["VmRSS"] > 1.0


def test_bad_peers_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "failover", "--peers", "201"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--peers must be 3..200" in err[0]


def test_small_run_reports_every_figure() -> None:
    argv = [sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "failover", "--peers", "3", "--rounds", "3",
            "--warmup", "1", "--crash-rounds", "1", "--stop-rounds", "1", "--fanout-s", "1", "--rt-rounds", "30", "--timeout", "60", "--json"]
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "sensor round 3/3" in done.stderr and "crash round 1/1" in done.stderr  # progress on stderr
    rep = json.loads(done.stdout)
    names = {f["name"] for f in rep["figures"]}
    assert names >= {"raw round trip median", "raw round trip p99", "sensor takeover p50", "sensor takeover p99",
                     "takeover p99 / raw p99", "crash takeover p50", "crash takeover p99", "status messages lost",
                     "one-proxy process peak RSS", "2-proxy gateway peak RSS"}
    assert all(f["value"] is not None and f["target"] for f in rep["figures"])
    raw, sensor, crash = rep["raw"], rep["sensor"], rep["crash"]
    assert raw["peers"] == 3 and raw["complete_rounds"] == 30
    assert 0 < raw["median_ms"] <= raw["p99_ms"]
    tot = sensor["total"]
    assert tot["n"] == 3 and 0 < tot["p50_ms"] <= tot["p99_ms"] < 60_000
    assert sensor["detect"]["n"] == 3 and sensor["detect"]["p99_ms"] < tot["p99_ms"]
    # every live peer is asked and answers; one late on a loaded machine is named in the round (a
    # timeout); one whose status went silent there is not live, which the notes must say
    assert sensor["accounted_per_round"] >= 2 and sensor["bids_per_round"] >= 2, sensor
    assert (sensor["accounted_per_round"] == 3) == (sensor["short_rounds"] == 0), sensor
    assert (sensor["short_rounds"] > 0) == any("did not count every peer live" in n for n in rep["notes"])
    assert (sensor["incomplete_auctions"] > 0) == any("did not bid within t_out" in n for n in rep["notes"])
    assert sensor["winners"] == ["g00"]  # the fittest bidder, never the failed holder
    assert crash["total"]["n"] == 1 and crash["winners"] == ["g00"]
    assert 0 < crash["total"]["p50_ms"] < 60_000
    assert crash["call"]["n"] == 1 and 0 < crash["call"]["p50_ms"] < crash["total"]["p50_ms"]  # kill -> call, then the auction
    stop = crash["sigstop"]  # SIGSTOP rounds, apart from the kill -9 ones
    assert stop["total"]["n"] == 1 and stop["winners"] == ["g00"] and stop["thawed_working_statuses"] == 0
    assert {"SIGSTOP takeover p99", "thawed holder working on a re-auctioned sub-task"} <= names
    fan = rep["fanout"]
    assert fan["robots"] == 3 and not fan["silent"] and fan["received"] > 0
    # the figure is the fan-out's losses, robot by robot, and most statuses arrived (loopback)
    lost = next(f for f in rep["figures"] if f["name"] == "status messages lost")
    assert lost["value"] == fan["lost"] == sum(fan["lost_by_robot"].values()) < fan["received"]
    for proc in ("one_proxy", "gateway"):
        assert rep["memory"][proc]["VmHWM"] >= rep["memory"][proc]["VmRSS"] > 10.0
    assert rep["memory"]["gateway"]["proxies"] == 2
    ratio = next(f for f in rep["figures"] if f["name"] == "takeover p99 / raw p99")
    assert ratio["value"] == pytest.approx(tot["p99_ms"] / raw["p99_ms"], rel=0.01)


def test_a_run_through_a_router_takes_over_with_every_process_a_client_of_it() -> None:
    """``--router``: holders, gateways and the observer are Zenoh clients of one ``ubswarm
    router`` (a client talks to its router only), so the take-overs seen went through it."""
    argv = [sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "failover", "--router", "--peers", "3", "--rounds", "2",
            "--warmup", "1", "--crash-rounds", "1", "--stop-rounds", "1", "--fanout-s", "1", "--rt-rounds", "30",
            "--timeout", "60", "--keep", "--json"]
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    rep = json.loads(done.stdout)
    assert any("--router" in n for n in rep["notes"])
    kept = Path(re.search(r"logs kept in (\S+)", done.stderr).group(1))
    try:  # the router logs each session that connects: the observer, 1 gateway, the holder and its restarts
        joined = re.findall(r"router: (\w+) \S+ connected", (kept / "router.log").read_text())
    finally:
        shutil.rmtree(kept, ignore_errors=True)
    assert len(joined) >= 1 + len(rep["layout"]["gateways"]) + len(rep["layout"]["holders"]) and set(joined) == {"client"}, joined
    assert rep["sensor"]["total"]["n"] == 2 and rep["sensor"]["winners"] == ["g00"]
    assert rep["crash"]["total"]["n"] == 1 and rep["crash"]["winners"] == ["g00"]
    stop = rep["crash"]["sigstop"]
    assert stop["total"]["n"] == 1 and stop["thawed_working_statuses"] == 0
    assert rep["fanout"]["received"] > 0 and not rep["fanout"]["silent"]
