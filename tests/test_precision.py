"""envs/precision.py: the simulator's dots at full float32 precision, the policy's left at the default."""
import jax
import jax.numpy as jnp

from envs.precision import dot_precisions, full_precision


def _precisions(fn, *args) -> list[tuple[str, str]]:
    return dot_precisions(jax.jit(fn).lower(*args).as_text())


def test_only_the_decorated_function_runs_at_highest_precision():
    @full_precision
    def physics(a, b):
        return jnp.einsum("ij,jk->ik", a, b) @ b

    def policy(a, b):
        return a @ b

    def closed_loop(a, b):  # one jitted program: the environment's dots and the policy's side by side
        return policy(physics(a, b), b)

    x = jnp.ones((4, 4))
    assert _precisions(physics, x, x) == [("HIGHEST", "HIGHEST")] * 2
    assert _precisions(closed_loop, x, x) == [("HIGHEST", "HIGHEST")] * 2 + [("DEFAULT", "DEFAULT")]
