"""Pure functions of (params, inputs) around TPFlowModel: init, encode_obs, encode_support, fold_support,
velocity (and its split: time_features, velocity_from_time_features)."""
from __future__ import annotations

import collections
import functools

import jax
import jax.numpy as jnp
import numpy as np

from configs.schema import Config
from tpflow_jax.model.tpflow import TPFlowModel


@functools.lru_cache(maxsize=None)
def make_model(cfg_model) -> TPFlowModel:
    return TPFlowModel(cfg_model)


# cfg.model -> jitted init, least recently used first: repeated calls with one model config reuse
# the traced and compiled init instead of tracing, lowering and compiling it again
_INIT_FNS: collections.OrderedDict = collections.OrderedDict()
_MAX_INIT_FNS = 8


def init_params(cfg: Config, rng: jax.Array) -> dict:
    """Parameters of cfg.model, initialised on fake inputs of batch 1."""
    m = cfg.model
    init = _INIT_FNS.get(m)
    if init is not None:
        _INIT_FNS.move_to_end(m)
    else:
        # host arrays: the cached function may first be built under a trace (eval_shape, jit)
        obs = cfg.fake_obs(1)
        support = jax.tree.map(lambda x: x[None], cfg.fake_support(1)) if m.uses_support else None

        def init_fn(key):
            inputs = jax.tree.map(jnp.asarray, (obs, support))
            return make_model(m).init(key, *inputs, jnp.zeros((1, m.action_flat_dim)), jnp.zeros((1,)))["params"]

        init = _INIT_FNS[m] = jax.jit(init_fn)
        while len(_INIT_FNS) > _MAX_INIT_FNS:
            _INIT_FNS.popitem(last=False)
    return init(rng)


def encode_obs(cfg: Config, params, obs: dict) -> jax.Array:
    return make_model(cfg.model).apply({"params": params}, obs, method=TPFlowModel.encode_obs)


def encode_text(cfg: Config, params, obs: dict) -> jax.Array | None:
    """Instruction features (..., d): pass them as obs["text_features"] to skip re-encoding the text."""
    return make_model(cfg.model).apply({"params": params}, obs, method=TPFlowModel.encode_text)


def encode_support(cfg: Config, params, support: dict | None, fold: bool = False) -> dict:
    """TPFlowModel.encode_support's cache; fold: with fold_support's folded context too (inference)."""
    cache = make_model(cfg.model).apply({"params": params}, support, method=TPFlowModel.encode_support)
    return fold_support(cfg, params, cache) if fold else cache


def fold_support(cfg: Config, params, cache: dict) -> dict:
    """The cache with the velocity blocks' folded context (TPFlowModel.fold_support), for inference."""
    return make_model(cfg.model).apply({"params": params}, cache, method=TPFlowModel.fold_support)


def encode_support_pair(cfg: Config, params, support_a: dict, support_b: dict) -> tuple[dict, jax.Array]:
    """(encode_support of support_a, prototypes of support_b), both encoded in one batched pass."""
    return make_model(cfg.model).apply({"params": params}, support_a, support_b,
                                       method=TPFlowModel.encode_support_pair)


def prototypes(cfg: Config, params, support: dict) -> jax.Array:
    return make_model(cfg.model).apply({"params": params}, support, method=TPFlowModel.prototypes)


def velocity(cfg: Config, params, x, s, h, context):
    return make_model(cfg.model).apply({"params": params}, x, s, h, context, method=TPFlowModel.velocity)


def time_features(cfg: Config, params, s: jax.Array) -> jax.Array:
    """MLP_s(PE(s)) (..., d) of flow times s (...,)."""
    return make_model(cfg.model).apply({"params": params}, s, method=TPFlowModel.time_features)


def velocity_from_time_features(cfg: Config, params, x, time_features, h, context):
    """velocity with s given as time_features (B, d) or (d,) (time_features of the flow time)."""
    return make_model(cfg.model).apply({"params": params}, x, time_features, h, context,
                                       method=TPFlowModel.velocity_from_time_features)


def broadcast_cache(cache: dict, batch: int) -> dict:
    """A support cache for one task (leading ()) broadcast to (batch, ...); batched caches pass through."""
    if cache["prior_mu"].ndim == 2:
        return cache
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), cache)


def count_params(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
