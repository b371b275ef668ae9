"""The simulated world and what a robot touches in it: bodies, devices, camera, the virtual HAL."""
