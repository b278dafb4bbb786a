"""tpflow_jax/pruning.py: which leaves a function reads, and the jitted call on only those."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpflow_jax.pruning import ReadLeavesJit, read_mask


def _fn(p, x):
    """Reads p["a"] and p["c"]; p["b"] feeds only a discarded value; p["d"] feeds a loop that is used."""
    _ = jnp.tanh(p["b"]) * 3.0
    y = jax.lax.fori_loop(0, 2, lambda i, v: v + p["d"], x)
    return p["a"] * y + jnp.sum(p["c"])


def _params():
    return {k: jnp.full(shape, i + 1.0) for i, (k, shape) in enumerate(
        (("a", (3,)), ("b", (4, 4)), ("c", (2,)), ("d", (3,))))}


def test_read_mask_follows_the_outputs_back():
    mask = read_mask(_fn, _params(), jnp.ones(3))
    assert mask == [True, False, True, True, True]  # a, b, c, d (sorted keys), then x


def test_pruned_call_drops_unread_leaves_and_computes_the_same():
    params, x = _params(), jnp.arange(3.0)
    call = ReadLeavesJit(_fn, max_traces=1)
    handle = call.prune((params,), (x,))
    assert handle.num_leaves == 4 and [k.shape for k in handle.kept] == [(3,), (2,), (3,)]
    np.testing.assert_array_equal(handle(x), _fn(params, x))
    moved = {k: v + 1.0 for k, v in params.items()}  # new values, same structure: the same program
    np.testing.assert_array_equal(call.prune((moved,), (x,))(x), _fn(moved, x))
    np.testing.assert_array_equal(call((params,), x), _fn(params, x))  # the call prunes on its own
    np.testing.assert_array_equal(call((moved,), x), _fn(moved, x))  # another object: pruned again
    assert [p._cache_size() for p in call.programs()] == [1]
    handle(x + 1.0)  # same shapes and dtypes: no new trace
    with pytest.raises(AssertionError, match="traced 2 times; expected at most max_traces=1"):
        handle(x.astype(jnp.float16))  # a handle called on other dtypes than it was pruned for retraces
