"""Torch mirror of tpflow_jax/model/support.py: frame subsampling and support tokens Z."""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from tpflow_jax.torch_policy.layers import Dense, LayerNorm, Mlp


def subsample_positions(num_tokens: int) -> np.ndarray:
    """jnp.linspace(0, 1, T') bit for bit: float32 i / (T' - 1), exact at both ends."""
    return np.arange(num_tokens, dtype=np.float32) / np.float32(max(num_tokens - 1, 1))


def subsample_indices(lengths, num_tokens: int):
    """lengths (..., K) -> (..., K, T') evenly spaced frame indices in [0, length - 1] (0 for padded demos)."""
    pos = torch.from_numpy(subsample_positions(num_tokens)).to(lengths.device)
    last = torch.clamp(lengths - 1, min=0).to(torch.float32)[..., None]
    return torch.round(pos * last).to(torch.int64)


def gather_frames(x, idx):
    """x (..., K, T, *f), idx (..., K, T') -> (..., K, T', *f)."""
    time_axis = idx.ndim - 1
    idx = idx.reshape(idx.shape + (1,) * (x.ndim - idx.ndim)).expand(idx.shape + x.shape[idx.ndim:])
    return torch.gather(x, time_axis, idx)


def subsample_support(support: dict, num_tokens: int) -> dict:
    idx = subsample_indices(support["lengths"], num_tokens)
    return {k: gather_frames(v, idx) for k, v in support.items() if k in ("state", "actions", "image")}


def token_mask(lengths, num_tokens: int):
    """(..., K) lengths -> (..., K*T') True for tokens of real demos."""
    return torch.repeat_interleave(lengths > 0, num_tokens, dim=-1)


class SupportTokenizer(nn.Module):
    """F_demo with E_a: per-frame h (..., K, T', d), actions (..., K, T', d_a) -> Z (..., K*T', d)."""

    def __init__(self, dim: int, action_dim: int, max_shots: int, num_tokens: int):
        super().__init__()
        self.dim = dim
        self.action_mlp = Mlp(action_dim, dim, dim)
        self.time_embed = nn.Parameter(torch.empty(num_tokens, dim))
        self.demo_embed = nn.Parameter(torch.empty(max_shots, dim))
        self.fuse = Dense(2 * dim, dim)
        self.ln_in = LayerNorm(dim)
        self.ln_mlp = LayerNorm(dim)
        self.mlp = Mlp(dim, 4 * dim, dim)

    def forward(self, h, actions):
        r = self.action_mlp(actions)
        z = self.fuse(torch.cat([h, r], dim=-1))
        z = self.ln_in(z + self.time_embed[None, :, :] + self.demo_embed[:, None, :])
        z = z + self.mlp(self.ln_mlp(z))
        return z.reshape(z.shape[:-3] + (-1, self.dim))
