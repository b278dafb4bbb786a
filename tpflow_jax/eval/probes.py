"""Model-internal probes of an evaluation: task representations (prototype stability) and gate
activation (against support noise), as jitted functions over a batch of E support sets."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from configs.schema import Config
from tpflow_jax.model import api
from tpflow_jax.model.layers import masked_mean
from tpflow_jax.model.tpflow import TPFlowModel

GATE_TIMES = (0.0, 0.5)  # flow times at which the gates are read


def has_gates(cfg: Config) -> bool:
    return cfg.model.context == "prototypes" and cfg.model.modulation == "gated_adaln"


def make_represent(cfg: Config):
    """jit(params, support (E, K_max, T, ...)) -> (E, 1, d): the masked mean support token (the task
    representation of In-Context Flow; TP-Flow variants and Pooled-Demo CFM read theirs from the
    support cache). None for configs without support."""
    if not cfg.model.uses_support:
        return None

    def represent(params, support):
        z, mask = api.make_model(cfg.model).apply({"params": params}, support, method=TPFlowModel.support_tokens)
        return masked_mean(z, mask, axis=-2)[..., None, :]

    return jax.jit(represent)


def make_gate_probe(cfg: Config):
    """jit(params, caches (E, ...), obs (E, F, ...) normalised) -> (E,) mean gate alpha over blocks,
    channels, the F observations and GATE_TIMES, at x = the prior mean mu. None without gates."""
    if not has_gates(cfg):
        return None

    def one(params, cache, obs):
        h = api.encode_obs(cfg, params, obs)
        f = h.shape[0]
        c = api.broadcast_cache(cache, f)
        gates = [api.velocity(cfg, params, c["prior_mu"], jnp.full((f,), s), h, c["context"])[1]["gates"].mean()
                 for s in GATE_TIMES]
        return jnp.mean(jnp.stack(gates))

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
