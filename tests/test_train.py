"""A gateway's status train (mesh/train.py): its rules on a publisher that records what it is given,
then a real gateway on a loopback mesh whose statuses reach another peer in shared trains."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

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

from .dashboard_util import wait_for
from .meshproc import PAPER


class Recorder:
    """A publisher (what the train needs of a session) that keeps every put, in order."""

    zid = "0123456789abcdef"

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.put_event = threading.Event()

        self.put_at: list[float] = []  # monotonic time of each put

    def publish(self, key: str, payload: bytes, qos: object = None) -> None:
        self.puts.append((key, payload))
        self.put_at.append(time.monotonic())
        self.put_event.set()


@contextmanager
def train_on(hold_s: float, members: int = 0) -> Iterator[tuple[Recorder, StatusTrain]]:
    """A train of ``members`` on a :class:`Recorder`, closed after the test."""
    rec = Recorder()
    train = StatusTrain(rec, hold_s=hold_s)
    for _ in range(members):
        train.join()
    try:
        yield rec, train
    finally:
        train.close()


def test_a_train_leaves_when_its_last_member_gives_its_status_in_the_order_given() -> None:
    with train_on(600.0) as (rec, train):  # no timer can send it in this test's time
        members = [train.join() for _ in range(3)]
        train.put("a", b"1", None)
        train.put("b", b"1", None)
        assert rec.puts == []  # one member has not given its own yet
        train.put("c", b"1", None)
        assert rec.puts == [("a", b"1"), ("b", b"1"), ("c", b"1")]
        assert (train.trains, train.sent) == (1, 3)
        for m in members:
            m.close()


def test_a_late_member_holds_the_others_for_the_hold_then_they_leave_without_it() -> None:
    with train_on(0.2, members=2) as (rec, train):  # the second member never gives a status
        given = time.monotonic()
        train.put("a", b"1", None)
        assert rec.put_event.wait(30.0), "the waiting status was never sent"
        assert rec.puts == [("a", b"1")]
        assert rec.put_at[0] - given >= 0.2  # it waited the hold for the late one


def test_a_member_leaving_sends_a_train_it_was_the_last_missing_from() -> None:
    with train_on(600.0, members=1) as (rec, train):
        gone = train.join()
        train.put("a", b"1", None)
        assert rec.puts == []
        gone.close()
        gone.close()  # idempotent: it left once
        assert rec.puts == [("a", b"1")]
        train.put("a", b"2", None)  # one member left: a train of one
        assert rec.puts[-1] == ("a", b"2")


def test_closing_the_train_sends_what_waits_and_later_statuses_at_once() -> None:
    with train_on(600.0, members=2) as (rec, train):
        train.put("a", b"1", None)
        train.close()
        assert rec.puts == [("a", b"1")]
        train.put("b", b"1", None)
        assert rec.puts[-1] == ("b", b"1")


def test_the_grid_gives_every_time_within_a_period_the_same_instant_at_or_before_it() -> None:
    with train_on(1.0) as (_rec, train):
        period = 0.5
        for now in (0.0, 0.01, 0.37, 0.49, 0.5, 12.34, 1e6 + 0.123):
            s = train.slot(now, period)
            assert s <= now < s + period
            assert train.slot(s, period) == pytest.approx(s)  # the instant is on the grid
            assert train.slot(s + period * 0.999, period) == pytest.approx(s)
        assert 0.0 <= train.phase < 1.0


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
        wait_for(lambda: all(len(got.get(r, ())) >= 8 for r in ("R1", "R2", "R3")), what="8 statuses of each robot")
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
    gw = Gateway(fleet, ["R1"], mesh[0], ScaledClock(1.0, epoch=0.0), ProxyOptions(swarm="train2"),
                 owns_session=False)
    try:
        gw.start()
        assert gw.proxies and gw.train is None and gw.proxies[0]._train is None
    finally:
        gw.stop()
        mesh.close()
