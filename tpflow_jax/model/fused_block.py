"""Experiment (issue 5, batch-1 latency): TP-Flow's gated velocity block as five Pallas kernels.

At batch 1 the ODE step is launch-bound: XLA emits about 13 kernels per velocity block (624 per 8-step
chunk, the GPU idle half the time; bench/RESULTS.md). Here each of the block's five products is one kernel
that also does what surrounds it: the LayerNorm (and AdaLN) before it, and the bias, GELU or gated residual
after it. Only the per-head softmax between the first two stays an XLA fusion. So 6 launches per block.

    packed = pack_block(folded)                          # once per support set (VelocityBlock.fold_kv)
    y2, alpha = fused_block(params, packed, y, mask)     # y (B, d) -> (B, d), B small (<= FUSED_MAX_BATCH)

`params` are one `VelocityBlock`'s ("gated_adaln") parameters, `folded` its `fold_kv` context for one task
(unbatched, (d, h, N) logit weights). The kernels are written for Pallas' Triton backend (GPU; deprecated since
JAX 0.11, still in 0.11.2); with interpret=True they run anywhere (the CPU tests). `ModelConfig.velocity_kernels="pallas"` makes the velocity
blocks use them; `bench/fused_block.py` times them against the Flax block.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from tpflow_jax.model_constants import NEG_INF

LN_EPS = 1e-6  # flax.linen.LayerNorm's default
FUSED_MAX_BATCH = 8  # chunks per call up to which the fused kernels replace XLA's (each program holds all rows)
_F32 = jnp.float32


def _compiler_params(num_warps: int):
    """The Triton backend's parameters (they select it on a GPU; without them Pallas picks Mosaic GPU there)."""
    try:
        from jax.experimental.pallas import triton as pl_triton
        return pl_triton.CompilerParams(num_warps=num_warps)
    except (ImportError, AttributeError) as e:
        raise RuntimeError(f"fused_block: this jax ({jax.__version__}) has no Pallas Triton backend "
                           f"(jax.experimental.pallas.triton.CompilerParams: {e}); the fused kernels need it, "
                           "or interpret=True") from None


def _gelu(x):
    """flax.linen.gelu's default (tanh approximation)."""
    return 0.5 * x * (1.0 + jnp.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x * x * x)))


def _linear_kernel(*refs, prologue: str, epilogue: str, block_k: int):
    x_ref, w_ref, b_ref, *extra, o_ref = refs
    pre, post = (extra[:2], extra[2:]) if prologue != "none" else ((), extra)
    batch, k_total = x_ref.shape
    if prologue != "none":
        x = x_ref[...].astype(_F32)
        mean = jnp.mean(x, axis=1, keepdims=True)
        rstd = jax.lax.rsqrt(jnp.mean(jnp.square(x - mean), axis=1, keepdims=True) + LN_EPS)

    def body(i, acc):
        ks = pl.ds(pl.multiple_of(i * block_k, block_k), block_k)
        xk = x_ref[:, ks].astype(_F32)
        if prologue == "ln":  # LayerNorm with its scale and bias, each (1, K)
            xk = (xk - mean) * rstd * pre[0][:, ks].astype(_F32) + pre[1][:, ks].astype(_F32)
        elif prologue == "adaln":  # LN(x) * (1 + gamma) + beta, gamma and beta (B, K)
            xk = (xk - mean) * rstd * (1.0 + pre[0][:, ks].astype(_F32)) + pre[1][:, ks].astype(_F32)
        wk = w_ref[ks, :].astype(_F32)
        return acc + jnp.sum(xk[:, :, None] * wk[None, :, :], axis=1)

    acc = jax.lax.fori_loop(0, k_total // block_k, body, jnp.zeros((batch, o_ref.shape[1]), _F32))
    out = acc + b_ref[...].astype(_F32)
    if epilogue == "gelu":
        out = _gelu(out)
    elif epilogue == "gated_residual":  # residual + sigmoid(gate) * out, both (B, block_n)
        out = post[0][...].astype(_F32) + jax.nn.sigmoid(post[1][...].astype(_F32)) * out
    o_ref[...] = out.astype(o_ref.dtype)


def _block(size: int, most: int, name: str) -> int:
    """The largest power of two <= most that divides size (Triton's blocks are powers of two)."""
    block = 1 << (min(most, size).bit_length() - 1)
    while size % block:
        block //= 2
    if block < 8 and size >= 8:
        raise ValueError(f"fused_linear: {name}={size} has no power-of-two block of 8 or more (expected a multiple of 8)")
    return block


def fused_linear(x, w, b, *, prologue: str = "none", pre=(), pre_blocks=(0, 0), epilogue: str = "none", post=(),
                 gate_block: int = 0, block_n: int = 64, block_k: int = 64, interpret: bool = False):
    """epilogue(prologue(x) @ w + b) in one kernel: x (B, K), w (K, N), b (N,) -> (B, N) in x's dtype.

    prologue "ln": LayerNorm(x) * pre[0] + pre[1] (scale, bias (K,)); "adaln": LayerNorm(x) * (1 + gamma) + beta
    with gamma, beta the column blocks pre_blocks of one or two (B, c K) arrays pre (so a (B, 3K) modulation is
    read in place). epilogue "gelu"; "gated_residual": post[0] + sigmoid(gate) * out, post[0] (B, N), the gate the
    (B, N) column block gate_block of post[1]. Blocks: the largest powers of two <= block_k / block_n dividing K / N.
    """
    batch, k = x.shape
    n = w.shape[1]
    block_n, block_k = _block(n, block_n, "N"), _block(k, block_k, "K")
    full = lambda j: (0, 0)  # noqa: E731
    in_specs = [pl.BlockSpec((batch, k), full), pl.BlockSpec((k, block_n), lambda j: (0, j)),
                pl.BlockSpec((1, block_n), lambda j: (0, j))]
    args = [x, w, b.reshape(1, n)]
    if prologue == "ln":
        in_specs += [pl.BlockSpec((1, k), full)] * 2
        args += [pre[0].reshape(1, k), pre[1].reshape(1, k)]
    elif prologue == "adaln":
        in_specs += [pl.BlockSpec((batch, k), lambda j, c=c: (0, c)) for c in pre_blocks]
        args += list(pre)
    if epilogue == "gated_residual":
        in_specs += [pl.BlockSpec((batch, block_n), lambda j: (0, j)),
                     pl.BlockSpec((batch, block_n), lambda j: (0, gate_block * (n // block_n) + j))]
        args += list(post)
    kernel = functools.partial(_linear_kernel, prologue=prologue, epilogue=epilogue, block_k=block_k)
    return pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((batch, n), x.dtype), grid=(n // block_n,),
                          in_specs=in_specs, out_specs=pl.BlockSpec((batch, block_n), lambda j: (0, j)),
                          compiler_params=None if interpret else _compiler_params(4), interpret=interpret)(*args)


def pack_block(folded: dict) -> dict:
    """One "gated_adaln" VelocityBlock's unbatched `fold_kv` context laid out for `fused_block`: keys padded to a
    power of two (padded keys get a NEG_INF logit bias and zero weights). Only the support-dependent arrays: the
    block's own weights are read from its parameters at every call, not copied into the cache."""
    logit_w, logit_b, gate_w = folded["logit_w"], folded["logit_b"], folded["gate_w"]
    if logit_w.ndim != 3:
        raise ValueError(f"pack_block: folded logit_w.shape={logit_w.shape}: expected an unbatched (d, h, N) context")
    d, h, n = logit_w.shape
    pad = (1 << (n - 1).bit_length()) - n
    return {"logit_w": jnp.pad(logit_w, ((0, 0), (0, 0), (0, pad))).reshape(d, -1),
            "logit_b": jnp.pad(logit_b, ((0, 0), (0, pad)), constant_values=NEG_INF),  # (h, N padded)
            "gate_w": jnp.pad(gate_w, ((0, 0), (0, pad), (0, 0))).reshape(h * (n + pad), -1),
            "gate_b": folded["gate_b"]}


def fused_block(params: dict, packed: dict, y, mask=None, *, block_n: int = 32, interpret: bool = False):
    """VelocityBlock ("gated_adaln", folded context) with parameters `params` and `pack_block`'s context on y (B, d),
    mask (..., N) broadcastable to (B, N) or None -> (y' (B, d), alpha (B, d) the residual gate).
    block_n: output columns per kernel program."""
    lin = functools.partial(fused_linear, block_n=block_n, interpret=interpret)
    dense = lambda p: (p["kernel"], p["bias"])  # noqa: E731
    batch, d = y.shape
    h, n_pad = packed["logit_b"].shape
    ln_q = params["ln_query"]
    logits = lin(y, packed["logit_w"], packed["logit_b"].reshape(-1), prologue="ln", pre=(ln_q["scale"], ln_q["bias"]))
    logits = logits.reshape(batch, h, n_pad)
    if mask is not None:
        keep = jnp.broadcast_to(mask, (batch, mask.shape[-1]))
        keep = jnp.pad(keep, ((0, 0), (0, n_pad - keep.shape[-1])))[:, None, :]
        logits = jnp.where(keep, logits, NEG_INF)
    weights = jax.nn.softmax(logits.astype(_F32), axis=-1).astype(y.dtype).reshape(batch, -1)
    hidden = lin(weights, packed["gate_w"], packed["gate_b"], epilogue="gelu")
    mod = lin(hidden, *dense(params["gate_mlp"]["fc2"]))                    # (B, 3d): gamma | beta | alpha
    u = lin(y, *dense(params["ffn"]["fc1"]), prologue="adaln", pre=(mod, mod), pre_blocks=(0, 1), epilogue="gelu")
    y2 = lin(u, *dense(params["ffn"]["fc2"]), epilogue="gated_residual", post=(y, mod), gate_block=2)
    return y2, jax.nn.sigmoid(mod[:, 2 * d:])
