"""Mixed precision: the model run in a compute dtype (bfloat16) around float32 parameters and losses."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def cast_floats(tree, dtype):
    """Every floating-point leaf of tree cast to dtype (integer and bool leaves, e.g. lengths and masks, unchanged)."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def _is_lookup_table(path) -> bool:
    """nn.Embed's table: read by a gather, whose gradient is a scatter-add."""
    return getattr(path[-1], "key", None) == "embedding"


def in_compute_dtype(dtype, params):
    """call(fn, *inputs) -> fn(params, *inputs) with params' and the inputs' float leaves cast to dtype
    and fn's float outputs cast back to float32. The params are cast once, here; their gradients come
    back through the casts in float32. Embedding tables stay float32 (the model casts what it looks up):
    in bfloat16 their gradient's scatter-add took 11 of the 22 ms of kernels of the paper config's
    batch-256 step on an H100 (bench/RESULTS.md). With dtype float32 every cast is the identity."""
    dtype = jnp.dtype(dtype)
    low = jax.tree_util.tree_map_with_path(lambda path, x: x if _is_lookup_table(path) else cast_floats(x, dtype), params)

    def call(fn, *inputs):
        return cast_floats(fn(low, *cast_floats(inputs, dtype)), jnp.float32)

    return call
