"""What the coordinator shows: its snapshot, utilities, progress, the robot's view."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

from ... import ruta
from ...kb.model import Robot
from ...wire.messages import (
    Claim,
    ClaimState,
    DeviceState,
    MissionSpec,
    Mode,
    Progress,
    RobotState,
    SubtaskProgress,
    Utility,
    UtilityValue,
)
from ..behaviours import name_for
from ..bids import Snapshot
from ..effects import (
    Effect,
    LogLevel,
    Publish,
    PublishDevices,
    StopWheels,
)
from .state import Phase, State, _changes, _moved


class Views(State):
    def snapshot(self) -> Snapshot:
        specs = {mid: r.spec for mid, r in self.runs.items() if r.active and r.phase != Phase.OBSERVING}
        holding = frozenset((c.mission, c.subtask) for c in self.held())
        current = {(c.mission, c.subtask): (c.epoch, c.holders[0] if c.holders else "", c.state == ClaimState.DONE)
                   for c in self.claims.all()}
        return Snapshot(self.rid, self.view, self.robot_state(), specs, holding, bool(self.jobs), self.paused,
                        frozenset(self.live), current, self.auctioneer(), dict(self._accepted), self.removed,
                        frozenset(self.unrunnable), self.utility_message(),
                        {k: frozenset(f for f, who in t.items() if f[1] and f[1][0] in who)
                         for k, t in self._acks.items()},
                        frozenset(self.suspects), bool(self.p.liars))

    def robot_state(self) -> RobotState:
        """What the protocol has this robot doing (the host adds its jobs' own states)."""
        if any(a.own for a in self._inflight.values()):
            return RobotState.AUCTIONING
        if any(r.phase == Phase.PLANNING for r in self.runs.values()):
            return RobotState.REASONING
        return RobotState.IDLE

    def mode(self) -> Mode:
        return Mode.CENTRALIZED if any(r.centralized and r.active for r in self.runs.values()) else Mode.DECENTRALIZED

    def utility_message(self) -> Utility:
        return Utility(self.rid, tuple(
            UtilityValue(mid, sid, u, f)
            for mid, run in sorted(self.runs.items()) if run.active
            for sid, (u, f) in sorted(run.utilities.items())
        ))

    def progress(self, mid: str, fractions: Mapping[str, float] | None = None) -> Progress | None:
        run = self.runs.get(mid)
        if run is None:
            return None
        done = self.claims.done(mid)
        parts = tuple(
            SubtaskProgress(s, 1.0 if s in done else float((fractions or {}).get(s, 0.0)), s in done)
            for s in run.spec.mission.ids
        )
        return Progress(mid, parts, all(p.done for p in parts))

    def known_specs(self) -> list[MissionSpec]:
        return [r.spec for _, r in sorted(self.runs.items()) if r.active]

    def held(self) -> list[Claim]:
        """This robot's held claims of missions still running."""
        return [c for c in self.claims.held_by(self.rid) if (r := self.runs.get(c.mission)) is not None and r.active]

    def answerable_claims(self) -> list[Claim]:
        """The claims a catch-up is answered with: those of missions still running or not known
        here, the DONE claims of ended ones (a robot that missed the end counts them), and the
        finishes this robot accepted (as DONE claims: its acceptances).  A re-read by a robot in
        :meth:`withheld_from` is answered with none of them."""
        out = [c for c in self.claims.all()
               if (r := self.runs.get(c.mission)) is None or r.active or c.state == ClaimState.DONE]
        for k, (epoch, holders) in self._accepted.items():  # its acceptances, each a DONE in its name
            c = self.claims.get(*k)
            if c is not None and c.state == ClaimState.HELD and c.epoch == epoch and c.holders == holders:
                out.append(replace(c, state=ClaimState.DONE))
        return out

    def withheld_from(self) -> frozenset[str]:
        """The robots whose re-reads this one answers with no claims: holders it vouched gone in a
        crash auction whose outcome has not come yet (:meth:`on_answered`).  Pure."""
        return frozenset().union(*(v[1] for v in self._vouched.values()))

    @_changes
    def on_view(self, view: Robot, now: float) -> list[Effect]:
        """The robot as it is now (battery, pose, devices): utilities follow it.  Devices known
        not ok (:meth:`on_devices`) leave the view."""
        if self.failed:
            view = replace(view, devices=tuple(d for d in view.devices if d.name not in self.failed))
        self.view = view
        out: list[Effect] = []
        changed = False
        for run in self.runs.values():
            if run.active and run.phase != Phase.OBSERVING:
                u = self._utilities(run.spec, now)
                if any(_moved(f, run.utilities.get(s, (0.0, 0.0))[1]) for s, (_, f) in u.items()):
                    changed = True
                run.utilities = u
        if changed:
            out.append(Publish(self.utility_message()))
        return out

    def _utilities(self, spec: MissionSpec, now: float) -> dict[str, tuple[float, float]]:
        m = spec.mission
        out = {}
        for st in m.subtasks:
            f = 0.0 if self.removed or name_for(m, st) in self.unrunnable else ruta.fitness(self.view, st, m)
            out[st.id] = (f * ruta.priority(now - spec.started_at, st.announced_at, m.gains.u1), f)
        return out

    def _refresh_utilities(self, now: float) -> list[Effect]:
        for run in self.runs.values():
            if run.active and run.phase != Phase.OBSERVING:
                run.utilities = self._utilities(run.spec, now)
        return [Publish(self.utility_message())]


    @_changes
    def on_devices(self, states: Mapping[str, DeviceState], now: float) -> list[Effect]:
        """Device health (a scan, a job's failing device, an operator's restore): a fleet device
        that is not ok leaves the view, one that is ok again comes back; the inventory is published."""
        fleet_devices = {d.name for d in self.robot.devices}
        for name, state in states.items():
            if name not in fleet_devices:
                continue  # found by a scan only: published, not bid with
            if state == DeviceState.OK:
                self.failed.pop(name, None)
            else:
                self.failed[name] = state
        view = replace(self.view, devices=tuple(d for d in self.robot.devices if d.name not in self.failed))
        return [*self.on_view(view, now), PublishDevices()]

    @_changes
    def on_overridden(self, devices: frozenset[str], now: float) -> list[Effect]:
        """The devices a remote HAL client holds the lock of (while jobs run): the lock holder
        drives and the jobs wait (:attr:`stepping`)."""
        fresh = bool(devices) and not self.overridden
        self.overridden = devices
        if not fresh:
            return []
        return [self._say(LogLevel.INFO, "jobs wait: a remote client holds the lock of %s", ", ".join(sorted(devices))),
                StopWheels("overridden")]

    @property
    def stepping(self) -> bool:
        """Do the jobs move now (quorum, claims re-read, nobody else driving)?"""
        return not self.paused and not self.overridden
