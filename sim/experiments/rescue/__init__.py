"""The human-rescue experiment (SPEC section 4): search, detect, grip and pull a dummy to the goal."""
