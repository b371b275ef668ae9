"""Record a simulated run into an MCAP file (``ubswarm demo --record``, ``compare --record``).

The recorder is one more peer of the run, counted by the delivery barrier, so
it hears every message of every tick; its log times are the run's mission
clock (``clock: mission`` in the file's metadata), counted from the wall time
at which the run was built, so ``ubswarm replay --speed 1`` plays the mission
in real time whatever speed the simulation ran at.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ubswarm_mesh.recording.format import RecordingWriter
from ubswarm_mesh.recording.recorder import MeshRecorder

__all__ = ["RunRecording", "record_run"]


class RunRecording:
    """A participant of a :class:`~ubswarm_sim.run.driver.SimRun` that records it; closed with the run."""

    def __init__(self, run: Any, path: str | Path) -> None:
        session = run.open_session("recorder")
        t0 = time.time_ns()
        clock = run.clock
        info = {"swarm": run.swarm, "mission": run.mission.id, "mode": run.mode, "seed": str(run.seed)}
        writer = RecordingWriter(path, keyexpr=run.keys.all, clock="mission", info=info)
        self.path = str(path)
        self.recorder = MeshRecorder(session, writer, run.keys.all, now_ns=lambda: t0 + int(clock.now() * 1e9)).start()
        run.add_participant(self, "recorder")

    def step(self) -> None:
        """Nothing per tick: the subscriptions do the work."""

    def close(self) -> None:
        self.recorder.stop()


def record_run(run: Any, path: str | Path) -> RunRecording:
    """Record ``run`` (before it starts) into ``path``; the file is closed when the run is."""
    return RunRecording(run, path)
