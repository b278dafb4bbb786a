"""Numbers the JAX model and its torch mirror (tpflow_jax/torch_policy) share exactly.

Numpy only: the torch side imports this without jax.
"""
from __future__ import annotations

import numpy as np

# ImageNet statistics: images arrive as uint8 RGB and are mapped to (x / 255 - MEAN) / STD.
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)

# Additive attention mask value for keys that must get zero weight.
NEG_INF = -1e30

# Flax's LayerNorm / GroupNorm epsilon (both default to 1e-6; torch's default is 1e-5).
NORM_EPS = 1e-6


def sinusoidal_frequencies(dim: int, max_period: float = 10_000.0) -> np.ndarray:
    """(dim // 2,) float32 frequencies of the flow-time embedding PE, computed in float64 and rounded once.

    A host constant rather than a device exp: XLA's float32 exp is one ulp off for some entries,
    which sin(scale * s * f) amplifies ~1000x, so a device-computed table differed between
    backends and from the torch export by up to 6e-5.
    """
    half = dim // 2
    return np.exp(-np.log(max_period) * np.arange(half) / half).astype(np.float32)
