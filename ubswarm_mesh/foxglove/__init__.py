"""Foxglove: the swarm in the robotics teams' viewer, live and in recordings.

:mod:`.translate` maps mesh messages to Foxglove's well-known schemas (one
source of truth for what Foxglove shows); :mod:`.record` adds those channels to
a recording beside the raw ones; :mod:`.live` serves them on a Foxglove
WebSocket server (``ubswarm foxglove``, ``demo --foxglove``, ``replay --foxglove``).
The schemas and the server come from the ``foxglove-sdk`` package, imported on
first use.
"""
