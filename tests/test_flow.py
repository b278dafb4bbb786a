"""Flow conventions and the fixed-step solvers: exactness on constant fields, convergence order."""
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from tpflow_jax import flow


def test_interpolation_endpoints_and_target():
    x0, x1 = jnp.ones((3, 4)), jnp.full((3, 4), 5.0)
    np.testing.assert_allclose(flow.interpolate(x0, x1, jnp.zeros(3)), x0)
    np.testing.assert_allclose(flow.interpolate(x0, x1, jnp.ones(3)), x1)
    np.testing.assert_allclose(flow.interpolate(x0, x1, jnp.full(3, 0.25)), 2.0)
    np.testing.assert_allclose(flow.target_velocity(x0, x1), 4.0)


@pytest.mark.parametrize("solver", sorted(flow.SOLVERS))
@pytest.mark.parametrize("steps", [1, 3, 8])
def test_constant_field_is_exact(solver, steps):
    c = jnp.array([[0.5, -2.0, 3.0]])
    x1 = flow.integrate(lambda x, s: jnp.broadcast_to(c, x.shape), jnp.ones((1, 3)), steps, solver)
    np.testing.assert_allclose(x1, 1.0 + c, rtol=1e-6)


def test_unrolled_steps_match_the_loop():
    def field(x, s):
        return jnp.sin(3.0 * x) * (1.0 + s)

    x0 = jnp.linspace(-1.0, 1.0, 6).reshape(2, 3)
    for solver in ("euler", "heun"):
        looped = flow.integrate(field, x0, 5, solver)
        np.testing.assert_allclose(flow.integrate(field, x0, 5, solver, unroll=True), looped, rtol=1e-6, atol=1e-7)
        assert not np.allclose(looped, flow.integrate(field, x0, 4, solver))  # the step count matters


def test_time_dependent_field_runs_from_0_to_1():
    # dx/ds = 2s -> x(1) = x(0) + 1; midpoint and Heun integrate a linear-in-s field exactly.
    for solver in ("midpoint", "heun"):
        x1 = flow.integrate(lambda x, s: jnp.full_like(x, 2.0 * s), jnp.zeros((2, 2)), 4, solver)
        np.testing.assert_allclose(x1, 1.0, rtol=1e-6)


@pytest.mark.parametrize("solver,order", [("euler", 1), ("midpoint", 2), ("heun", 2)])
def test_convergence_order_on_linear_field(solver, order):
    a = np.array([[-0.5, 1.2], [-1.0, -0.3]], np.float32)
    x0 = np.array([[1.0, -0.5]], np.float32)
    exact = x0 @ scipy.linalg.expm(a).T
    errs = []
    for steps in (4, 8, 16):
        x1 = flow.integrate(lambda x, s: x @ jnp.asarray(a).T, jnp.asarray(x0), steps, solver)
        errs.append(np.abs(np.asarray(x1) - exact).max())
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(rates - order) < 0.3), (errs, rates)


def test_bad_solver_and_steps():
    with pytest.raises(ValueError, match="solver='rk9'"):
        flow.integrate(lambda x, s: x, jnp.ones((1, 1)), 2, "rk9")
    with pytest.raises(ValueError, match="steps=0"):
        flow.integrate(lambda x, s: x, jnp.ones((1, 1)), 0)


def test_bfloat16_state_stays_bfloat16_and_sees_bfloat16_time():
    """A bfloat16 sampler: the carry keeps x0's dtype and v receives s in that dtype (k/8 is exact)."""
    seen = []

    def v(x, s):
        seen.append(s.dtype)
        return jnp.ones_like(x) * (1.0 + s)  # dx/ds = 1 + s: x(1) = x0 + 1.5, exact for Heun

    x1 = flow.integrate(v, jnp.zeros((2, 3), jnp.bfloat16), 8, "heun")
    assert x1.dtype == jnp.bfloat16 and set(seen) == {jnp.dtype(jnp.bfloat16)}
    np.testing.assert_allclose(np.asarray(x1, np.float32), 1.5, atol=1e-2)
