"""Matmul and convolution flops of a traced program, counted on its jaxpr (any backend).

XLA's count of a lowered program (`Lowered.cost_analysis`) gives None on GPUs (jax-ml/jax issue 22713), so
on a GPU the training bench's MFU takes this count instead: 2 x multiply-adds of every `dot_general` and
`conv_general_dilated`, a `scan` body times its length, a `cond` by its costliest branch. A convolution
counts only the kernel taps that land on the input, not on its padding or between dilated input elements
(as XLA counts them). A `while` body counts once (its trip count is not static); `while_loops` says how
many were met.
"""
from __future__ import annotations

import math

import jax
import jax.extend.core
import numpy as np


def _dot_flops(eqn) -> float:
    """lhs = batch x free x contracted elements, each met by every free element of rhs."""
    lhs, rhs = (v.aval.shape for v in eqn.invars)
    (_, rhs_contract), (_, rhs_batch) = eqn.params["dimension_numbers"]
    rhs_free = [d for i, d in enumerate(rhs) if i not in rhs_contract and i not in rhs_batch]
    return 2.0 * math.prod(lhs) * math.prod(rhs_free)


def _valid_taps(size: int, kernel: int, out: int, stride: int, pad_lo: int, lhs_dil: int, rhs_dil: int) -> int:
    """(output position, kernel tap) pairs of one spatial dimension whose input index is a real element."""
    o, k = np.arange(out)[:, None], np.arange(kernel)[None, :]
    pos = o * stride + k * rhs_dil - pad_lo  # index into the lhs-dilated input
    ok = (pos >= 0) & (pos <= (size - 1) * lhs_dil) & (pos % lhs_dil == 0)
    return int(ok.sum())


def _conv_flops(eqn) -> float:
    p = eqn.params
    lhs, rhs = (v.aval.shape for v in eqn.invars)
    out = eqn.outvars[0].aval.shape
    dn = p["dimension_numbers"]
    lhs_spec, rhs_spec, out_spec = dn.lhs_spec, dn.rhs_spec, dn.out_spec
    taps = 1
    for i in range(len(lhs_spec) - 2):
        taps *= _valid_taps(lhs[lhs_spec[i + 2]], rhs[rhs_spec[i + 2]], out[out_spec[i + 2]], p["window_strides"][i],
                            p["padding"][i][0], p["lhs_dilation"][i], p["rhs_dilation"][i])
    # rhs_spec = (out feature, in feature, spatial...): the in-feature size is already per feature group
    return 2.0 * out[out_spec[0]] * out[out_spec[1]] * rhs[rhs_spec[1]] * taps


def _sub_jaxprs(params: dict):
    for value in params.values():
        for v in value if isinstance(value, (tuple, list)) else (value,):
            if isinstance(v, jax.extend.core.ClosedJaxpr):
                yield v.jaxpr
            elif isinstance(v, jax.extend.core.Jaxpr):
                yield v


def _count(jaxpr, stats: dict) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            total += _dot_flops(eqn)
        elif name == "conv_general_dilated":
            total += _conv_flops(eqn)
        elif name == "cond":
            total += max(_count(b.jaxpr, stats) for b in eqn.params["branches"])
        elif name == "scan":
            total += eqn.params["length"] * _count(eqn.params["jaxpr"].jaxpr, stats)
        else:
            if name == "while":
                stats["while_loops"] += 1
            total += sum(_count(j, stats) for j in _sub_jaxprs(eqn.params))
    return total


def matmul_flops(closed_jaxpr) -> dict:
    """{"flops": 2 x multiply-adds of the program's dots and convolutions, "while_loops": bodies counted once},
    for a ClosedJaxpr (`jax.make_jaxpr(fn)(*args)`, or `jax.jit(fn).trace(*args).jaxpr`)."""
    stats = {"while_loops": 0}
    flops = _count(closed_jaxpr.jaxpr, stats)
    return {"flops": flops, **stats}
