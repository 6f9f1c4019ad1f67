"""Simulation: the in-process reference (the node cores in one loop) and the batch engine."""
