"""Structured prototypes by symmetric cross-attention (Section 3.4, Eqs. 8-13)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from tpflow_jax.model.layers import MultiHeadAttention, Mlp


class PrototypeLayer(nn.Module):
    """One symmetric cross-attention layer.

    P_qd = Q + Attn(Q, Z, Z)                    (Eq. 11, with a residual from the incoming queries)
    Z_dq = Attn(Z, P_qd, P_qd)                  (Eq. 12, skipped when reverse=False: Z_dq = Z)
    P    = LN(P_qd + FFN[Attn(P_qd, Z_dq, Z_dq)]) (Eq. 13)
    The refined support tokens LN(Z + Z_dq) feed the next layer.
    q (..., M, d), z (..., L, d), mask (..., L) -> (P (..., M, d), Z_next (..., L, d)).
    """

    dim: int
    num_heads: int
    reverse: bool

    @nn.compact
    def __call__(self, q, z, mask):
        p_qd = q + MultiHeadAttention(self.dim, self.num_heads, name="query_to_demo")(q, z, mask)
        p_qd = nn.LayerNorm(name="ln_qd")(p_qd)
        if self.reverse:
            z_dq = MultiHeadAttention(self.dim, self.num_heads, name="demo_to_query")(z, p_qd)
            z_next = nn.LayerNorm(name="ln_z")(z + z_dq)
        else:
            z_dq = z_next = z
        fused = MultiHeadAttention(self.dim, self.num_heads, name="fuse")(p_qd, z_dq, mask)
        p = nn.LayerNorm(name="ln_out")(p_qd + Mlp(4 * self.dim, self.dim, name="ffn")(fused))
        return p, z_next


class PrototypeEncoder(nn.Module):
    """M learnable queries Q_0 (Eq. 9) through L_P layers: Z (..., L, d), mask (..., L) -> P (..., M, d)."""

    dim: int
    num_heads: int
    num_prototypes: int
    layers: int
    reverse: bool

    @nn.compact
    def __call__(self, z: jax.Array, mask: jax.Array) -> jax.Array:
        q0 = self.param("queries", nn.initializers.normal(1.0), (self.num_prototypes, self.dim))
        p = jnp.broadcast_to(q0, z.shape[:-2] + q0.shape)
        for i in range(self.layers):
            p, z = PrototypeLayer(self.dim, self.num_heads, self.reverse, name=f"layer{i}")(p, z, mask)
        return p
