"""Shared fixtures: real loopback Zenoh meshes and real peer processes.

* ``loopback_mesh(n, **kw)`` opens ``n`` real peers on ``tcp/127.0.0.1:<free
  port>`` (multicast scouting off) that already see each other, closed at
  teardown.  Options as :func:`ubswarm_mesh.mesh.net.open_loopback_mesh`.
* ``spawn_peer(mesh, token_key, lease_s=...)`` starts a peer in a separate
  Python process that joins ``mesh``, declares a liveliness token and reports
  its transport changes on stdout; killed at teardown.
* ``key_prefix``: a unique ``ubswarm/<name>`` prefix per test.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from ubswarm_mesh.mesh.net import LoopbackMesh, open_loopback_mesh

_CHILD = r"""
import json, sys
from ubswarm_mesh.mesh.session import MeshConfig, open_session

cfg = MeshConfig(**json.loads(sys.argv[1]))
s = open_session(cfg)
def report(ch):
    sys.stdout.write(f"transport {'up' if ch.up else 'down'} {len(ch.connected)}\n")
    sys.stdout.flush()
s.watch_transports(report, history=False)
s.declare_token(sys.argv[2])
sys.stdout.write(f"ready {s.zid}\n")
sys.stdout.flush()
sys.stdin.read()  # until the parent closes our stdin (or kills us)
s.close()
"""


class ChildPeer:
    """A peer in its own process; its stdout lines are queued for :meth:`expect`."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: queue.Queue[str] = queue.Queue()
        self.zid = ""
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.strip())

    def expect(self, prefix: str, timeout: float = 20.0) -> str:
        """The next stdout line starting with ``prefix`` (earlier other lines are skipped)."""
        while True:
            try:
                line = self.lines.get(timeout=timeout)
            except queue.Empty:
                raise AssertionError(f"child peer never printed {prefix!r} within {timeout} s") from None
            if line.startswith(prefix):
                return line

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
        self.proc.wait(timeout=10)


@pytest.fixture
def loopback_mesh() -> Iterator[Callable[..., LoopbackMesh]]:
    opened: list[LoopbackMesh] = []

    def factory(n: int, **kw: Any) -> LoopbackMesh:
        mesh = open_loopback_mesh(n, **kw)
        opened.append(mesh)
        return mesh

    yield factory
    for mesh in reversed(opened):
        mesh.close()


@pytest.fixture
def spawn_peer() -> Iterator[Callable[..., ChildPeer]]:
    children: list[ChildPeer] = []

    def factory(mesh: LoopbackMesh, token_key: str, *, lease_s: float | None = None) -> ChildPeer:
        cfg = mesh.peer_config(lease_s=lease_s)
        args = {
            "mode": cfg.mode,
            "listen": list(cfg.listen),
            "connect": list(cfg.connect),
            "multicast_scouting": False,
            "lease_s": cfg.lease_s,
        }
        proc = subprocess.Popen(
            [sys.executable, "-c", _CHILD, json.dumps(args), token_key],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        child = ChildPeer(proc)
        children.append(child)
        child.zid = child.expect("ready").split()[1]
        return child

    yield factory
    for child in children:
        child.stop()


@pytest.fixture
def key_prefix() -> str:
    return f"ubswarm/t{secrets.token_hex(6)}"


# ----------------------------------------------------------------- the unit layer (./dev test --quick)
#: modules of pure logic, run in this process (no peers, no child processes beyond a compiler or an
#: import check): their tests get the ``unit`` marker, and ``./dev test --quick`` runs only those.
#: A module not listed runs in the full suite only (``./dev test``, what CI runs).
UNIT_LAYER = frozenset({
    "test_api_docs", "test_assignment", "test_auction", "test_behaviours", "test_bench_plan", "test_boards",
    "test_camera_vision", "test_cli_plan", "test_client_views", "test_codec", "test_codec_fast",
    "test_codec_fuzz", "test_coordinator", "test_dashboard_state", "test_ekf", "test_eventlog",
    "test_examples_load", "test_guard", "test_kb", "test_localiser", "test_mapper", "test_matching",
    "test_packages", "test_planner", "test_qos", "test_ruta", "test_serial_e2e", "test_serial_framing",
    "test_serial_protocol", "test_sim_hal", "test_skeleton", "test_wire_jsonschema",
})


#: modules that share something of the machine's, run one test at a time on one worker when the suite
#: runs on several (pytest-xdist, ``--dist loadgroup``: ``./dev test``): the embedded default ports
#: (rendezvous 7447..7462, the demo's dashboard 8470 and Foxglove 8765) and network namespaces
#: (a test checks its lab left none behind).
SHARED_GROUPS = {
    "default-ports": frozenset({
        "test_cli_mesh", "test_user_paths", "test_client", "test_lease_default", "test_cli_secure_defaults",
        "test_cli_demo", "test_demo_dashboard", "test_dashboard_browser", "test_foxglove_browser",
        "test_foxglove_live", "test_gateway_install", "test_security_tls",
    }),
    "netns": frozenset({"test_multihost", "test_bench_failover_hosts"}),
}


def pytest_configure(config: pytest.Config) -> None:
    here = Path(__file__).resolve().parent
    named = UNIT_LAYER.union(*SHARED_GROUPS.values())
    gone = sorted(m for m in named if not (here / f"{m}.py").is_file())
    if gone:
        raise pytest.UsageError(f"tests/conftest.py UNIT_LAYER or SHARED_GROUPS names modules that do not exist: {gone}; "
                                "drop or rename them there")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    groups = {m: g for g, mods in SHARED_GROUPS.items() for m in mods}
    for item in items:
        if item.path.stem in UNIT_LAYER and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.unit)
        if item.path.stem in groups:
            item.add_marker(pytest.mark.xdist_group(groups[item.path.stem]))


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    """With ``-m unit`` alone (``--quick``), the other modules are not even imported."""
    if (config.getoption("markexpr", "") == "unit" and collection_path.suffix == ".py"
            and collection_path.name.startswith("test_") and collection_path.stem not in UNIT_LAYER):
        return True
    return None
