"""A gateway's status train (mesh/train.py): its rules on a publisher that records what it is given,
then a real gateway on a loopback mesh whose statuses reach another peer in shared trains."""

from __future__ import annotations

import threading
import time

import pytest

from ubswarm_mesh.clock import ScaledClock
from ubswarm_mesh.kb import load_fleet
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.gateway import Gateway
from ubswarm_mesh.mesh.net import open_loopback_mesh
from ubswarm_mesh.mesh.proxy import ProxyOptions
from ubswarm_mesh.mesh.train import StatusTrain
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Status

from .meshproc import PAPER


class Recorder:
    """A publisher (what the train needs of a session) that keeps every put, in order."""

    zid = "0123456789abcdef"

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.put_event = threading.Event()

    def publish(self, key: str, payload: bytes, qos: object = None) -> None:
        self.puts.append((key, payload))
        self.put_event.set()


def wait(pred, what: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_a_train_leaves_when_its_last_member_gives_its_status_in_the_order_given() -> None:
    rec = Recorder()
    train = StatusTrain(rec, hold_s=600.0)  # no timer can send it in this test's time
    try:
        members = [train.join() for _ in range(3)]
        train.put("a", b"1", None)
        train.put("b", b"1", None)
        assert rec.puts == []  # one member has not given its own yet
        train.put("c", b"1", None)
        assert rec.puts == [("a", b"1"), ("b", b"1"), ("c", b"1")]
        assert (train.trains, train.sent) == (1, 3)
        for m in members:
            m.close()
    finally:
        train.close()


def test_a_late_member_holds_the_others_only_for_the_hold() -> None:
    rec = Recorder()
    train = StatusTrain(rec, hold_s=0.05)
    try:
        train.join()
        train.join()  # never gives a status
        train.put("a", b"1", None)
        assert rec.put_event.wait(30.0), "the waiting status was never sent"
        assert rec.puts == [("a", b"1")]
    finally:
        train.close()


def test_a_member_leaving_sends_a_train_it_was_the_last_missing_from() -> None:
    rec = Recorder()
    train = StatusTrain(rec, hold_s=600.0)
    try:
        train.join()
        gone = train.join()
        train.put("a", b"1", None)
        assert rec.puts == []
        gone.close()
        gone.close()  # idempotent: it left once
        assert rec.puts == [("a", b"1")]
        train.put("a", b"2", None)  # one member left: a train of one
        assert rec.puts[-1] == ("a", b"2")
    finally:
        train.close()


def test_closing_the_train_sends_what_waits_and_later_statuses_at_once() -> None:
    rec = Recorder()
    train = StatusTrain(rec, hold_s=600.0)
    for _ in range(2):
        train.join()
    train.put("a", b"1", None)
    train.close()
    assert rec.puts == [("a", b"1")]
    train.put("b", b"1", None)
    assert rec.puts[-1] == ("b", b"1")


def test_the_grid_puts_every_member_on_the_same_instant_within_one_period() -> None:
    train = StatusTrain(Recorder(), hold_s=1.0)
    try:
        period = 0.5
        for now in (0.0, 0.01, 0.37, 0.49, 0.5, 12.34, 1e6 + 0.123):
            s = train.slot(now, period)
            assert s <= now < s + period
            assert train.slot(s, period) == pytest.approx(s)  # the instant is on the grid
            assert train.slot(s + period * 0.999, period) == pytest.approx(s)
        assert 0.0 <= train.phase < 1.0
    finally:
        train.close()


def test_two_sessions_trains_send_at_different_phases_of_a_period() -> None:
    """The phase comes from the session's id: processes of one swarm do not all send at once."""
    a, b = Recorder(), Recorder()
    b.zid = "fedcba9876543210"
    ta, tb, tc = StatusTrain(a), StatusTrain(b), StatusTrain(Recorder())
    try:
        assert ta.phase != tb.phase
        assert ta.slot(10.0, 0.5) != tb.slot(10.0, 0.5)
        assert tc.phase == ta.phase  # the same id, the same phase
    finally:
        for t in (ta, tb, tc):
            t.close()


def test_a_hold_that_is_not_positive_is_refused() -> None:
    with pytest.raises(ValueError, match="hold must be > 0"):
        StatusTrain(Recorder(), hold_s=0.0)


def test_a_gateways_statuses_reach_another_peer_in_trains_carrying_several_robots() -> None:
    """On a real mesh: three proxies of one gateway, statuses at 4 Hz, started 90 ms apart (longer
    than the hold).  Every status arrives at the other peer decoded and in order per robot, and the
    train carried more statuses than it made trains: after its first status each proxy's instants
    fall on the gateway's grid, so their statuses go together."""
    fleet = load_fleet(PAPER)
    clock = ScaledClock(1.0, epoch=0.0)
    swarm = "train1"
    keys = Keys(swarm)
    mesh = open_loopback_mesh(2)
    got: dict[str, list[int]] = {}
    lock = threading.Lock()

    def on_status(key: str, payload: bytes) -> None:
        env = codec.decode(payload)
        assert isinstance(env.body, Status)
        with lock:
            got.setdefault(env.body.robot, []).append(env.seq)

    mesh[1].subscribe(keys.robots("status"), on_status)
    gw = Gateway(fleet, ["R1", "R2", "R3"], mesh[0], clock, ProxyOptions(swarm=swarm, status_hz=4), owns_session=False)
    try:
        gw.start(on_started=lambda _p: time.sleep(0.09))
        assert gw.train is not None
        wait(lambda: all(len(got.get(r, ())) >= 8 for r in ("R1", "R2", "R3")), "8 statuses of each robot")
        with lock:
            for rid, seqs in got.items():
                assert seqs == sorted(seqs), f"{rid}'s statuses out of order: {seqs}"
        assert gw.train.sent > gw.train.trains, (gw.train.sent, gw.train.trains)
    finally:
        gw.stop()
        mesh.close()


def test_a_lone_proxy_has_no_train() -> None:
    fleet = load_fleet(PAPER)
    mesh = open_loopback_mesh(1)
    try:
        gw = Gateway(fleet, ["R1"], mesh[0], ScaledClock(1.0, epoch=0.0), ProxyOptions(swarm="train2"),
                     owns_session=False)
        assert gw.train is None
    finally:
        mesh.close()
