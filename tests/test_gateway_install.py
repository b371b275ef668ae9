"""A gateway install: ``pip install ubswarm-mesh`` without the ``sim`` extra, in a fresh venv.

The package is installed (not editable) from a copy of this checkout into a new
virtual environment with pip's cache, once per module; the tests then run that
venv's ``ubswarm`` and Python, never this one's.  They check that none of the
simulator's packages came along, that every ``ubswarm_mesh`` module imports
without them, that a kinematic proxy and a serial proxy (the real firmware in
simavr behind a pty, started by this process) come up on the mesh (seen from
this process through a real Zenoh session), and that the commands needing the
simulator say so in one line and exit 2.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import venv
from pathlib import Path
from typing import Any

import pytest

from tests.firmware_tools import build_firmware_and_sim
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
from ubswarm_mesh.mesh.session import MeshConfig, open_session
from ubswarm_mesh.serial.simboard import SimBoard
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Status

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SIM_MODULES = ("pymunk", "cv2", "filterpy", "matplotlib")
# what the copy leaves out: local state, builds and outputs, never sources
_SKIP = shutil.ignore_patterns(".git", ".venv", "__pycache__", "*.egg-info", "build", "dist", ".pytest_cache",
                               ".hypothesis", ".ruff_cache", "test-output", "out", "ubswarm-demo-*",
                               "ubswarm-compare-*")

FLEET = """\
[fleet]
name = "gw"

[[robot]]
id = "R1"
board = "uno"
url = "virtual"
battery_mah = 2400
capacity_mah = 2500
pose = [0.5, 0.5, 0.0]

[[robot.device]]
name = "wheel_left"
kind = "servo"
model = "Parallax continuous-rotation servo"
pins = [5]
current_ma = 150

[[robot.device]]
name = "wheel_right"
kind = "servo"
model = "Parallax continuous-rotation servo"
pins = [6]
current_ma = 150
"""

# the real firmware in simavr behind a pty (started by this process); the gateway's proxy opens the pty
SERIAL_FLEET = """\
[fleet]
name = "gwserial"

[[robot]]
id = "S1"
board = "uno"
url = "{url}"
battery_mah = 2400
capacity_mah = 2500

[[robot.device]]
name = "front_us"
kind = "ultrasonic"
model = "PING)))"
pins = ["D7"]
current_ma = 30

[[robot.device]]
name = "side_sonar"
kind = "sonar"
model = "MaxBotix LV-EZ"
pins = ["A1"]
current_ma = 3
"""


class GatewayVenv:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.bin = root / "bin"
        self.python = self.bin / "python"
        self.ubswarm = self.bin / "ubswarm"

    def run(self, *argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
        # cwd outside the checkout: imports must come from the installed package
        return subprocess.run([*argv], capture_output=True, text=True, timeout=timeout, cwd=self.root,
                              env=_clean_env())


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture(scope="module")
def gateway(tmp_path_factory: pytest.TempPathFactory) -> GatewayVenv:
    base = tmp_path_factory.mktemp("gateway-install")
    src = base / "src"
    shutil.copytree(ROOT, src, ignore=_SKIP)
    venv.EnvBuilder(with_pip=True, clear=True).create(base / "venv")
    gw = GatewayVenv(base / "venv")
    proc = gw.run(str(gw.python), "-m", "pip", "install", "--disable-pip-version-check", "-q", str(src),
                  timeout=900.0)
    assert proc.returncode == 0, f"pip install of the package without extras failed:\n{proc.stderr[-4000:]}"
    return gw


def test_gateway_install_has_no_simulator_packages(gateway: GatewayVenv) -> None:
    code = ("import importlib.util, json, sys; "
            f"print(json.dumps({{m: importlib.util.find_spec(m) is not None for m in {SIM_MODULES!r}}}))")
    proc = gateway.run(str(gateway.python), "-c", code)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == '{"pymunk": false, "cv2": false, "filterpy": false, "matplotlib": false}'
    freeze = gateway.run(str(gateway.python), "-m", "pip", "freeze", "--disable-pip-version-check").stdout.lower()
    assert "eclipse-zenoh" in freeze and "ubswarm-mesh" in freeze, freeze


def test_every_ubswarm_mesh_module_of_the_checkout_is_installed_and_imports_without_the_sim_extra(
    gateway: GatewayVenv,
) -> None:
    # the checkout's modules, found on the source tree (a package left out of pyproject's list is missing)
    want = sorted(p.relative_to(ROOT).with_suffix("").as_posix().replace("/", ".").removesuffix(".__init__")
                  for p in (ROOT / "ubswarm_mesh").rglob("*.py"))
    code = f"""
import importlib, json, pkgutil, sys
import ubswarm_mesh
assert "site-packages" in ubswarm_mesh.__file__, ubswarm_mesh.__file__
names = ["ubswarm_mesh"] + [m.name for m in pkgutil.walk_packages(ubswarm_mesh.__path__, "ubswarm_mesh.")]
for name in names:
    importlib.import_module(name)
print(json.dumps({{"names": sorted(names), "loaded": sorted(m for m in {SIM_MODULES!r} if m in sys.modules)}}))
"""
    proc = gateway.run(str(gateway.python), "-c", code)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert sorted(set(want) - set(got["names"])) == [], "modules of the checkout missing from the install"
    assert len(got["names"]) > 40 and got["loaded"] == [], got


class GatewayPeer:
    """``ubswarm peer`` of the gateway venv for one robot, up (its line on stderr) and seen alive through a real session."""

    def __init__(self, gateway: GatewayVenv, fleet: Path, rid: str, swarm: str, backend: str) -> None:
        self.keys = Keys(swarm)
        port = free_port()
        self.proc = subprocess.Popen(
            [str(gateway.ubswarm), "peer", "--fleet", str(fleet), "--robot", rid, "--swarm", swarm,
             "--listen", loopback_endpoint(port), "--lease", "2"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            cwd=gateway.root, env=_clean_env(),
        )
        self.session: Any = None
        try:
            assert self.proc.stderr is not None
            seen: list[str] = []
            for line in self.proc.stderr:
                seen.append(line)
                if f"peer {rid} up (uno, {backend})" in line:
                    break
            else:
                pytest.fail(f"the gateway proxy exited {self.proc.wait()} before coming up:\n{''.join(seen)}")
            # it is on the mesh: this process sees its liveliness token through a real session
            self.session = open_session(MeshConfig(listen=(loopback_endpoint(free_port()),),
                                                   connect=(loopback_endpoint(port),), multicast_scouting=False))
            self.session.wait_alive(self.keys.alive_all, [self.keys.alive(rid)], timeout=30.0)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> int:
        """SIGTERM; the exit code (killed after 20 s)."""
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode


def test_kinematic_proxy_comes_up_on_the_mesh_from_the_gateway_install(gateway: GatewayVenv, tmp_path: Path) -> None:
    fleet = tmp_path / "gw.toml"
    fleet.write_text(FLEET)
    peer = GatewayPeer(gateway, fleet, "R1", "gwinstall", "kinematic")
    assert peer.stop() == 0


def test_serial_proxy_on_the_firmware_in_simavr_comes_up_on_the_mesh_from_the_gateway_install(
    gateway: GatewayVenv, tmp_path: Path
) -> None:
    elf, sim = build_firmware_and_sim()  # cached per session (the serial tests build the same)
    link = tmp_path / "uno0"
    fleet = tmp_path / "serial.toml"
    fleet.write_text(SERIAL_FLEET.format(url=link))
    with SimBoard(elf=elf, sim=sim, link=link, uid="5e71a1b0a2d00002") as board:
        board.attach(7, "ultrasonic", 1.0)
        peer = GatewayPeer(gateway, fleet, "S1", "gwserial", "serial")
        try:
            # the board's scan went over the pty: S1's status says its ranger works and the absent sonar does not
            got: list[Status] = []
            ok = threading.Event()

            def on_status(key: str, payload: bytes) -> None:
                body = codec.decode(payload).body
                if isinstance(body, Status) and body.robot == "S1":
                    got.append(body)
                    ok.set()

            sub = peer.session.subscribe(peer.keys.status("S1"), on_status)
            try:
                assert ok.wait(30), "no status from the gateway's serial proxy S1"
            finally:
                sub.close()
            assert {n: s.value for n, s in got[-1].devices} == {"front_us": "ok", "side_sonar": "absent"}
        finally:
            code = peer.stop()
    assert code == 0


@pytest.mark.parametrize(
    ("argv", "what"),
    [(["demo"], "ubswarm demo rescue"), (["compare", "rescue"], "ubswarm compare"),
     (["bench", "sim"], "ubswarm bench sim")],
)
def test_simulator_commands_say_the_sim_extra_is_missing(gateway: GatewayVenv, argv: list[str], what: str) -> None:
    proc = gateway.run(str(gateway.ubswarm), *argv)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert what in lines[0] and "pip install 'ubswarm-mesh[sim]'" in lines[0], lines[0]
    assert "pymunk" in lines[0]


def test_sim_extra_is_installed_in_the_dev_environment() -> None:
    from ubswarm_mesh.extras import missing

    # ./dev installs .[sim,test]; the rest of the suite needs the simulator
    assert missing("sim") == (), f"run ./dev to install the sim extra ({sys.executable})"
