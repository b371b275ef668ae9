"""The deterministic simulation on the production host: each robot the real RobotProxy (driven, no
threads) on a simulated Zenoh session, under the same seeded faults and invariants as the core host."""

from __future__ import annotations

import json
import logging

import pytest

from ubswarm_mesh.chaos import HOSTS, run_seed
from ubswarm_mesh.chaos.hosted import HostedWorld, _HostedProxy
from ubswarm_mesh.chaos.sim import random_schedule
from ubswarm_mesh.cli.main import main
from ubswarm_mesh.mesh.proxy import RobotProxy

SEEDS = range(0, 48)  # every fault kind among them: kills, restarts, freezes, partitions, cuts, closes, sensors, spikes


@pytest.fixture(autouse=True)
def _quiet() -> None:
    for name in ("ubswarm_mesh.mesh.coordinator", "ubswarm_mesh.mesh.proxy", "ubswarm_mesh.wire.guard"):
        logging.getLogger(name).setLevel(logging.ERROR)


def test_the_seeds_in_the_suite_cover_every_fault_kind() -> None:
    kinds = {f.kind for s in SEEDS for f in random_schedule(s).faults}
    assert kinds >= {"kill", "restart", "freeze", "partition", "cut", "close", "sensor", "slow"}, kinds


@pytest.mark.parametrize("seed", SEEDS)
def test_the_production_proxy_keeps_every_invariant_under_seeded_faults(seed: int) -> None:
    out = run_seed(seed, host="proxy")
    assert out.ok, [str(v) for v in out.violations]
    assert out.messages > 0


def test_a_hosted_schedule_replays_exactly() -> None:
    a, b = (run_seed(3, host="proxy", trace=True) for _ in range(2))
    assert a.trace == b.trace and a.messages == b.messages and a.sim_time == b.sim_time
    assert any(" starts " in line for line in a.trace) and any(" declares " in line for line in a.trace)


def test_the_hosted_robots_are_the_production_proxy_with_only_observers_added() -> None:
    own = {k for k in vars(_HostedProxy) if not k.startswith("__")}
    assert own == {"_journal", "_start_job"}, own  # each calls the proxy's own, then notes it for the trace
    assert issubclass(_HostedProxy, RobotProxy)
    w = HostedWorld(random_schedule(1))
    carried: list[type] = []
    route = w.route

    def spy(writer: str, key: str, payload: bytes) -> None:
        carried.append(type(payload))
        route(writer, key, payload)

    w.route = spy  # type: ignore[method-assign]
    w.run()
    assert all(type(n.proxy) is _HostedProxy for n in w.nodes.values())
    assert carried and set(carried) == {bytes}, "only encoded bytes cross the simulated session"
    assert all(n.coord.records for n in w.nodes.values() if n.alive), "every live robot recorded the mission's end"


def test_chaos_replays_a_seed_on_the_production_host(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["chaos", "4", "--host", "proxy", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["host"] == "proxy" and out["ok"] and out["violations"] == []


def test_liar_mode_on_the_production_host_is_refused_with_one_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["chaos", "4", "--host", "proxy", "--liars", "1"]) == 2
    err = capsys.readouterr().err
    assert "liar mode runs on the core host only" in err and err.count("\n") <= 2
    assert HOSTS == ("core", "proxy")
