"""A mission's record as one proxy saw it: hand-overs, rounds, team utility over time.

Pure bookkeeping for the coordinator.  The record is bounded (the codec's
sequence limit): past ``MAX_ENTRIES`` hand-overs or utility samples the oldest
half is thinned, so a long mission keeps its beginning, its end and an even
spread in between.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..wire.messages import (
    CallReason,
    Claim,
    ClaimState,
    HandOver,
    MissionSpec,
    Outcome,
    Record,
    Round,
    UtilitySample,
)

__all__ = ["MAX_ENTRIES", "RunRecord"]

MAX_ENTRIES = 1024


def _thin(items: list, limit: int) -> None:  # type: ignore[type-arg]
    if len(items) > limit:
        head = items[: limit // 2]
        items[: limit // 2] = head[::2]


@dataclass(slots=True)
class RunRecord:
    spec: MissionSpec
    handovers: list[HandOver] = field(default_factory=list)
    utility: list[UtilitySample] = field(default_factory=list)
    rounds: dict[tuple[str, int], Round] = field(default_factory=dict)  # (sid, epoch) -> round

    def on_round(self, r: Round) -> None:
        self.rounds[(r.subtask, r.epoch)] = r
        if len(self.rounds) > MAX_ENTRIES:
            for k in sorted(self.rounds, key=lambda k: k[1])[: MAX_ENTRIES // 2]:
                del self.rounds[k]

    def on_claim(self, t: float, claim: Claim, writer: str, table: dict[str, Claim]) -> None:
        rnd = self.rounds.get((claim.subtask, claim.epoch))
        reason = rnd.reason if rnd else (CallReason.INITIAL.value if claim.epoch == 1 else "")  # a plain str on the wire
        self.handovers.append(HandOver(t, claim.subtask, claim.epoch, claim.holders, claim.state, reason, rnd.caller if rnd else writer))
        team = sum(c.utility for c in table.values() if c.state in (ClaimState.HELD, ClaimState.DONE))
        self.utility.append(UtilitySample(t, team))
        _thin(self.handovers, MAX_ENTRIES)
        _thin(self.utility, MAX_ENTRIES)

    def finish(self, outcome: Outcome, ended_at: float, writer: str) -> Record:
        m = self.spec.mission
        return Record(
            m.id, m.task, self.spec.mode, outcome, self.spec.started_at, ended_at, m.ids,
            tuple(self.handovers), tuple(self.utility), writer, self.spec.speed, self.spec.run,
        )
