"""The dashboard obeys only its operator: token, own origin, own Host names; over real HTTP on a real mesh.

Each refused request is answered 401 or 403 with a one-line reason, counted, and
nothing reaches the swarm (a subscriber on every robot's command key hears nothing).
"""

from __future__ import annotations

import http.client
import json
import threading
import time
from collections.abc import Iterator

import pytest

from ubswarm_mesh.dashboard.access import SECURITY_HEADERS, Access, cookie_name
from ubswarm_mesh.dashboard.server import Dashboard, ServerThread
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.net import open_loopback_mesh
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import DeviceState, Mode, RobotState, Status

from .dashboard_util import TOKEN, post_json, wait_for
from .meshproc import RESCUE

SWARM = "dashacc"


class Rig:
    def __init__(self) -> None:
        self.mesh = open_loopback_mesh(2)
        self.keys = Keys(SWARM)
        self.heard: list[str] = []
        self.envelopes: list = []
        self._lock = threading.Lock()
        self.sub = self.mesh[1].subscribe(f"{self.keys.prefix}/robot/*/cmd", self._hear)
        self.specs = self.mesh[1].subscribe(f"{self.keys.prefix}/mission/**", self._hear)
        self.dash = Dashboard(self.mesh[0], SWARM, mission_dirs=[RESCUE.parent])
        self.server = ServerThread(self.dash.app).start()
        self.port = self.server.port
        st = Status("R2", RobotState.IDLE, 1.0, 2.0, 0.0, 1000.0, 1.0, Mode.DECENTRALIZED, (), (("cam", DeviceState.OK),))
        self.mesh[1].publish(self.keys.status("R2"), codec.encode(codec.envelope(st, "R2", 1, time.time())))
        wait_for(lambda: "R2" in self.dash.state.robots, what="R2 in the dashboard")

    def _hear(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.heard.append(key)
            self.envelopes.append(codec.decode(payload))

    def request(self, method: str, path: str, body: bytes | None = None, **headers: str) -> tuple[int, dict, dict]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        hdrs = {k.replace("_", "-"): v for k, v in headers.items()}
        conn.request(method, path, body=body, headers=hdrs)
        r = conn.getresponse()
        raw = r.read()
        out = {k.lower(): v for k, v in r.getheaders()}
        conn.close()
        try:
            data = json.loads(raw) if raw else {}
        except ValueError:
            data = {"raw": raw.decode(errors="replace")}
        return r.status, data, out

    def close(self) -> None:
        self.server.stop()
        self.mesh.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


DRAIN = json.dumps({"action": "drain", "mah": 0}).encode()
BEARER = f"Bearer {TOKEN}"


def attacks(port: int) -> list[tuple[str, str, bytes, dict[str, str], int, str]]:
    """(method, path, body, headers, status, words): what the hostile page of the report tried, and more."""
    own = f"http://127.0.0.1:{port}"
    return [
        # the report's attack: text/plain from another site, no preflight
        ("POST", "/api/robots/R2/fault", DRAIN, {"content-type": "text/plain", "origin": "http://evil.example"},
         401, "no token"),
        ("POST", "/api/stop-all", b"{}", {"content-type": "text/plain", "origin": "http://evil.example"},
         401, "no token"),
        # with the operator's cookie (a browser sends it: 127.0.0.1 on another port is the same site)
        ("POST", "/api/robots/R2/fault", DRAIN, {"content-type": "text/plain", "origin": "http://127.0.0.1:1",
                                                 "cookie": f"{cookie_name(port)}={TOKEN}"},
         403, "Content-Type: application/json"),
        ("POST", "/api/robots/R2/fault", DRAIN, {"content-type": "application/json", "origin": "http://127.0.0.1:1",
                                                 "cookie": f"{cookie_name(port)}={TOKEN}"},
         403, "is not this dashboard's"),
        ("POST", "/api/missions", json.dumps({"file": "rescue.toml"}).encode(),
         {"content-type": "application/json", "referer": "http://evil.example/page",
          "cookie": f"{cookie_name(port)}={TOKEN}"}, 403, "is not this dashboard's"),
        ("POST", "/api/stop-all", b"{}", {"content-type": "application/json", "cookie": f"{cookie_name(port)}={TOKEN}"},
         403, "must carry its Origin"),
        ("GET", "/api/stop-all", b"", {"cookie": f"{cookie_name(port)}={TOKEN}"}, 403, "is a command: POST it"),
        # a wrong token, a token but another site's Origin, DNS rebinding (another Host)
        ("POST", "/api/stop-all", b"{}", {"content-type": "application/json", "origin": own,
                                          "authorization": "Bearer not-the-token"}, 401, "a wrong token"),
        ("POST", "/api/stop-all", b"{}", {"content-type": "application/json", "origin": "http://evil.example",
                                          "authorization": BEARER}, 403, "is not this dashboard's"),
        ("GET", "/api/state", b"", {"host": f"attacker.example:{port}", "authorization": BEARER}, 403,
         "Host attacker.example"),
        ("GET", "/api/state", b"", {}, 401, "no token"),
        ("GET", "/", b"", {}, 401, "no token"),
    ]


def test_every_attack_is_refused_with_one_line_and_nothing_reaches_the_swarm(rig: Rig) -> None:
    before = rig.dash.state.robots["R2"].status
    for method, path, body, headers, status, words in attacks(rig.port):
        code, out, hdrs = rig.request(method, path, body or None, **headers)
        assert code == status and words in out.get("error", ""), (method, path, headers, code, out)
        assert "\n" not in out["error"]
        assert hdrs["x-frame-options"] == "DENY" and "frame-ancestors 'none'" in hdrs["content-security-policy"]
    assert rig.dash.refused_total == len(attacks(rig.port))
    # the operator's own command does arrive (so silence above means refusal, not a deaf subscriber)
    code, out = post_json(rig.server.url, "/api/robots/R2/fault", {"action": "drain", "mah": 0})
    assert code == 200, out
    wait_for(lambda: rig.heard, what="the operator's drain on R2's command key")
    assert rig.heard == [rig.keys.cmd("R2")], rig.heard  # one command: the operator's, none of the attacks'
    assert rig.dash.state.robots["R2"].status == before


def test_the_url_with_the_token_logs_in_with_a_strict_httponly_cookie(rig: Rig) -> None:
    code, _, hdrs = rig.request("GET", f"/?token={TOKEN}")
    assert code == 303 and hdrs["location"] == "/"
    cookie = hdrs["set-cookie"]
    assert cookie.startswith(f"{cookie_name(rig.port)}={TOKEN};") and "HttpOnly" in cookie and "SameSite=Strict" in cookie
    code, out, _ = rig.request("GET", "/?token=wrong-token-value")
    assert code == 401 and "wrong token" in out["error"]
    code, out, hdrs = rig.request("GET", "/", cookie=f"{cookie_name(rig.port)}={TOKEN}")
    assert code == 200 and 'data-testid="robot-table"' in out["raw"]
    for name, value in SECURITY_HEADERS:
        assert hdrs[name] == value
    code, out, _ = rig.request("GET", "/api/state", cookie=f"{cookie_name(rig.port)}={TOKEN}")
    assert code == 200 and "R2" in out["robots"]
    code, _, _ = rig.request("GET", "/static/app.js")  # the shipped files are public; the Host rule still holds
    assert code == 200
    code, out, _ = rig.request("GET", "/static/app.js", host="rebind.example")
    assert code == 403 and "Host rebind.example" in out["error"]


def test_host_names_served_are_loopback_the_bound_host_and_the_allowed_ones() -> None:
    a = Access("t" * 16, bind_host="0.0.0.0", allow_hosts=["dash.lan", "10.0.0.5"])
    ok = {"host": "x"}

    def host(h: str) -> int | None:
        r = a.check("GET", "/api/state", {"host": h, "authorization": "Bearer " + "t" * 16}, {}, "http", 8470)
        return None if r is None else r.status
    for good in ("localhost:8470", "127.0.0.1:8470", "[::1]:8470", "dash.lan:8470", "10.0.0.5", "LOCALHOST"):
        assert host(good) is None, good
    for bad in ("0.0.0.0:8470", "evil.example:8470", "127.0.0.2:8470", "", "dash.lan.evil:8470"):
        assert host(bad) == 403, bad
    assert Access("t" * 16, bind_host="192.168.1.4").check(
        "GET", "/api/state", {**ok, "host": "192.168.1.4:1", "authorization": "Bearer " + "t" * 16}, {}, "http", 1) is None
    with pytest.raises(ValueError, match="at least 8"):
        Access("short")


def test_cli_prints_the_url_with_a_random_token_or_the_given_one() -> None:
    import os
    import re
    import signal
    import subprocess
    import sys

    from ubswarm_mesh.dashboard.access import ENV_TOKEN

    from .meshproc import ROOT

    env = {k: v for k, v in os.environ.items() if k != ENV_TOKEN}
    tokens = []
    for extra in ([], ["--token", "scripted-token-42"]):
        proc = subprocess.Popen([sys.executable, "-m", "ubswarm_mesh.cli.main", "dashboard", "--port", "0", *extra],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                cwd=ROOT, env=env)
        try:
            line = proc.stderr.readline()
            m = re.search(r"on http://127\.0\.0\.1:(\d+)/\?token=(\S+) ", line)
            assert m, line
            tokens.append(m.group(2))
            conn = http.client.HTTPConnection("127.0.0.1", int(m.group(1)), timeout=10)
            conn.request("GET", "/api/features", headers={"authorization": f"Bearer {m.group(2)}"})
            assert conn.getresponse().status == 200
            conn.close()
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert len(tokens[0]) >= 24 and tokens[1] == "scripted-token-42"


def test_with_secure_the_dashboard_serves_https_with_the_operators_certificate(tmp_path) -> None:
    import re
    import signal
    import ssl
    import subprocess
    import sys

    from ubswarm_mesh.cli.main import main

    from .meshproc import PAPER, ROOT

    pki = tmp_path / "pki"
    assert main(["certs", "--fleet", str(PAPER), "--out", str(pki)]) == 0
    proc = subprocess.Popen([sys.executable, "-m", "ubswarm_mesh.cli.main", "dashboard", "--port", "0",
                             "--secure", str(pki)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        line = proc.stderr.readline()
        m = re.search(r"on https://127\.0\.0\.1:(\d+)/\?token=(\S+) ", line)
        assert m, line
        port, token = int(m.group(1)), m.group(2)
        ctx = ssl.create_default_context(cafile=str(pki / "ca.pem"))  # the fleet CA vouches for the operator
        conn = http.client.HTTPSConnection("127.0.0.1", port, timeout=10, context=ctx)
        conn.request("GET", f"/?token={token}")
        r = conn.getresponse()
        r.read()
        assert r.status == 303 and "; Secure" in r.getheader("set-cookie")
        cert = conn.sock.getpeercert()
        assert dict(x[0] for x in cert["subject"])["commonName"].startswith("operator.")
        conn.close()
        plain = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        with pytest.raises((ConnectionError, http.client.HTTPException, OSError)):
            plain.request("GET", "/api/state", headers={"authorization": f"Bearer {token}"})
            plain.getresponse().read()
        plain.close()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_everything_the_dashboard_sends_is_one_origin_with_one_sequence(rig: Rig) -> None:
    """Commands and mission specs go through one Outbox: origin ``dashboard``, numbered 1, 2, 3, ... without a gap."""
    for body in ({"action": "cover", "device": "cam"}, {"action": "restore", "device": "cam"}):
        assert post_json(rig.server.url, "/api/robots/R2/fault", body)[0] == 200
    code, out = post_json(rig.server.url, "/api/missions", {"file": "rescue.toml"})
    assert code == 200, out
    assert post_json(rig.server.url, "/api/robots/R2/remove", {"reassign": False})[0] == 200
    wait_for(lambda: len(rig.envelopes) >= 4, what="four messages from the dashboard")
    mine = [e for e in rig.envelopes if e.origin == "dashboard"]
    assert len(mine) == len(rig.envelopes) >= 4
    assert sorted(e.seq for e in mine) == list(range(1, len(mine) + 1)), [e.seq for e in mine]
