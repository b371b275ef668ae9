"""The arrival times of statuses, on a real loopback mesh: proxies sharing a session (a
gateway) share one subscriber and one table, each sees every fleet robot's arrivals, a
stranger's ids take no room, and the subscriber goes with the last proxy."""

from __future__ import annotations

import time

from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.hal.kinematic import KinematicHal
from ubswarm_mesh.kb import load_fleet
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.net import open_loopback_mesh
from ubswarm_mesh.mesh.proxy import ProxyOptions, RobotProxy

from .meshproc import PAPER


def status_subscribers(session, key: str) -> int:
    return sum(1 for d in list(session._decls) if d.what == "subscriber" and d.key == key and not d.closed)


def wait(pred, what: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def test_proxies_of_one_session_share_one_status_subscriber_and_every_arrival() -> None:
    fleet = load_fleet(PAPER)
    clock = ScaledClock(1.0, epoch=0.0)
    swarm = "heard1"
    keys = Keys(swarm)
    mesh = open_loopback_mesh(2)
    gateway, other = mesh[0], mesh[1]
    proxies = []
    try:
        for i, rid in enumerate(("R1", "R2", "R3")):
            r = fleet.robot(rid)
            p = RobotProxy(r, gateway, KinematicHal(r, clock, seed=i), clock,
                           ProxyOptions(swarm=swarm, status_hz=1), fleet=fleet)
            p.start()
            proxies.append(p)
        key = keys.robots("status")
        assert status_subscribers(gateway, key) == 1  # not one per proxy
        before = clock.now()

        def arrived() -> bool:  # again until the subscription has reached the other session
            # a stranger's status first, then a fleet robot's: whatever kept the second saw the first
            other.publish(keys.status("X9"), b"not decoded")
            other.publish(keys.status("R4"), b"not decoded")
            return all("R4" in p._heard for p in proxies)

        wait(arrived, "R4's status in every proxy's table")
        for p in proxies:
            assert p._heard["R4"] >= before
            assert "X9" not in p._heard
        proxies.pop(0).stop()
        proxies.pop(0).stop()
        assert status_subscribers(gateway, key) == 1  # R3 still uses it
        proxies.pop(0).stop()
        assert status_subscribers(gateway, key) == 0
    finally:
        for p in proxies:
            p.stop()
        mesh.close()
