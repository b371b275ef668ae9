"""The Foxglove channels of a recording, written beside the raw ones (``record``, ``demo --record``).

:class:`FoxgloveRecordingWriter` is a :class:`~ubswarm_mesh.recording.format.RecordingWriter`
that also hands every sample and token change to a :class:`~.translate.Translator`
and writes what it makes on channels of their own (metadata ``ubswarm:
foxglove``, which replay leaves out).  Foxglove's well-known schemas are stored
as the SDK gives them (protobuf, with their descriptor set), the JSON topics
with a JSON Schema.  A simulated run adds its arena (:meth:`arena`) and, on
separate ``/sim/truth/*`` channels, the simulator's true poses (:meth:`truth`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping, Sequence
from typing import Any

from ..recording.format import RecordingWriter
from .translate import TOPICS, Out, Translator, schema_of

__all__ = ["FoxgloveRecordingWriter"]

log = logging.getLogger(__name__)


class FoxgloveRecordingWriter(RecordingWriter):
    """A recording writer that adds the Foxglove channels.  Safe to call from two threads (a recorder's
    writer thread and a simulation driver adding truth): one lock around the file."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.translator = Translator()
        self._fox: dict[str, int] = {}
        self._lock = threading.Lock()

    def sample(self, key: str, payload: bytes, t_ns: int) -> None:
        with self._lock:
            super().sample(key, payload, t_ns)
            self._put(self.translator.sample(key, payload, t_ns))

    def token(self, key: str, alive: bool, t_ns: int) -> None:
        with self._lock:
            super().token(key, alive, t_ns)
            self._put(self.translator.token(key, alive, t_ns))

    def arena(self, layout: Any, t_ns: int) -> None:
        """The run's walls, obstacles and goal zone (once, at the start)."""
        with self._lock:
            self._put(self.translator.arena(layout, t_ns))

    def truth(self, t_ns: int, robots: Mapping[str, tuple[float, float, float]],
              dummies: Sequence[tuple[float, float, float]] = ()) -> None:
        """The simulator's true poses, on the ``/sim/truth/*`` channels."""
        with self._lock:
            if not self._closed:
                self._put(self.translator.truth(t_ns, robots, dummies))

    def close(self) -> None:
        with self._lock:
            super().close()

    def _put(self, outs: list[Out]) -> None:
        for o in outs:
            cid = self._fox.get(o.topic)
            if cid is None:
                t = TOPICS[o.topic]
                cid = self._fox[o.topic] = self.add_channel(o.topic, schema_of(o.topic), t.encoding,
                                                            {"ubswarm": "foxglove", "source": t.source})
            self.add_message(cid, o.data, o.t_ns)
