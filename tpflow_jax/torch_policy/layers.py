"""Torch mirrors of tpflow_jax/model/layers.py and of the flax layers the model uses.

Every module keeps flax's parameter names, so a state_dict key is the flax parameter path joined
by '.'. Kernels are held in torch's fast layout; each module's `flax_layout` is the permutation
from flax's layout (tpflow_jax/torch_policy/weights.py applies it). Norms mirror flax exactly:
epsilon 1e-6 and the one-pass variance E[x^2] - E[x]^2.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from tpflow_jax.model_constants import NEG_INF, NORM_EPS, sinusoidal_frequencies


class Dense(nn.Module):
    """flax nn.Dense: (..., in) -> (..., out). The kernel is held as (out, in), torch's fast layout;
    `flax_layout` tells the weight loader how to permute flax's (in, out) into it."""

    flax_layout = {"kernel": (1, 0)}

    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.kernel = nn.Parameter(torch.empty(d_out, d_in))
        self.bias = nn.Parameter(torch.zeros(d_out))

    def forward(self, x):
        return F.linear(x, self.kernel, self.bias)


class DenseToHeads(nn.Module):
    """flax nn.DenseGeneral((heads, head_dim)): (..., in) -> (..., heads, head_dim); kernel held as
    (heads, head_dim, in) (flax: (in, heads, head_dim)), bias (heads, head_dim)."""

    flax_layout = {"kernel": (1, 2, 0)}

    def __init__(self, d_in: int, heads: int, head_dim: int):
        super().__init__()
        self.kernel = nn.Parameter(torch.empty(heads, head_dim, d_in))
        self.bias = nn.Parameter(torch.zeros(heads, head_dim))

    def forward(self, x):
        k = self.kernel
        return F.linear(x, k.reshape(-1, k.shape[-1]), self.bias.reshape(-1)).unflatten(-1, k.shape[:2])


class DenseFromHeads(nn.Module):
    """flax nn.DenseGeneral(out, axis=(-2, -1)): (..., heads, head_dim) -> (..., out); kernel held as
    (out, heads, head_dim) (flax: (heads, head_dim, out))."""

    flax_layout = {"kernel": (2, 0, 1)}

    def __init__(self, heads: int, head_dim: int, d_out: int):
        super().__init__()
        self.kernel = nn.Parameter(torch.empty(d_out, heads, head_dim))
        self.bias = nn.Parameter(torch.zeros(d_out))

    def forward(self, x):
        k = self.kernel
        return F.linear(x.flatten(-2), k.reshape(k.shape[0], -1), self.bias)


def normalize(x, dims: tuple[int, ...]):
    """(x - E[x]) and rsqrt(Var[x] + eps) over dims, Var = max(E[x^2] - E[x]^2, 0) as flax's fast variance."""
    mean = x.mean(dims, keepdim=True)
    var = torch.clamp((x * x).mean(dims, keepdim=True) - mean * mean, min=0.0)
    return x - mean, torch.rsqrt(var + NORM_EPS)


class LayerNorm(nn.Module):
    """flax nn.LayerNorm over the last axis (affine=False: use_scale=use_bias=False)."""

    def __init__(self, dim: int, affine: bool = True):
        super().__init__()
        self.affine = affine
        if affine:
            self.scale = nn.Parameter(torch.ones(dim))
            self.bias = nn.Parameter(torch.zeros(dim))

    def forward(self, x):
        centred, mul = normalize(x, (-1,))
        if not self.affine:
            return centred * mul
        return centred * (mul * self.scale) + self.bias


class Embed(nn.Module):
    """flax nn.Embed: integer ids (...) -> embedding (vocab, dim) rows (..., dim)."""

    def __init__(self, vocab: int, dim: int):
        super().__init__()
        self.embedding = nn.Parameter(torch.empty(vocab, dim))

    def forward(self, ids):
        return F.embedding(ids, self.embedding)


def attention(q, k, v, mask):
    """softmax(Q K^T / sqrt(d_h)) V per head; q (..., Nq, h, d), k/v (..., Nk, h, d), mask (..., Nk) bool."""
    logits = torch.einsum("...qhd,...khd->...hqk", q, k) / (q.shape[-1] ** 0.5)
    if mask is not None:
        keep = mask[..., None, None, :]
        logits = torch.where(keep, logits, NEG_INF)
    weights = torch.softmax(logits, dim=-1)
    if mask is not None:
        weights = torch.where(keep, weights, 0.0)
    return torch.einsum("...hqk,...khd->...qhd", weights, v)


class MultiHeadAttention(nn.Module):
    """Cross-attention with cacheable K/V: project_kv(ctx) once, attend(x, kv, mask) per query."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        head_dim = dim // heads
        self.query = DenseToHeads(dim, heads, head_dim)
        self.key = DenseToHeads(dim, heads, head_dim)
        self.value = DenseToHeads(dim, heads, head_dim)
        self.out = DenseFromHeads(heads, head_dim, dim)

    def project_kv(self, ctx):
        return self.key(ctx), self.value(ctx)

    def attend(self, x, kv, mask):
        return self.out(attention(self.query(x), kv[0], kv[1], mask))

    def forward(self, x, ctx, mask=None):
        return self.attend(x, self.project_kv(ctx), mask)


class Mlp(nn.Module):
    """Dense(hidden) -> GELU (tanh approximation, flax's default) -> Dense(out)."""

    def __init__(self, d_in: int, hidden: int, d_out: int):
        super().__init__()
        self.fc1 = Dense(d_in, hidden)
        self.fc2 = Dense(hidden, d_out)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SinusoidalEmbedding(nn.Module):
    """PE(s): (...,) flow times -> (..., dim) sin/cos of scale * s * f, f the shared host constants."""

    def __init__(self, dim: int, scale: float = 1000.0):
        super().__init__()
        self.scale = scale
        self.register_buffer("freqs", torch.from_numpy(sinusoidal_frequencies(dim)), persistent=False)

    def forward(self, s):
        angles = (self.scale * s)[..., None] * self.freqs
        return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


def masked_mean(x, mask, dim: int):
    """Mean of x (..., N, d) over the N axis where mask (..., N) is True."""
    w = mask.to(x.dtype)[..., None]
    return (x * w).sum(dim) / torch.clamp(w.sum(dim), min=1.0)
