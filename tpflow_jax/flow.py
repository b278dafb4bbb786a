"""Flow matching on action chunks: interpolation, target velocity, fixed-step ODE solvers.

Convention: flow time s runs from 0 (prior sample x_0) to 1 (data x_1);
x_s = (1 - s) x_0 + s x_1, target u = x_1 - x_0 (Eqs. 1, 18-19).
"""
from __future__ import annotations

from typing import Callable

import jax

VelocityFn = Callable[[jax.Array, jax.Array], jax.Array]  # (x (B, D), s scalar) -> (B, D)


def interpolate(x0: jax.Array, x1: jax.Array, s: jax.Array) -> jax.Array:
    """x_s for x0, x1 (B, D) and s (B,)."""
    s = s[:, None]
    return (1.0 - s) * x0 + s * x1


def target_velocity(x0: jax.Array, x1: jax.Array) -> jax.Array:
    """u = x_1 - x_0 (B, D)."""
    return x1 - x0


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


def integrate(v: VelocityFn, x0: jax.Array, steps: int, solver: str = "euler", unroll: bool = False) -> jax.Array:
    """Integrate dx/ds = v(x, s) from s=0 to s=1 in `steps` equal steps (lax.fori_loop, fixed count;
    unroll=True inlines every step into one straight-line program)."""
    if solver not in SOLVERS:
        raise ValueError(f"solver={solver!r}: expected one of {sorted(SOLVERS)}")
    if steps < 1:
        raise ValueError(f"steps={steps}: expected >= 1")
    step_fn, ds = SOLVERS[solver], 1.0 / steps

    def body(i, x):
        return step_fn(v, x, i * ds, ds)

    return jax.lax.fori_loop(0, steps, body, x0, unroll=steps if unroll else 1)
