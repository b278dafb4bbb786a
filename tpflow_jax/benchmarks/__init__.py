"""Benchmarks behind `tpflow-jax bench ...` and the scripts in bench/ (speed targets live there, never in tests)."""
