"""Feature statistics in LeRobot's layout (`datasets/compute_stats.py`): per episode and aggregated.

A feature's stats are {"min", "max", "mean", "std", "count"}: over frames for vectors (shape
(d,)), per channel over frames and pixels, scaled to [0, 1], for images (shape (3, 1, 1)).
"""
from __future__ import annotations

import numpy as np


def feature_stats(x: np.ndarray) -> dict:
    """Stats of (L, d) or (L,) numbers, or of (L, H, W, 3) uint8 images."""
    x = np.asarray(x)
    if x.dtype == np.uint8 and x.ndim == 4:
        axes, v, keep = (0, 1, 2), x.astype(np.float64) / 255.0, lambda s: s.reshape(3, 1, 1)
    else:
        axes, v, keep = (0,), x.astype(np.float64).reshape(len(x), -1), lambda s: s
    return {"min": keep(v.min(axes)), "max": keep(v.max(axes)), "mean": keep(v.mean(axes)),
            "std": keep(v.std(axes)), "count": np.array([len(x)])}


def aggregate_stats(parts: list[dict]) -> dict:
    """Stats of the union of the frames behind each of `parts` (same features in each)."""
    out = {}
    for key in parts[0]:
        get = lambda stat: np.stack([s[key][stat] for s in parts])  # noqa: E731
        n = get("count")[:, 0].astype(np.float64)
        w = (n / n.sum()).reshape((-1,) + (1,) * parts[0][key]["mean"].ndim)
        mean = (get("mean") * w).sum(0)
        var = ((get("std") ** 2 + (get("mean") - mean) ** 2) * w).sum(0)
        out[key] = {"min": get("min").min(0), "max": get("max").max(0), "mean": mean, "std": np.sqrt(var),
                    "count": np.array([int(n.sum())])}
    return out


def to_json(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in fs.items()} for k, fs in stats.items()}
