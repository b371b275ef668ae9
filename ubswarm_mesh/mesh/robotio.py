"""A robot proxy's robot-side I/O: the HAL (the view, status, devices, faults an operator
injects) and the jobs (behaviours stepped through the HAL), on the proxy's loop thread."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from ..errors import BehaviourError, HalError, UbswarmError
from ..hal.base import BATTERY, DeviceInfo
from ..kb.model import Robot
from ..limits import MAX_STATUS_HELD
from ..wire.messages import (
    Action,
    DeviceReport,
    Devices,
    DeviceState,
    Event,
    EventType,
    HeldClaim,
    RobotState,
    Status,
)
from . import effects as fx
from .behaviours import BehaviourContext, StepFn, factory_for
from .connect import is_loopback_endpoint

__all__ = ["RobotIO"]

log = logging.getLogger("ubswarm_mesh.mesh.proxy")

@dataclass(slots=True)
class Job:
    mission: str
    subtask: str
    ctx: BehaviourContext
    step: StepFn
    progress: float = 0.0
    state: RobotState = RobotState.WORKING


class RobotIO:
    """Part of :class:`.proxy.RobotProxy` (its state is the proxy's)."""

    def _host_command(self, e: fx.HostCommand) -> None:
        """A command the coordinator accepted and the host carries out: HAL faults, a drain, a kill."""
        args = dict(e.args)
        now = self.clock.now()
        if e.action == Action.KILL:
            if self.opts.driven:
                raise UbswarmError("a driven proxy is killed by its driver (the simulator), not by a command")
            log.warning("%s: killed by a command from %s", self.rid, e.origin)
            threading.Thread(target=self.kill, name=f"kill-{self.rid}", daemon=True).start()
            return
        if e.action == Action.DRAIN_BATTERY:
            drain: Callable[[float], None] | None = getattr(self.hal, "drain", None)
            if drain is None:
                raise HalError(f"{self.hal.backend} HAL cannot drain its battery", op="set", device=BATTERY)
            drain(float(args.get("mah", "0") or 0))
            self._apply(self.coord.on_view(self._view(), now))
            return
        dev = args.get("device", "")
        fn = {Action.FAIL_DEVICE: "fail", Action.COVER_DEVICE: "cover", Action.RESTORE_DEVICE: "restore"}[e.action]
        inject: Callable[[str], None] | None = getattr(self.hal, fn, None)
        if inject is None:
            raise HalError(f"{self.hal.backend} HAL cannot {fn} devices", op="set", device=dev)
        inject(dev)
        if e.action == Action.RESTORE_DEVICE:
            self._apply(self.coord.on_devices({dev: DeviceState.OK}, now))

    def _start_job(self, e: fx.StartJob) -> None:
        run = self.coord.runs.get(e.mission)
        if run is None:
            return
        m = run.spec.mission
        st = m.subtask(e.subtask)
        try:
            factory = factory_for(m, st)
        except BehaviourError as exc:  # the launcher's machine has the behaviour's package, this one has not
            log.error("%s: cannot start %s/%s, handing it over: %s", self.rid, e.mission, e.subtask, exc)
            self._apply(self.coord.on_behaviour_missing(e.mission, e.subtask, str(exc), self.clock.now()))
            return
        ctx = BehaviourContext(self.robot, self.hal, self.clock, m, st, self.odometry, self.outbox,
                               self.behaviour_memory(e.mission), e.holders, self.clock.now() - run.spec.started_at)
        self._jobs[(e.mission, e.subtask)] = Job(e.mission, e.subtask, ctx, factory(ctx))

    def _journal(self, e: fx.Journal) -> None:
        ev = self._events
        if ev is None:
            return
        t = self.clock.now()
        if e.action == "claim":
            ev.claim(t, e.mission, e.subtask, e.epoch, e.holders)
        elif e.action in ("release", "done", "lost"):
            getattr(ev, e.action)(t, e.mission, e.subtask, e.epoch)
        elif e.action == "declared_dead":
            ev.declared_dead(t, e.holders[0])
        elif e.action == "alive":
            ev.alive(t, e.holders[0])

    def _step_jobs(self, now: float) -> None:
        c = self.coord
        for key, job in list(self._jobs.items()):
            run = c.runs.get(job.mission)
            if run is None or key not in self._jobs:
                continue
            claim = c.claims.get(*key)
            job.ctx.holders = claim.holders if claim else job.ctx.holders
            step = job.step(now - run.spec.started_at)
            job.progress = step.progress
            job.state = step.state
            if step.failed:
                self._jobs.pop(key, None)
                job.ctx.stop()
                self._apply(c.on_devices({step.failed: DeviceState.FAILED}, now))
                self._apply(c.on_job_failed(job.mission, job.subtask, step.failed, now))
            elif step.done:
                self._jobs.pop(key, None)
                job.ctx.stop()
                self._apply(c.on_job_done(job.mission, job.subtask, now))
                prog = c.progress(job.mission)
                if prog is not None:
                    self.outbox.send(prog)
            elif step.stuck:
                self._apply(c.on_job_stuck(job.mission, job.subtask, now))

    def _view(self) -> Robot:
        """This robot as it is now: sensed battery and pose (the coordinator drops failed devices)."""
        return replace(self.robot, battery_mah=self._battery(), pose=self.odometry.pose)

    def _battery(self) -> float:
        """Remaining charge as the board reports it; 0 when it cannot be read."""
        try:
            return float(self.hal.read(BATTERY))
        except HalError:
            return 0.0

    def _robot_state(self) -> RobotState:
        s = self.coord.robot_state()
        if s in (RobotState.FAILED, RobotState.AUCTIONING, RobotState.REASONING):
            return s
        if self._jobs and not self.coord.paused:
            return next(iter(self._jobs.values())).state
        return RobotState.IDLE

    def _status(self, battery: float | None = None) -> Status:
        p = self.odometry.pose
        # bounded: a status must always encode (the codec's item limit), whatever the claims say
        held = tuple(HeldClaim(c.mission, c.subtask, c.epoch) for c in self.coord.held()[:MAX_STATUS_HELD])
        devices = tuple((d.name, self.coord.failed.get(d.name, DeviceState.OK)) for d in self.robot.devices)
        return Status(
            self.rid, self._robot_state(), p.x, p.y, p.theta, self._battery() if battery is None else battery,
            self.robot.slip, self.coord.mode(),
            # what it dropped: bad messages, entries bounded tables evicted, tokens it found were copies
            held, devices, self.interpreter.response_times(),
            self.drops.total + sum(self.coord.evicted.values()) + sum(self.coord.ghosts.values()),
            getattr(self.clock, "speed", 1.0), tuple(sorted(self.coord.suspects))[:MAX_STATUS_HELD],
        )

    def _publish_status(self, battery: float | None = None, at: float | None = None) -> None:
        """The status, stamped ``at``: the tick whose state it tells (a status built before a freeze
        and sent after it must not look newer than it is)."""
        status = self._status(battery)
        self._last_sent = (status, self._last_sent[1])  # one reference swap: read by the queryable
        if self._train is None:
            self.outbox.send(status, rate_hz=self.opts.status_hz, at=at)
        else:  # with the gateway's others (:mod:`.train`)
            self._train.put(*self.outbox.prepare(status, rate_hz=self.opts.status_hz, at=at))

    def _scan(self) -> tuple[DeviceInfo, ...]:
        try:
            return self.hal.scan()
        except HalError:
            return ()

    def _on_hal(self, what: str, detail: Any) -> None:
        """What the HAL reported on its own (``Hal.subscribe``): a scan changes the view and is
        published; a failing device or a lost or returning board is also an event."""
        if what == "scan":
            self._take_scan(tuple(detail))
        elif what == "device_error":
            self._event(EventType.SENSOR_FAILED, detail=str(detail))
        elif what in ("board_lost", "board_back"):
            self._event(EventType(what), detail=str(detail)[:500])

    def _take_scan(self, scan: Sequence[DeviceInfo]) -> None:
        """A scan the HAL made: a fleet device that is not ok leaves the view (and one that is ok
        again comes back), utilities follow, and the inventory is published."""
        states = {d.name: DeviceState(d.state) if d.state in DeviceState._value2member_map_ else DeviceState.FAILED
                  for d in scan}
        self._scanned = tuple(scan)
        self._apply(self.coord.on_devices(states, self.clock.now()))

    def _devices(self, scan: Sequence[DeviceInfo] | None = None, failed: Mapping[str, str] | None = None) -> Devices:
        """The inventory: ``scan`` (else a fresh HAL scan), health from ``failed`` (else the coordinator's)."""
        scan = self._scan() if scan is None else scan
        failed = self.coord.failed if failed is None else failed
        reports = tuple(
            DeviceReport(
                d.name, d.pin, str(d.kind), d.model,
                DeviceState(failed[d.name]) if d.name in failed
                else DeviceState(d.state) if d.state in DeviceState._value2member_map_ else DeviceState.FAILED,
                next((x.current_ma for x in self.robot.devices if x.name == d.name), 0.0),
            )
            for d in scan
        )
        return Devices(self.rid, reports)

    def _publish_devices(self, scan: Sequence[DeviceInfo] | None = None) -> None:
        devices = self._devices(scan)
        self._last_sent = (self._last_sent[0], devices)
        self.outbox.send(devices)

    def _event(self, kind: EventType, mission: str = "", subtask: str = "", detail: str = "") -> None:
        self.outbox.send(Event(self.rid, kind, mission, subtask, detail))

    def _report_error(self, detail: str) -> None:
        log.error("%s: %s", self.rid, detail)
        try:
            self._event(EventType.ERROR, detail=detail[:500])
        except UbswarmError:
            pass

    def _hal_writes_refused(self) -> str | None:
        """Plain mode, without --insecure: no remote-HAL write or lock while a link leaves this machine
        (a Zenoh query names no origin we could trust; off loopback, anyone on the network could send it)."""
        if self.opts.insecure or getattr(getattr(self.session, "config", None), "tls", None) is not None:
            return None
        links = getattr(self.session, "link_addresses", None)
        off = [a for a in (links() if links is not None else ()) if not is_loopback_endpoint(a)]
        if off:
            return (f"{self.rid} runs in clear text with a link off this machine ({off[0]}); remote-HAL writes come "
                    "only from this machine's processes unless it runs --secure DIR (operators only) or --insecure")
        return None
