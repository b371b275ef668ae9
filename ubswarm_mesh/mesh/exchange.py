"""A robot proxy's request/reply I/O: the gets it runs on its workers (calls for bids,
confirmations, gatherings, catch-ups) and the queryables it answers.

Queryables run on Zenoh's threads and answer from :class:`Answers`, immutable values the
loop rebuilds after a batch when the coordinator's version or the jobs moved: they take
no lock and call no HAL.  The gets run on worker threads and post typed inputs
(:mod:`.inputs`) back to the loop's queue.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from ..clock import Clock
from ..keys import (
    last_segment,
    matches_key,
    mission_of_claim_or_round,
    mission_topic,
    unrelay,
    writer_of,
)
from ..limits import MAX_INBOX, MAX_INBOX_BYTES, MAX_NAME, MAX_WAIT_S, UNKNOWN_RATE_HZ
from ..wire.guard import DropReason
from ..wire.messages import (
    Bid,
    Claim,
    Envelope,
    Kind,
    MissionSpec,
    Record,
    Utility,
)
from . import effects as fx
from . import freshness, inputs
from .bids import answer_call, gather_reply, gathered_table
from .coordinator import Snapshot
from .halserver import devices_in_use

__all__ = ["Exchange"]

log = logging.getLogger("ubswarm_mesh.mesh.proxy")

def wait_wall_s(clock: Clock, mission_s: float, floor_s: float, cap_s: float = MAX_WAIT_S) -> float:
    """Wall seconds a get may wait for ``mission_s`` of mission time: never below ``floor_s``
    (a loaded machine answers slowly), never above ``cap_s``, the proxy's own bound (a spec
    that names a huge t_out, or a queryable that never answers, must not hold the robot's
    worker: a round's deadline is this robot's, not a peer's)."""
    want = clock.to_wall(mission_s) if mission_s == mission_s else cap_s  # NaN: the cap
    return min(cap_s, max(floor_s, want))


@dataclass(frozen=True, slots=True)
class Answers:
    """What the queryables answer with (read without a lock), rebuilt after a batch when the
    coordinator's version or the jobs moved."""

    snap: Snapshot
    specs: tuple[MissionSpec, ...] = ()
    claims: tuple[Claim, ...] = ()
    records: tuple[Record, ...] = ()
    in_use: tuple[tuple[str, str], ...] = ()  # device -> mission/sub-task of the running jobs
    missions: frozenset[str] = frozenset()  # every mission the coordinator keeps a run of
    failed: tuple[tuple[str, str], ...] = ()  # fleet devices known not ok, and their state
    runs: tuple[tuple[str, str], ...] = ()  # mission -> the nonce of the run this robot knows
    withheld: frozenset[str] = frozenset()  # readers answered with no claims (Coordinator.withheld_from)

    def run_nonce(self, mid: str) -> str | None:
        return dict(self.runs).get(mid)


class Exchange:
    """Part of :class:`.proxy.RobotProxy` (its state is the proxy's)."""

    # Zenoh's threads: decode, check the key, enqueue; read only immutable values (the answers)
    def _rx(self, key: str, payload: bytes) -> None:
        if self._q.full_for(len(payload)):
            self.drops.drop(f"{self.keys.all} (inbox full)", DropReason.UNEXPECTED,
                            f"{self._q.qsize()} messages of {self._q.bytes} bytes wait already "
                            f"(at most {MAX_INBOX} messages, {MAX_INBOX_BYTES} bytes)")
            return
        if self._unknown_mission(key):
            return
        env = self._decode_on(key, payload)
        if env is None:
            return
        if isinstance(env.body, Claim) and freshness.foreign_run(env.body, self._answers.run_nonce) is None:
            # the behaviours hear claims as they arrive, like the team's news (of this run only; the
            # loop drops and counts the others, by the coordinator's runs)
            self._hear(env.body.mission, freshness.strip(env.body))
        self._q.put(inputs.Message(key, env, size=len(payload)))

    def _rx_team(self, key: str, payload: bytes) -> None:
        """A teammate's (or this robot's own) typed news: into its mission's team log, at once, so a
        behaviour stepped (or stopped) after this delivery has heard it."""
        env = self._decode_on(key, payload)
        if env is None:
            return
        why = freshness.foreign_run(env.body, self._answers.run_nonce)
        if why is not None:
            self.drops.drop(key, DropReason.OTHER_RUN, why)
            return
        self._hear(env.body.mission, freshness.strip(env.body))

    def _decode_on(self, key: str, payload: bytes) -> Envelope | None:
        """The envelope of a publication ``payload`` if it decodes, its body belongs on ``key`` and its
        writer's (boot, seq) is new there (:class:`.freshness.Streams`); else dropped and counted."""
        env = self._decoder.decode_or_drop(payload, source=key, now=self.clock.now())
        if env is None:
            return None
        if not matches_key(key, env.body):
            self.drops.drop(key, DropReason.UNEXPECTED, f"{type(env.body).__name__} does not belong on this key")
            return None
        with self._streams_lock:
            why = self._streams.admit(key, env.origin, env.boot, env.seq)
        if why is not None:
            self.drops.drop(key, DropReason.REPLAYED, why)
            return None
        return env

    @property
    def replayed(self) -> dict[str, int]:
        """Publications dropped as replays so far, per writer (the envelope's origin)."""
        with self._streams_lock:
            return dict(self._streams.replayed)

    def _replies(self, replies: list[tuple[str, bytes]], kind: type) -> list:  # type: ignore[type-arg]
        """The bodies of ``kind`` among a get's replies that decode, belong on their key and are of the
        runs this robot knows (run-free, as the coordinator keeps them); the rest dropped and counted."""
        out = []
        for key, payload in replies:
            env = self._decoder.decode_or_drop(payload, source=key, now=None)
            if env is None or not isinstance(env.body, kind) or not matches_key(key, env.body):
                continue
            why = freshness.foreign_run(env.body, self._answers.run_nonce)
            if why is not None:
                self.drops.drop(key, DropReason.OTHER_RUN, why)
                continue
            out.append(freshness.strip(env.body))
        return out

    def _unknown_mission(self, key: str) -> bool:
        """Cheap early rejection, before decoding: claims and rounds of missions this robot does
        not know pass at most UNKNOWN_RATE_HZ a second (a flood of them costs a key split each)."""
        mid = mission_of_claim_or_round(key)
        if mid is None or mid in self._answers.missions:
            return False
        with self._mem_lock:  # the bucket's two numbers, shared by Zenoh's threads
            if self._unknown.take(self._mono()):
                return False
        self.drops.drop(f"{self.keys.missions} (unknown missions)", DropReason.UNEXPECTED,
                        f"more than {UNKNOWN_RATE_HZ:g} messages a second of missions this robot does not know")
        return True

    def _on_join(self, key: str) -> None:
        self._q.put(inputs.Joined(last_segment(key)))

    def _on_leave(self, key: str) -> None:
        self._q.put(inputs.Left(last_segment(key)))

    def _wait_s(self, mission_s: float) -> float:
        return wait_wall_s(self.clock, mission_s, self.opts.min_wait_s, self.opts.max_wait_s)

    def _request(self, selector: str, payload: bytes | None, timeout: float, expected: set[str] | None,
                 then: Callable[[list[tuple[str, bytes]]], None]) -> None:
        """One get, its replies handed to ``then``: on this worker, or when a simulated network
        (a session with ``get_later``) has them in its own time."""
        later = getattr(self.session, "get_later", None)
        if later is not None:
            later(selector, payload, timeout, expected, then)
        else:
            then(self.session.get(selector, payload, timeout=timeout, expected=expected))

    def _call_for_bids(self, e: fx.CallForBids | fx.Confirm) -> None:
        """A call for bids, or a confirmation (the same get; the coordinator reads its answers otherwise)."""
        t0 = self._mono()

        def then(replies: list[tuple[str, bytes]]) -> None:
            bids = tuple(self._replies(replies, Bid))
            if isinstance(e, fx.Confirm):
                self._q.put(inputs.Confirmed(e.token, bids))
            else:
                self._q.put(inputs.Bids(e.token, bids, (self._mono() - t0) * 1000.0))

        self._request(self.keys.call_for_bids(e.mission, e.subtask), e.call.encode(), self._wait_s(e.timeout_s),
                      {self.keys.bid(e.mission, e.subtask, r) for r in e.expected}, then)

    def _gather(self, e: fx.Gather) -> None:
        self._request(self.keys.robots("utility"), e.call.encode(), self._wait_s(e.timeout_s),
                      {self.keys.utility(r) for r in e.expected},
                      lambda replies: self._q.put(inputs.Gathered(
                          e.token, gathered_table(e.mission, self._replies(replies, Utility)))))

    def _catch_up(self, mission: str, records: tuple[str, ...] | None = None,
                  only: frozenset[str] | None = None) -> None:
        """Fetch running missions' specs, claims and records (all, or of ``records``) from whoever knows
        them (``only``: from those robots, through their relay queryables), one get after another;
        then say it caught up (also when a get failed)."""
        k = self.keys
        claims = k.claims(mission) if mission else k.claims()
        if mission:
            sels = [k.spec(mission), claims, k.record(mission)]
        else:
            sels = [k.spec_all, claims, *([k.records] if records is None else [k.record(m) for m in records])]
        asks = [(sel, sel == claims) for sel in sels]  # (selector, a claims get: it names its reader)
        if only is not None:
            asks = [(k.relay(r, sel), c) for r in sorted(only - {self.rid}) for sel, c in asks]
        answered: set[str] = set()  # the relayers of claims (their key's writer segment)
        said: list[bool] = []  # CaughtUp goes once, whichever nested get raised

        def caught_up() -> None:
            if not said:
                said.append(True)
                self._q.put(inputs.CaughtUp(mission, frozenset(answered), everyone=only is None))

        def next_get(i: int) -> None:
            if i == len(asks):
                caught_up()
                return
            try:
                sel, of_claims = asks[i]
                reader = self.rid.encode() if of_claims else None  # Coordinator.withheld_from
                self._request(sel, reader, max(1.0, self.opts.min_wait_s), None, lambda replies: took(i, replies))
            except BaseException:
                caught_up()
                raise

        def took(i: int, replies: list[tuple[str, bytes]]) -> None:
            for key, payload in replies:
                if only is not None:
                    relayed = unrelay(key)
                    if relayed is None or relayed[0] not in only or writer_of(relayed[1]) not in (None, relayed[0]):
                        # a relayer speaks for itself only: another writer's claim key under its
                        # relay (which its ACL lets it answer on) would pass for that writer's word
                        self.drops.drop(key, DropReason.UNEXPECTED, "not a relay of its own by a robot asked")
                        continue
                    key = relayed[1]
                env = self._decoder.decode_or_drop(payload, source=key, now=None)
                if env is not None and matches_key(key, env.body):
                    self._q.put(inputs.Message(key, env, late=True))
                    w = writer_of(key)
                    if w is not None:
                        answered.add(w)
            next_get(i + 1)

        next_get(0)

    def _refresh_answers(self) -> None:
        c = self.coord
        built = (c.version, tuple(self._jobs))
        if built == self._answers_of:
            return  # nothing they are made of changed since the last build
        self._answers_of = built
        in_use = devices_in_use(self.robot, ((j.mission, j.ctx.subtask) for j in self._jobs.values()))
        self._answers = Answers(
            c.snapshot(), tuple(c.known_specs()), tuple(c.answerable_claims()), tuple(c.records[m] for m in sorted(c.records)),
            tuple(in_use.items()), frozenset(c.runs), tuple((d, str(st)) for d, st in sorted(c.failed.items())),
            tuple((m, r.spec.run) for m, r in sorted(c.runs.items())), c.withheld_from(),
        )

    def _answer_bid(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        target = self.keys.parse_call_for_bids(key, self.rid)
        if target is None:
            return []
        mid, sid = target
        call = fx.Call.decode(payload)
        t0 = time.perf_counter()
        answer = answer_call(self._answers.snap, mid, sid, call, self.clock.now())
        if answer.remember:
            self._q.put(inputs.Answered(mid, sid, call))  # remembered on the loop
        reply = [(self.keys.bid(mid, sid, self.rid), self.outbox.encode(answer.bid, kind=Kind.REQUEST_REPLY))]
        self.interpreter.record("auction", (time.perf_counter() - t0) * 1000.0)
        return reply

    # Only what the query's key names: a catch-up of one mission once got every record kept here
    # (up to 64), each refused by Zenoh as an error, from every proxy at once.

    def _answer_spec(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        mid, _ = self.keys.queried(key)
        return [(self.keys.spec(s.mission.id), self.outbox.encode(s, kind=Kind.DOCUMENT)) for s in self._answers.specs
                if mid in (None, s.mission.id)]

    def _answer_claims(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        mid, sid = self.keys.queried(key)
        if (payload and self._answers.withheld and len(payload) <= MAX_NAME
                and payload.decode("utf-8", "replace") in self._answers.withheld):
            return []  # a re-read by a holder this robot just vouched gone (its payload names the reader)
        # the outbox puts this robot's run of each claim's mission on (a relayed claim vouches for it)
        return [(self.keys.claim(c.mission, c.subtask, self.rid), self.outbox.encode(c)) for c in self._answers.claims
                if mid in (None, c.mission) and sid in (None, c.subtask)]

    def _answer_records(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        mid, _ = self.keys.queried(key)
        return [(self.keys.record(r.mission), self.outbox.encode(r)) for r in self._answers.records
                if mid in (None, r.mission)]

    def _answer_relay(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        """A get asked of this robot alone (``relay/<rid>/mission/...``: a join's re-read): what
        the same mission key is answered with, each reply under this robot's relay."""
        relayed = unrelay(key)
        if relayed is None or relayed[0] != self.rid:
            return []
        inner = relayed[1]
        answer = {"spec": self._answer_spec, "record": self._answer_records,
                  "claim": self._answer_claims}.get(mission_topic(inner) or "")
        if answer is None:
            return []
        return [(self.keys.relay(self.rid, k), v) for k, v in answer(inner, payload)]

    def _answer_robot(self, key: str, payload: bytes | None) -> list[tuple[str, bytes]]:
        """From what the loop last published or built (immutable values), and for the devices a
        fresh scan: no lock of the proxy's."""
        topic = last_segment(key)
        out: list[tuple[str, bytes]] = []
        if topic in ("status", "*") and self._last_sent[0] is not None:
            out.append((self.keys.status(self.rid), self.outbox.encode(self._last_sent[0])))
        if topic in ("utility", "*"):
            utility = gather_reply(self._answers.snap, fx.Call.decode(payload))
            if utility is not None:
                out.append((self.keys.utility(self.rid), self.outbox.encode(utility)))
        if topic in ("devices", "*"):  # a fresh scan (the HAL is thread-safe), health as the loop last saw it
            devices = self._devices(None, dict(self._answers.failed))
            out.append((self.keys.devices(self.rid), self.outbox.encode(devices)))
        return out

