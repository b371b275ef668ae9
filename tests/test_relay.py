"""The TCP relay (``ubswarm relay``): delay and jitter in order, loss as stalls, nothing lost; its CLI's errors.

Real sockets on loopback: an echo server behind the relay, a client in front.
"""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from ubswarm_mesh.mesh.net import free_port
from ubswarm_mesh.mesh.relay import LinkShape, Relay, parse_duration, parse_fraction, parse_hostport

from .meshproc import ROOT


@pytest.fixture
def echo():
    """An echo server on loopback; yields its address."""
    srv = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def serve() -> None:
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=_echo, args=(c,), daemon=True).start()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    yield srv.getsockname()[:2]
    stop.set()
    srv.close()
    t.join(5)


def _echo(c: socket.socket) -> None:
    with c:
        while data := c.recv(65536):
            c.sendall(data)


def _roundtrip(s: socket.socket, data: bytes) -> float:
    t0 = time.perf_counter()
    s.sendall(data)
    got = b""
    while len(got) < len(data):
        chunk = s.recv(65536)
        assert chunk, "the relay closed the connection"
        got += chunk
    assert got == data
    return time.perf_counter() - t0


def test_relay_delays_every_chunk_both_ways_and_keeps_bytes_in_order(echo) -> None:
    relay = Relay(("127.0.0.1", 0), echo, LinkShape(delay_s=0.05, jitter_s=0.02), seed=3)
    addr = relay.start()
    try:
        with socket.create_connection(addr, timeout=30) as s:
            rtts = [_roundtrip(s, bytes([i]) * 100) for i in range(10)]
            # a stream of many writes comes back whole and in order through the jittered link
            blob = random.Random(1).randbytes(300_000)
            sender = threading.Thread(target=lambda: [s.sendall(blob[i:i + 1000]) for i in range(0, len(blob), 1000)])
            sender.start()
            got = b""
            while len(got) < len(blob):
                got += s.recv(65536)
            sender.join(30)
            assert got == blob
    finally:
        relay.close()
    # the delay is applied each way (an echo crosses it twice): at least 2 x (50 - 20) ms
    assert min(rtts) >= 0.06, rtts
    assert all(0.03 <= h <= 0.07 for h in relay.stats.held_s), (min(relay.stats.held_s), max(relay.stats.held_s))
    assert relay.stats.stalled == 0 and relay.stats.connections == 1


def test_relay_loss_stalls_the_stream_by_the_rto_and_loses_nothing(echo) -> None:
    relay = Relay(("127.0.0.1", 0), echo, LinkShape(delay_s=0.0, loss=0.5, rto_s=0.15), seed=7)
    addr = relay.start()
    try:
        with socket.create_connection(addr, timeout=30) as s:
            rtts = [_roundtrip(s, f"message {i}".encode()) for i in range(10)]
    finally:
        relay.close()
    st = relay.stats
    assert st.stalled > 0 and st.chunks == 20, st.as_dict()
    assert st.bytes == 2 * sum(len(f"message {i}") for i in range(10))
    stalled = [r for r in rtts if r >= 0.15]
    clean = [r for r in rtts if r < 0.15]
    assert stalled and clean, rtts  # some round trips waited a retransmission timeout, others did not
    assert {round(h, 3) for h in st.held_s} == {0.0, 0.15}


def test_relay_closes_the_client_side_when_the_target_is_not_listening() -> None:
    dead = ("127.0.0.1", free_port())
    relay = Relay(("127.0.0.1", 0), dead, LinkShape(delay_s=0.01))
    addr = relay.start()
    try:
        with socket.create_connection(addr, timeout=30) as s:
            s.settimeout(30)
            assert s.recv(10) == b""  # closed, not hung
    finally:
        relay.close()
    assert relay.stats.failed_dials == 1


def test_relay_arguments_name_what_is_wrong() -> None:
    assert parse_duration("50ms") == 0.05 and parse_duration("0.2s") == 0.2
    assert parse_fraction("2%") == 0.02 and parse_fraction("0.1") == 0.1
    assert parse_hostport(":7448") == ("0.0.0.0", 7448) and parse_hostport("[::1]:7447") == ("::1", 7447)
    with pytest.raises(ValueError, match="with a unit"):
        parse_duration("50")
    with pytest.raises(ValueError, match="within 0..100%"):
        parse_fraction("150%")
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_hostport("10.250.1.1")
    with pytest.raises(ValueError, match="delay must be 0..60 s"):
        LinkShape(delay_s=-1.0)


def test_ubswarm_relay_cli_relays_with_its_delay_and_reports_totals_on_sigterm(echo) -> None:
    port = free_port()
    cmd = [sys.executable, "-m", "ubswarm_mesh.cli.main", "relay", "--listen", f"127.0.0.1:{port}",
           "--to", f"{echo[0]}:{echo[1]}", "--delay", "40ms", "--json"]
    bad = subprocess.run([*cmd[:-1], "--loss", "lots"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert bad.returncode == 2 and "--loss 'lots' is not a fraction" in bad.stderr, bad.stderr
    helped = subprocess.run([*cmd[:3], "relay", "--help"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert helped.returncode == 0 and "retransmission timeout" in helped.stdout, helped.stdout
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        assert f"relay listening on 127.0.0.1:{port}" in line and "delay 40 ms" in line, line
        with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
            assert _roundtrip(s, b"ping") >= 0.08
        os.kill(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0
    assert '"connections": 1' in out and '"bytes": 8' in out, out
