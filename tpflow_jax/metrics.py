"""Evaluation metrics: bootstrap confidence intervals, chunk smoothness/magnitude, few-shot AUC and gain.

`smoothness` and `action_magnitude` use only array operators, so they accept numpy or jax arrays
(and run under jit); the others are host-side numpy.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def _as_array(x):
    return x if hasattr(x, "shape") and hasattr(x, "ndim") else np.asarray(x, np.float64)


def _check_chunk(chunk, min_h: int):
    x = _as_array(chunk)
    if x.ndim < 2 or x.shape[-2] < min_h:
        raise ValueError(f"chunk: expected shape (..., H, d_a) with H >= {min_h}, got {tuple(x.shape)}")
    return x


def smoothness(chunk):
    """Mean squared second difference (..., H, d_a) -> (...,):
    (1 / (H - 2)) sum_{i=1}^{H-2} ||a_{i+1} - 2 a_i + a_{i-1}||^2."""
    x = _check_chunk(chunk, 3)
    d2 = x[..., 2:, :] - 2 * x[..., 1:-1, :] + x[..., :-2, :]
    return (d2**2).sum(-1).mean(-1)


def action_magnitude(chunk):
    """Mean L2 norm per step (..., H, d_a) -> (...,)."""
    x = _check_chunk(chunk, 1)
    return ((x**2).sum(-1) ** 0.5).mean(-1)


def _check_rates(field: str, sr) -> np.ndarray:
    values = np.asarray(list(sr.values()) if isinstance(sr, Mapping) else sr, np.float64).reshape(-1)
    if values.size == 0 or not np.all(np.isfinite(values)) or np.any((values < 0) | (values > 1)):
        raise ValueError(f"{field}: expected a non-empty set of success rates in [0, 1], got {sr!r}")
    return values


def fs_auc(sr_by_k) -> float:
    """Few-shot AUC: mean success rate over the K values given ({K: SR} mapping or sequence of SR)."""
    return float(_check_rates("sr_by_k", sr_by_k).mean())


def gain_at_k(sr_method, sr_cfm):
    """SR(method) - SR(CFM): floats -> float, or {K: SR} mappings with equal keys -> {K: gain}."""
    if isinstance(sr_method, Mapping) or isinstance(sr_cfm, Mapping):
        if not (isinstance(sr_method, Mapping) and isinstance(sr_cfm, Mapping)) or set(sr_method) != set(sr_cfm):
            raise ValueError(f"sr_cfm: expected a mapping with the K keys of sr_method={sr_method!r}, got {sr_cfm!r}")
        _check_rates("sr_method", sr_method)
        _check_rates("sr_cfm", sr_cfm)
        return {k: float(sr_method[k]) - float(sr_cfm[k]) for k in sorted(sr_method)}
    return float(_check_rates("sr_method", [sr_method])[0] - _check_rates("sr_cfm", [sr_cfm])[0])


def _cluster_means(v: np.ndarray, groups: np.ndarray, num_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(R,) means of a two-stage bootstrap: resample groups, then episodes within each picked group."""
    _, inverse = np.unique(groups, return_inverse=True)
    sizes = np.bincount(inverse)
    sorted_v = v[np.argsort(inverse, kind="stable")]
    offsets = np.cumsum(sizes) - sizes
    picked = rng.integers(0, sizes.size, (num_resamples, sizes.size))  # (R, G)
    n_picked = sizes[picked]
    within = (rng.random((num_resamples, sizes.size, sizes.max())) * n_picked[..., None]).astype(np.int64)
    mask = np.arange(sizes.max()) < n_picked[..., None]  # (R, G, max group size)
    draws = sorted_v[offsets[picked][..., None] + within] * mask
    return draws.sum(axis=(1, 2)) / n_picked.sum(axis=1)


def bootstrap_ci(values, num_resamples: int = 2000, alpha: float = 0.05, seed: int = 0, groups=None) -> dict:
    """Percentile bootstrap CI of the mean of values (n,) (0/1 or real).

    With `groups` (n,) (e.g. seed ids) it is a cluster bootstrap: groups are resampled with
    replacement, then episodes within each picked group. Returns {"mean", "ci_low", "ci_high", "n"}.
    """
    v = np.asarray(values, np.float64)
    if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)):
        raise ValueError(f"values: expected a non-empty 1-D array of finite numbers, got shape {v.shape}")
    if isinstance(num_resamples, bool) or not isinstance(num_resamples, (int, np.integer)) or num_resamples < 1:
        raise ValueError(f"num_resamples: expected an int >= 1, got {num_resamples!r}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha: expected a float in (0, 1), got {alpha!r}")
    rng = np.random.default_rng(seed)
    if groups is None:
        means = v[rng.integers(0, v.size, (num_resamples, v.size))].mean(axis=1)
    else:
        g = np.asarray(groups)
        if g.shape != v.shape:
            raise ValueError(f"groups: expected shape {v.shape} like values, got {g.shape}")
        means = _cluster_means(v, g, num_resamples, rng)
    low, high = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return {"mean": float(v.mean()), "ci_low": float(low), "ci_high": float(high), "n": int(v.size)}
