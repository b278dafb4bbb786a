"""Building blocks shared by every module: multi-head attention with cacheable K/V, MLP, PE."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from tpflow_jax.model_constants import NEG_INF, sinusoidal_frequencies


def attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None) -> jax.Array:
    """softmax(Q K^T / sqrt(d_h)) V per head (Eq. 10).

    q: (..., Nq, h, d_h); k, v: (..., Nk, h, d_h); mask: (..., Nk) bool (True = attend).
    Returns (..., Nq, h, d_h). Masked keys get exactly zero weight.
    """
    logits = jnp.einsum("...qhd,...khd->...hqk", q, k) / jnp.sqrt(q.shape[-1]).astype(q.dtype)
    weights = masked_softmax(logits, None if mask is None else mask[..., None, None, :])
    return jnp.einsum("...hqk,...khd->...qhd", weights, v)


def masked_softmax(logits: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Softmax over the last axis; mask broadcastable to logits (True = keep), masked entries get exactly zero."""
    if mask is None:
        return jax.nn.softmax(logits, axis=-1)
    weights = jax.nn.softmax(jnp.where(mask, logits, NEG_INF), axis=-1)
    return jnp.where(mask, weights, 0.0)


class MultiHeadAttention(nn.Module):
    """Cross-attention whose key/value projections can be computed once and cached.

    `project_kv(ctx (..., Nk, d)) -> (k, v)` each (..., Nk, h, d_h);
    `attend(x (..., Nq, d), kv, mask (..., Nk)) -> (..., Nq, d)`.
    """

    dim: int
    num_heads: int

    def setup(self):
        head = self.dim // self.num_heads
        self.q_proj = nn.DenseGeneral((self.num_heads, head), name="query")
        self.k_proj = nn.DenseGeneral((self.num_heads, head), name="key")
        self.v_proj = nn.DenseGeneral((self.num_heads, head), name="value")
        self.out_proj = nn.DenseGeneral(self.dim, axis=(-2, -1), name="out")

    def project_kv(self, ctx: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.k_proj(ctx), self.v_proj(ctx)

    def attend(self, x: jax.Array, kv: tuple[jax.Array, jax.Array], mask: jax.Array | None) -> jax.Array:
        return self.out_proj(attention(self.q_proj(x), kv[0], kv[1], mask))

    def __call__(self, x: jax.Array, ctx: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        return self.attend(x, self.project_kv(ctx), mask)


class Mlp(nn.Module):
    """Dense(hidden) "fc1" -> GELU -> Dense(out) "fc2"."""

    hidden: int
    out: int
    zero_init_out: bool = False

    def setup(self):
        self.fc1 = nn.Dense(self.hidden)
        self.fc2 = nn.Dense(self.out, kernel_init=nn.initializers.zeros if self.zero_init_out
                            else nn.initializers.lecun_normal())

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.from_hidden(self.fc1(x))

    def from_hidden(self, pre: jax.Array) -> jax.Array:
        """fc2(GELU(pre)) for fc1's output pre (..., hidden) computed elsewhere -> (..., out)."""
        return self.fc2(nn.gelu(pre))


def sinusoidal_embedding(s: jax.Array, dim: int, max_period: float = 10_000.0, scale: float = 1000.0) -> jax.Array:
    """PE(s): (...,) flow times in [0, 1] -> (..., dim) sin/cos features of scale*s, computed in float32
    and returned in s's dtype (bfloat16 for a bfloat16 sampler)."""
    freqs = sinusoidal_frequencies(dim, max_period)
    angles = (scale * jnp.asarray(s, jnp.float32))[..., None] * freqs
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1).astype(jnp.result_type(s))


def masked_mean(x: jax.Array, mask: jax.Array, axis: int) -> jax.Array:
    """Mean of x (..., N, d) over the N axis where mask (..., N) is True."""
    w = mask.astype(x.dtype)[..., None]
    return jnp.sum(x * w, axis=axis) / jnp.maximum(jnp.sum(w, axis=axis), 1.0)
