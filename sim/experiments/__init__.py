"""The paper's experiments on the simulator: the human rescue and the building mapping."""
