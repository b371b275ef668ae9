"""The dashboard's server: one Zenoh session in, a Starlette app out.

One subscriber on ``ubswarm/<swarm>/**`` decodes every sample on Zenoh's
thread (bad ones are dropped and counted by the wire guard) and hands the
envelope to the event loop with ``call_soon_threadsafe``; everything else
(the :class:`~.state.SwarmState`, the :class:`~.fanout.Fanout`) lives on the
loop, so no lock is shared with Zenoh and a slow browser only ever fills its
own bounded queue.

HTTP:

=========================================  ======================================================
``GET /``                                  the page (static files shipped in the package)
``GET /api/state``                         the full snapshot, with ``seq``: the id of the last change in it
``GET /api/stream``                        server-sent events: ``robot``, ``mission``, ``round``, ``event``,
                                           ``meta``, each with an increasing id; ``resync`` when this client's
                                           queue overflowed (reload the snapshot)
``GET /api/mission-files``                 mission files the server offers (``--missions``)
``POST /api/missions``                     start a mission: ``{"toml": text}`` or ``{"file": name}``, optional
                                           ``"mode"`` and ``"robots"`` (the group it is assigned to)
``POST /api/missions/<mid>/stop``          stop one mission
``POST /api/stop-all``                     stop every running mission
``POST /api/robots/<rid>/fault``           ``{"action": "cover"|"fail"|"restore", "device": name}``,
                                           ``{"action": "drain", "mah": remaining}`` or ``{"action": "kill"}``: a
                                           Command on ``robot/<rid>/cmd`` (a kill of a robot this process hosts
                                           goes to its ``kill`` hook instead)
``POST /api/robots/<rid>/remove``          ``{"reassign": true}``: out of service, its sub-tasks re-auctioned
``POST /api/robots/<rid>/add``             back in service
``POST /api/robots/<rid>/firmware/prepare`` ``{"hex": text}`` or ``{}`` (its own build): what would be flashed, and a
                                           one-use ``confirm`` code (2 minutes) the page asks the operator about
``POST /api/robots/<rid>/firmware``        ``{"confirm": code}``: build its firmware and upload it to its board
                                           (``flash=True`` only)
``GET /api/compare``                       the ``compare.json`` results found in ``compare_dirs``
``GET /api/features``                      what this server can do: robots it can flash, how it kills
=========================================  ======================================================

Bad requests get a 400 with ``{"error": "..."}`` that says what to change.

Every request first passes :class:`~.access.Access` (the operator's token, the
dashboard's own origin for commands, the hosts it serves; 401 or 403 with a
one-line ``error`` otherwise, counted in ``refused`` and logged), and every
response carries the security headers (:data:`~.access.SECURITY_HEADERS`).
``GET /?token=T`` sets the session cookie and redirects to ``/``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import secrets
import threading
import time
import tomllib
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from ..client.views import DEFAULT_STALE_S
from ..clock import ScaledClock
from ..errors import ConfigError, MeshError, UbswarmError
from ..keys import SUPERVISOR_ID, Keys, check_name, matches_key
from ..wire.guard import Decoder, DropCounter, DropReason
from ..wire.messages import Action, Command, Envelope, Mode
from .access import ENV_TOKEN, SECURITY_HEADERS, Access, Refusal, cookie_name, new_token
from .fanout import ClientQueue, Fanout
from .state import Change, SwarmState

__all__ = ["Dashboard", "ServerThread", "STATIC", "FAULT_ACTIONS", "DASHBOARD_ID"]

log = logging.getLogger(__name__)

STATIC = Path(__file__).with_name("static")
DASHBOARD_ID = "dashboard"
FAULT_ACTIONS = {"cover": Action.COVER_DEVICE, "fail": Action.FAIL_DEVICE, "restore": Action.RESTORE_DEVICE,
                 "drain": Action.DRAIN_BATTERY, "kill": Action.KILL}
DEVICE_ACTIONS = frozenset({"cover", "fail", "restore"})
_MAX_TOML = 256 * 1024
FIRMWARE_CONFIRM_S = 120.0  # how long a firmware confirmation code stays good


class _BadRequest(UbswarmError, ValueError):
    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


class Dashboard:
    """The swarm view of one session, served as a Starlette app (:attr:`app`).

    ``session`` is a :class:`~ubswarm_mesh.mesh.session.MeshSession` the caller
    opened and closes; ``speed`` is the clock speed-up used to start missions
    when no robot has reported its own yet.  ``clock``: the clock missions are
    started on, when the robots run on one the caller owns (a simulation's);
    ``kill``: crashes a robot this process hosts (the demo's simulator);
    ``compare_dirs``: folders searched for ``compare.json`` results; ``fleet``
    with ``flash=True``: robots whose fleet entry names a serial board can be
    flashed from the page (``ubswarm flash``'s commands, run here).

    ``token``: the operator's token (default: ``UBSWARM_DASHBOARD_TOKEN``, else
    a fresh random one, in :attr:`token`); ``bind_host`` and ``allow_hosts``:
    the ``Host`` names it serves besides loopback (see :mod:`.access`).
    """

    def __init__(
        self,
        session: Any,
        swarm: str,
        *,
        speed: float = 1.0,
        mission_dirs: Sequence[str | Path] = (),
        stale_s: float = DEFAULT_STALE_S,
        queue_len: int = 2000,
        coalesce_s: float = 0.1,
        query_timeout: float = 2.0,
        clock: Any = None,
        kill: Callable[[str], None] | None = None,
        compare_dirs: Sequence[str | Path] = (),
        fleet: Any = None,
        flash: bool = False,
        token: str | None = None,
        bind_host: str = "127.0.0.1",
        allow_hosts: Sequence[str] = (),
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.session = session
        self.keys = Keys(swarm)
        self.speed = float(speed)
        self.mission_dirs = tuple(Path(d) for d in mission_dirs)
        self.queue_len = queue_len
        self.query_timeout = query_timeout
        self.clock = clock
        self.kill = kill
        self.compare_dirs = tuple(Path(d) for d in compare_dirs)
        self.fleet = fleet
        self.flash = flash
        self._flashing: set[str] = set()
        self._confirms: dict[str, tuple[str, str | None, float]] = {}  # code -> (robot, hex or None, expires)
        self.token = token or os.environ.get(ENV_TOKEN) or new_token()
        self.access = Access(self.token, bind_host=bind_host, allow_hosts=allow_hosts)
        self.refused: list[tuple[int, str, str, str]] = []  # (status, method, path, reason), the latest 100
        self.refused_total = 0
        self.state = SwarmState(swarm, stale_s=stale_s)
        self.fanout = Fanout(coalesce_s)
        self.drops = DropCounter(time.monotonic)
        self._decoder = Decoder(self.drops)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._decls: list[Any] = []
        self._tasks: list[asyncio.Task[Any]] = []
        self._flush_handle: asyncio.TimerHandle | None = None
        # the one MissionControl commands go through, and the clock speed it was made for (-1: ``clock``'s)
        self._ctl: Any = None
        self._ctl_speed: float | None = None
        self._closing = False
        self._starting: set[str] = set()  # missions whose start is being published (the loop's thread)
        self.app = self._build_app()

    # ------------------------------------------------------------------ mesh side
    def _on_sample(self, key: str, payload: bytes) -> None:
        """Zenoh's thread: decode (or drop and count), then hand over to the loop."""
        env = self._decoder.decode_or_drop(payload, source=key, now=None)
        if env is None:
            return
        if not matches_key(key, env.body):
            self.drops.drop(key, DropReason.UNEXPECTED, f"{type(env.body).__name__} does not belong on this key")
            return
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._fold, key, env, time.time())

    def _on_alive(self, key: str, present: bool) -> None:
        loop = self._loop
        rid = self.keys.alive_id(key)
        if loop is not None and not loop.is_closed() and rid is not None and rid != SUPERVISOR_ID:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._presence, rid, present)

    def _fold(self, key: str, env: Envelope, now: float) -> None:
        self._submit(self.state.apply(key, env, now), now)
        ended = self.state.pop_ended()
        if ended:
            self._spawn(self._ask_records(f"mission {', '.join(ended)} ended"))

    def _presence(self, rid: str, present: bool) -> None:
        now = time.time()
        self._submit(self.state.alive(rid, present, now), now)

    def _submit(self, changes: list[Change], now: float) -> None:
        for c in changes:
            self.fanout.submit(c, now)
        self._schedule_flush(now)

    def _schedule_flush(self, now: float) -> None:
        due = self.fanout.coalescer.next_due()
        if due is not None and self._flush_handle is None and self._loop is not None:
            self._flush_handle = self._loop.call_later(max(0.0, due - now), self._flush)

    def _flush(self) -> None:
        self._flush_handle = None
        now = time.time()
        self.fanout.flush(now)
        self._schedule_flush(now)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.append(task)
        task.add_done_callback(lambda t: self._tasks.remove(t) if t in self._tasks else None)

    async def _query(self, selector: str) -> None:
        """A get whose replies are folded like samples (catching up with what was said before us)."""
        try:
            replies = await asyncio.to_thread(self.session.get, selector, timeout=self.query_timeout)
        except MeshError as exc:
            log.warning("dashboard: query %s failed: %s", selector, exc)
            return
        for key, payload in replies:
            self._on_sample(key, payload)

    async def _ask_records(self, why: str) -> None:
        log.info("dashboard: asking for mission records (%s)", why)
        await self._query(self.keys.records)

    async def _housekeeping(self) -> None:
        was_live = None
        last_meta = 0.0
        while True:
            await asyncio.sleep(0.5)
            now = time.time()
            self.state.drops = self.drops.total
            changes = self.state.expire(now)
            live = self.state.live(now)
            if live != was_live or now - last_meta >= 1.0:
                changes.append(self.state.meta_change(now))
                was_live, last_meta = live, now
            self._submit(changes, now)

    async def start(self) -> None:
        """Subscribe and catch up; called by the app's lifespan on the server's loop."""
        self._loop = asyncio.get_running_loop()
        s, k = self.session, self.keys
        self._decls.append(s.subscribe(k.all, self._on_sample))
        self._decls.append(s.watch_liveliness(
            k.alive_all, lambda key: self._on_alive(key, True), lambda key: self._on_alive(key, False), history=True
        ))
        self._spawn(self._housekeeping())
        for sel in (k.spec_all, k.claims(), k.robots_all):
            self._spawn(self._query(sel))
        self._spawn(self._ask_records("start-up"))
        log.info("dashboard: watching %s", k.all)

    def close_streams(self) -> None:
        """End every SSE stream (from any thread), so a server that stops is not held by open pages."""
        def close() -> None:
            self._closing = True
            for c in list(self.fanout.clients):
                c.wake()

        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(close)

    async def stop(self) -> None:
        for d in self._decls:
            with contextlib.suppress(MeshError):
                d.close()
        self._decls.clear()
        if self._flush_handle is not None:
            self._flush_handle.cancel()
        for t in list(self._tasks):
            t.cancel()
        for t in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._loop = None

    # ------------------------------------------------------------------ commands
    def _control(self) -> Any:
        """The MissionControl on the robots' clock.  Every message of origin ``dashboard`` goes through its
        Outbox, so the origin has one sequence: a new clock speed gets a new control whose Outbox
        goes on from the last number."""
        from ..mesh.control import MissionControl
        from ..mesh.outbox import Outbox

        if self.clock is not None:
            speed, clock = -1.0, self.clock
        else:
            speeds = self.state.speeds()
            if len(speeds) > 1:
                raise _BadRequest(
                    f"the robots run at different clock speeds ({', '.join(f'{s:g}' for s in sorted(speeds))}); "
                    "restart them with one --speed", 409)
            speed = next(iter(speeds)) if speeds else self.speed
            clock = None
        if self._ctl is None or self._ctl_speed != speed:
            clock = clock or ScaledClock(speed, epoch=0.0)
            first = self._ctl.outbox.seq if self._ctl is not None else 0
            ctl = MissionControl(self.session, self.keys, clock, origin=DASHBOARD_ID)
            ctl.outbox = Outbox(self.session, self.keys, DASHBOARD_ID, clock, first_seq=first)
            self._ctl, self._ctl_speed = ctl, speed
        return self._ctl

    def mission_files(self) -> dict[str, Path]:
        out: dict[str, Path] = {}
        for d in self.mission_dirs:
            if d.is_dir():
                for p in sorted(d.glob("*.toml")):
                    out.setdefault(p.name, p)
        return out

    def _parse_mission(self, body: dict[str, Any]) -> Any:
        from ..kb.loader import load_mission, parse_mission

        if "toml" in body:
            text = body["toml"]
            if not isinstance(text, str) or not text.strip():
                raise _BadRequest("'toml' must be the text of a mission file")
            if len(text) > _MAX_TOML:
                raise _BadRequest(f"the mission file is over {_MAX_TOML // 1024} KiB; is it a mission file?")
            name = str(body.get("name") or "<uploaded>")
            try:
                data = tomllib.loads(text)
            except tomllib.TOMLDecodeError as exc:
                raise _BadRequest(f"{name}: bad TOML syntax: {exc}; fix the file at that place") from exc
            mission = parse_mission(data, name)
        elif "file" in body:
            files = self.mission_files()
            path = files.get(str(body["file"]))
            if path is None:
                raise _BadRequest(f"no mission file {body['file']!r} here; choose one of: {', '.join(files) or '(none)'}")
            mission = load_mission(path)
        else:
            raise _BadRequest("give the mission as {'toml': <file text>} or {'file': <name from /api/mission-files>}")
        robots = body.get("robots")
        if robots:
            if not isinstance(robots, list):
                raise _BadRequest("'robots' must be a list of robot ids")
            mission = replace(mission, robots=tuple(check_name(r, "robot id") for r in robots))
        return mission

    async def start_mission(self, body: dict[str, Any]) -> dict[str, Any]:
        try:
            mode = Mode(body.get("mode") or Mode.DECENTRALIZED.value)
        except ValueError:
            raise _BadRequest(f"mode must be one of {', '.join(m.value for m in Mode)}") from None
        mission = self._parse_mission(body)
        running = self.state.missions.get(mission.id)
        if mission.id in self._starting or (
                running is not None and running.status == "running" and running.started_at is not None):
            raise _BadRequest(f"mission {mission.id!r} is already running; stop it first", 409)
        ctl = self._control()
        self._starting.add(mission.id)  # a second request while this one publishes is refused too
        try:
            spec = await asyncio.to_thread(ctl.start, mission, mode)
        finally:
            self._starting.discard(mission.id)
        now = time.time()
        self._submit([*self.state.started(spec),
                      self.state.log(now, "info", f"dashboard: started mission {mission.id} ({mode.value}, "
                                                  f"{len(mission.subtasks)} sub-tasks)", mission=mission.id,
                                     kind="command")], now)
        return {"ok": True, "mission": mission.id, "mode": mode.value, "speed": spec.speed}

    async def stop_mission(self, mid: str) -> dict[str, Any]:
        check_name(mid, "mission id")
        ctl = self._control()
        ok = await asyncio.to_thread(ctl.stop, mid, self.query_timeout)
        if not ok:
            raise _BadRequest(f"no robot knows mission {mid!r}", 404)
        now = time.time()
        self._submit([self.state.log(now, "warn", f"dashboard: stopped mission {mid}", mission=mid,
                                     kind="command")], now)
        return {"ok": True, "mission": mid}

    async def stop_all(self) -> dict[str, Any]:
        running = [mid for mid, m in sorted(self.state.missions.items()) if m.status == "running"]
        stopped = []
        for mid in running:
            with contextlib.suppress(_BadRequest):
                stopped.append((await self.stop_mission(mid))["mission"])
        return {"ok": True, "stopped": stopped}

    def _send(self, rid: str, action: Action, args: tuple[tuple[str, str], ...] = ()) -> None:
        self._control().command(Command(rid, action, args=args))

    def _known(self, rid: str) -> Any:
        check_name(rid, "robot id")
        robot = self.state.robots.get(rid)
        if robot is None:
            raise _BadRequest(f"no robot {rid!r} seen on swarm {self.keys.swarm!r}", 404)
        return robot

    def inject_fault(self, rid: str, body: dict[str, Any]) -> dict[str, Any]:
        robot = self._known(rid)
        verb = str(body.get("action"))
        action = FAULT_ACTIONS.get(verb)
        if action is None:
            raise _BadRequest(f"action must be one of {', '.join(FAULT_ACTIONS)}")
        now = time.time()
        if verb in DEVICE_ACTIONS:
            device = body.get("device")
            if not isinstance(device, str) or not device:
                raise _BadRequest("give the device's name, e.g. {'action': 'cover', 'device': 'cam'}")
            names = {d["name"] for d in robot.devices} | {n for n, _ in (robot.status or {}).get("devices", [])}
            if names and device not in names:
                raise _BadRequest(f"{rid} has no device {device!r}; it has {', '.join(sorted(names))}")
            self._send(rid, action, (("device", device),))
            what = f"{rid}/{device}"
        elif verb == "drain":
            mah = body.get("mah", 0)
            if isinstance(mah, bool) or not isinstance(mah, int | float) or not (math.isfinite(mah) and mah >= 0):
                raise _BadRequest(f"'mah' must be the charge left, a number >= 0, got {mah!r}")
            self._send(rid, action, (("mah", f"{float(mah):g}"),))
            device, what = "battery", f"{rid}'s battery to {float(mah):g} mAh"
        else:  # kill
            if self.kill is not None:
                self.kill(rid)
            else:
                self._send(rid, action)
            device, what = "robot", rid
        self._submit(self.state.injected(rid, device, verb), now)
        self._submit([self.state.log(now, "warn" if verb != "restore" else "info",
                                     f"dashboard: {verb} {what}", robot=rid, kind="command")], now)
        return {"ok": True, "robot": rid, "action": verb, "device": device}

    def membership(self, rid: str, add: bool, body: dict[str, Any]) -> dict[str, Any]:
        """Take a robot out of service (its sub-tasks re-auctioned when ``reassign``) or back in."""
        self._known(rid)
        reassign = body.get("reassign", True)
        if not isinstance(reassign, bool):
            raise _BadRequest("'reassign' must be true or false")
        if add:
            self._send(rid, Action.ADD)
        else:
            self._send(rid, Action.REMOVE, (("reassign", "1" if reassign else "0"),))
        now = time.time()
        self._submit(self.state.membership_sent(rid, not add), now)
        text = f"dashboard: add {rid}" if add else f"dashboard: remove {rid}" + (" (reassign its sub-tasks)" if reassign else "")
        self._submit([self.state.log(now, "info" if add else "warn", text, robot=rid, kind="command")], now)
        return {"ok": True, "robot": rid, "removed": not add, "reassign": reassign and not add}

    # ------------------------------------------------------------------ firmware
    def flashable(self) -> dict[str, dict[str, str]]:
        """Robots whose board can be flashed from here: id -> {board, port}."""
        if not self.flash or self.fleet is None:
            return {}
        from ..serial.flashing import SUPPORTED

        return {r.id: {"board": r.board, "port": r.url} for r in self.fleet.robots
                if r.url != "virtual" and "://" not in r.url and r.board in SUPPORTED}

    def _flash_target(self, rid: str) -> dict[str, str]:
        check_name(rid, "robot id")
        if not self.flash:
            raise _BadRequest("firmware upload is off; start the dashboard with --flash --fleet F on the machine "
                              "the boards are plugged into", 403)
        target = self.flashable().get(rid)
        if target is None:
            raise _BadRequest(f"{rid} has no serial board in the fleet file that can be flashed "
                              f"(flashable: {', '.join(self.flashable()) or 'none'})", 404)
        if rid in self._flashing:
            raise _BadRequest(f"{rid}'s board is being flashed already; wait for it", 409)
        return target

    def prepare_firmware(self, rid: str, body: dict[str, Any]) -> dict[str, Any]:
        """Step one of an upload: what would be flashed where, and the code its confirmation returns."""
        target = self._flash_target(rid)
        hex_text = body.get("hex")
        if hex_text is not None and (not isinstance(hex_text, str) or not hex_text.startswith(":")):
            raise _BadRequest("'hex' must be the text of an Intel HEX file (lines starting with ':')")
        now = time.monotonic()
        self._confirms = {c: v for c, v in self._confirms.items() if v[2] > now}
        code = secrets.token_urlsafe(16)
        self._confirms[code] = (rid, hex_text, now + FIRMWARE_CONFIRM_S)
        image = f"the uploaded HEX file ({len(hex_text)} bytes)" if hex_text is not None else "its own build"
        return {"confirm": code, "robot": rid, **target, "expires_s": FIRMWARE_CONFIRM_S,
                "question": f"Upload {image} to {rid}'s {target['board']} on {target['port']}? The board resets."}

    async def upload_firmware(self, rid: str, body: dict[str, Any]) -> dict[str, Any]:
        """Step two: the upload, for the confirmation code :meth:`prepare_firmware` returned (used once)."""
        from ..serial.flashing import assignments_header, avrdude_command, make_command
        from ..serial.simboard import firmware_dir

        target = self._flash_target(rid)
        code = body.get("confirm")
        pending = self._confirms.pop(code, None) if isinstance(code, str) else None
        if pending is None or pending[0] != rid or pending[2] <= time.monotonic():
            raise _BadRequest(f"flashing {rid} needs its confirmation: POST /api/robots/{rid}/firmware/prepare, "
                              "confirm in the page, then send {'confirm': <the code it returned>} within "
                              f"{FIRMWARE_CONFIRM_S:g} s", 403)
        hex_text = pending[1]
        robot = self.fleet.robot(rid)
        fw = firmware_dir()
        build = fw / "build" / rid
        steps: list[list[str]] = []
        if hex_text is not None:
            hex_file = build / "uploaded.hex"
        else:
            steps.append(make_command(fw, build, build / "assignments.h"))
            hex_file = build / "ubswarm.hex"
        steps.append(avrdude_command(target["port"], hex_file, board=target["board"]))
        self._flashing.add(rid)
        now = time.time()
        self._submit([self.state.log(now, "warn", f"dashboard: flashing {rid}'s {target['board']} on {target['port']}",
                                     robot=rid, kind="command")], now)
        try:
            out = await asyncio.to_thread(_run_steps, steps, build, hex_file, hex_text, assignments_header(robot))
        finally:
            self._flashing.discard(rid)
        now = time.time()
        self._submit([self.state.log(now, "info" if out["ok"] else "error",
                                     f"dashboard: flashing {rid}: {'done' if out['ok'] else out['error']}",
                                     robot=rid, kind="command")], now)
        if not out["ok"]:
            raise _BadRequest(f"flashing {rid} failed: {out['error']}", 502)
        return {"ok": True, "robot": rid, **out}

    # ------------------------------------------------------------------ compare results
    def compare_results(self) -> list[dict[str, Any]]:
        """Every ``compare.json`` under the compare folders (one level deep): its grid and groups."""
        import json

        found: list[dict[str, Any]] = []
        for d in self.compare_dirs:
            paths = [d] if d.is_file() else sorted([*d.glob("compare.json"), *d.glob("*/compare.json")])
            for p in paths:
                try:
                    doc = json.loads(p.read_text(encoding="utf-8"))
                    groups = doc["groups"]
                    scenario = doc.get("grid", {}).get("scenario", "rescue")
                except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
                    log.warning("dashboard: %s is not a compare result: %s", p, exc)
                    continue
                found.append({"name": str(p.parent.name or p), "path": str(p), "scenario": scenario,
                              "groups": groups, "wall_s": doc.get("wall_s")})
        return found

    # ------------------------------------------------------------------ HTTP side
    def snapshot(self) -> dict[str, Any]:
        self.state.drops = self.drops.total
        snap = self.state.snapshot(time.time())
        snap["seq"] = self.fanout.seq
        snap["refused"] = self.refused_total
        return snap

    async def _stream(self, client: ClientQueue, wake: asyncio.Event) -> AsyncIterator[dict[str, Any]]:
        try:
            yield {"event": "hello", "id": str(self.fanout.seq), "data": "{}"}
            while not self._closing:
                await wake.wait()
                wake.clear()
                resync, msgs = client.take()
                if resync:
                    yield {"event": "resync", "data": f'{{"dropped":{client.dropped}}}'}
                for m in msgs:
                    yield {"event": m.kind, "id": str(m.id), "data": m.payload}
        finally:
            self.fanout.clients.discard(client)
            self.state.operators = len(self.fanout.clients)
            now = time.time()
            if self._loop is not None:
                self._submit([self.state.meta_change(now)], now)

    def _build_app(self) -> Any:
        from sse_starlette.sse import EventSourceResponse
        from starlette.applications import Starlette
        from starlette.requests import Request
        from starlette.responses import FileResponse, JSONResponse
        from starlette.routing import Mount, Route
        from starlette.staticfiles import StaticFiles

        async def body_of(request: Request) -> dict[str, Any]:
            try:
                data = await request.json()
            except ValueError:
                raise _BadRequest("the request body must be JSON") from None
            if not isinstance(data, dict):
                raise _BadRequest("the request body must be a JSON object")
            return data

        def handler(fn: Callable[[Request], Any]) -> Callable[[Request], Any]:
            async def wrapped(request: Request) -> Any:
                try:
                    return JSONResponse(await fn(request))
                except _BadRequest as exc:
                    return JSONResponse({"error": str(exc)}, status_code=exc.status)
                except (ConfigError, ValueError) as exc:
                    return JSONResponse({"error": str(exc)}, status_code=400)
                except MeshError as exc:
                    log.error("dashboard: %s", exc)
                    return JSONResponse({"error": f"mesh: {exc}"}, status_code=503)
            return wrapped

        async def index(request: Request) -> Any:
            return FileResponse(STATIC / "index.html")

        async def state(request: Request) -> Any:
            return self.snapshot()

        async def files(request: Request) -> Any:
            return {"files": sorted(self.mission_files())}

        async def missions(request: Request) -> Any:
            return await self.start_mission(await body_of(request))

        async def stop(request: Request) -> Any:
            return await self.stop_mission(request.path_params["mid"])

        async def stop_all(request: Request) -> Any:
            return await self.stop_all()

        async def fault(request: Request) -> Any:
            return self.inject_fault(request.path_params["rid"], await body_of(request))

        async def remove(request: Request) -> Any:
            return self.membership(request.path_params["rid"], False, await body_of(request))

        async def add(request: Request) -> Any:
            return self.membership(request.path_params["rid"], True, await body_of(request))

        async def firmware(request: Request) -> Any:
            return await self.upload_firmware(request.path_params["rid"], await body_of(request))

        async def firmware_prepare(request: Request) -> Any:
            return self.prepare_firmware(request.path_params["rid"], await body_of(request))

        async def compare(request: Request) -> Any:
            return {"results": await asyncio.to_thread(self.compare_results)}

        async def features(request: Request) -> Any:
            return {"flash": self.flashable(), "kill": "local" if self.kill is not None else "command"}

        async def stream(request: Request) -> Any:
            wake = asyncio.Event()
            client = ClientQueue(self.queue_len, wake=wake.set)
            self.fanout.clients.add(client)
            self.state.operators = len(self.fanout.clients)
            now = time.time()
            self._submit([self.state.meta_change(now)], now)
            return EventSourceResponse(self._stream(client, wake), ping=10)

        @contextlib.asynccontextmanager
        async def lifespan(app: Any) -> AsyncIterator[None]:
            await self.start()
            try:
                yield
            finally:
                await self.stop()

        routes = [
            Route("/", index),
            Route("/api/state", handler(state)),
            Route("/api/mission-files", handler(files)),
            Route("/api/stream", stream),
            Route("/api/missions", handler(missions), methods=["POST"]),
            Route("/api/missions/{mid}/stop", handler(stop), methods=["POST"]),
            Route("/api/stop-all", handler(stop_all), methods=["POST"]),
            Route("/api/robots/{rid}/fault", handler(fault), methods=["POST"]),
            Route("/api/robots/{rid}/remove", handler(remove), methods=["POST"]),
            Route("/api/robots/{rid}/add", handler(add), methods=["POST"]),
            Route("/api/robots/{rid}/firmware", handler(firmware), methods=["POST"]),
            Route("/api/robots/{rid}/firmware/prepare", handler(firmware_prepare), methods=["POST"]),
            Route("/api/compare", handler(compare)),
            Route("/api/features", handler(features)),
            Mount("/static", StaticFiles(directory=STATIC), name="static"),
        ]
        app = Starlette(routes=routes, lifespan=lifespan)
        app.state.on_stop = self.close_streams
        return _Guarded(app, self)

    # ------------------------------------------------------------------ access
    def refuse(self, method: str, path: str, refusal: Refusal) -> None:
        """Count and log one refused request (the latest 100 kept in :attr:`refused`)."""
        self.refused_total += 1
        self.refused.append((refusal.status, method, path, refusal.reason))
        del self.refused[:-100]
        log.warning("dashboard: refused %s %s (%d): %s", method, path, refusal.status, refusal.reason)


class _Guarded:
    """The ASGI app behind :class:`~.access.Access`: refusals answered here, security headers on every reply."""

    def __init__(self, app: Any, dash: Dashboard) -> None:
        self.app, self.dash = app, dash
        self.state = app.state

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        from http.cookies import CookieError, SimpleCookie
        from urllib.parse import parse_qs

        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
        cookies: dict[str, str] = {}
        with contextlib.suppress(CookieError):
            jar = SimpleCookie(headers.get("cookie", ""))
            cookies = {k: m.value for k, m in jar.items()}
        server = scope.get("server") or (None, None)
        port, scheme = server[1], scope.get("scheme", "http")
        method, path = scope["method"], scope["path"]
        access = self.dash.access
        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        if path == "/" and "token" in query and method in ("GET", "HEAD"):
            given = query["token"][-1]
            refusal = access.check(method, "/static/", headers, {}, scheme, port)  # the Host rule only
            if refusal is None and not access.token_ok(given):
                refusal = Refusal(401, "a wrong token in the URL: open the URL the dashboard printed")
            if refusal is None:  # log in: the cookie, then the page without the token in the address bar
                secure = "; Secure" if scheme == "https" else ""
                cookie = f"{cookie_name(port)}={given}; HttpOnly; SameSite=Strict; Path=/{secure}"
                return await _reply(send, 303, b"", [(b"location", b"/"), (b"set-cookie", cookie.encode())])
        else:
            refusal = access.check(method, path, headers, cookies, scheme, port)
        if refusal is not None:
            self.dash.refuse(method, path, refusal)
            import json

            body = json.dumps({"error": refusal.reason}).encode()
            return await _reply(send, refusal.status, body, [(b"content-type", b"application/json")])

        async def send_with_headers(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                message = dict(message)
                message["headers"] = [*message.get("headers", ()), *_SECURITY]
            await send(message)

        await self.app(scope, receive, send_with_headers)


_SECURITY = [(k.encode(), v.encode()) for k, v in SECURITY_HEADERS]


async def _reply(send: Any, status: int, body: bytes, headers: list[tuple[bytes, bytes]]) -> None:
    await send({"type": "http.response.start", "status": status,
                "headers": [*headers, (b"content-length", str(len(body)).encode()), *_SECURITY]})
    await send({"type": "http.response.body", "body": body})


def _run_steps(steps: list[list[str]], build: Path, hex_file: Path, hex_text: str | None,
               header: str) -> dict[str, Any]:
    """Run a build and an upload (``ubswarm flash``'s commands); the output's tail, or why it failed."""
    import shutil
    import subprocess

    build.mkdir(parents=True, exist_ok=True)
    if hex_text is not None:
        hex_file.write_text(hex_text, encoding="ascii")
    else:
        (build / "assignments.h").write_text(header, encoding="utf-8")
    lines: list[str] = []
    for cmd in steps:
        if shutil.which(cmd[0]) is None:
            return {"ok": False, "error": f"{cmd[0]} is not installed on the dashboard's machine "
                                          f"(apt-get install {cmd[0]})", "log": "\n".join(lines)}
        lines.append("$ " + " ".join(cmd))
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            return {"ok": False, "error": f"{cmd[0]} took over 300 s", "log": "\n".join(lines)}
        lines += (proc.stdout + proc.stderr).strip().splitlines()[-20:]
        if proc.returncode != 0:
            return {"ok": False, "error": f"{cmd[0]} exited with {proc.returncode}: "
                                          f"{(proc.stderr.strip().splitlines() or ['no output'])[-1]}",
                    "log": "\n".join(lines)}
    return {"ok": True, "log": "\n".join(lines)}


class ServerThread:
    """uvicorn serving ``app`` on a thread of its own (tests, benches, the demo): ``start()``, ``stop()``."""

    def __init__(self, app: Any, host: str = "127.0.0.1", port: int = 0,
                 on_stop: Callable[[], None] | None = None, *, tls: tuple[str, str] | None = None) -> None:
        """``tls``: (certificate, key) PEM files: serve HTTPS (the operator's certificate with ``--secure``)."""
        import uvicorn

        self.host = host
        self.scheme = "https" if tls else "http"
        ssl = {"ssl_certfile": tls[0], "ssl_keyfile": tls[1]} if tls else {}
        self._config = uvicorn.Config(app, host=host, port=port, log_level="warning", lifespan="on",
                                      timeout_graceful_shutdown=1, **ssl)
        self.server = uvicorn.Server(self._config)
        self._done = threading.Event()  # set when the server has shut down (see wait())
        self._thread = threading.Thread(target=self._serve, name="dashboard-http", daemon=True)
        self.port = port
        self._on_stop = on_stop or getattr(getattr(app, "state", None), "on_stop", None)

    def _serve(self) -> None:
        try:
            self.server.run()
        finally:
            self._done.set()

    def start(self, timeout: float = 30.0) -> ServerThread:
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if self._done.is_set():
                raise MeshError(f"the dashboard server did not start on {self.host}:{self.port}; see the log")
            if time.monotonic() > deadline:
                raise MeshError(f"the dashboard server did not start within {timeout} s")
            time.sleep(0.02)
        sock = self.server.servers[0].sockets[0]
        self.port = int(sock.getsockname()[1])
        return self

    @property
    def url(self) -> str:
        shown = "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host
        shown = f"[{shown}]" if ":" in shown else shown
        return f"{self.scheme}://{shown}:{self.port}"

    def login_url(self, token: str) -> str:
        """The URL an operator opens: it sets the session cookie (see :mod:`.access`)."""
        return f"{self.url}/?token={token}"

    def wait(self) -> None:
        """Block until the server ends (Ctrl-C raises KeyboardInterrupt here).

        On an event, not ``Thread.join``: a KeyboardInterrupt that lands inside ``join`` marks the
        thread as ended while it still runs (CPython 3.11), so ``stop`` would not wait for the
        server's shutdown, and the session and then the interpreter were torn down under it."""
        while not self._done.wait(0.5):
            pass

    def stop(self) -> None:
        if self._on_stop is not None:
            self._on_stop()
        self.server.should_exit = True
        if not self._done.wait(10):
            log.warning("dashboard: the HTTP server is still shutting down after 10 s")
