"""The human-rescue experiment: search, detect, grip and pull a dummy to the goal.

``behaviours``  the four behaviour factories (entry points ``rescue.*`` of ``ubswarm.behaviours``)
``team``        a robot's view of its team: sightings, grips, pulls, who stands where
``scenario``    a whole simulated run (:func:`~.scenario.run_rescue`) and its metrics
"""
