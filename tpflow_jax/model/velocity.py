"""Gated prototype-modulated velocity network v_theta(x_s, s, h_t, P) (Section 3.6, Eqs. 18-25)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from tpflow_jax.model.layers import MultiHeadAttention, Mlp, masked_softmax, sinusoidal_embedding


def adaptive_layer_norm(y_norm: jax.Array, gamma: jax.Array, beta: jax.Array) -> jax.Array:
    """LN(y) * (1 + gamma) + beta (Eq. 21); y_norm is already layer-normalised."""
    return y_norm * (1.0 + gamma) + beta


def gated_residual(y: jax.Array, alpha: jax.Array, m: jax.Array) -> jax.Array:
    """y + alpha * m with alpha in [0, 1] (Eq. 22)."""
    return y + alpha * m


def folded_gate_hidden(q: jax.Array, folded: dict, mask: jax.Array | None) -> jax.Array:
    """fc1 of MLP_gate(Attn(q, P, P)) from `VelocityBlock.fold_kv`'s weights: q (..., d) the normalised
    query, mask (..., N) -> (..., d_g). Two small matmuls around the per-head softmax over the N keys."""
    logits = jnp.einsum("...d,...dhn->...hn", q, folded["logit_w"]) + folded["logit_b"]
    weights = masked_softmax(logits, None if mask is None else mask[..., None, :])
    return jnp.einsum("...hn,...hng->...g", weights, folded["gate_w"]) + folded["gate_b"]


class VelocityBlock(nn.Module):
    """One velocity block. y (B, d), kv per-head context projections (k, v) or their `fold_kv` dict,
    mask (B, N) -> (y', gate (B, d) | None).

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

    def fold_kv(self, kv: tuple) -> dict:
        """("gated_adaln") The cached (k, v) (..., N, h, d_h) multiplied into the query projection and
        into the output projection followed by MLP_gate's fc1: an exact rewrite of `modulation`, once
        per support set -> {"logit_w" (..., d, h, N), "logit_b" (..., h, N), "gate_w" (..., h, N, d_g),
        "gate_b" (..., d_g)}, in the dtype of k, v and the weights."""
        k, v = kv
        query, out = self.attn.q_proj.variables["params"], self.attn.out_proj.variables["params"]
        fc1 = self.gate_mlp.fc1.variables["params"]
        logit_w = jnp.einsum("dhe,...nhe->...dhn", query["kernel"], k)
        logit_b = jnp.einsum("he,...nhe->...hn", query["bias"], k)
        scale = jnp.sqrt(k.shape[-1]).astype(logit_w.dtype)
        gate_w = jnp.einsum("...nhe,hef,fg->...hng", v, out["kernel"], fc1["kernel"])
        gate_b = out["bias"] @ fc1["kernel"] + fc1["bias"]
        return {"logit_w": logit_w / scale, "logit_b": logit_b / scale, "gate_w": gate_w,
                "gate_b": jnp.broadcast_to(gate_b, k.shape[:-3] + gate_b.shape)}

    def modulation(self, q: jax.Array, kv, mask) -> jax.Array:
        """MLP_gate(Attn(q, P, P)) (Eqs. 19-20): q (..., d) the normalised query, kv the cached (k, v)
        or their `fold_kv` dict -> (..., 3d)."""
        if isinstance(kv, dict):
            return self.gate_mlp.from_hidden(folded_gate_hidden(q, kv, mask))
        return self.gate_mlp(self.attn.attend(q[..., None, :], kv, mask)[..., 0, :])

    def __call__(self, y, kv=None, mask=None):
        if self.mode == "plain":
            return y + self.ffn(self.ln(y)), None
        q = self.ln_query(y)
        if self.mode == "additive":
            y = y + self.attn.attend(q[..., None, :], kv, mask)[..., 0, :]  # Eq. 19
            return y + self.ffn(self.ln(y)), None
        gamma, beta, alpha_raw = jnp.split(self.modulation(q, kv, mask), 3, axis=-1)
        alpha = jax.nn.sigmoid(alpha_raw)
        m = self.ffn(adaptive_layer_norm(self.ln(y), gamma, beta))
        return gated_residual(y, alpha, m), alpha


class VelocityNet(nn.Module):
    """x (B, D), s (B,), h (B, d), context -> v (B, D) and intermediates {"gates": (L_v, B, d)}
    (`from_time_features`: the same from MLP_s(PE(s)) instead of s).

    context: {"kv": per-block (k, v) from `project_context`, "mask": (B, N)} for attention modes
    (plus "folded": per-block `fold_context` dicts, used instead of "kv" when present),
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

    def fold_context(self, kv: tuple) -> tuple:
        """("gated_adaln") Per-block `VelocityBlock.fold_kv` of `project_context`'s (k, v)."""
        return tuple(layer.fold_kv(x) for layer, x in zip(self.layers, kv))

    def time_features(self, s: jax.Array) -> jax.Array:
        """MLP_s(PE(s)): flow times s (...,) -> (..., d). They depend on s alone, so a sampler with a fixed
        step grid tabulates them once per chunk instead of once per ODE step."""
        return self.time_mlp(sinusoidal_embedding(s, self.dim))

    def __call__(self, x, s, h, context):
        return self.from_time_features(x, self.time_features(s), h, context)

    def from_time_features(self, x, time_features, h, context):
        """As __call__ with MLP_s(PE(s)) given: time_features (B, d) or (d,) (one flow time for the batch),
        taken in the state embedding's dtype (float32 flow times under bfloat16 weights keep a float32 PE)."""
        e = self.state_embed(x)
        y = e + time_features.astype(e.dtype) + self.obs_embed(h)  # Eq. 18
        if self.mode == "concat":
            y = y + self.context_embed(context["vector"])
        gates = []
        kv = context.get("folded", context.get("kv"))
        for i, layer in enumerate(self.layers):
            y, gate = layer(y, None if kv is None else kv[i], context.get("mask"))
            if gate is not None:
                gates.append(gate)
        v = self.head(self.head_ln(y))  # Eq. 23
        return v, {"gates": jnp.stack(gates) if gates else jnp.zeros((0,) + y.shape, y.dtype)}
