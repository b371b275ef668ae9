"""QoS table: category x priority -> Zenoh QoS, checked as data and on real Zenoh sessions."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from ubswarm_mesh.mesh.net import free_port
from ubswarm_mesh.wire.codec import envelope
from ubswarm_mesh.wire.messages import Category, Claim, Priority, RobotState, Status
from ubswarm_mesh.wire.qos import (
    REALTIME_FLOOR,
    QosSpec,
    qos_for,
    qos_for_envelope,
    zenoh_publisher_options,
    zenoh_put_options,
)


@pytest.mark.parametrize("prio", list(Priority))
def test_simple_blocks_reliably_at_the_message_priority(prio):
    assert qos_for(Category.SIMPLE, prio) == QosSpec(int(prio), False, "block", True)


@pytest.mark.parametrize("prio", list(Priority))
def test_realtime_is_express_dropped_and_raised(prio):
    q = qos_for(Category.REALTIME, prio)
    assert q.express and q.congestion == "drop" and q.reliable
    assert q.priority == min(int(prio), int(REALTIME_FLOOR))


@pytest.mark.parametrize("prio", list(Priority))
def test_stream_may_drop_best_effort(prio):
    assert qos_for(Category.STREAM, prio) == QosSpec(int(prio), False, "drop", False)


def test_raising_a_message_priority_raises_its_zenoh_priority():
    for cat in Category:
        ps = [qos_for(cat, p).priority for p in Priority]
        assert ps == sorted(ps)  # monotone: a higher message priority is never sent lower
    assert qos_for(Category.REALTIME, Priority.REAL_TIME).priority == 1


def test_envelope_qos_follows_its_header():
    claim = envelope(Claim("m", "s", ("R1",), 1.0, 1), "R1", 0, 0.0)
    assert qos_for_envelope(claim).congestion == "block"
    status = envelope(Status("R1", RobotState.IDLE, 0, 0, 0, 1, 1), "R1", 0, 0.0)
    assert qos_for_envelope(status) == QosSpec(int(Priority.DATA), False, "drop", False)


@pytest.mark.parametrize("bad", [0, 8, 2.0, True])
def test_qos_spec_validates_priority(bad):
    with pytest.raises(ValueError, match="priority"):
        QosSpec(bad, False, "drop", True)


def test_qos_spec_validates_congestion():
    with pytest.raises(ValueError, match="congestion"):
        QosSpec(3, False, "maybe", True)  # type: ignore[arg-type]


def test_importing_the_wire_never_imports_zenoh():
    code = "import sys, ubswarm_mesh.wire, ubswarm_mesh.wire.qos; assert 'zenoh' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_zenoh_options_are_real_zenoh_values():
    import zenoh

    opts = zenoh_publisher_options(QosSpec(2, True, "block", False))
    assert opts == {
        "priority": zenoh.Priority.INTERACTIVE_HIGH,
        "express": True,
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "reliability": zenoh.Reliability.BEST_EFFORT,
    }
    assert "reliability" not in zenoh_put_options(QosSpec(7, False, "drop", True))
    for p in Priority:
        assert int(zenoh_put_options(QosSpec(int(p), False, "drop", True))["priority"]) == int(p)


def _config(zenoh, **endpoints: str):
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    for kind, ep in endpoints.items():
        c.insert_json5(f"{kind}/endpoints", f'["{ep}"]')
    return c


@pytest.fixture
def two_peers():
    zenoh = pytest.importorskip("zenoh")
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(_config(zenoh, listen=ep))
    b = zenoh.open(_config(zenoh, connect=ep))
    yield a, b
    b.close()
    a.close()


@pytest.mark.parametrize(
    "cat, prio",
    [
        (Category.SIMPLE, Priority.DATA_LOW),
        (Category.REALTIME, Priority.DATA),
        (Category.STREAM, Priority.BACKGROUND),
    ],
)
def test_qos_travels_on_real_zenoh(two_peers, cat, prio):
    import zenoh

    a, b = two_peers
    got: list = []
    arrived = threading.Event()

    def on_sample(sample) -> None:
        got.append((sample.priority, sample.congestion_control, sample.express))
        arrived.set()

    spec = qos_for(cat, prio)
    sub = a.declare_subscriber("qos/test", on_sample)
    pub = b.declare_publisher("qos/test", **zenoh_publisher_options(spec))
    give_up = time.monotonic() + 20
    while not arrived.is_set() and time.monotonic() < give_up:  # until the peers have matched
        pub.put(b"x")
        arrived.wait(0.2)
    sub.undeclare()
    pub.undeclare()
    assert got, "no sample within 20 s"
    want_cc = (
        zenoh.CongestionControl.BLOCK
        if spec.congestion == "block"
        else zenoh.CongestionControl.DROP
    )
    assert got[0] == (getattr(zenoh.Priority, Priority(spec.priority).name), want_cc, spec.express)
