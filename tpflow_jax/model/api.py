"""Pure functions of (params, inputs) around TPFlowModel: init, encode_obs, encode_support, velocity."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from configs.schema import Config
from tpflow_jax.model.tpflow import TPFlowModel


@functools.lru_cache(maxsize=None)
def make_model(cfg_model) -> TPFlowModel:
    return TPFlowModel(cfg_model)


def init_params(cfg: Config, rng: jax.Array) -> dict:
    """Parameters of cfg.model, initialised on fake inputs of batch 1."""
    m = cfg.model
    obs = jax.tree.map(jnp.asarray, cfg.fake_obs(1))
    support = jax.tree.map(lambda x: jnp.asarray(x)[None], cfg.fake_support(1)) if m.uses_support else None
    x = jnp.zeros((1, m.action_flat_dim))
    init = jax.jit(lambda key: make_model(m).init(key, obs, support, x, jnp.zeros((1,)))["params"])
    return init(rng)


def encode_obs(cfg: Config, params, obs: dict) -> jax.Array:
    return make_model(cfg.model).apply({"params": params}, obs, method=TPFlowModel.encode_obs)


def encode_support(cfg: Config, params, support: dict | None) -> dict:
    return make_model(cfg.model).apply({"params": params}, support, method=TPFlowModel.encode_support)


def prototypes(cfg: Config, params, support: dict) -> jax.Array:
    return make_model(cfg.model).apply({"params": params}, support, method=TPFlowModel.prototypes)


def velocity(cfg: Config, params, x, s, h, context):
    return make_model(cfg.model).apply({"params": params}, x, s, h, context, method=TPFlowModel.velocity)


def broadcast_cache(cache: dict, batch: int) -> dict:
    """A support cache for one task (leading ()) broadcast to (batch, ...); batched caches pass through."""
    if cache["prior_mu"].ndim == 2:
        return cache
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), cache)


def count_params(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
