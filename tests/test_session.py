"""The Zenoh layer on real loopback peers: config, pub/sub, queries, liveliness, connectivity."""

from __future__ import annotations

import queue
import signal
import socket
import threading
import time
from pathlib import Path

import pytest

from ubswarm_mesh.errors import ConfigError, MeshError
from ubswarm_mesh.mesh.net import free_port, loopback_endpoint
from ubswarm_mesh.mesh.session import MeshConfig, TransportChange, check_endpoint, open_session
from ubswarm_mesh.wire.qos import QosSpec

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"
WAIT = 20.0  # generous: the machine is small and shared


# ------------------------------------------------------------------ config (no network)


@pytest.mark.parametrize(
    "ep", ["tcp/127.0.0.1:7447", "udp/10.0.0.2:0", "tcp/[::1]:7447", "tcp/r2.local:7447",
           "tls/host:1?prio=1-3", "unixsock-stream//tmp/z.sock"],
)
def test_good_endpoints_pass(ep: str) -> None:
    assert check_endpoint(ep) == ep


@pytest.mark.parametrize(
    ("ep", "hint"),
    [("127.0.0.1:7447", "<protocol>/"), ("tcp/127.0.0.1", "<host>:<port>"),
     ("tcp/127.0.0.1:99999", "0..65535"), ("http/x:1", "unknown protocol"), ("", "string")],
)
def test_bad_endpoints_say_what_to_fix(ep: str, hint: str) -> None:
    with pytest.raises(ValueError, match="e.g. tcp/127.0.0.1:7447") as info:
        MeshConfig(connect=(ep,))
    assert hint in str(info.value)


def test_bad_fields_refused() -> None:
    with pytest.raises(ValueError, match="mode"):
        MeshConfig(mode="broker")
    with pytest.raises(ValueError, match="lease_s"):
        MeshConfig(lease_s=0)
    with pytest.raises(ValueError, match="sequence of endpoints"):
        MeshConfig(listen="tcp/127.0.0.1:7447")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="no such Zenoh config file"):
        MeshConfig(config_file="/nonexistent/z.json5")


def test_precedence_argument_environment_file_default(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7001"] },'
                 ' connect: { endpoints: ["tcp/127.0.0.1:7002"] },'
                 ' scouting: { multicast: { enabled: true } } }')
    env = {"UBSWARM_ZENOH_CONFIG": str(f), "UBSWARM_CONNECT": "tcp/127.0.0.1:7003, tcp/127.0.0.1:7004"}
    cfg = MeshConfig.resolve(listen=["tcp/127.0.0.1:7005"], lease_s=1.5, environ=env)
    z = cfg.to_zenoh_config()
    assert z.get_json("listen/endpoints") == '["tcp/127.0.0.1:7005"]'  # argument beats file
    assert z.get_json("connect/endpoints") == '["tcp/127.0.0.1:7003","tcp/127.0.0.1:7004"]'  # env beats file
    assert z.get_json("scouting/multicast/enabled") == "true"  # file beats default
    assert z.get_json("transport/link/tx/lease") == "1500"
    bare = MeshConfig.resolve(environ={}).to_zenoh_config()
    assert bare.get_json("scouting/multicast/enabled") == "false"  # our default: off
    assert bare.get_json("mode") == '"peer"'


def test_broken_config_file_is_a_config_error(tmp_path: Path) -> None:
    f = tmp_path / "bad.json5"
    f.write_text("{ mode: 42 ")
    with pytest.raises(ConfigError, match="bad.json5"):
        MeshConfig(config_file=str(f)).to_zenoh_config()


@pytest.mark.parametrize("name", ["peer-loopback.json5", "peer-lan.json5", "router.json5"])
def test_shipped_configs_load(name: str) -> None:
    z = MeshConfig(config_file=str(DEPLOY / name)).to_zenoh_config()
    assert z.get_json("mode") == ('"router"' if name.startswith("router") else '"peer"')


# ------------------------------------------------------------------ real peers


def _barrier(sender, receiver, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    """Wait until ``receiver``'s earlier declarations have reached ``sender``.

    Declarations travel in order, so once ``sender`` sees a token ``receiver``
    declared last, it also knows ``receiver``'s subscribers and queryables.
    """
    key = f"{key_prefix}/barrier/{receiver.zid}/{time.monotonic_ns()}"
    with receiver.declare_token(key):
        sender.wait_alive(key, [key], timeout=WAIT)


def test_pubsub_between_two_peers(loopback_mesh, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    a, b = loopback_mesh(2)
    got: queue.Queue[tuple[str, bytes]] = queue.Queue()
    b.subscribe(f"{key_prefix}/**", lambda k, p: got.put((k, p)))
    _barrier(a, b, key_prefix)
    simple = QosSpec(priority=5, express=False, congestion="block", reliable=True)
    realtime = QosSpec(priority=2, express=True, congestion="drop", reliable=True)
    for i in range(5):
        a.publish(f"{key_prefix}/s", b"simple-%d" % i, simple)
    a.publish(f"{key_prefix}/rt", b"urgent", realtime)
    a.publish(f"{key_prefix}/plain", b"no qos")
    received = [got.get(timeout=WAIT) for _ in range(7)]
    assert [p for k, p in received if k.endswith("/s")] == [b"simple-%d" % i for i in range(5)]
    assert (f"{key_prefix}/rt", b"urgent") in received
    assert (f"{key_prefix}/plain", b"no qos") in received


def test_get_collects_every_reply_from_five_peers(loopback_mesh, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    mesh = loopback_mesh(5)
    for i, s in enumerate(mesh):
        s.queryable(f"{key_prefix}/bid/{i}", lambda k, p, i=i: [(f"{key_prefix}/bid/{i}", b"%d" % i)])
        # five replies on ONE key: the default consolidation would merge them
        s.queryable(f"{key_prefix}/same", lambda k, p, i=i: [(f"{key_prefix}/same", b"%d" % i)])
    for s in mesh[1:]:
        _barrier(mesh[0], s, key_prefix)
    replies = mesh[0].get(f"{key_prefix}/bid/*", timeout=30.0)
    assert sorted(replies) == [(f"{key_prefix}/bid/{i}", b"%d" % i) for i in range(5)]
    same = mesh[0].get(f"{key_prefix}/same", timeout=30.0)
    assert sorted(p for _, p in same) == [b"%d" % i for i in range(5)]


def test_get_returns_early_when_expected_replies_arrived(loopback_mesh, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    mesh = loopback_mesh(5)
    release = threading.Event()
    for i, s in enumerate(mesh[:4]):
        s.queryable(f"{key_prefix}/bid/{i}", lambda k, p, i=i: [(f"{key_prefix}/bid/{i}", p or b"")])

    def stuck(key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        release.wait(60)  # a bidder that does not answer: only `expected` can end the get early
        return []

    mesh[4].queryable(f"{key_prefix}/bid/4", stuck)
    for s in mesh[1:]:
        _barrier(mesh[0], s, key_prefix)
    try:
        want = {f"{key_prefix}/bid/{i}" for i in range(4)}
        t0 = time.monotonic()
        by_keys = mesh[0].get(f"{key_prefix}/bid/*", b"call", timeout=30.0, expected=want)
        t_keys = time.monotonic() - t0
        t0 = time.monotonic()
        by_count = mesh[0].get(f"{key_prefix}/bid/*", timeout=30.0, expected=4)
        t_count = time.monotonic() - t0
    finally:
        release.set()
    assert {k for k, _ in by_keys} == want and all(p == b"call" for _, p in by_keys)
    assert len(by_count) == 4
    assert t_keys < 15.0 and t_count < 15.0  # half the timeout: it did not wait for the stuck bidder


def test_get_without_expected_stops_at_its_timeout(loopback_mesh, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    a, b = loopback_mesh(2)
    release = threading.Event()
    b.queryable(f"{key_prefix}/slow", lambda k, p: release.wait(60) and [])
    a.queryable(f"{key_prefix}/fast", lambda k, p: [(f"{key_prefix}/fast", b"ok")])
    _barrier(a, b, key_prefix)
    try:
        replies = a.get(f"{key_prefix}/*", timeout=0.5)
    finally:
        release.set()
    assert replies == [(f"{key_prefix}/fast", b"ok")]


def test_failing_handler_does_not_keep_the_asker_waiting(loopback_mesh, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    a, b = loopback_mesh(2)

    def broken(key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        raise RuntimeError("boom")

    b.queryable(f"{key_prefix}/x", broken)
    b.queryable(f"{key_prefix}/y", lambda k, p: [("elsewhere/key", b"wrong key")])
    _barrier(a, b, key_prefix)
    t0 = time.monotonic()
    assert a.get(f"{key_prefix}/*", timeout=30.0) == []
    assert time.monotonic() - t0 < 15.0  # finalised by the drops, not by the timeout


def test_liveliness_join_leave_and_alive(loopback_mesh, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    a, b = loopback_mesh(2)
    events: queue.Queue[tuple[str, str]] = queue.Queue()
    a.watch_liveliness(f"{key_prefix}/alive/*", lambda k: events.put(("join", k)),
                       lambda k: events.put(("leave", k)))
    tok = b.declare_token(f"{key_prefix}/alive/R2")
    assert events.get(timeout=WAIT) == ("join", f"{key_prefix}/alive/R2")
    assert a.alive(f"{key_prefix}/alive/*") == {f"{key_prefix}/alive/R2"}
    tok.close()
    assert events.get(timeout=WAIT) == ("leave", f"{key_prefix}/alive/R2")
    assert a.alive(f"{key_prefix}/alive/*") == set()


def test_kill_9_is_seen_before_the_lease(loopback_mesh, spawn_peer, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    mesh = loopback_mesh(1)
    events: queue.Queue[tuple[str, str]] = queue.Queue()
    mesh[0].watch_liveliness(f"{key_prefix}/alive/*", lambda k: events.put(("join", k)),
                             lambda k: events.put(("leave", k)))
    child = spawn_peer(mesh, f"{key_prefix}/alive/R9", lease_s=60.0)
    assert events.get(timeout=WAIT) == ("join", f"{key_prefix}/alive/R9")
    t0 = time.monotonic()
    child.signal(signal.SIGKILL)
    assert events.get(timeout=30.0) == ("leave", f"{key_prefix}/alive/R9")
    assert time.monotonic() - t0 < 30.0  # well inside the 60 s lease: the TCP close told us


def test_frozen_peer_is_cut_off_after_its_lease(loopback_mesh, spawn_peer, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    mesh = loopback_mesh(1)
    changes: queue.Queue[TransportChange] = queue.Queue()
    mesh[0].watch_transports(changes.put, history=True)
    child = spawn_peer(mesh, f"{key_prefix}/alive/R7", lease_s=1.0)
    up = changes.get(timeout=WAIT)
    assert (up.zid, up.up, up.isolated) == (child.zid, True, False)
    child.signal(signal.SIGSTOP)
    down = changes.get(timeout=WAIT)  # after the child's 1 s lease
    assert (down.zid, down.up, down.isolated) == (child.zid, False, True)
    child.signal(signal.SIGCONT)
    # the thawed child learns it was cut off from everyone, then reconnects
    assert child.expect("transport down") == "transport down 0"
    assert child.expect("transport up") == "transport up 1"
    again = changes.get(timeout=WAIT)
    assert (again.zid, again.up, again.isolated) == (child.zid, True, False)
    assert mesh[0].peers() == {child.zid}


def test_router_config_opens_and_peers_join_it(key_prefix: str) -> None:
    router_ep = loopback_endpoint(free_port())
    cfg = MeshConfig(config_file=str(DEPLOY / "router.json5"), listen=(router_ep,),
                     multicast_scouting=False)
    with open_session(cfg) as router, open_session(
        MeshConfig(listen=(loopback_endpoint(free_port()),), connect=(router_ep,))
    ) as peer:
        tok = f"{key_prefix}/alive/peer"
        peer.declare_token(tok)
        router.wait_alive(tok, [tok], timeout=WAIT)
        assert router.zid in peer.peers()


def test_close_is_idempotent_and_threadsafe(loopback_mesh, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    a, b = loopback_mesh(2)
    closed = threading.Event()

    def close_inside_callback(key: str, payload: bytes) -> None:
        b.close()  # from a zenoh callback thread
        closed.set()

    b.subscribe(f"{key_prefix}/close", close_inside_callback)
    _barrier(a, b, key_prefix)
    a.publish(f"{key_prefix}/close", b"now")
    assert closed.wait(WAIT)
    threads = [threading.Thread(target=b.close) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT)
    assert b.closed
    with pytest.raises(MeshError, match="closed"):
        b.publish(f"{key_prefix}/x", b"late")
    with pytest.raises(MeshError, match="closed"):
        b.get(f"{key_prefix}/x", timeout=1.0)
    b.close()


def test_bad_get_arguments(loopback_mesh) -> None:  # type: ignore[no-untyped-def]
    (a,) = loopback_mesh(1)
    with pytest.raises(ValueError, match="timeout"):
        a.get("x/y", timeout=0)
    with pytest.raises(ValueError, match="collection of reply keys"):
        a.get("x/y", expected="x/y")
    assert a.get("x/y", expected=0) == []
    with pytest.raises(MeshError):
        a.get("x/**/**//", timeout=1.0)


# ------------------------------------------------------------------ bench functions (small sizes)


def test_roundtrip_bench_counts_complete_rounds_and_skips_stragglers() -> None:
    from ubswarm_mesh.bench.roundtrip import query_roundtrip

    r = query_roundtrip(4, rounds=20, warmup=2, stragglers=1, timeout=30.0)
    assert (r["peers"], r["replies_per_get"], r["complete_rounds"]) == (4, 2, 20)
    assert 0 < r["min_ms"] <= r["median_ms"] <= r["p99_ms"] <= r["max_ms"] < 15_000.0


def test_rss_probe_reads_a_fresh_process() -> None:
    from ubswarm_mesh.bench.roundtrip import session_rss

    r = session_rss(2)
    assert r["sessions"] == 2 and r["rss_mib"] > r["rss_base_mib"] > 0
    assert r["threads"] > r["threads_base"]


def test_the_publisher_cache_is_bounded_and_an_evicted_key_still_publishes(loopback_mesh, key_prefix: str) -> None:  # type: ignore[no-untyped-def]
    from ubswarm_mesh.mesh.session import MAX_PUBLISHERS

    a, b = loopback_mesh(2)
    got: queue.Queue[str] = queue.Queue()
    b.subscribe(f"{key_prefix}/k/0", lambda k, p: got.put(k))
    _barrier(a, b, key_prefix)
    a.publish(f"{key_prefix}/k/0", b"first")
    assert got.get(timeout=10) == f"{key_prefix}/k/0"
    for i in range(1, MAX_PUBLISHERS + 50):  # one mission after another brings new keys
        a.publish(f"{key_prefix}/k/{i}", b"x")
    assert len(a._publishers) == MAX_PUBLISHERS
    assert (f"{key_prefix}/k/0", next(iter(a._publishers))[1]) not in a._publishers  # evicted
    a.publish(f"{key_prefix}/k/0", b"again")  # declared anew
    assert got.get(timeout=10) == f"{key_prefix}/k/0"


def test_zenoh_refuses_messages_past_the_codec_limit_and_a_file_may_only_lower_it(tmp_path: Path) -> None:
    import json

    from ubswarm_mesh.limits import MAX_TRANSPORT_MESSAGE_BYTES

    def rx_max(cfg: MeshConfig) -> int:
        return json.loads(cfg.to_zenoh_config().get_json("transport/link/rx/max_message_size"))

    assert rx_max(MeshConfig()) == MAX_TRANSPORT_MESSAGE_BYTES  # Zenoh's own default is 1 GiB
    lower, higher = tmp_path / "lower.json5", tmp_path / "higher.json5"
    lower.write_text('{ transport: { link: { rx: { max_message_size: 65536 } } } }')
    higher.write_text('{ transport: { link: { rx: { max_message_size: 1073741824 } } } }')
    assert rx_max(MeshConfig(config_file=str(lower))) == 65536
    assert rx_max(MeshConfig(config_file=str(higher))) == MAX_TRANSPORT_MESSAGE_BYTES


_SHM_PROBE = """
import threading
from ubswarm_mesh.mesh.net import open_loopback_mesh
mesh = open_loopback_mesh(2)
a, b = mesh.sessions
got = threading.Event()
sub = b.subscribe("shmprobe/**", lambda k, p: got.set() if len(p) == 20000 else None)
for _ in range(600):
    a.publish("shmprobe/x", b"x" * 20000)
    if got.wait(0.05):
        break
maps = {line.split()[-1] for line in open("/proc/self/maps") if "/dev/shm/" in line and ".zenoh" in line}
print("received" if got.is_set() else "lost", len(maps))
sub.close()
mesh.close()
"""


def test_no_message_goes_through_zenoh_shared_memory(tmp_path: Path) -> None:
    """Zenoh 1.x would copy every message over 3 KB into a 16 MiB /dev/shm pool that each peer on
    the machine maps (220 MiB a proxy at N = 50) and a killed process leaves behind.  In a fresh
    process (nothing else of the suite's mapped there), two peers exchange a 20 KB message."""
    import subprocess
    import sys

    file = tmp_path / "shm.json5"
    file.write_text('{ transport: { shared_memory: { enabled: true } } }')
    for cfg in (MeshConfig(), MeshConfig(config_file=str(file))):
        assert cfg.to_zenoh_config().get_json("transport/shared_memory/enabled") == "false"
    out = subprocess.run([sys.executable, "-c", _SHM_PROBE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["received", "0"], out.stdout  # delivered, and no pool mapped


def test_free_ports_are_distinct_bindable_and_outside_the_ephemeral_range() -> None:
    """Outgoing connections take their source ports from the ephemeral range, so a listen port drawn
    there is soon taken again on a busy machine: free_port draws below it, never one port twice."""
    lo, hi = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    ports = [free_port() for _ in range(200)]
    assert len(set(ports)) == len(ports)
    assert all(not lo <= p <= hi and p not in range(7447, 7463) for p in ports), sorted(ports)[:10]
    with socket.socket() as s:
        s.bind(("127.0.0.1", ports[-1]))
