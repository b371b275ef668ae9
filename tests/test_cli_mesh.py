"""The mesh commands as a user runs them: default ports, no flags, two terminals.

One `ubswarm peer` process with the paper fleet on the embedded default
(rendezvous ports from 7447), then `mission start --wait`, `status`, `watch`,
and the README's subscribe-from-your-own-script example.
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time

import pytest

from .meshproc import PAPER, RESCUE, ROOT, Proc

pytestmark = pytest.mark.slow

UBSWARM = [sys.executable, "-m", "ubswarm_mesh.cli.main"]


def ubswarm(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*UBSWARM, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def readme_example() -> str:
    text = (ROOT / "docs" / "keys.md").read_text()
    m = re.search(r"<!-- subscribe-example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "docs/keys.md lost its subscribe example"
    return m.group(1)


@pytest.fixture(scope="module")
def default_peer(tmp_path_factory):
    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", 7447)) == 0:
            pytest.fail("port 7447 is taken: these tests use the embedded default ports; stop what listens there")
    log = tmp_path_factory.mktemp("peer") / "peer.log"
    p = Proc("peer", ["peer", "--fleet", str(PAPER), "--speed", "40"], log)
    p.expect("5 proxies on swarm 'default'")
    yield p
    p.stop()


def test_two_terminals_no_flags(default_peer) -> None:
    r = ubswarm("mission", "start", str(RESCUE), "--speed", "40", "--wait", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["complete"] and set(out["claims"]) == {"navigate", "detect", "grip", "pull"}
    assert "mission rescue started" in r.stderr
    st = ubswarm("status", "--json")
    assert st.returncode == 0, st.stderr
    data = json.loads(st.stdout)
    assert set(data["robots"]) == {"R1", "R2", "R3", "R4", "R5"}
    assert data["missions"] == [] or all(m["complete"] for m in data["missions"])
    w = ubswarm("watch", "--json", "--count", "3", timeout=60)
    assert w.returncode == 0, w.stderr
    lines = [json.loads(x) for x in w.stdout.splitlines()]
    assert len(lines) == 3 and all(x["key"].startswith("ubswarm/default/") for x in lines)


def test_readme_subscribe_example_runs(default_peer, tmp_path) -> None:
    script = tmp_path / "example.py"
    script.write_text(readme_example())
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        assert p.stdout is not None
        deadline = time.monotonic() + 60
        seen = set()
        while len(seen) < 5:
            assert time.monotonic() < deadline, f"example printed statuses of {seen} only"
            line = p.stdout.readline()
            m = re.match(r"ubswarm/default/robot/(R\d)/status (\w+)", line)
            if m:
                seen.add(m.group(1))
    finally:
        p.kill()
        p.wait(timeout=10)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["peer", "--fleet", "no/such/fleet.toml"], "no/such/fleet.toml"),
        (["peer", "--fleet", str(PAPER), "--speed", "0"], "--speed"),
        (["peer", "--fleet", str(PAPER), "--robot", "R9"], "R9"),
        (["peer", "--fleet", str(PAPER), "--connect", "localhost"], "endpoint"),
        (["mission", "start", "missing.toml"], "missing.toml"),
        (["mission", "stop", "a/b"], "mission id"),
        (["status", "--swarm", "bad*name"], "swarm name"),
        (["watch", "--count", "0"], "--count"),
        (["supervise", "--fleet", "nope.toml"], "nope.toml"),
        (["mission"], "ACTION"),
    ],
)
def test_bad_input_one_line_exit_2(args, needle) -> None:
    r = ubswarm(*args, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr


@pytest.mark.parametrize("argv", [["record", "robot//status", "-o", "{tmp}/x.mcap"], ["foxglove", "robot//status"]],
                         ids=["record", "foxglove"])
def test_a_bad_key_expression_is_one_line_and_exit_2(argv, tmp_path) -> None:
    done = ubswarm(*(a.format(tmp=tmp_path) for a in argv), timeout=60.0)
    err = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(err) == 1 and "invalid key expression 'robot//status'" in err[0], done.stderr
    assert not (tmp_path / "x.mcap").exists()
