"""The deployment files of ``deploy/``: Zenoh configs, ``ubswarm router``, the systemd unit.

Configs are loaded the way every command loads them (``MeshConfig(config_file=...)``
into ``zenoh.Config.from_file``); the router runs as a real ``ubswarm router``
process and carries a proxy's keys between two "sites" on loopback; the unit
file is checked by ``systemd-analyze verify`` and its ``ExecStart`` is run.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
from ubswarm_mesh.mesh.session import MeshConfig, open_session

from .meshproc import PAPER, ROOT, Proc

DEPLOY = ROOT / "deploy"
ZENOH = DEPLOY / "zenoh"
UNIT = DEPLOY / "systemd" / "ubswarm-gateway@.service"
CONFIGS = sorted(ZENOH.glob("*.json5"))
PEERS = ("laptop.json5", "gateway.json5", "peer-lan.json5", "peer-loopback.json5")
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def _zcfg(path: Path):  # type: ignore[no-untyped-def]
    return MeshConfig(config_file=str(path)).to_zenoh_config()


def _get(cfg, key: str):  # type: ignore[no-untyped-def]
    return json.loads(cfg.get_json(key))


def test_deploy_ships_laptop_gateway_and_router_configs() -> None:
    assert {"laptop.json5", "gateway.json5", "router.json5"} <= {p.name for p in CONFIGS}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_config_loads_with_its_mode(path: Path) -> None:
    cfg = _zcfg(path)
    assert _get(cfg, "mode") == ("router" if path.name == "router.json5" else "peer")


def test_every_shipped_config_announces_the_same_lease() -> None:
    leases = {p.name: _get(_zcfg(p), "transport/link/tx/lease") for p in CONFIGS}
    assert len(set(leases.values())) == 1, leases
    keep_alive = {p.name: _get(_zcfg(p), "transport/link/tx/keep_alive") for p in CONFIGS}
    assert len(set(keep_alive.values())) == 1, keep_alive


@pytest.mark.parametrize("name", ["laptop.json5", "gateway.json5", "router.json5"])
def test_deployment_configs_dial_nobody_by_default(name: str) -> None:
    # who dials whom is the site plan's (--connect): one side of each pair only
    assert _get(_zcfg(ZENOH / name), "connect/endpoints") == []


@pytest.mark.parametrize("name", PEERS)
def test_peer_configs_let_only_the_greater_id_dial_a_peer_found_by_scouting(name: str) -> None:
    cfg = _zcfg(ZENOH / name)
    assert _get(cfg, "scouting/gossip/autoconnect_strategy")["peer"]["to_peer"] == "greater-zid"
    if _get(cfg, "scouting/multicast/enabled"):
        assert _get(cfg, "scouting/multicast/autoconnect_strategy")["peer"]["to_peer"] == "greater-zid"


@pytest.mark.parametrize("name", ["laptop.json5", "gateway.json5"])
def test_laptop_and_gateway_dial_only_their_connect_list(name: str) -> None:
    # a gossip dial from one side plus an explicit one from the other would be two links for a pair
    assert _get(_zcfg(ZENOH / name), "scouting/gossip/autoconnect") == {"router": [], "peer": []}


@pytest.mark.parametrize("name", ["laptop.json5", "gateway.json5", "router.json5"])
def test_deployment_configs_retry_a_lost_link_within_a_second(name: str) -> None:
    retry = _get(_zcfg(ZENOH / name), "connect/retry")
    assert retry["period_init_ms"] <= 250 and retry["period_max_ms"] <= 1000, retry


def test_gateway_and_router_listen_on_the_well_known_port_and_multicast_is_off() -> None:
    for name in ("gateway.json5", "router.json5"):
        cfg = _zcfg(ZENOH / name)
        assert _get(cfg, "listen/endpoints") == ["tcp/[::]:7447"], name
        assert _get(cfg, "scouting/multicast/enabled") is False, name


def test_a_proxy_takes_its_lease_from_the_config_file() -> None:
    import argparse

    from ubswarm_mesh.cli.common import add_mesh_args, mesh_config

    p = argparse.ArgumentParser()
    add_mesh_args(p)
    cfg = mesh_config(p.parse_args(["--config", str(ZENOH / "gateway.json5"), "--insecure"]))
    assert cfg.lease_s == 5.0
    cfg = mesh_config(p.parse_args(["--config", str(ZENOH / "gateway.json5"), "--lease", "2", "--insecure"]))
    assert cfg.lease_s == 2.0


@pytest.mark.parametrize("name", ["gateway.json5", "laptop.json5", "peer-lan.json5"])
def test_a_shipped_lan_config_refuses_clear_text_without_secure_or_insecure(name: str) -> None:
    import argparse

    from ubswarm_mesh.cli.common import add_mesh_args, mesh_config

    p = argparse.ArgumentParser()
    add_mesh_args(p)
    with pytest.raises(ValueError, match=r"clear text.*--secure DIR.*--insecure"):
        mesh_config(p.parse_args(["--config", str(ZENOH / name)]))


# ------------------------------------------------------------------ ubswarm router


def test_router_rejects_a_bad_endpoint_in_one_line(tmp_path: Path) -> None:
    from ubswarm_mesh.cli.main import main

    assert main(["router", "--listen", "tcp/nowhere"]) == 2


@pytest.mark.slow
def test_two_routers_carry_a_proxy_between_two_sites(tmp_path: Path) -> None:
    """Site A: a router and a gateway proxy dialling it; site B: a router dialling A's, and a laptop."""
    ep_a, ep_b, ep_gw = (loopback_endpoint(free_port()) for _ in range(3))
    swarm = "sites"
    procs: list[Proc] = []
    session = None
    try:
        ra = Proc("router-a", ["router", "--config", str(ZENOH / "router.json5"), "--listen", ep_a], tmp_path / "ra.log")
        procs.append(ra)
        ra.expect("router ")
        rb = Proc("router-b", ["router", "--config", str(ZENOH / "router.json5"), "--listen", ep_b, "--connect", ep_a],
                  tmp_path / "rb.log")
        procs.append(rb)
        assert "lease 5 s" in rb.expect("router ")
        ra.expect("router: router ")  # B's router dialled A's
        gw = Proc("gateway-a", ["peer", "--config", str(ZENOH / "gateway.json5"), "--fleet", str(PAPER),
                                "--robot", "R1", "--robot", "R2", "--swarm", swarm,
                                "--listen", ep_gw, "--connect", ep_a], tmp_path / "gw.log")
        procs.append(gw)
        gw.expect("2 proxies on swarm")
        ra.expect("router: peer ")
        cfg = MeshConfig(config_file=str(ZENOH / "laptop.json5"), listen=(loopback_endpoint(free_port()),),
                         connect=(ep_b,))
        session = open_session(cfg)
        keys = Keys(swarm)
        session.wait_alive(keys.alive_all, [keys.alive("R1"), keys.alive("R2")], timeout=60.0)
        # the laptop's only link is to its site's router: the proxies' keys came through both routers
        assert len(session.peers()) == 1, session.peers()
    finally:
        if session is not None:
            session.close()
        for p in reversed(procs):
            p.stop()
    for p in procs:
        assert p.proc.returncode == 0, f"{p.name} exited {p.proc.returncode}; see {p.log}"


# ------------------------------------------------------------------ systemd unit


def _unit(path: Path = UNIT) -> dict[str, dict[str, list[str]]]:
    """section -> key -> values, in order (a systemd key may repeat, as Environment= does)."""
    out: dict[str, dict[str, list[str]]] = {}
    section: dict[str, list[str]] = {}
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = out.setdefault(line[1:-1], {})
            continue
        key, _, value = line.partition("=")
        section.setdefault(key.strip(), []).append(value.strip())
    return out


def test_unit_runs_ubswarm_peer_restarts_on_failure_and_logs_to_the_journal() -> None:
    svc = {k: v[-1] for k, v in _unit()["Service"].items()}
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].endswith("/ubswarm") and argv[1] == "peer" and "--fleet" in argv
    assert argv[argv.index("--secure") + 1] == "/etc/ubswarm/pki"  # a gateway's links leave the machine: TLS
    assert svc["Restart"] == "on-failure"
    assert svc["StandardOutput"] == "journal" and svc["StandardError"] == "journal"
    assert svc["KillSignal"] == "SIGTERM"


def _systemd_analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None and os.geteuid() == 0 and shutil.which("apt-get"):
        subprocess.run(["apt-get", "update", "-qq"], check=False, capture_output=True)
        subprocess.run(["apt-get", "install", "-y", "-qq", "systemd"], check=False, capture_output=True)
        tool = shutil.which("systemd-analyze")
    if tool is None:
        if IN_CI:
            pytest.fail("systemd-analyze is missing and could not be installed (apt-get install systemd)")
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    return tool


def _venv_unit(tmp_path: Path) -> Path:
    """The unit with /opt/ubswarm, /etc/ubswarm and /var/lib/ubswarm moved under tmp_path (this checkout's venv)."""
    venv_bin = Path(shutil.which("ubswarm") or Path(sys.executable).with_name("ubswarm")).parent
    text = UNIT.read_text().replace("/opt/ubswarm/bin", str(venv_bin))
    text = text.replace("/etc/ubswarm", str(tmp_path / "etc")).replace("/var/lib/ubswarm", str(tmp_path / "var"))
    out = tmp_path / "units" / UNIT.name
    out.parent.mkdir(parents=True)
    out.write_text(text)
    return out


def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    tool = _systemd_analyze()
    unit = _venv_unit(tmp_path)
    proc = subprocess.run([tool, "verify", str(unit.with_name("ubswarm-gateway@lab.service"))],
                          capture_output=True, text=True, timeout=60)
    # verify exits 0 even on a bad setting; anything it says about our file is a finding
    said = [ln for ln in (proc.stdout + proc.stderr).splitlines() if unit.name.split("@")[0] in ln]
    assert proc.returncode == 0 and not said, proc.stdout + proc.stderr


@pytest.mark.slow
def test_unit_exec_start_brings_the_gateway_up_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    """Runs the unit's ExecStart as systemd would (%i, Environment=, EnvironmentFile=), then SIGTERM."""
    svc = _unit(_venv_unit(tmp_path))["Service"]
    etc = tmp_path / "etc"
    etc.mkdir()
    shutil.copy(ZENOH / "gateway.json5", etc / "gateway.json5")
    shutil.copy(PAPER, etc / "lab.toml")
    # the certificates as an operator installs them: one node's bundle, unpacked into /etc/ubswarm/pki
    import tarfile

    from ubswarm_mesh.cli.main import main
    from ubswarm_mesh.security.pki import load_pki

    assert main(["certs", "--fleet", str(PAPER), "--out", str(tmp_path / "pki"), "--swarm", "svc",
                 "--bundle", "gateway", str(tmp_path / "gw.tar")]) == 0
    with tarfile.open(tmp_path / "gw.tar") as tar:
        tar.extractall(etc / "pki", filter="data")
    port = free_port()
    (etc / "lab.env").write_text(
        f"UBSWARM_SWARM=svc\nUBSWARM_LISTEN=tcp/127.0.0.1:{port}\nUBSWARM_ARGS=--robot R1 --robot R2\n")
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin")}
    for line in svc["Environment"]:
        k, _, v = line.partition("=")
        env[k] = v
    assert env["UBSWARM_ZENOH_CONFIG"] == str(etc / "gateway.json5")
    envfile = svc["EnvironmentFile"][0].lstrip("-").replace("%i", "lab")
    for line in Path(envfile).read_text().splitlines():
        k, _, v = line.partition("=")
        env[k] = v
    cmd = svc["ExecStart"][0].replace("%i", "lab").replace("$UBSWARM_ARGS", env["UBSWARM_ARGS"])
    (tmp_path / "var" / "lab").mkdir(parents=True)
    proc = subprocess.Popen(shlex.split(cmd), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=dict(env, PYTHONUNBUFFERED="1"))
    session = None
    try:
        assert proc.stderr is not None
        up: list[str] = []
        for line in proc.stderr:
            up.append(line)
            if "2 proxies on swarm 'svc'" in line:
                break
        else:
            pytest.fail(f"the service's command exited {proc.wait()}:\n{''.join(up)}")
        assert any("peer R1 up" in ln for ln in up) and any("peer R2 up" in ln for ln in up), up
        session = open_session(MeshConfig(listen=(loopback_endpoint(free_port()),),
                                          connect=(f"tcp/127.0.0.1:{port}",),
                                          tls=load_pki(tmp_path / "pki").tls("operator")))
        k = Keys("svc")
        session.wait_alive(k.alive_all, [k.alive("R1"), k.alive("R2")], timeout=30.0)
    finally:
        if session is not None:
            session.close()
        proc.send_signal(signal.SIGTERM)  # what `systemctl stop` sends (KillSignal)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    # exit 0 on SIGTERM: Restart=on-failure leaves a stopped service stopped
    assert proc.returncode == 0
    assert (tmp_path / "var" / "lab" / "events").is_dir()
