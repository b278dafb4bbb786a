"""Torch mirror of tpflow_jax/model/prior.py: mu, sigma of x_0 from the mean prototype."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from tpflow_jax.torch_policy.layers import Dense


class PrototypePrior(nn.Module):
    """prototypes (..., M, d) -> (mu (..., D), sigma (..., D)), sigma in [sigma_min, sigma_max]."""

    def __init__(self, dim: int, flat_dim: int, sigma_min: float, sigma_max: float):
        super().__init__()
        self.sigma_min, self.sigma_max = sigma_min, sigma_max
        self.fc1 = Dense(dim, dim)
        self.fc2 = Dense(dim, 2 * flat_dim)

    def forward(self, prototypes):
        out = self.fc2(F.silu(self.fc1(prototypes.mean(-2))))
        mu, raw = out.chunk(2, dim=-1)
        return mu, self.sigma_min + (self.sigma_max - self.sigma_min) * torch.sigmoid(raw)
