"""Hosts in Linux network namespaces, made and removed by the code that uses them (tests, benchmarks).

:class:`Lab` builds LANs (one bridge each, in a namespace of its own) and hosts
(a namespace each, with loopback up and a veth ``eth<k>`` plugged into a LAN's
bridge); a host may sit on several LANs (a router between sites).  Addresses
are ``10.250.<lan>.<n>/24``, inside the namespaces only: nothing is routed to
or from the machine's own network, and no traffic leaves the namespaces.
:meth:`Lab.cut` / :meth:`Lab.heal` take a host's link down and up (in its own
namespace), the partition the tests inject.  :meth:`Lab.close` removes every
namespace it made (their veths and bridges go with them); use it in a finally.

Needs root and ``ip`` (iproute2): :func:`netns_unavailable` says why not, or
returns ``""``.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
from dataclasses import dataclass, field

__all__ = ["Host", "Lab", "netns_unavailable"]


def netns_unavailable() -> str:
    """Why this process cannot make namespaces and veths ('' when it can)."""
    if os.geteuid() != 0:
        return "not running as root"
    if shutil.which("ip") is None:
        return "no 'ip' command (apt-get install iproute2)"
    probe = f"ubprobe{secrets.token_hex(3)}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"'ip netns add' failed: {made.stderr.strip()}"
    try:
        veth = subprocess.run(["ip", "-n", probe, "link", "add", "a0", "type", "veth", "peer", "name", "b0"],
                              capture_output=True, text=True)
        if veth.returncode != 0:
            return f"cannot make a veth pair: {veth.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return ""


def _ip(*args: str) -> None:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)} failed: {proc.stderr.strip()}")


@dataclass
class Host:
    name: str
    ns: str
    addrs: dict[int, str] = field(default_factory=dict)  # lan -> address
    links: dict[int, str] = field(default_factory=dict)  # lan -> interface name in the host

    @property
    def ip(self) -> str:
        """The host's address on its first LAN."""
        return next(iter(self.addrs.values()))

    def prefix(self) -> tuple[str, ...]:
        """Run a command inside this host: ``[*host.prefix(), "ubswarm", ...]``."""
        return ("ip", "netns", "exec", self.ns)


class Lab:
    def __init__(self) -> None:
        self.tag = secrets.token_hex(3)  # namespaces of concurrent runs never collide
        self._namespaces: list[str] = []
        self.lans: dict[int, str] = {}  # lan -> bridge namespace
        self.hosts: dict[str, Host] = {}

    def _ns(self, name: str) -> str:
        ns = f"ub{self.tag}{name}"
        _ip("netns", "add", ns)
        self._namespaces.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")
        return ns

    def lan(self, n: int) -> str:
        """LAN ``10.250.<n>.0/24``: a bridge in a namespace of its own."""
        if not 0 <= n <= 255:
            raise ValueError(f"LAN number must be 0..255, got {n}")
        if n not in self.lans:
            ns = self._ns(f"lan{n}")
            _ip("-n", ns, "link", "add", "br0", "type", "bridge")
            _ip("-n", ns, "link", "set", "br0", "up")
            self.lans[n] = ns
        return self.lans[n]

    def host(self, name: str, *, lans: dict[int, int]) -> Host:
        """A host with one link per LAN: ``lans`` maps LAN number -> host number (its last octet)."""
        h = Host(name, self._ns(name))
        for k, (lan, n) in enumerate(sorted(lans.items())):
            br = self.lan(lan)
            inside, outside = f"eth{k}", f"{name}{k}"[:15]
            _ip("-n", h.ns, "link", "add", inside, "type", "veth", "peer", "name", outside, "netns", br)
            _ip("-n", br, "link", "set", outside, "master", "br0")
            _ip("-n", br, "link", "set", outside, "up")
            addr = f"10.250.{lan}.{n}"
            _ip("-n", h.ns, "addr", "add", f"{addr}/24", "dev", inside)
            _ip("-n", h.ns, "link", "set", inside, "up")
            h.addrs[lan] = addr
            h.links[lan] = inside
        self.hosts[name] = h
        return h

    def cut(self, host: Host, lan: int | None = None) -> None:
        """Take the host's link (to ``lan``, default every link) down, in its own namespace."""
        for ln, ifname in host.links.items():
            if lan is None or ln == lan:
                _ip("-n", host.ns, "link", "set", ifname, "down")

    def heal(self, host: Host, lan: int | None = None) -> None:
        for ln, ifname in host.links.items():
            if lan is None or ln == lan:
                _ip("-n", host.ns, "link", "set", ifname, "up")

    def close(self) -> None:
        errors = []
        for ns in reversed(self._namespaces):
            proc = subprocess.run(["ip", "netns", "del", ns], capture_output=True, text=True)
            if proc.returncode != 0:
                errors.append(f"{ns}: {proc.stderr.strip()}")
        self._namespaces.clear()
        if errors:
            raise RuntimeError("could not remove namespaces: " + "; ".join(errors))

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
