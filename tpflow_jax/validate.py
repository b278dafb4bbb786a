"""Host-side checks of user inputs before they reach a jitted function.

Each check raises ValueError naming the field, the value found and what was expected.
"""
from __future__ import annotations

import numpy as np

from configs.schema import Config


def _finite(field: str, x) -> None:
    x = np.asarray(x)
    if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
        bad = int(np.size(x) - np.count_nonzero(np.isfinite(x)))
        raise ValueError(f"{field}: contains {bad} NaN/inf values; expected finite numbers")


def _last_dim(field: str, x, expected: int, what: str) -> None:
    shape = np.shape(x)
    if not shape or shape[-1] != expected:
        raise ValueError(f"{field}: last dimension is {shape[-1] if shape else 'missing'} (shape {shape}); "
                         f"expected {what}={expected}")


def _require(field_prefix: str, data: dict, keys) -> None:
    missing = [k for k in keys if k not in data]
    if missing:
        raise ValueError(f"{field_prefix}: missing keys {missing}; present: {sorted(data)}")


def obs_keys(cfg: Config) -> list[str]:
    o = cfg.model.obs
    keys = ["state"] + (["image"] if o.use_image else [])
    return keys + {"bytes": ["text_tokens"], "embedding": ["text_embedding"], "none": []}[o.text_mode]


def validate_obs(cfg: Config, obs: dict, field: str = "obs") -> None:
    """obs: state (B, d_q), image (B, S, S, 3), text_tokens (B, Lt) | text_embedding (B, d_text) |
    text_features (B, d) (the instruction already encoded by `api.encode_text`)."""
    o = cfg.model.obs
    cached_text = "text_features" in obs
    if cached_text and o.text_mode == "none":
        raise ValueError(f"{field}['text_features']: given, but model.obs.text_mode='none' uses no text")
    _require(field, obs, obs_keys(cfg)[:1 + int(o.use_image)] if cached_text else obs_keys(cfg))
    _last_dim(f"{field}['state']", obs["state"], o.state_dim, "model.obs.state_dim")
    _finite(f"{field}['state']", obs["state"])
    batch = np.shape(obs["state"])[:-1]
    if o.use_image:
        shape = np.shape(obs["image"])
        want = batch + (o.image_size, o.image_size, 3)
        if shape != want:
            raise ValueError(f"{field}['image']: shape {shape}; expected {want} (model.obs.image_size={o.image_size})")
        _finite(f"{field}['image']", obs["image"])
    if cached_text:
        _last_dim(f"{field}['text_features']", obs["text_features"], cfg.model.hidden_dim, "model.hidden_dim")
        _finite(f"{field}['text_features']", obs["text_features"])
    elif o.text_mode == "bytes":
        _last_dim(f"{field}['text_tokens']", obs["text_tokens"], o.text_max_len, "model.obs.text_max_len")
    elif o.text_mode == "embedding":
        _last_dim(f"{field}['text_embedding']", obs["text_embedding"], o.text_embed_dim, "model.obs.text_embed_dim")
        _finite(f"{field}['text_embedding']", obs["text_embedding"])


def validate_support(cfg: Config, support: dict, field: str = "support") -> None:
    """One task's support set padded to max_shots: state (K_max, T, d_q), actions (K_max, T, d_a),
    image (K_max, T, S, S, 3), lengths (K_max,), text. Real demos come first; 1 <= K <= max_shots;
    every real demo is at least `horizon` frames long."""
    m = cfg.model
    _require(field, support, ["state", "actions", "lengths"] + obs_keys(cfg)[1 + int(m.obs.use_image):]
             + (["image"] if m.obs.use_image else []))
    lengths = np.asarray(support["lengths"])
    if lengths.ndim != 1 or lengths.shape[0] != m.max_shots:
        raise ValueError(f"{field}['lengths']: shape {lengths.shape}; expected ({m.max_shots},) "
                         f"(model.max_shots; pad missing demos with length 0)")
    k = int(np.count_nonzero(lengths))
    if k == 0:
        raise ValueError(f"{field}: K=0 demonstrations (all lengths are 0); expected 1 <= K <= {m.max_shots}")
    if np.any(lengths[:k] == 0) or np.any(lengths[k:] != 0):
        raise ValueError(f"{field}['lengths']={lengths.tolist()}: a demo of length 0 among the real demos; "
                         "expected real demos first, then zero-length padding")
    short = [i for i in range(k) if lengths[i] < m.horizon]
    if short:
        raise ValueError(f"{field}: demo {short[0]} has length {int(lengths[short[0]])}; expected at least "
                         f"model.horizon={m.horizon} frames")
    t = np.shape(support["state"])[1] if np.ndim(support["state"]) >= 2 else 0
    if lengths.max() > t or t > m.max_demo_len:
        raise ValueError(f"{field}: demo arrays hold {t} frames for lengths up to {int(lengths.max())}; expected "
                         f"max(lengths) <= frames <= model.max_demo_len={m.max_demo_len}")
    for key, dim, what in (("state", m.obs.state_dim, "model.obs.state_dim"), ("actions", m.action_dim, "model.action_dim")):
        x = np.asarray(support[key])
        if x.shape[:2] != (m.max_shots, t):
            raise ValueError(f"{field}['{key}']: shape {x.shape}; expected ({m.max_shots}, {t}, {dim})")
        _last_dim(f"{field}['{key}']", x, dim, what)
        valid = np.arange(t)[None] < lengths[:, None]
        _finite(f"{field}['{key}']", x[valid])
    if m.obs.use_image:
        want = (m.max_shots, t, m.obs.image_size, m.obs.image_size, 3)
        if np.shape(support["image"]) != want:
            raise ValueError(f"{field}['image']: shape {np.shape(support['image'])}; expected {want}")
    text = {k: support[k] for k in ("text_tokens", "text_embedding") if k in support}
    if text:
        validate_text(cfg, text, field)


def validate_text(cfg: Config, text: dict, field: str) -> None:
    o = cfg.model.obs
    if o.text_mode == "bytes":
        _last_dim(f"{field}['text_tokens']", text["text_tokens"], o.text_max_len, "model.obs.text_max_len")
    elif o.text_mode == "embedding":
        _last_dim(f"{field}['text_embedding']", text["text_embedding"], o.text_embed_dim, "model.obs.text_embed_dim")
        _finite(f"{field}['text_embedding']", text["text_embedding"])


def pad_support(cfg: Config, demos: list[dict], text: dict) -> dict:
    """Build a padded support dict from a list of K demos {"state" (T_k, d_q), "actions" (T_k, d_a),
    optional "image" (T_k, S, S, 3)} and the task text {"text_tokens": (Lt,)}; validates it."""
    m = cfg.model
    if not 1 <= len(demos) <= m.max_shots:
        raise ValueError(f"support: K={len(demos)} demonstrations; expected 1 <= K <= model.max_shots={m.max_shots}")
    for i, d in enumerate(demos):
        if len(d["state"]) != len(d["actions"]):
            raise ValueError(f"support demo {i}: {len(d['state'])} state frames but {len(d['actions'])} actions")
        if len(d["state"]) < m.horizon:
            raise ValueError(f"support: demo {i} has length {len(d['state'])}; expected at least "
                             f"model.horizon={m.horizon} frames")
    t = max(len(d["state"]) for d in demos)
    out = {"lengths": np.zeros(m.max_shots, np.int32)}
    keys = ["state", "actions"] + (["image"] if m.obs.use_image else [])
    for key in keys:
        first = np.asarray(demos[0][key])
        buf = np.zeros((m.max_shots, t) + first.shape[1:], first.dtype)
        for i, d in enumerate(demos):
            x = np.asarray(d[key])
            if x.shape[1:] != first.shape[1:]:
                raise ValueError(f"support demo {i} '{key}': frame shape {x.shape[1:]}; expected {first.shape[1:]}")
            buf[i, : len(x)] = x
        out[key] = buf
    out["lengths"][: len(demos)] = [len(d["state"]) for d in demos]
    out.update(text)
    validate_support(cfg, out)
    return out
