"""Plain text stays on this machine: mesh commands whose endpoints leave loopback, or that scout by multicast,
refuse to start without ``--secure DIR`` or ``--insecure`` (exit 2, one line naming both); loopback runs as before.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ubswarm_mesh.mesh.connect import is_loopback_endpoint

from .meshproc import PAPER, ROOT, Proc


def ubswarm(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", *argv], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout, stdin=subprocess.DEVNULL)


def test_loopback_endpoints_are_told_from_those_that_leave_the_machine() -> None:
    for ep in ("tcp/127.0.0.1:7447", "tcp/127.8.9.10:1", "tcp/[::1]:7447", "tls/localhost:7447",
               "unixsock-stream//tmp/zenoh.sock", "tcp/127.0.0.1:0"):
        assert is_loopback_endpoint(ep), ep
    for ep in ("tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/10.250.1.1:7447", "tcp/gateway.lan:7447",
               "udp/192.168.1.4:7447", "tcp/[fe80::1%eth0]:7447"):
        assert not is_loopback_endpoint(ep), ep


@pytest.mark.parametrize("argv, where", [
    (["peer", "--fleet", str(PAPER), "--listen", "tcp/0.0.0.0:7447"], "listening on tcp/0.0.0.0:7447"),
    (["peer", "--fleet", str(PAPER), "--robot", "R4", "--connect", "tcp/10.250.1.1:7447"],
     "connecting to tcp/10.250.1.1:7447"),
    (["router"], "listening on tcp/[::]:7447"),  # a router's default: every interface
    (["supervise", "--fleet", str(PAPER), "--connect", "tcp/192.168.1.4:7447"], "connecting to tcp/192.168.1.4:7447"),
    (["dashboard", "--connect", "tcp/10.0.0.2:7447"], "connecting to tcp/10.0.0.2:7447"),
    (["status", "--config", "deploy/zenoh/peer-lan.json5"], "listening on tcp/[::]:0"),
    (["hal", "R1", "read", "front_us", "--connect", "tcp/10.0.0.2:7447"], "connecting to tcp/10.0.0.2:7447"),
    (["mission", "status", "--listen", "tcp/[::]:0"], "listening on tcp/[::]:0"),
])
def test_a_plain_command_beyond_loopback_exits_2_with_one_line_naming_both_ways_out(argv, where) -> None:
    done = ubswarm(*argv)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert where in lines[0] and "clear text" in lines[0], lines[0]
    assert "--secure DIR" in lines[0] and "--insecure" in lines[0], lines[0]


def test_multicast_scouting_alone_is_refused_too(tmp_path: Path) -> None:
    cfg = tmp_path / "scout.json5"
    cfg.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }, '
                   'connect: { endpoints: ["tcp/127.0.0.1:7447"] }, scouting: { multicast: { enabled: true } } }')
    done = ubswarm("status", "--config", str(cfg), "--timeout", "0.5")
    assert done.returncode == 2 and "multicast scouting" in done.stderr and "--insecure" in done.stderr, done.stderr


def test_secure_and_insecure_together_is_an_error(tmp_path: Path) -> None:
    assert ubswarm("certs", "--fleet", str(PAPER), "--out", str(tmp_path / "pki")).returncode == 0
    done = ubswarm("status", "--secure", str(tmp_path / "pki"), "--insecure", "--timeout", "0.5")
    assert done.returncode == 2 and "contradict" in done.stderr, done.stderr


def test_insecure_accepts_clear_text_on_purpose_and_loopback_needs_no_flag(tmp_path: Path) -> None:
    from ubswarm_mesh.mesh.net import free_port

    port = free_port()
    router = Proc("router", ["router", "--listen", f"tcp/0.0.0.0:{port}", "--insecure"], tmp_path / "router.log")
    try:
        assert f"tcp/0.0.0.0:{port}" in router.expect("router ", timeout=60)
    finally:
        router.kill(signal.SIGTERM)
        router.proc.wait(timeout=30)
    assert router.proc.returncode == 0
    loopback = ubswarm("status", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.5")
    assert loopback.returncode == 0 and "clear text" not in loopback.stderr, loopback.stderr


def test_certs_bundle_holds_exactly_one_nodes_files_each_0600(tmp_path: Path) -> None:
    import tarfile

    pki = tmp_path / "pki"
    assert ubswarm("certs", "--fleet", str(PAPER), "--out", str(pki)).returncode == 0
    done = ubswarm("certs", "--out", str(pki), "--bundle", "R3", str(tmp_path / "R3.tar"))
    assert done.returncode == 0, done.stderr
    with tarfile.open(tmp_path / "R3.tar") as tar:
        members = tar.getmembers()
        assert sorted(m.name for m in members) == ["R3.key", "R3.pem", "ca.pem", "pki.json"]
        assert all(m.mode == 0o600 and m.isfile() for m in members)
        assert tar.extractfile("R3.key").read() == (pki / "R3.key").read_bytes()
        tar.extractall(tmp_path / "pi", filter="data")
    assert (tmp_path / "R3.tar").stat().st_mode & 0o777 == 0o600
    # what was unpacked is enough for that node's --secure (and holds no CA key)
    from ubswarm_mesh.security.pki import secure_settings

    assert secure_settings(tmp_path / "pi", "robot", robots=["R3"]).identity == "R3"
    assert not (tmp_path / "pi" / "ca.key").exists()
    bad = ubswarm("certs", "--out", str(pki), "--bundle", "R9", str(tmp_path / "R9.tar"))
    assert bad.returncode == 2 and "no identity 'R9'" in bad.stderr and not (tmp_path / "R9.tar").exists()
    no_out = ubswarm("certs", "--bundle", "R3", str(tmp_path / "x.tar"))
    assert no_out.returncode == 2 and "--out DIR" in no_out.stderr
