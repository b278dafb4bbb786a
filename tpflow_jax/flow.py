"""Flow matching on action chunks: interpolation, target velocity, fixed-step ODE integration
(the solver steps are in tpflow_jax/solvers.py, shared with the torch export).

Convention: flow time s runs from 0 (prior sample x_0) to 1 (data x_1);
x_s = (1 - s) x_0 + s x_1, target u = x_1 - x_0 (Eqs. 1, 18-19).
"""
from __future__ import annotations

import jax

from tpflow_jax.solvers import EVALS_PER_STEP, SOLVERS, VelocityFn, check_solver

__all__ = ["EVALS_PER_STEP", "SOLVERS", "integrate", "interpolate", "target_velocity"]


def interpolate(x0: jax.Array, x1: jax.Array, s: jax.Array) -> jax.Array:
    """x_s for x0, x1 (B, D) and s (B,)."""
    s = s[:, None]
    return (1.0 - s) * x0 + s * x1


def target_velocity(x0: jax.Array, x1: jax.Array) -> jax.Array:
    """u = x_1 - x_0 (B, D)."""
    return x1 - x0


def integrate(v: VelocityFn, x0: jax.Array, steps: int, solver: str = "euler", unroll: bool = False) -> jax.Array:
    """Integrate dx/ds = v(x, s) from s=0 to s=1 in `steps` equal steps (lax.fori_loop, fixed count;
    unroll=True inlines every step into one straight-line program). The state keeps x0's dtype (with
    bfloat16 x0 and weights the time s is bfloat16 too, so the velocity net runs in bfloat16)."""
    ds = check_solver(steps, solver)
    step_fn = SOLVERS[solver]

    def body(i, x):
        return step_fn(v, x, (i * ds).astype(x.dtype), ds).astype(x.dtype)

    return jax.lax.fori_loop(0, steps, body, x0, unroll=steps if unroll else 1)
