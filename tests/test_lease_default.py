"""The lease suits the default: loopback-only sessions announce a short lease, files and --lease win.

The real-process test runs the tour's way (``ubswarm peer`` with no --lease
and no --config, on loopback) and kills one robot with kill -9: the survivors
re-auction its sub-tasks.  It asserts on what the processes print and publish,
never on time; ``ubswarm bench failover`` measures the take-over time.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.mesh.connect import LOOPBACK_LEASE_S, resolve_connection

from .meshproc import RESCUE, Swarm

ZENOH = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
NO_ENV: dict[str, str] = {}


def test_the_embedded_default_announces_the_loopback_lease() -> None:
    cfg = resolve_connection(environ=NO_ENV)
    assert cfg.lease_s == LOOPBACK_LEASE_S == 1.0
    assert cfg.to_zenoh_config().get_json("transport/link/tx/lease") == "1000"


@pytest.mark.parametrize("eps", [["tcp/localhost:7447"], ["tcp/[::1]:7447"], ["tls/127.0.0.2:7447"]])
def test_every_loopback_spelling_gets_the_loopback_lease(eps: list[str]) -> None:
    assert resolve_connection(connect=eps, environ=NO_ENV).lease_s == LOOPBACK_LEASE_S


def test_a_lan_endpoint_keeps_zenohs_lease() -> None:
    assert resolve_connection(connect=["tcp/192.168.1.10:7447"], environ=NO_ENV).lease_s is None
    assert resolve_connection(listen=["tcp/0.0.0.0:7447"], environ=NO_ENV).lease_s is None
    assert resolve_connection(environ={"UBSWARM_CONNECT": "tcp/10.0.0.2:7447"}).lease_s is None


def test_the_deploy_files_keep_a_lan_lease_and_lease_overrides_both() -> None:
    for name in ("peer-loopback.json5", "laptop.json5", "gateway.json5"):
        assert resolve_connection(config_file=ZENOH / name, environ=NO_ENV).lease_s == 5.0, name
    assert resolve_connection(config_file=ZENOH / "peer-loopback.json5", lease_s=2.5, environ=NO_ENV).lease_s == 2.5
    assert resolve_connection(lease_s=7.0, environ=NO_ENV).lease_s == 7.0


ROBOTS = ["R1", "R2", "R3", "R4", "R5"]


@pytest.mark.slow
def test_the_tour_default_takes_over_a_killed_robot(tmp_path: Path) -> None:
    sw = Swarm(tmp_path, ROBOTS, speed=40.0, lease=None, swarm=f"lease{tmp_path.name[-8:].replace('_', '')}")
    try:
        procs = {r: sw.start_robot(r) for r in ROBOTS}
        # each process says which lease it announces and the take-over wait it counts on
        line = procs["R1"].expect("proxies on swarm")
        assert "lease 1 s, take-over after 2 s" in line, line
        sw.wait_robots(set(ROBOTS))
        ctl = sw.tool()
        mission = load_mission(RESCUE)
        ctl.start(mission)
        holder = _wait_holder(ctl, "navigate")
        procs[holder].kill(signal.SIGKILL)
        summary = ctl.follow(mission.id, timeout=180.0)
        assert summary["complete"], summary
        rounds = [e for e in summary["timeline"] if e["what"] == "round" and e["reason"] == "crash"]
        assert "navigate" in {r["subtask"] for r in rounds}, summary["timeline"]
        assert all(r["winner"] and holder not in r["winner"] for r in rounds)
        assert holder not in summary["claims"]["navigate"]["holders"]
    finally:
        sw.close()


def _wait_holder(ctl, subtask: str, timeout: float = 60.0) -> str:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c = ctl.claims("rescue", timeout=1.0).get(("rescue", subtask))
        if c is not None and c.holders and c.state.value == "held":
            return c.holders[0]
        time.sleep(0.05)
    raise AssertionError(f"nobody held {subtask} within {timeout} s")
