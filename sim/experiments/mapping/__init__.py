"""The mapping experiment: robots explore a building, a base station maps it.

``explore``      a robot's side: pose EKF on its own map, rangers, frontier exploration
                 (the ``explore`` behaviour)
``basestation``  the one shared map, built from the robots' scans on the mesh
``scenario``     a whole run (:func:`~.scenario.run_mapping`) and its metrics against ground truth
"""
