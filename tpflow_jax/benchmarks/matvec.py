"""A latency experiment: vector-matrix products written as multiply + sum instead of dot_general.

At batch 1 every matmul of the velocity network is a (1, k) x (k, n) product. XLA runs each as its own
kernel (a library gemv or a reduction), with the elementwise work around it (LayerNorm's scale, GELU,
AdaLN) in separate kernels: 74 per ODE step on an H100 (bench/RESULTS.md). Written as
sum(x[:, None] * W, axis=0) the product is a reduction, and XLA fuses a reduction's elementwise producers
into its input: fewer, larger kernels per step, if the reduction reads W as fast as the library does.

    fast = as_reductions(chunk)   # same signature and result, up to float summation order

Only the chunk's program changes (parameters, checkpoints and the export are untouched), and only
products whose left side has one row (free size 1, no batch dimensions); `tpflow-jax bench latency`
measures it as the point field "matvec": "reduce".
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.extend.core import Literal


def is_matvec(lhs, dimension_numbers) -> bool:
    """A dot_general whose left operand has no batch dimension and a single row (free size 1)."""
    (lhs_contract, _), (lhs_batch, _) = dimension_numbers
    free = [lhs.shape[d] for d in range(lhs.ndim) if d not in lhs_contract]
    return not lhs_batch and all(n == 1 for n in free)


def matvec_as_reduction(lhs, rhs, dimension_numbers, preferred_element_type=None, **_):
    """dot_general(lhs, rhs) for `is_matvec` operands as a broadcast multiply and a sum over the contracted
    dimensions, accumulated in at least float32: lhs (1.., k..), rhs (k.., n..) -> (1.., n..)."""
    (lhs_contract, rhs_contract), _ = dimension_numbers
    lhs_free = [d for d in range(lhs.ndim) if d not in lhs_contract]
    rhs_free = [d for d in range(rhs.ndim) if d not in rhs_contract]
    out_dtype = preferred_element_type or jnp.result_type(lhs, rhs)
    acc = jnp.promote_types(out_dtype, jnp.float32)
    x = jnp.transpose(lhs, lhs_free + list(lhs_contract)).reshape(-1).astype(acc)
    w = jnp.transpose(rhs, list(rhs_contract) + rhs_free).reshape(x.shape[0], -1).astype(acc)
    out = jnp.sum(x[:, None] * w, axis=0).astype(out_dtype)
    return out.reshape([lhs.shape[d] for d in lhs_free] + [rhs.shape[d] for d in rhs_free])


def _eval(jaxpr, consts, *args):
    """Evaluate a jaxpr with its matvecs rewritten: nested jit and custom-derivative calls inlined, scan bodies
    rewritten (the chunk's ODE loop is a scan); other higher-order primitives (while, cond) run unchanged."""
    env = dict(zip(jaxpr.constvars, consts)) | dict(zip(jaxpr.invars, args))

    def read(v):
        return v.val if isinstance(v, Literal) else env[v]

    for eqn in jaxpr.eqns:
        invals, name = [read(v) for v in eqn.invars], eqn.primitive.name
        if name == "dot_general" and is_matvec(invals[0], eqn.params["dimension_numbers"]):
            outs = [matvec_as_reduction(*invals, **eqn.params)]
        elif name in ("jit", "pjit", "custom_jvp_call", "custom_vjp_call"):  # inlined (inference: no derivatives)
            inner = eqn.params["jaxpr" if "jit" in name else "call_jaxpr"]
            outs = _eval(inner.jaxpr, inner.consts, *invals)
        elif name == "scan":
            outs = eqn.primitive.bind(*invals, **(eqn.params | {"jaxpr": _rewrite_closed(eqn.params["jaxpr"])}))
        else:
            outs = eqn.primitive.bind(*invals, **eqn.params)
            outs = outs if eqn.primitive.multiple_results else [outs]
        env.update(zip(eqn.outvars, outs))
    return [read(v) for v in jaxpr.outvars]


def _rewrite_closed(closed):
    """A ClosedJaxpr with the same inputs and outputs, its matvecs rewritten."""
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in closed.in_avals]
    return jax.make_jaxpr(lambda *xs: _eval(closed.jaxpr, closed.consts, *xs))(*specs)


def as_reductions(fn):
    """fn with every `is_matvec` dot_general of its program written as multiply + sum (traceable, jittable;
    keyword arguments are static)."""
    @functools.wraps(fn)
    def rewritten(*args, **kwargs):
        leaves, tree = jax.tree.flatten(args)
        closed, out_tree = jax.make_jaxpr(lambda *xs: functools.partial(fn, **kwargs)(*jax.tree.unflatten(tree, xs)),
                                          return_shape=True)(*leaves)
        outs = _eval(closed.jaxpr, closed.consts, *leaves)
        return jax.tree.unflatten(jax.tree.structure(out_tree), outs)

    return rewritten
