"""Fixed-step ODE solver steps for dx/ds = v(x, s), written once for every array library.

Each step only adds and scales arrays, so the JAX sampler (tpflow_jax/flow.py) and the torch
export (tpflow_jax/torch_policy) run these same functions. Numpy only: imports without jax.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

VelocityFn = Callable  # (x (B, D), s scalar) -> (B, D)


def euler_step(v: VelocityFn, x, s, ds):
    return x + ds * v(x, s)


def midpoint_step(v: VelocityFn, x, s, ds):
    return x + ds * v(x + 0.5 * ds * v(x, s), s + 0.5 * ds)


def heun_step(v: VelocityFn, x, s, ds):
    k1 = v(x, s)
    k2 = v(x + ds * k1, s + ds)
    return x + 0.5 * ds * (k1 + k2)


SOLVERS = {"euler": euler_step, "midpoint": midpoint_step, "heun": heun_step}
# velocity evaluations per step, for cost accounting
EVALS_PER_STEP = {"euler": 1, "midpoint": 2, "heun": 2}


def time_grid(steps: int):
    """(2 steps + 1,) flow times k ds / 2: every solver above evaluates v only at step starts, midpoints
    and ends, so a sampler can tabulate what depends on s alone once per chunk."""
    return np.arange(2 * steps + 1) / (2 * steps)


def check_solver(steps: int, solver: str) -> float:
    """ds = 1 / steps; ValueError for an unknown solver or steps < 1."""
    if solver not in SOLVERS:
        raise ValueError(f"solver={solver!r}: expected one of {sorted(SOLVERS)}")
    if steps < 1:
        raise ValueError(f"steps={steps}: expected >= 1")
    return 1.0 / steps
