"""Gated prototype-modulated velocity network v_theta(x_s, s, h_t, P) (Section 3.6, Eqs. 18-25)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from tpflow_jax.model.layers import MultiHeadAttention, Mlp, sinusoidal_embedding


def adaptive_layer_norm(y_norm: jax.Array, gamma: jax.Array, beta: jax.Array) -> jax.Array:
    """LN(y) * (1 + gamma) + beta (Eq. 21); y_norm is already layer-normalised."""
    return y_norm * (1.0 + gamma) + beta


def gated_residual(y: jax.Array, alpha: jax.Array, m: jax.Array) -> jax.Array:
    """y + alpha * m with alpha in [0, 1] (Eq. 22)."""
    return y + alpha * m


class VelocityBlock(nn.Module):
    """One velocity block. y (B, d), kv per-head context projections, mask (B, N) -> (y', gate (B, d) | None).

    modulation "gated_adaln": c = Attn(y, P, P); (gamma, beta, alpha) = MLP_gate(c); AdaLN; gated residual.
    modulation "additive":    y += c; y += F(LN(y))  (ablation w/o gated AdaLN, and In-Context Flow).
    no context ("plain"):     y += F(LN(y)).
    """

    dim: int
    num_heads: int
    mlp_ratio: int
    mode: str  # "gated_adaln" | "additive" | "plain"

    def setup(self):
        if self.mode != "plain":
            self.attn = MultiHeadAttention(self.dim, self.num_heads)
            self.ln_query = nn.LayerNorm()
        if self.mode == "gated_adaln":
            self.gate_mlp = Mlp(self.dim, 3 * self.dim, zero_init_out=True)  # MLP_gate (Eq. 20)
            self.ln = nn.LayerNorm(use_scale=False, use_bias=False)
        else:
            self.ln = nn.LayerNorm()
        self.ffn = Mlp(self.mlp_ratio * self.dim, self.dim)  # F_theta

    def project_kv(self, ctx: jax.Array):
        return self.attn.project_kv(ctx)

    def __call__(self, y, kv=None, mask=None):
        if self.mode == "plain":
            return y + self.ffn(self.ln(y)), None
        c = self.attn.attend(self.ln_query(y)[..., None, :], kv, mask)[..., 0, :]  # Eq. 19
        if self.mode == "additive":
            y = y + c
            return y + self.ffn(self.ln(y)), None
        gamma, beta, alpha_raw = jnp.split(self.gate_mlp(c), 3, axis=-1)
        alpha = jax.nn.sigmoid(alpha_raw)
        m = self.ffn(adaptive_layer_norm(self.ln(y), gamma, beta))
        return gated_residual(y, alpha, m), alpha


class VelocityNet(nn.Module):
    """x (B, D), s (B,), h (B, d), context -> v (B, D) and intermediates {"gates": (L_v, B, d)}.

    context: {"kv": per-block (k, v) from `project_context`, "mask": (B, N)} for attention modes,
    {"vector": (B, d_c)} for "concat", {} for no context.
    """

    dim: int
    num_heads: int
    mlp_ratio: int
    blocks: int
    flat_dim: int
    mode: str  # "gated_adaln" | "additive" | "concat" | "plain"

    def setup(self):
        block_mode = "plain" if self.mode == "concat" else self.mode
        self.state_embed = nn.Dense(self.dim)  # W_x
        self.time_mlp = Mlp(self.dim, self.dim)  # MLP_s
        self.obs_embed = nn.Dense(self.dim)  # W_h
        if self.mode == "concat":
            self.context_embed = nn.Dense(self.dim)
        self.layers = [VelocityBlock(self.dim, self.num_heads, self.mlp_ratio, block_mode) for _ in range(self.blocks)]
        self.head_ln = nn.LayerNorm()
        self.head = nn.Dense(self.flat_dim)

    def project_context(self, tokens: jax.Array) -> tuple:
        """Per-block key/value projections of the context tokens (..., N, d): computed once per support set."""
        return tuple(layer.project_kv(tokens) for layer in self.layers)

    def __call__(self, x, s, h, context):
        y = self.state_embed(x) + self.time_mlp(sinusoidal_embedding(s, self.dim)) + self.obs_embed(h)  # Eq. 18
        if self.mode == "concat":
            y = y + self.context_embed(context["vector"])
        gates = []
        for i, layer in enumerate(self.layers):
            kv = context["kv"][i] if "kv" in context else None
            y, gate = layer(y, kv, context.get("mask"))
            if gate is not None:
                gates.append(gate)
        v = self.head(self.head_ln(y))  # Eq. 23
        return v, {"gates": jnp.stack(gates) if gates else jnp.zeros((0,) + y.shape, y.dtype)}
