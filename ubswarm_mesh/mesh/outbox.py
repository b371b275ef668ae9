"""One publishing path for every writer on the mesh: envelope, sequence, key and QoS.

An :class:`Outbox` belongs to one origin (a robot id, ``supervisor``, a tool):
it numbers that origin's messages, wraps each body in its envelope (header
defaults from the codec), derives the key from the body
(:func:`..keys.key_for`, the one table of where each message belongs) and maps category and
priority onto Zenoh's QoS (:func:`..wire.qos.qos_for`).

Publications are numbered 1, 2, 3, ... with no gaps, so a subscriber that
sees a gap knows it missed a publication.  Replies to queries are encoded by
the same outbox but do not advance that sequence: they carry the number of
the origin's last publication (a reply is an answer to one asker, not part
of the stream).  Every envelope also carries the outbox's boot id, drawn when
it starts: (boot, seq) names each publication once, so a subscriber drops a
replay of one (:class:`..freshness.Streams`).

With ``--secure`` as the supervisor or an operator, every mission spec an
outbox publishes carries that identity's seal (security/signing.py: the one
place specs are signed); a robot's outbox relays the seals it got untouched.
"""

from __future__ import annotations

import threading
from typing import Any

from ..clock import Clock
from ..keys import Keys, key_for
from ..security.signing import signer_for
from ..wire import codec
from ..wire.messages import Envelope, MissionSpec
from ..wire.qos import QosSpec, qos_for
from .freshness import RunOf, new_boot_id, stamp

__all__ = ["Outbox"]


class Outbox:
    """Publishes ``origin``'s messages on ``session`` (a MeshSession or anything with ``publish``)."""

    def __init__(self, session: Any, keys: Keys, origin: str, clock: Clock, *, first_seq: int = 0,
                 boot: int | None = None, run_of: RunOf | None = None) -> None:
        """``run_of``: the run this writer knows of a mission; its messages about a mission carry it
        (:func:`..freshness.stamp`), whoever sends them through this outbox (its behaviours too)."""
        self.session = session
        self.keys = keys
        self.origin = origin
        self.clock = clock
        self._seq = first_seq
        self.boot = new_boot_id() if boot is None else boot  # this stream's id (a new one per outbox)
        self._lock = threading.Lock()
        self.run_of = run_of
        self.signer = signer_for(getattr(getattr(session, "config", None), "tls", None))  # issuers only

    def sealed(self, body: Any) -> Any:
        """``body``, a mission spec sealed by this outbox's identity if it issues specs (else as it is)."""
        return self.signer.sign(body) if self.signer is not None and isinstance(body, MissionSpec) else body

    def _next(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq

    @property
    def seq(self) -> int:
        return self._seq

    def _stamped(self, body: Any) -> Any:
        return body if self.run_of is None else stamp(body, self.run_of)

    def envelope(self, body: Any, *, at: float | None = None, **kw: Any) -> Envelope:
        """The next publication's envelope, stamped ``at`` (the time its body describes; now by default)."""
        ts = self.clock.now() if at is None else at
        return codec.envelope(self._stamped(body), self.origin, self._next(), ts, boot=self.boot, **kw)

    def encode(self, body: Any, **kw: Any) -> bytes:
        """An encoded reply to a query (numbered with the last publication's sequence)."""
        return codec.encode(codec.envelope(self._stamped(body), self.origin, self._seq, self.clock.now(), boot=self.boot, **kw))

    def send_to(self, key: str, body: Any, **kw: Any) -> None:
        """Publish ``body`` on an explicit key (a key :func:`..keys.key_for` does not give: a benchmark's)."""
        self.session.publish(*self.prepare_to(key, body, **kw))

    def prepare_to(self, key: str, body: Any, **kw: Any) -> tuple[str, bytes, QosSpec]:
        """What :meth:`send_to` puts, numbered now, for the caller to put (a status train)."""
        env = self.envelope(self.sealed(body), **kw)
        return key, codec.encode(env), qos_for(env.category, env.priority)

    def prepare(self, body: Any, **kw: Any) -> tuple[str, bytes, QosSpec]:
        """What :meth:`send` puts: key, payload and QoS."""
        return self.prepare_to(key_for(self.keys, body, self.origin), body, **kw)

    def send(self, body: Any, **kw: Any) -> None:
        """Publish ``body`` on the key it belongs to."""
        self.session.publish(*self.prepare(body, **kw))
