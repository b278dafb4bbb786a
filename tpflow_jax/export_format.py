"""The exported policy folder (docs/EXPORT.md): file names, config.json, tensor names, checks.

Numpy only, shared by the JAX exporter (tpflow_jax/export.py) and the torch loader
(tpflow_jax/torch_policy), which imports it without jax.

    DIR/config.json                 format, format_version, variant, architecture, chunk size, ...
    DIR/model.safetensors           every weight, named by its flax parameter path joined by '.'
    DIR/normalization.safetensors   observation.state.{mean,std}, action.{mean,std} (if trained with them)
    DIR/support.safetensors         support cache of one task (if exported with a support set)
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

FORMAT = "tpflow-policy"
FORMAT_VERSION = 1
SUPPORT_FORMAT = "tpflow-support"
SUPPORT_FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
NORMALIZATION_FILE = "normalization.safetensors"
SUPPORT_FILE = "support.safetensors"
PROGRAM_FILE = "online.pt2"
TORCH_COMPILE_MODES = ("default", "reduce-overhead", "max-autotune")  # torch.compile modes the torch policy takes

# What the torch mirror implements, per config field; export refuses anything else.
SUPPORTED = {
    "model.context": ("none", "pooled_support", "support_tokens", "prototypes"),
    "model.modulation": ("gated_adaln", "additive", "concat"),
    "model.prior": ("adaptive", "standard"),
    "model.obs.text_mode": ("bytes", "embedding", "none"),
    "flow.solver": ("euler", "midpoint", "heun"),
}

# normaliser key (tpflow_jax.data.episodic.compute_normalizer) -> LeRobot-style tensor name
NORMALIZATION_NAMES = {"state_mean": "observation.state.mean", "state_std": "observation.state.std",
                       "action_mean": "action.mean", "action_std": "action.std"}


def check_supported(config: dict) -> None:
    """Raise ValueError naming the first config field whose value the torch mirror does not implement."""
    for path, values in SUPPORTED.items():
        value = config
        for part in path.split("."):
            value = value[part]
        if value not in values:
            raise ValueError(f"export: config field {path}={value!r} is not supported by the torch policy; "
                             f"supported values: {list(values)}")


# ---- weights ----
def flatten_params(tree, prefix: str = "", leaf=np.asarray) -> dict:
    """Nested {name: subtree | array} -> {"a.b.c": leaf(array)}; names containing '.' are refused."""
    flat = {}
    for key, value in tree.items():
        if "." in key:
            raise ValueError(f"parameter name {prefix}{key!r} contains '.', which the export uses as separator")
        if hasattr(value, "items"):
            flat.update(flatten_params(value, f"{prefix}{key}.", leaf))
        else:
            flat[f"{prefix}{key}"] = leaf(value)
    return flat


def unflatten_params(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for name, value in flat.items():
        *parents, leaf = name.split(".")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def weights_fingerprint(flat: dict[str, np.ndarray]) -> str:
    """sha256 over every weight's name, dtype, shape and bytes (sorted by name): ties a support file to its weights."""
    h = hashlib.sha256()
    for name in sorted(flat):
        x = np.ascontiguousarray(flat[name])
        h.update(f"{name}|{x.dtype.str}|{x.shape}|".encode())
        h.update(x.tobytes())
    return h.hexdigest()


def check_weight_names(expected: dict[str, tuple], found: dict[str, tuple], where: str) -> None:
    """expected/found: {name: shape}. Raise ValueError listing missing, unexpected and mis-shaped weights."""
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    shapes = [f"{n}: {tuple(found[n])} != {tuple(expected[n])}" for n in sorted(set(expected) & set(found))
              if tuple(found[n]) != tuple(expected[n])]
    if missing or extra or shapes:
        parts = ([f"missing {missing[:8]}{' ...' if len(missing) > 8 else ''}"] if missing else []) + \
                ([f"unexpected {extra[:8]}{' ...' if len(extra) > 8 else ''}"] if extra else []) + \
                ([f"shapes (found != expected) {'; '.join(shapes[:8])}"] if shapes else [])
        raise ValueError(f"{where}: the weights do not match the config's architecture: " + "; ".join(parts))


# ---- support cache ----
def cache_to_tensors(cache: dict) -> dict[str, np.ndarray]:
    """Support cache {"prior_mu", "prior_sigma", ["prototypes"], "context": {["kv"], ["mask"], ["vector"]}}
    -> flat tensors: prior_mu, prior_sigma, prototypes, context.mask, context.vector,
    context.kv.<block>.key, context.kv.<block>.value."""
    out = {k: np.asarray(cache[k]) for k in ("prior_mu", "prior_sigma", "prototypes") if k in cache}
    ctx = cache["context"]
    for key in ("mask", "vector"):
        if key in ctx:
            out[f"context.{key}"] = np.asarray(ctx[key])
    for i, (k, v) in enumerate(ctx.get("kv", ())):
        out[f"context.kv.{i}.key"], out[f"context.kv.{i}.value"] = np.asarray(k), np.asarray(v)
    return out


def cache_from_tensors(tensors: dict[str, np.ndarray], convert=lambda x: x) -> dict:
    """Inverse of cache_to_tensors; `convert` maps each array into the caller's array type."""
    cache = {k: convert(tensors[k]) for k in ("prior_mu", "prior_sigma", "prototypes") if k in tensors}
    ctx = {key: convert(tensors[f"context.{key}"]) for key in ("mask", "vector") if f"context.{key}" in tensors}
    blocks = sorted({int(n.split(".")[2]) for n in tensors if n.startswith("context.kv.")})
    if blocks:
        ctx["kv"] = tuple((convert(tensors[f"context.kv.{i}.key"]), convert(tensors[f"context.kv.{i}.value"]))
                          for i in blocks)
    cache["context"] = ctx
    return cache


def support_metadata(config_name: str, fingerprint: str, instruction: str, shots: int) -> dict[str, str]:
    return {"format": SUPPORT_FORMAT, "format_version": str(SUPPORT_FORMAT_VERSION), "config": config_name,
            "weights_sha256": fingerprint, "task": instruction, "shots": str(shots)}


def check_support_metadata(meta: dict, fingerprint: str, where: str) -> None:
    if meta.get("format") != SUPPORT_FORMAT:
        raise ValueError(f"{where}: metadata format={meta.get('format')!r}; expected {SUPPORT_FORMAT!r}")
    version = int(meta.get("format_version", "0"))
    if version > SUPPORT_FORMAT_VERSION:
        raise ValueError(f"{where}: support format_version {version} is newer than this loader's "
                         f"{SUPPORT_FORMAT_VERSION}; update tpflow-jax")
    if meta.get("weights_sha256") != fingerprint:
        raise ValueError(f"{where}: computed with other weights (weights_sha256 {meta.get('weights_sha256')!r}); "
                         f"this policy's weights have {fingerprint!r}: re-run set_support with the demonstrations")


# ---- config.json ----
def read_config(policy_dir: str | Path) -> dict:
    """config.json of an exported policy; refuses another format or a newer format_version."""
    path = Path(policy_dir) / CONFIG_FILE
    if not path.is_file():
        raise ValueError(f"{policy_dir}: no {CONFIG_FILE}; expected a folder written by `tpflow-jax export`")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if config.get("format") != FORMAT:
        raise ValueError(f"{path}: format={config.get('format')!r}; expected {FORMAT!r}")
    version = config.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise ValueError(f"{path}: format_version={version!r}; expected a positive int")
    if version > FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {version} is newer than this loader, which reads up to "
                         f"format_version {FORMAT_VERSION}; update tpflow-jax to load it")
    return config


def normalizer_to_tensors(stats: dict) -> dict[str, np.ndarray]:
    return {NORMALIZATION_NAMES[k]: np.asarray(v, np.float32) for k, v in stats.items()}


def normalizer_from_tensors(tensors: dict[str, np.ndarray], where: str) -> dict:
    missing = sorted(set(NORMALIZATION_NAMES.values()) - set(tensors))
    if missing:
        raise ValueError(f"{where}: missing tensors {missing}")
    return {k: np.asarray(tensors[name], np.float32) for k, name in NORMALIZATION_NAMES.items()}
