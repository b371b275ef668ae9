"""Helpers for the dashboard tests: a real server on a free port, HTTP and SSE over real sockets."""

from __future__ import annotations

import http.client
import json
import os
import queue
import threading
import time
import urllib.error
import urllib.request
from typing import Any

from ubswarm_mesh.dashboard.access import ENV_TOKEN

# The dashboards these tests start (in this process, or as commands that inherit the environment) use this
# fixed token, and the helpers below send it as a script would.
TOKEN = os.environ.setdefault(ENV_TOKEN, "test-token-0123456789")
AUTH = {"authorization": f"Bearer {TOKEN}"}


def get_json(base: str, path: str) -> Any:
    with urllib.request.urlopen(urllib.request.Request(base + path, headers=AUTH), timeout=10) as r:
        return json.loads(r.read())


def post_json(base: str, path: str, body: Any) -> tuple[int, Any]:
    """A command as the dashboard's own page sends it: JSON, with its Origin (and the token)."""
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method="POST",
                                 headers={"content-type": "application/json", "origin": base, **AUTH})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def wait_for(pred, timeout: float = 30.0, what: str = "condition", every: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(every)


class SseClient:
    """Reads ``/api/stream`` on a thread; every event goes to ``events`` as (id or None, kind, data)."""

    def __init__(self, host: str, port: int, on_event=None) -> None:
        self.conn = http.client.HTTPConnection(host, port, timeout=60)
        self.conn.request("GET", "/api/stream", headers={"accept": "text/event-stream", **AUTH})
        self.resp = self.conn.getresponse()
        assert self.resp.status == 200, self.resp.status
        self.events: queue.Queue[tuple[int | None, str, Any]] = queue.Queue()
        self.on_event = on_event
        self._closed = False
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        ev: dict[str, str] = {}
        try:
            while not self._closed:
                line = self.resp.readline()
                if not line:
                    return
                line = line.decode().rstrip("\r\n")
                if not line:
                    if "data" in ev:
                        item = (int(ev["id"]) if "id" in ev else None, ev.get("event", "message"), json.loads(ev["data"]))
                        if self.on_event is not None:
                            self.on_event(item)
                        else:
                            self.events.put(item)
                    ev = {}
                elif line.startswith(":"):
                    continue
                else:
                    k, _, v = line.partition(":")
                    ev[k] = v[1:] if v.startswith(" ") else v
        except (OSError, ValueError, http.client.HTTPException):
            return

    def next(self, pred, timeout: float = 30.0) -> tuple[int | None, str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("no matching SSE event in time")
            try:
                item = self.events.get(timeout=left)
            except queue.Empty:
                continue
            if pred(item):
                return item

    def close(self) -> None:
        self._closed = True
        sock = self.conn.sock
        if sock is not None:
            try:
                sock.shutdown(2)  # the reader sees the end of the stream and returns
            except OSError:
                pass
        self.thread.join(timeout=10)
        self.conn.close()
