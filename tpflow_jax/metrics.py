"""Evaluation metrics: bootstrap and Student-t confidence intervals, chunk smoothness/magnitude, few-shot AUC
and gain.

`smoothness` and `action_magnitude` use only array operators, so they accept numpy or jax arrays
(and run under jit); the others are host-side numpy (`student_t_quantile` calls jax.scipy's betainc).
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


def student_t_quantile(q: float, df: int) -> float:
    """The q-quantile (0.5 < q < 1) of Student's t with df degrees of freedom, by bisection on its CDF
    1 - I_{df / (df + t^2)}(df / 2, 1 / 2) / 2 (regularized incomplete beta, float32: about 4 digits)."""
    from jax.scipy.special import betainc

    if not 0.5 < q < 1.0:
        raise ValueError(f"q: expected a float in (0.5, 1), got {q!r}")
    if isinstance(df, bool) or not isinstance(df, (int, np.integer)) or df < 1:
        raise ValueError(f"df: expected an int >= 1, got {df!r}")
    low, high = 0.0, 1e6
    for _ in range(60):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if 1.0 - 0.5 * float(betainc(df / 2, 0.5, df / (df + mid * mid))) < q else (low, mid)
    return 0.5 * (low + high)


def t_interval(values, alpha: float = 0.05) -> dict:
    """Student-t CI of the mean of a few independent replicates (n,) with n >= 2, e.g. one value per
    training seed: mean -+ t_{1 - alpha/2, n-1} * sd / sqrt(n). Returns {"mean", "ci_low", "ci_high", "n"}."""
    v = np.asarray(values, np.float64)
    if v.ndim != 1 or v.size < 2 or not np.all(np.isfinite(v)):
        raise ValueError(f"values: expected a 1-D array of at least 2 finite numbers, got {values!r}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha: expected a float in (0, 1), got {alpha!r}")
    half = student_t_quantile(1 - alpha / 2, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size)
    return {"mean": float(v.mean()), "ci_low": float(v.mean() - half), "ci_high": float(v.mean() + half),
            "n": int(v.size)}


# ---- closed-loop episode metrics (host-side numpy; an episode's arrays with a validity mask) ----
def _masked_mean(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Mean of values over the last axis where mask holds; nan where no entry is valid."""
    n = mask.sum(-1)
    total = np.where(mask, values, 0.0).sum(-1)
    return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def chunk_quality(chunks, chunk_active) -> dict:
    """Per episode, the mean over its predicted chunks (B, R, H, d_a) that ran (chunk_active (B, R))
    of `smoothness` and `action_magnitude`: {"smoothness" (B,), "action_norm" (B,)} (nan: no chunk)."""
    c, act = np.asarray(chunks, np.float64), np.asarray(chunk_active, bool)
    return {"smoothness": _masked_mean(np.asarray(smoothness(c)), act),
            "action_norm": _masked_mean(np.asarray(action_magnitude(c)), act)}


def replan_error(chunks, chunk_active, exec_steps: int):
    """Replanning consistency (B,): mean L2 distance between the actions that consecutive chunks
    both predict. Chunk r (planned at step r*n, n = exec_steps) and chunk r+1 overlap on the H - n
    steps (r+1)*n ... r*n + H - 1: ||c_r[n + i] - c_{r+1}[i]||_2 for i < H - n, averaged over i and
    over the pairs where both chunks ran. nan if H <= n or an episode has no such pair."""
    c, act = np.asarray(chunks, np.float64), np.asarray(chunk_active, bool)
    h = c.shape[-2]
    if not 1 <= exec_steps < h:
        return np.full(c.shape[0], np.nan)
    diff = np.linalg.norm(c[:, :-1, exec_steps:] - c[:, 1:, : h - exec_steps], axis=-1).mean(-1)  # (B, R-1)
    return _masked_mean(diff, act[:, :-1] & act[:, 1:])


def jerk_events(actions, active, threshold: float):
    """Jerk events per episode (B,): executed steps t (actions (B, T, d_a), active (B, T)) where the
    second difference ||a_{t+1} - 2 a_t + a_{t-1}||_2 exceeds `threshold`, with t-1, t, t+1 all run."""
    a, act = np.asarray(actions, np.float64), np.asarray(active, bool)
    if a.shape[1] < 3:
        return np.zeros(a.shape[0], np.int64)
    d2 = np.linalg.norm(a[:, 2:] - 2 * a[:, 1:-1] + a[:, :-2], axis=-1)
    ok = act[:, 2:] & act[:, 1:-1] & act[:, :-2]
    return ((d2 > threshold) & ok).sum(-1)


def completion_horizon(success, success_step) -> np.ndarray:
    """Control steps to success of the successful episodes (the values whose mean is the average
    completion horizon)."""
    s, step = np.asarray(success, bool), np.asarray(success_step)
    return step[s].astype(np.float64)


def token_cosine(a, b) -> np.ndarray:
    """Cosine similarity of matching tokens averaged over tokens: (..., M, d) x (..., M, d) -> (...,)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    num = (a * b).sum(-1)
    den = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return (num / np.maximum(den, 1e-12)).mean(-1)


def pearson(x, y) -> float:
    """Pearson correlation of two equal-length 1-D samples; nan if either is constant."""
    x, y = np.asarray(x, np.float64).reshape(-1), np.asarray(y, np.float64).reshape(-1)
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"pearson: expected two samples of equal length >= 2, got {x.size} and {y.size}")
    xc, yc = x - x.mean(), y - y.mean()
    den = np.sqrt((xc**2).sum() * (yc**2).sum())
    return float((xc * yc).sum() / den) if den > 0 else float("nan")
