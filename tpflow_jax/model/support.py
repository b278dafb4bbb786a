"""Support tokens z_{k,j} = F_demo(h^S_{k,j}, E_a(a_{k,j}), e_j, e_k^demo) (Eqs. 4-7)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from tpflow_jax.model.layers import Mlp


def subsample_indices(lengths: jax.Array, num_tokens: int) -> jax.Array:
    """Evenly spaced frame indices: lengths (..., K) int -> (..., K, T') int in [0, length-1].

    Indices never reach padded frames; a zero-length (padded) demo maps to index 0.
    """
    pos = jnp.linspace(0.0, 1.0, num_tokens)
    last = jnp.maximum(lengths - 1, 0).astype(jnp.float32)[..., None]
    return jnp.round(pos * last).astype(jnp.int32)


def gather_frames(x: jax.Array, idx: jax.Array) -> jax.Array:
    """x (..., K, T, *f), idx (..., K, T') -> (..., K, T', *f)."""
    time_axis = idx.ndim - 1
    idx = idx.reshape(idx.shape + (1,) * (x.ndim - idx.ndim))
    return jnp.take_along_axis(x, idx, axis=time_axis)


def subsample_support(support: dict, num_tokens: int) -> dict:
    """Gather T' frames of every per-frame field (state, actions, image) of a support dict."""
    idx = subsample_indices(support["lengths"], num_tokens)
    return {k: gather_frames(v, idx) for k, v in support.items() if k in ("state", "actions", "image")}


def token_mask(lengths: jax.Array, num_tokens: int) -> jax.Array:
    """(..., K) lengths -> (..., K*T') True for tokens of real demos."""
    return jnp.repeat(lengths > 0, num_tokens, axis=-1)


class SupportTokenizer(nn.Module):
    """F_demo with the action MLP E_a: per-frame h^S (..., K, T', d), actions (..., K, T', d_a) -> Z (..., K*T', d)."""

    dim: int
    max_shots: int
    num_tokens: int

    @nn.compact
    def __call__(self, h: jax.Array, actions: jax.Array) -> jax.Array:
        r = Mlp(self.dim, self.dim, name="action_mlp")(actions)  # E_a
        e_time = self.param("time_embed", nn.initializers.normal(0.02), (self.num_tokens, self.dim))
        e_demo = self.param("demo_embed", nn.initializers.normal(0.02), (self.max_shots, self.dim))
        z = nn.Dense(self.dim, name="fuse")(jnp.concatenate([h, r], axis=-1))
        z = nn.LayerNorm(name="ln_in")(z + e_time[None, :, :] + e_demo[:, None, :])
        z = z + Mlp(4 * self.dim, self.dim, name="mlp")(nn.LayerNorm(name="ln_mlp")(z))
        return z.reshape(z.shape[:-3] + (-1, self.dim))
