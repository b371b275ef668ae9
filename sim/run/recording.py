"""Record a simulated run into an MCAP file (``ubswarm demo --record``, ``compare --record``).

The recorder is one more peer of the run, counted by the delivery barrier, so
it hears every message of every tick; its log times are the run's mission
clock (``clock: mission`` in the file's metadata), counted from the wall time
at which the run was built, so ``ubswarm replay --speed 1`` plays the mission
in real time whatever speed the simulation ran at.  Unless ``foxglove=False``
the file also gets the Foxglove channels (:mod:`ubswarm_mesh.foxglove.record`):
the run's arena at the start and, every :data:`TRUTH_EVERY_S` of mission time,
the simulator's true poses on their own ``/sim/truth/*`` channels.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ubswarm_mesh.recording.format import RecordingWriter
from ubswarm_mesh.recording.recorder import MeshRecorder

__all__ = ["RunRecording", "record_run", "TRUTH_EVERY_S"]

TRUTH_EVERY_S = 0.5  # mission seconds between two true poses in the Foxglove channels


class RunRecording:
    """A participant of a :class:`~ubswarm_sim.run.driver.SimRun` that records it; closed with the run."""

    def __init__(self, run: Any, path: str | Path, *, foxglove: bool = True) -> None:
        session = run.open_session("recorder")
        t0 = time.time_ns()
        clock = run.clock
        info = {"swarm": run.swarm, "mission": run.mission.id, "mode": run.mode, "seed": str(run.seed)}
        cls = RecordingWriter
        if foxglove:
            from ubswarm_mesh.foxglove.record import FoxgloveRecordingWriter as cls
        writer = cls(path, keyexpr=run.keys.all, clock="mission", info=info)
        self._run, self._t0, self._next_truth = run, t0, 0.0
        self._fox = writer if foxglove else None
        if self._fox is not None and run.world.layout is not None:
            self._fox.arena(run.world.layout, t0)
        self.path = str(path)
        self.recorder = MeshRecorder(session, writer, run.keys.all, now_ns=lambda: t0 + int(clock.now() * 1e9)).start()
        run.add_participant(self, "recorder")

    def step(self) -> None:
        """The subscriptions record the mesh; this adds the simulator's true poses (Foxglove channels only)."""
        run, fox = self._run, self._fox
        if fox is None or run.now < self._next_truth - 1e-9:
            return
        self._next_truth = run.now + TRUTH_EVERY_S
        w = run.world
        robots = {rid: (p.x, p.y, p.theta) for rid in run.hals if run.alive(rid) for p in (w.truth_pose(rid),)}
        dummies = [(p.x, p.y, p.theta) for i in range(len(w.dummies)) for p in (w.truth_dummy_pose(i),)]
        fox.truth(self._t0 + int(run.now * 1e9), robots, dummies)

    def close(self) -> None:
        self.recorder.stop()


def record_run(run: Any, path: str | Path, *, foxglove: bool = True) -> RunRecording:
    """Record ``run`` (before it starts) into ``path``; the file is closed when the run is."""
    return RunRecording(run, path, foxglove=foxglove)
