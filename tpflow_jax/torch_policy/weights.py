"""Flax-layout weights (export_format names) into and out of a TPFlowTorch module.

A parameter's name is its flax path joined by '.'; its layout is flax's, except where the owning
module declares `flax_layout = {leaf: permutation}` that maps flax's layout to the module's
(Dense: (in, out) -> (out, in); Conv: (kh, kw, in, out) -> (out, in, kh, kw)).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from tpflow_jax.export_format import check_weight_names


def _permutation(module: nn.Module, name: str):
    owner, _, leaf = name.rpartition(".")
    return getattr(module.get_submodule(owner), "flax_layout", {}).get(leaf)


def _inverse(perm: tuple) -> tuple:
    return tuple(int(i) for i in np.argsort(perm))


def flax_shapes(module: nn.Module) -> dict[str, tuple]:
    """{name: flax-layout shape} of every parameter of the module."""
    out = {}
    for name, p in module.named_parameters():
        perm = _permutation(module, name)
        out[name] = tuple(p.shape) if perm is None else tuple(p.shape[i] for i in _inverse(perm))
    return out


@torch.no_grad()
def load_flax_weights(module: nn.Module, tensors: dict[str, np.ndarray], where: str) -> None:
    """Copy every tensor into the module; ValueError naming missing, unexpected or mis-shaped weights."""
    check_weight_names(flax_shapes(module), {k: v.shape for k, v in tensors.items()}, where)
    for name, p in module.named_parameters():
        x = torch.from_numpy(np.ascontiguousarray(tensors[name], np.float32))
        perm = _permutation(module, name)
        p.copy_(x if perm is None else x.permute(perm))


@torch.no_grad()
def flax_weights(module: nn.Module) -> dict[str, np.ndarray]:
    """Inverse of load_flax_weights: {name: float32 flax-layout array}."""
    out = {}
    for name, p in module.named_parameters():
        perm = _permutation(module, name)
        x = p.detach().cpu()
        out[name] = np.ascontiguousarray((x if perm is None else x.permute(_inverse(perm))).numpy())
    return out


@torch.no_grad()
def random_weights(module: nn.Module, seed: int = 0) -> None:
    """Random weights for benchmarks (no trained export needed): N(0, 0.02), norm scales 1."""
    gen = torch.Generator().manual_seed(seed)
    for name, p in module.named_parameters():
        if name.endswith(".scale"):
            p.fill_(1.0)
        else:
            p.copy_(torch.randn(p.shape, generator=gen) * 0.02)
