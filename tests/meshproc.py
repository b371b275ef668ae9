"""Real robot proxies in real processes (``ubswarm peer``), for fault tests.

Every process listens on its own free loopback port and connects to the ones
before it in one fixed order (the robots, then the tool, the supervisor and any
other spare), multicast scouting and gossip off; the test process joins as a tool
peer.  One side of each pair connects: with both dialling each other, Zenoh 1.x
sometimes merges a thawed peer's reconnect into the stale transport, and that pair
exchanges nothing again (about 1 thaw in 9 under load; eclipse-zenoh/zenoh#2806,
#1886).  Gossip would dial the other way again.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.control import MissionControl
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
from ubswarm_mesh.mesh.session import MeshConfig, open_session

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "deploy" / "fleets" / "paper.toml"
RESCUE = ROOT / "sim" / "scenarios" / "rescue.toml"


class Proc:
    """One ``ubswarm`` child process whose stderr lines are queued."""

    def __init__(self, name: str, argv: list[str], log: Path, *, prefix: tuple[str, ...] = (),
                 env: dict[str, str] | None = None) -> None:
        """``prefix`` runs the command inside something, e.g. ``("ip", "netns", "exec", "ns1")``."""
        self.name = name
        self.log = log
        self.lines: queue.Queue[str] = queue.Queue()
        env = dict(os.environ if env is None else env, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [*prefix, sys.executable, "-m", "ubswarm_mesh.cli.main", *argv],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True, env=env, cwd=ROOT,
        )
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stderr is not None
        with open(self.log, "a") as out:
            for line in self.proc.stderr:
                out.write(line)
                out.flush()
                self.lines.put(line.rstrip("\n"))

    def expect(self, text: str, timeout: float = 60.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"{self.name} never printed {text!r} in {timeout} s; see {self.log}"
                                     f"{self._stacks()}")
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            if text in line:
                return line

    def _stacks(self) -> str:
        """Ask a live child where its threads are (``ubswarm`` prints them on SIGUSR1) and wait for
        the dump in its log: a child that stopped talking shows where it stopped."""
        if self.proc.poll() is not None:
            return f" (it exited with {self.proc.returncode})"
        os.kill(self.proc.pid, signal.SIGUSR1)
        deadline = time.monotonic() + 10.0
        while (left := deadline - time.monotonic()) > 0:
            try:
                if "most recent call first" in self.lines.get(timeout=left):
                    time.sleep(0.5)  # the rest of the dump
                    return " (its threads' stacks are at the end of the log)"
            except queue.Empty:
                break
        return " (it printed no stacks on SIGUSR1 within 10 s)"

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


class Swarm:
    """Proxies of a fleet, one process each, plus a tool session in this process."""

    def __init__(self, tmp: Path, robots: list[str], *, speed: float, lease: float | None = 1.0,
                 swarm: str = "t", fleet: Path = PAPER, extra_ports: int = 2) -> None:
        self.tmp = tmp
        self.speed = speed
        self.lease = lease
        self.swarm = swarm
        self.fleet = fleet
        self.eventlog = tmp / "events"
        self.ports = {r: free_port() for r in robots}
        self.spare = [free_port() for _ in range(extra_ports)]
        self.procs: dict[str, Proc] = {}
        self.env: dict[str, dict[str, str]] = {}  # a robot's whole environment, when not this process's
        self.clock = ScaledClock(speed, epoch=0.0)
        self.keys = Keys(swarm)
        self.session = None

    def endpoints(self, exclude: int | None = None) -> list[str]:
        ports = [*self.ports.values(), *self.spare]
        return [loopback_endpoint(p) for p in ports if p != exclude]

    def before(self, port: int) -> list[str]:
        """The endpoints a process on ``port`` dials: those before it in the fixed order."""
        ports = [*self.ports.values(), *self.spare]
        return [loopback_endpoint(p) for p in ports[:ports.index(port)]]

    @property
    def zenoh_config(self) -> Path:
        path = self.tmp / "zenoh-no-gossip.json5"
        if not path.exists():
            path.write_text('{ scouting: { gossip: { enabled: false } } }\n')
        return path

    def mesh_args(self, port: int) -> list[str]:
        out = ["--swarm", self.swarm, "--listen", loopback_endpoint(port)]
        if self.lease is not None:  # None: no --lease and no file (a file's lease would stand), the default
            out += ["--lease", str(self.lease), "--config", str(self.zenoh_config)]
        for ep in self.before(port):
            out += ["--connect", ep]
        return out

    def start_robot(self, rid: str) -> Proc:
        argv = ["peer", "--fleet", str(self.fleet), "--robot", rid, "--speed", str(self.speed),
                "--eventlog", str(self.eventlog), "--status-hz", "4", *self.mesh_args(self.ports[rid])]
        p = Proc(rid, argv, self.tmp / f"{rid}.log", env=self.env.get(rid))
        self.procs[rid] = p
        p.expect(f"peer {rid} up")
        return p

    def start_supervisor(self) -> Proc:
        port = self.spare[1]
        argv = ["supervise", "--fleet", str(self.fleet), "--speed", str(self.speed), *self.mesh_args(port)]
        p = Proc("supervisor", argv, self.tmp / "supervisor.log")
        self.procs["supervisor"] = p
        p.expect("supervisor up")
        return p

    def tool(self) -> MissionControl:
        if self.session is None:
            port = self.spare[0]
            cfg = MeshConfig(listen=(loopback_endpoint(port),), connect=tuple(self.before(port)),
                             lease_s=self.lease, config_file=str(self.zenoh_config))
            self.session = open_session(cfg)
        return MissionControl(self.session, self.keys, self.clock)

    def wait_robots(self, robots: set[str], timeout: float = 60.0) -> None:
        ctl = self.tool()
        deadline = time.monotonic() + timeout
        while not robots <= ctl.robots(timeout=1.0):
            if time.monotonic() > deadline:
                raise AssertionError(f"robots {sorted(robots - ctl.robots())} never became alive")
            time.sleep(0.1)

    def close(self) -> None:
        for p in self.procs.values():
            p.stop()
        if self.session is not None:
            self.session.close()


#: a command given Ctrl-C closes down within this many seconds, or the test fails: past it, the
#: CLI's backstop ends the process and prints where each thread was stuck (into the failure)
CLOSE_WITHIN_S = 5.0


def interrupt_env() -> dict[str, str]:
    """The environment for a child that a test will Ctrl-C: its backstop fires at CLOSE_WITHIN_S, and
    a crash on the way out prints every thread's stack too."""
    return dict(os.environ, UBSWARM_INTERRUPT_GRACE_S=str(CLOSE_WITHIN_S), PYTHONFAULTHANDLER="1")


def assert_closed_on_its_own(code: int, stderr: str) -> None:
    """After Ctrl-C: the command itself returned 130; the backstop did not have to end it."""
    from ubswarm_mesh.cli.main import BACKSTOP_MESSAGE

    assert BACKSTOP_MESSAGE not in stderr, f"still closing down {CLOSE_WITHIN_S} s after Ctrl-C:\n{stderr}"
    assert code == 130 and "ubswarm: interrupted" in stderr, f"exit {code}:\n{stderr}"
