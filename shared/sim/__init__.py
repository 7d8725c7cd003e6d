"""Simulation code shared by the twin, the render mirrors, the oracle and the simulated world (PyBullet, DIRECT)."""
