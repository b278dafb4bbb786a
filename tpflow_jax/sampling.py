"""Jitted inference: encode the support set once, then sample action chunks with a fixed-step ODE.

    sampler = make_sampler(cfg)
    cache = sampler.encode_support(params, support)             # once per support set
    actions = sampler.sample_actions(params, cache, obs, rng)   # (B, H, d_a), every control step

Both are compiled once per input shape; a new support set of the same shape reuses the
compiled programs (tests/test_sampling.py proves it with chex.assert_max_traces).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import chex
import jax
import jax.numpy as jnp

from configs.schema import Config
from tpflow_jax.flow import integrate
from tpflow_jax.model import api
from tpflow_jax.model.prior import sample_prior


def sample_chunk(cfg: Config, params, cache: dict, obs: dict, rng: jax.Array | None,
                 noise: jax.Array | None = None, steps: int | None = None, solver: str | None = None,
                 return_intermediates: bool = False):
    """Pure sampler: obs with leading (B,), cache for one task or for B tasks -> actions (B, H, d_a).

    noise: optional eps (B, H, d_a) of x_0 = mu + sigma * eps (for parity checks); else drawn from rng.
    """
    m = cfg.model
    steps = steps or cfg.flow.ode_steps
    solver = solver or cfg.flow.solver
    h = api.encode_obs(cfg, params, obs)
    batch = h.shape[0]
    cache = api.broadcast_cache(cache, batch)
    if noise is None:
        eps = jax.random.normal(rng, (batch, m.action_flat_dim))
    else:
        eps = noise.reshape(batch, m.action_flat_dim)
    x0 = sample_prior(cache["prior_mu"], cache["prior_sigma"], eps)

    def v(x, s):
        return api.velocity(cfg, params, x, jnp.full((batch,), s), h, cache["context"])[0]

    x1 = integrate(v, x0, steps, solver)
    actions = x1.reshape(batch, m.horizon, m.action_dim)
    if return_intermediates:
        return actions, {"h": h, "x0": x0}
    return actions


@dataclasses.dataclass(frozen=True)
class Sampler:
    """The two jitted entry points of inference for one config."""

    cfg: Config
    encode_support: Callable  # (params, support) -> cache
    sample_actions: Callable  # (params, cache, obs, rng) -> (B, H, d_a)
    sample_actions_with_noise: Callable  # (params, cache, obs, noise (B, H, d_a)) -> (B, H, d_a)


def make_sampler(cfg: Config, steps: int | None = None, solver: str | None = None,
                 max_traces: int | None = None) -> Sampler:
    """Jitted encode_support / sample_actions with a fixed ODE step count and solver.

    max_traces: if set, each entry point raises (chex.assert_max_traces) when traced more often,
    which is how the tests prove that new support sets of one shape never recompile.
    """
    def jit(fn):
        return jax.jit(chex.assert_max_traces(fn, n=max_traces) if max_traces else fn)

    enc = jit(lambda params, support: api.encode_support(cfg, params, support))
    samp = jit(lambda params, cache, obs, rng: sample_chunk(cfg, params, cache, obs, rng, steps=steps, solver=solver))
    samp_noise = jit(lambda params, cache, obs, noise: sample_chunk(
        cfg, params, cache, obs, None, noise=noise, steps=steps, solver=solver))
    return Sampler(cfg, enc, samp, samp_noise)
