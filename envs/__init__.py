"""Environments: the pure-JAX toy reaching family (toy) and the SO-101 simulator."""
