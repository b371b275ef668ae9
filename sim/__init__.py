"""The simulator (installed as ``ubswarm_sim``), laid out by concept.

``world``        the pymunk world, robots, their devices and camera, the virtual HAL
``estimation``   what a robot makes of its readings: pose EKF, stripe vision, the occupancy mapper
``run``          driving a swarm in lockstep over a real Zenoh mesh: driver, barrier, recorder,
                 report, the grid of runs that ``ubswarm compare`` executes
``experiments``  the paper's experiments: ``rescue`` and ``mapping``

The simulator imports the library (``ubswarm_mesh``), never its CLI; the library
reaches the simulator only through entry points and the CLI and bench modules
that run it (docs/design.md "Packages").
"""
