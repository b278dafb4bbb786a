"""Torch mirror of tpflow_jax/model/prototype.py: symmetric cross-attention prototypes P."""
from __future__ import annotations

import torch
from torch import nn

from tpflow_jax.torch_policy.layers import LayerNorm, Mlp, MultiHeadAttention


class PrototypeLayer(nn.Module):
    """q (..., M, d), z (..., L, d), mask (..., L) -> (P (..., M, d), Z_next (..., L, d))."""

    def __init__(self, dim: int, heads: int, reverse: bool):
        super().__init__()
        self.reverse = reverse
        self.query_to_demo = MultiHeadAttention(dim, heads)
        self.ln_qd = LayerNorm(dim)
        if reverse:
            self.demo_to_query = MultiHeadAttention(dim, heads)
            self.ln_z = LayerNorm(dim)
        self.fuse = MultiHeadAttention(dim, heads)
        self.ffn = Mlp(dim, 4 * dim, dim)
        self.ln_out = LayerNorm(dim)

    def forward(self, q, z, mask):
        p_qd = self.ln_qd(q + self.query_to_demo(q, z, mask))
        if self.reverse:
            z_dq = self.demo_to_query(z, p_qd)
            z_next = self.ln_z(z + z_dq)
        else:
            z_dq = z_next = z
        fused = self.fuse(p_qd, z_dq, mask)
        return self.ln_out(p_qd + self.ffn(fused)), z_next


class PrototypeEncoder(nn.Module):
    """M learnable queries through L_P layers: Z (..., L, d), mask (..., L) -> P (..., M, d)."""

    def __init__(self, dim: int, heads: int, num_prototypes: int, layers: int, reverse: bool):
        super().__init__()
        self.layers = layers
        self.queries = nn.Parameter(torch.empty(num_prototypes, dim))
        for i in range(layers):
            setattr(self, f"layer{i}", PrototypeLayer(dim, heads, reverse))

    def forward(self, z, mask):
        p = self.queries.expand(z.shape[:-2] + self.queries.shape)
        for i in range(self.layers):
            p, z = getattr(self, f"layer{i}")(p, z, mask)
        return p
