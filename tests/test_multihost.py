"""Several machines, each its own network namespace: the deployment doc's multi-machine commands, run as written.

Every machine runs secure, as the doc says: ``ubswarm certs`` makes the fleet's
PKI once (the addresses each node is dialled at as subject alternative names),
``ubswarm certs --bundle`` packs each machine's files, and each host runs in a
folder of its own holding only its bundle (``pki/``) and the repository's
``deploy/`` and ``sim/``; every command gets ``--secure pki``.  One run of the
three-host scenario is plain, with ``--insecure`` (without it each command
refuses to start: its endpoints leave loopback).

Three gateway hosts on one LAN (10.250.1.0/24, a bridge in a namespace of its
own) each run one ``ubswarm peer`` process for their robots (A: R1, R2; B: R4,
R5; C: R3, the camera robot that searches and detects), and a laptop host
starts the rescue with ``ubswarm mission start ... --wait --json``.  Only one
side of each pair dials (B dials A; C dials A and B; the laptop dials all
three), every node has the same lease.  Mid-mission, host C's link goes down:
the majority (4 of 5 robots) must re-auction C's sub-task to another robot at a
higher epoch and complete the mission while C, without quorum, pauses (its
process logs that it lost quorum and paused its work, after the cut); when
the link comes back C learns it lost its claim and every view converges.  The
claims event logs of all proxies are checked with the partition and the heal
as faults (one holder set at a time, settled, nothing lost, no false death).
The two-site case puts a Zenoh router (``ubswarm router``) on each site and
one link between the routers.  The slow-link case runs the three-host scenario
with every link between hosts through an ``ubswarm relay`` in front of the
dialled host's listener (50 ms each way, ±20 ms jitter, 2 % of chunks stalled
200 ms as a lost TCP segment is): tc netem is not needed.

Needs root (network namespaces): skipped outside CI without it, failed in CI.
"""

from __future__ import annotations

import datetime
import json
import queue
import re
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.kb import load_mission
from ubswarm_mesh.mesh.eventlog import Fault, FaultKind, check_all, merge_logs
from ubswarm_mesh.mesh.proxy import ProxyOptions

from .meshproc import ROOT, Proc
from .netns import Host, Lab, require_netns

pytestmark = pytest.mark.slow

SPEED = 15.0  # R3 detects for 90 mission s = 6 wall s: it is still detecting when it learns it is cut off
LEASE = 3.0  # wall seconds, the same on every node (overrides the files' 5 s); as the loopback fault tests,
# generous enough that a loaded 2-core machine never misses keep-alives for this long
FENCE = ProxyOptions().fence_s
GATEWAY = "deploy/zenoh/gateway.json5"
LAPTOP = "deploy/zenoh/laptop.json5"
ROUTER = "deploy/zenoh/router.json5"
FLEET = "deploy/fleets/paper.toml"
MISSION = "sim/scenarios/rescue.toml"
PKI = "pki"  # on every machine: the folder its bundle was unpacked into
DOCS = (ROOT / "docs" / "deployment.md", ROOT / "README.md")  # where "From one laptop to two sites" lives
SECTION = "From one laptop to two sites"

# The site plans of the README: host -> ({LAN: host number}, robots, addresses it dials), in start order.
# One LAN, three gateways and a laptop:
SITE = {
    "A": ({1: 1}, ["R1", "R2"], []),
    "B": ({1: 2}, ["R4", "R5"], ["10.250.1.1"]),
    "C": ({1: 3}, ["R3"], ["10.250.1.1", "10.250.1.2"]),
}
LAPTOP_AT = {1: 10}
LAPTOP_DIALS = ["10.250.1.1", "10.250.1.2", "10.250.1.3"]
# Two sites, a router each (LAN 0 joins the routers); the laptop is on site 1, the majority's:
ROUTERS = {
    "R1x": ({0: 1, 1: 254}, [], []),
    "R2x": ({0: 2, 2: 254}, [], ["10.250.0.1"]),
}
SITES2 = {
    "A": ({1: 1}, ["R1", "R2"], ["10.250.1.254"]),
    "B": ({1: 2}, ["R4", "R5"], ["10.250.1.254", "10.250.1.1"]),
    "C": ({2: 1}, ["R3"], ["10.250.2.254"]),
}
LAPTOP2_DIALS = ["10.250.1.254", "10.250.1.1", "10.250.1.2"]  # its router for site 2, its site's gateways directly
SITE2_TOOL_DIALS = ["10.250.2.254", "10.250.2.1"]  # as a laptop of site 2 would: its router and gateway
# One LAN again, every host's listener behind a relay on port 7448 that the others dial instead:
RELAY_PORT = 7448
RELAY_SHAPE = ["--delay", "50ms", "--jitter", "20ms", "--loss", "2%"]
RELAYED = {
    "A": ({1: 1}, ["R1", "R2"], []),
    "B": ({1: 2}, ["R4", "R5"], ["10.250.1.1:7448"]),
    "C": ({1: 3}, ["R3"], ["10.250.1.1:7448", "10.250.1.2:7448"]),
}
LAPTOP_RELAYED = ["10.250.1.1:7448", "10.250.1.2:7448", "10.250.1.3:7448"]
# The addresses each identity is dialled at (its certificate's names: TLS checks the dialled one). A and B
# serve two robots each, so they run as the fleet's gateway identity; C serves R3 alone, as R3.
SANS = [("gateway", "10.250.1.1"), ("gateway", "10.250.1.2"), ("R3", "10.250.1.3"), ("R3", "10.250.2.1"),
        ("router", "10.250.0.1"), ("router", "10.250.1.254"), ("router", "10.250.2.254")]
IDENTITY = {"A": "gateway", "B": "gateway", "C": "R3", "R1x": "router", "R2x": "router", "L": "operator"}


def certs_argv() -> list[str]:
    """Once, on the machine that keeps the fleet CA."""
    return ["certs", "--fleet", FLEET, "--out", PKI, *(a for ident, ip in SANS for a in ("--san", f"{ident}={ip}"))]


def bundle_argv(ident: str) -> list[str]:
    """Each machine's files, to copy there and unpack into its pki/."""
    return ["certs", "--out", PKI, "--bundle", ident, f"{ident}.tar"]


def secure_flags(secure: bool) -> list[str]:
    return ["--secure", PKI] if secure else ["--insecure"]


def _dial(ips: list[str]) -> list[str]:
    """``--connect`` options: an address alone is a host's Zenoh listener (port 7447)."""
    return [a for ip in ips for a in ("--connect", f"tcp/{ip}" if ":" in ip else f"tcp/{ip}:7447")]


def gateway_argv(host: str, site: dict = SITE, secure: bool = True) -> list[str]:
    """The doc's command for one gateway host (without the test-only options)."""
    _, robots, dials = site[host]
    return ["peer", "--config", GATEWAY, "--fleet", FLEET, *(a for r in robots for a in ("--robot", r)),
            *secure_flags(secure), *_dial(dials)]


def router_argv(host: str, secure: bool = True) -> list[str]:
    return ["router", "--config", ROUTER, *secure_flags(secure), *_dial(ROUTERS[host][2])]


def relay_argv(ip: str) -> list[str]:
    """The relay in front of the Zenoh listener of the host at ``ip``."""
    return ["relay", "--listen", f"{ip}:{RELAY_PORT}", "--to", "127.0.0.1:7447", *RELAY_SHAPE]


def mission_argv(dials: list[str] = LAPTOP_DIALS, secure: bool = True) -> list[str]:
    return ["mission", "start", MISSION, "--config", LAPTOP, *secure_flags(secure), *_dial(dials), "--wait"]


def status_argv(dials: list[str] = LAPTOP_DIALS, secure: bool = True) -> list[str]:
    return ["mission", "status", "rescue", "--config", LAPTOP, *secure_flags(secure), *_dial(dials)]


def deployment_doc() -> tuple[Path, str]:
    """The page holding the multi-machine steps: docs/deployment.md once moved there, else the README."""
    for path in DOCS:
        if path.is_file() and SECTION in (text := path.read_text()):
            return path, text
    raise AssertionError(f"no page has the section {SECTION!r}: looked in {', '.join(str(p) for p in DOCS)}")


def test_the_deployment_doc_shows_the_commands_the_namespace_tests_run() -> None:
    path, text = deployment_doc()
    cmds = [certs_argv(), *(bundle_argv(i) for i in ("gateway", "R3", "operator", "router")),
            *(gateway_argv(h) for h in SITE), mission_argv(), status_argv(),
            *(router_argv(h) for h in ROUTERS), *(gateway_argv(h, SITES2) for h in SITES2), mission_argv(LAPTOP2_DIALS),
            relay_argv("10.250.1.1"), *(gateway_argv(h, RELAYED) for h in ("B", "C")), mission_argv(LAPTOP_RELAYED)]
    for argv in cmds:
        cmd = "ubswarm " + shlex.join(argv)
        assert cmd in text, f"{path.name} lacks: {cmd}"


def test_the_doc_commands_refuse_clear_text_without_secure() -> None:
    """Each machine's command, with neither --secure nor --insecure, stops at once: exit 2, one line."""
    for argv in (gateway_argv("B"), router_argv("R1x"), mission_argv()):
        plain = [a for a in argv if a not in ("--secure", PKI)]
        done = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", *plain], capture_output=True, text=True,
                              cwd=ROOT, timeout=60)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, done.stderr
        assert "clear text" in lines[0] and "--secure DIR" in lines[0] and "--insecure" in lines[0], lines


# ------------------------------------------------------------------ helpers


class Tool:
    """A ``ubswarm`` command in a host: stderr lines queued (progress), stdout kept (JSON)."""

    def __init__(self, host: Host, argv: list[str], log: Path, cwd: Path = ROOT) -> None:
        self.log = log
        self.lines: queue.Queue[str] = queue.Queue()
        self.out: list[str] = []
        self.proc = subprocess.Popen([*host.prefix(), sys.executable, "-m", "ubswarm_mesh.cli.main", *argv],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, cwd=cwd)
        self._pumps = [threading.Thread(target=self._pump_err, daemon=True),
                       threading.Thread(target=self._pump_out, daemon=True)]
        for t in self._pumps:
            t.start()

    def _pump_err(self) -> None:
        assert self.proc.stderr is not None
        with open(self.log, "a") as f:
            for line in self.proc.stderr:
                f.write(line)
                f.flush()
                self.lines.put(line.rstrip("\n"))

    def _pump_out(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.out.append(line)

    def expect(self, pattern: str, timeout: float = 60.0) -> re.Match[str]:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"never saw /{pattern}/ within {timeout} s; see {self.log}")
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            m = rx.search(line)
            if m:
                return m

    def wait(self, timeout: float) -> int:
        rc = self.proc.wait(timeout=timeout)
        for t in self._pumps:
            t.join(10)
        return rc

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def run_in(host: Host, argv: list[str], timeout: float = 60.0, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*host.prefix(), sys.executable, "-m", "ubswarm_mesh.cli.main", *argv],
                          capture_output=True, text=True, cwd=cwd, timeout=timeout)


def machines(tmp: Path, names: list[str], swarm: str) -> dict[str, Path]:
    """One folder per machine: its own bundle unpacked into pki/ (an operator's too where tools run), and the
    repository's deploy/ and sim/.  The PKI is made as the doc says, in a folder of its own (the CA's machine)."""
    ca_home = tmp / "ca"
    ca_home.mkdir()
    (ca_home / "deploy").symlink_to(ROOT / "deploy")
    # --swarm: the test's own swarm name, as on every other command
    for argv in ([*certs_argv(), "--swarm", swarm],
                 *(bundle_argv(i) for i in sorted({IDENTITY[n] for n in names} | {"operator"}))):
        done = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", *argv], capture_output=True, text=True,
                              cwd=ca_home, timeout=120)
        assert done.returncode == 0, done.stderr
    import tarfile

    out = {}
    for name in names:
        home = tmp / "machines" / name
        (home / PKI).mkdir(parents=True, mode=0o700)
        for ident in dict.fromkeys([IDENTITY[name], "operator"]):
            with tarfile.open(ca_home / f"{ident}.tar") as tar:
                tar.extractall(home / PKI, filter="data")
        assert not (home / PKI / "ca.key").exists()
        for d in ("deploy", "sim"):
            (home / d).symlink_to(ROOT / d)
        out[name] = home
    return out


def in_dir(host: Host, home: Path | None) -> tuple[str, ...]:
    """``host``'s prefix, run from the machine's own folder (``Proc`` always starts in the repository)."""
    return (*host.prefix(), *(("env", "-C", str(home)) if home is not None else ()))


@pytest.fixture
def lab():
    require_netns()
    lab = Lab()
    try:
        yield lab
    finally:
        lab.close()


def make_hosts(lab: Lab, plan: dict) -> dict[str, Host]:
    return {name: lab.host(name, lans=lans) for name, (lans, _, _) in plan.items()}


def extra(swarm: str, tmp: Path) -> list[str]:
    """Test-only options: a swarm of its own, faster mission time, a short lease, the claims logs."""
    return ["--swarm", swarm, "--speed", f"{SPEED:g}", "--lease", f"{LEASE:g}", "--eventlog", str(tmp / "events")]


def start_gateways(lab: Lab, hosts: dict[str, Host], tmp: Path, swarm: str, site: dict,
                   homes: dict[str, Path] | None) -> dict[str, Proc]:
    procs: dict[str, Proc] = {}
    for name in site:  # in the plan's order: each dials only those started before it
        # -v: the coordinator's INFO lines too (R3's "claims re-read; resuming" after the heal)
        procs[name] = Proc(name, ["-v", *gateway_argv(name, site, homes is not None), *extra(swarm, tmp)],
                           tmp / f"{name}.log", prefix=in_dir(hosts[name], homes and homes[name]))
    for name, p in procs.items():
        up = p.expect(f"{len(site[name][1])} proxies on swarm", timeout=90.0)
        assert ("mutual TLS as" in up) == (homes is not None), up
    return procs


def _addr(col: str) -> tuple[str, int]:
    ip, _, port = col.rpartition(":")
    return ip.removeprefix("[").removeprefix("::ffff:").removesuffix("]"), int(port)


def tcp_links(host: Host) -> list[tuple[tuple[str, int], tuple[str, int]]]:
    """(local, remote) of the host's established TCP connections to other hosts (loopback ones are
    within the host: a relay's own link to its listener)."""
    out = subprocess.run([*host.prefix(), "ss", "-tnH", "state", "established"], capture_output=True, text=True,
                         timeout=30, check=True).stdout
    links = [(_addr(line.split()[-2]), _addr(line.split()[-1])) for line in out.splitlines()]
    return [(loc, rem) for loc, rem in links if not rem[0].startswith("127.") and rem[0] != "::1"]


def tcp_peers(host: Host) -> list[str]:
    """Remote addresses of the host's established TCP connections to other hosts (its Zenoh links)."""
    return [rem[0] for _, rem in tcp_links(host)]


def assert_one_link_per_pair(hosts: dict[str, Host]) -> None:
    """Only one side of each pair dialled: one TCP connection per pair of hosts, none doubled."""
    by_ip = {ip: n for n, h in hosts.items() for ip in h.addrs.values()}
    for name, h in hosts.items():
        seen = [by_ip.get(ip, ip) for ip in tcp_peers(h)]
        doubled = sorted({p for p in seen if seen.count(p) > 1})
        assert not doubled, f"host {name} has more than one link to {doubled}: {seen}"


def check_logs(tmp: Path, faults: list[Fault], until: float) -> None:
    mission = load_mission(ROOT / MISSION)
    events = [e for e in merge_logs(sorted((tmp / "events").glob("*.jsonl"))) if e.t <= until]
    claimers = {e.proxy for e in events if e.action.value == "claim"}
    assert len(claimers) >= 2, f"the logs hold too little to check: {claimers}"
    t_out = mission.gains.t_out
    # the same bounds as the loopback fault tests: settled once the orphan wait (lease + fence) and one
    # call for bids are over, with 2 s of wall-clock slack; conflicting beliefs no longer than the fence
    bound = (LEASE + FENCE + 2.0) * SPEED + t_out
    report = check_all(events, faults, bound=bound, missions={mission.id: mission.ids},
                       grace=(LEASE + 5.0) * SPEED, tolerance=(FENCE + 2.0) * SPEED)
    assert report.ok, str(report)


def claims_of(status_json: str) -> dict[str, tuple[str, int, tuple[str, ...]]]:
    (m,) = json.loads(status_json)
    return {c["subtask"]: (c["state"], c["epoch"], tuple(c["holders"])) for c in m["subtasks"]}


# ------------------------------------------------------------------ the scenario


def logged_at(line: str) -> float:
    """The wall time of a process's log line (logging's default ``asctime``, local time)."""
    return datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()


def cut_mid_mission_and_heal(
    lab: Lab, tmp: Path, swarm: str, *, plan: dict, hosts: dict[str, Host], laptop: Host, laptop_dials: list[str],
    cut, heal, views: dict[str, tuple[Host, list[str], str]], on_links=None, homes: dict[str, Path] | None = None,
) -> None:
    """Start the plan's gateways, the rescue from the laptop; cut R3 off once it detects; heal; check.

    ``homes``: each machine's folder (its bundle in pki/): every command runs ``--secure pki`` from there;
    None: plain, every command with ``--insecure``.  ``views``: name -> (host, dials, machine) of a status tool."""
    clock = ScaledClock(SPEED, epoch=0.0)
    procs: dict[str, Proc] = {}
    tool: Tool | None = None
    secure = homes is not None

    def home(name: str) -> Path:
        return homes[name] if homes is not None else ROOT
    try:
        procs = start_gateways(lab, hosts, tmp, swarm, plan, homes)
        tool = Tool(laptop, [*mission_argv(laptop_dials, secure), "--json", "--swarm", swarm, "--speed", f"{SPEED:g}",
                             "--lease", f"{LEASE:g}"], tmp / "mission.log", cwd=home("L"))
        # mid-mission: R3 has searched and is detecting (90 mission s, 6 wall s) when it is cut off
        tool.expect(r"navigate\s+done\s+epoch 1 -> R3")
        assert_one_link_per_pair({**hosts, "L": laptop})
        if on_links is not None:
            on_links()
        t_cut = clock.now()
        wall_cut = time.time()
        cut()
        m = tool.expect(r"detect\s+held\s+epoch (\d+) -> (\S+)", timeout=90.0)
        epoch, holders = int(m[1]), m[2].split(",")
        assert epoch >= 2 and "R3" not in holders, m[0]
        # the cut-off host really paused: R3's process says it lost quorum, after the cut (pausing the work
        # it ran, or taking none if its next job had not started yet; the event log below shows it never
        # finished detect)
        while True:  # an earlier "no quorum" is from the start, before the fleet was up
            paused = procs["C"].expect("R3: no quorum", timeout=60.0)
            if logged_at(paused) >= wall_cut - 1.0:
                break
        assert "pausing its work" in paused or "it takes no work" in paused, paused
        t_heal, wall_heal = clock.now(), time.time()
        heal()
        assert tool.wait(timeout=180.0) == 0, f"mission did not complete; see {tool.log}"
        summary = json.loads("".join(tool.out))
        assert summary["complete"], summary
        assert "R3" not in summary["claims"]["detect"]["holders"]
        # converged: tools on either side of the cut see the same finished mission
        seen = {}
        for name, (where, dials, machine) in views.items():
            done = run_in(where, [*status_argv(dials, secure), "--json", "--timeout", "3", "--swarm", swarm],
                          cwd=home(machine))
            assert done.returncode == 0, done.stderr
            seen[name] = claims_of(done.stdout)
        # and R3, back on the mesh, holds nothing any more (it may have learned of the hand-over as a
        # lost claim or, when it came back later, as the sub-task done)
        c_host, c_dials, c_machine = list(views.values())[-1]  # the view from R3's side of the cut
        deadline = time.monotonic() + 60.0
        while True:
            st = run_in(c_host, ["status", "--json", "--config", LAPTOP, *secure_flags(secure), *_dial(c_dials),
                                 "--swarm", swarm], cwd=home(c_machine))
            robots = json.loads(st.stdout)["robots"] if st.returncode == 0 else {}
            if "R3" in robots and not robots["R3"]["held"]:
                break
            assert time.monotonic() < deadline, f"R3 still holds {robots.get('R3', {}).get('held')}: {st.stderr}"
            time.sleep(0.5)
        first = next(iter(seen.values()))
        assert all(v == first for v in seen.values()), seen
        assert all(state == "done" for state, _, _ in first.values()), seen
        assert first["detect"][1] >= 2 and "R3" not in first["detect"][2], first
        # R3 held detect when it was cut off and never finished it; the logs keep the invariants
        events = merge_logs(sorted((tmp / "events").glob("*.jsonl")))
        assert any(e.proxy == "R3" and e.action.value == "claim" and e.subtask == "detect" and e.epoch == 1
                   and e.t < t_cut for e in events)
        assert not any(e.proxy == "R3" and e.action.value == "done" and e.subtask == "detect" for e in events)
        # R3 stands still from the cut until it has its quorum back and has re-read the claims, which its
        # own log says ("claims re-read; resuming"): links come back through Zenoh's reconnect (and the
        # relays) some seconds after the heal, and only from then does its stale belief count
        resumed = [t for t in (logged_at(line) for line in procs["C"].log.read_text().splitlines()
                               if "R3: claims re-read; resuming" in line) if t >= wall_heal - 1.0]
        assert resumed, f"R3 never logged that it resumed after the heal; see {procs['C'].log}"
        t_back = max(t_heal, resumed[0] * SPEED)  # the clock's epoch is 0: mission time is wall time x SPEED
        check_logs(tmp, [Fault(t_cut, "R3", FaultKind.PARTITION), Fault(t_back, "R3", FaultKind.HEAL)], clock.now())
    finally:
        if tool is not None:
            tool.stop()
        for p in procs.values():
            p.stop()


@pytest.mark.parametrize("secure", [True, False], ids=["secure", "plain-insecure"])
def test_three_hosts_majority_reauctions_a_cut_hosts_subtask_and_all_converge_after_heal(
    lab: Lab, tmp_path: Path, secure: bool
) -> None:
    hosts = make_hosts(lab, SITE)
    laptop = lab.host("L", lans=LAPTOP_AT)
    cut_mid_mission_and_heal(
        lab, tmp_path, "ns3", plan=SITE, hosts=hosts, laptop=laptop, laptop_dials=LAPTOP_DIALS,
        cut=lambda: lab.cut(hosts["C"]), heal=lambda: lab.heal(hosts["C"]),
        views={"laptop": (laptop, LAPTOP_DIALS, "L"), "C": (hosts["C"], LAPTOP_DIALS, "C")},
        homes=machines(tmp_path, [*SITE, "L"], "ns3") if secure else None,
    )


def test_two_sites_joined_by_routers_majority_site_goes_on_when_the_link_between_them_is_cut(
    lab: Lab, tmp_path: Path
) -> None:
    routers = make_hosts(lab, ROUTERS)
    hosts = make_hosts(lab, SITES2)
    laptop = lab.host("L", lans=LAPTOP_AT)
    homes = machines(tmp_path, [*ROUTERS, *SITES2, "L"], "ns2")
    procs: list[Proc] = []
    try:
        for name in ROUTERS:  # site 1's first: site 2's dials it
            procs.append(Proc(name, [*router_argv(name), "--lease", f"{LEASE:g}"], tmp_path / f"{name}.log",
                              prefix=in_dir(routers[name], homes[name])))
            procs[-1].expect("router ")
        procs[0].expect("router: router ")  # the routers are linked
        cut_mid_mission_and_heal(
            lab, tmp_path, "ns2", plan=SITES2, hosts={**hosts, **routers}, laptop=laptop, laptop_dials=LAPTOP2_DIALS,
            cut=lambda: lab.cut(routers["R2x"], lan=0), heal=lambda: lab.heal(routers["R2x"], lan=0),
            views={"site 1": (laptop, LAPTOP2_DIALS, "L"), "site 2": (hosts["C"], SITE2_TOOL_DIALS, "C")},
            homes=homes,
        )
    finally:
        for p in procs:
            p.stop()


def test_three_hosts_through_delaying_lossy_relays_reauction_a_cut_hosts_subtask_and_converge(
    lab: Lab, tmp_path: Path
) -> None:
    hosts = make_hosts(lab, RELAYED)
    laptop = lab.host("L", lans=LAPTOP_AT)
    relays: dict[str, Proc] = {}
    try:
        for k, (name, h) in enumerate(hosts.items()):
            relays[name] = Proc(f"relay{name}", [*relay_argv(h.ip), "--seed", str(k)], tmp_path / f"relay{name}.log",
                                prefix=h.prefix())
            relays[name].expect(f"relay listening on {h.ip}:{RELAY_PORT}")

        def through_relays() -> None:
            # every link between hosts ends at a relay's port: none bypasses the slow link
            for name, h in {**hosts, "L": laptop}.items():
                links = tcp_links(h)
                assert links, f"host {name} has no links"
                direct = [(loc, rem) for loc, rem in links if RELAY_PORT not in (loc[1], rem[1])]
                assert not direct, f"host {name} has links that bypass the relays: {direct}"

        cut_mid_mission_and_heal(
            lab, tmp_path, "nsr", plan=RELAYED, hosts=hosts, laptop=laptop, laptop_dials=LAPTOP_RELAYED,
            cut=lambda: lab.cut(hosts["C"]), heal=lambda: lab.heal(hosts["C"]),
            views={"laptop": (laptop, LAPTOP_RELAYED, "L"), "C": (hosts["C"], LAPTOP_RELAYED, "C")},
            on_links=through_relays, homes=machines(tmp_path, [*RELAYED, "L"], "nsr"),
        )
    finally:
        for p in relays.values():
            p.stop()
    # each relay carried the mesh; together they stalled some of it (the 2 % "lost" chunks)
    totals = {}
    for name, p in relays.items():
        line = p.expect("relay stopped:", timeout=30)
        totals[name] = dict((k, int(v)) for k, v in (kv.rsplit(" ", 1) for kv in line.split(": ", 1)[1].split(", ")))
        assert totals[name]["connections"] >= 1 and totals[name]["bytes"] > 10_000, totals
    assert sum(t["stalled"] for t in totals.values()) > 0, totals
