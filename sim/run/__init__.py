"""Running a simulated swarm: the lockstep driver and barrier, the recorder, reports, grids of runs."""
