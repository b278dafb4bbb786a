"""Torch mirror of tpflow_jax/model/velocity.py: the gated prototype-modulated velocity network."""
from __future__ import annotations

import torch
from torch import nn

from tpflow_jax.torch_policy.layers import Dense, LayerNorm, Mlp, MultiHeadAttention, SinusoidalEmbedding


class VelocityBlock(nn.Module):
    """mode "gated_adaln" | "additive" | "plain"; y (B, d), kv, mask (B, N) -> y' (B, d)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, mode: str):
        super().__init__()
        self.mode = mode
        if mode != "plain":
            self.attn = MultiHeadAttention(dim, heads)
            self.ln_query = LayerNorm(dim)
        if mode == "gated_adaln":
            self.gate_mlp = Mlp(dim, dim, 3 * dim)
        self.ln = LayerNorm(dim, affine=mode != "gated_adaln")
        self.ffn = Mlp(dim, mlp_ratio * dim, dim)

    def project_kv(self, ctx):
        return self.attn.project_kv(ctx)

    def forward(self, y, kv=None, mask=None):
        if self.mode == "plain":
            return y + self.ffn(self.ln(y))
        c = self.attn.attend(self.ln_query(y)[..., None, :], kv, mask)[..., 0, :]
        if self.mode == "additive":
            y = y + c
            return y + self.ffn(self.ln(y))
        gamma, beta, alpha_raw = self.gate_mlp(c).chunk(3, dim=-1)
        m = self.ffn(self.ln(y) * (1.0 + gamma) + beta)
        return y + torch.sigmoid(alpha_raw) * m


class VelocityNet(nn.Module):
    """x (B, D), s (B,), h (B, d), context -> v (B, D); mode adds "concat" (context vector embedded into y)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, blocks: int, flat_dim: int, mode: str,
                 context_dim: int | None):
        super().__init__()
        self.mode, self.blocks = mode, blocks
        self.state_embed = Dense(flat_dim, dim)
        self.time_embedding = SinusoidalEmbedding(dim)
        self.time_mlp = Mlp(dim, dim, dim)
        self.obs_embed = Dense(dim, dim)
        if mode == "concat":
            self.context_embed = Dense(context_dim, dim)
        block_mode = "plain" if mode == "concat" else mode
        for i in range(blocks):
            setattr(self, f"layers_{i}", VelocityBlock(dim, heads, mlp_ratio, block_mode))
        self.head_ln = LayerNorm(dim)
        self.head = Dense(dim, flat_dim)

    def project_context(self, tokens) -> tuple:
        return tuple(getattr(self, f"layers_{i}").project_kv(tokens) for i in range(self.blocks))

    def time_features(self, s):
        """MLP_s(PE(s)): flow times s (...,) -> (..., d)."""
        return self.time_mlp(self.time_embedding(s))

    def forward(self, x, s, h, context: dict):
        return self.from_time_features(x, self.time_features(s), h, context)

    def from_time_features(self, x, time_features, h, context: dict):
        """forward with MLP_s(PE(s)) given: time_features (B, d) or (d,)."""
        y = self.state_embed(x) + time_features + self.obs_embed(h)
        if self.mode == "concat":
            y = y + self.context_embed(context["vector"])
        kv, mask = context.get("kv"), context.get("mask")
        for i in range(self.blocks):
            y = getattr(self, f"layers_{i}")(y, kv[i] if kv is not None else None, mask)
        return self.head(self.head_ln(y))
