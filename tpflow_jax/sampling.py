"""Jitted inference: encode the support set once, then sample action chunks with a fixed-step ODE.

    sampler = make_sampler(cfg)
    cache = sampler.encode_support(params, support)             # once per support set (folded: api.fold_support)
    actions = sampler.sample_actions(params, cache, obs, rng)   # (B, H, d_a), every control step

Both are compiled once per input shape; a new support set of the same shape reuses the
compiled programs (tests/test_sampling.py proves it with chex.assert_max_traces).
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from configs.schema import Config
from tpflow_jax import pruning
from tpflow_jax.flow import integrate
from tpflow_jax.solvers import time_grid
from tpflow_jax.model import api
from tpflow_jax.model.prior import sample_prior
from tpflow_jax.validate import validate_obs, validate_support


def generate(cfg: Config, params, cache: dict, h: jax.Array, eps: jax.Array, steps: int | None = None,
             solver: str | None = None, unroll: bool = False) -> tuple[jax.Array, jax.Array]:
    """The flow part of a chunk: h (B, d), eps (B, D), cache for one task (leading ()) or for B tasks
    -> (actions (B, H, d_a), x0 (B, D)). A one-task cache stays unbatched: the velocity's einsums then
    contract the batch of queries against one set of keys (a matmul) instead of B copies of it."""
    m = cfg.model
    batch, steps = h.shape[0], steps or cfg.flow.ode_steps
    x0 = sample_prior(cache["prior_mu"], cache["prior_sigma"], eps)
    # MLP_s(PE(s)) of every flow time the solver visits, once per chunk and not per ODE step (s is one
    # value for the whole batch): (2 steps + 1, d)
    grid = time_grid(steps)
    time_table = api.time_features(cfg, params, jnp.asarray(grid, x0.dtype))

    def v(x, s):
        k = jnp.round(jnp.asarray(s, jnp.float32) * (len(grid) - 1)).astype(jnp.int32)
        return api.velocity_from_time_features(cfg, params, x, time_table[k], h, cache["context"])[0]

    x1 = integrate(v, x0, steps, solver or cfg.flow.solver, unroll)
    return x1.reshape(batch, m.horizon, m.action_dim), x0


def sample_chunk(cfg: Config, params, cache: dict, obs: dict, rng: jax.Array | None,
                 noise: jax.Array | None = None, steps: int | None = None, solver: str | None = None,
                 return_intermediates: bool = False, unroll: bool = False):
    """Pure sampler: obs with leading (B,), cache for one task or for B tasks -> actions (B, H, d_a).

    noise: optional eps (B, H, d_a) of x_0 = mu + sigma * eps (for parity checks); else drawn from rng.
    """
    m = cfg.model
    h = api.encode_obs(cfg, params, obs)
    batch = h.shape[0]
    if noise is None:
        eps = jax.random.normal(rng, (batch, m.action_flat_dim))
    else:
        eps = noise.reshape(batch, m.action_flat_dim)
    actions, x0 = generate(cfg, params, cache, h, eps, steps, solver, unroll)
    if return_intermediates:
        return actions, {"h": h, "x0": x0}
    return actions


class Sampler:
    """Inference entry points of one config.

    `encode_support` / `sample_actions` validate host inputs (clear errors naming the field) and
    call the jitted programs; `sample_actions[_with_noise]` hand the chunk only the parameter and cache
    leaves it reads (pruning.py: half of them with a folded cache), pruned once per parameter and support
    set. `encode_support_jit` / `sample_actions_jit` take every leaf; closed loops and benchmarks may
    call them directly on device arrays. `fold_support_jit` folds a cache encoded elsewhere
    (e.g. loaded from a support file); it returns the cache unchanged when fold is off.
    """

    def __init__(self, cfg: Config, steps: int | None = None, solver: str | None = None,
                 max_traces: int | None = None, unroll: bool = False, fold: bool = True):
        def jit(fn):
            return jax.jit(chex.assert_max_traces(fn, n=max_traces) if max_traces else fn)

        def fold_support(params, cache):
            return api.fold_support(cfg, params, cache) if fold else cache

        def chunk(params, cache, obs, rng):
            return sample_chunk(cfg, params, cache, obs, rng, steps=steps, solver=solver, unroll=unroll)

        def chunk_with_noise(params, cache, obs, noise):
            return sample_chunk(cfg, params, cache, obs, None, noise=noise, steps=steps, solver=solver, unroll=unroll)

        self.cfg = cfg
        self.encode_support_jit = jit(lambda params, support: api.encode_support(cfg, params, support, fold))
        self.fold_support_jit = jit(fold_support)
        self.sample_actions_jit, self.sample_with_noise_jit = jit(chunk), jit(chunk_with_noise)
        # what sample_actions[_with_noise] call: the same chunks handed only the leaves they read
        self.sample_actions_pruned = pruning.ReadLeavesJit(chunk, max_traces)
        self.sample_with_noise_pruned = pruning.ReadLeavesJit(chunk_with_noise, max_traces)

    def encode_support(self, params, support: dict | None) -> dict:
        """support: one task (K_max, T, ...) or a batch of tasks (B, K_max, T, ...) -> cache."""
        if self.cfg.model.uses_support:
            if support is None:
                raise ValueError(f"support: None, but config {self.cfg.name!r} conditions on a support set")
            lengths = np.asarray(support["lengths"])
            for i in np.ndindex(lengths.shape[:-1]):
                validate_support(self.cfg, jax.tree.map(lambda x: np.asarray(x)[i], support),
                                 field="support" + (f"[{', '.join(map(str, i))}]" if i else ""))
        else:
            support = None
        return self.encode_support_jit(params, support)

    def sample_actions(self, params, cache: dict, obs: dict, rng: jax.Array) -> jax.Array:
        """obs (B, ...) -> actions (B, H, d_a) in the units the model was trained on."""
        validate_obs(self.cfg, obs)
        return self.sample_actions_pruned((params, cache), obs, rng)

    def sample_actions_with_noise(self, params, cache: dict, obs: dict, noise) -> jax.Array:
        """As sample_actions with x_0 = mu + sigma * noise, noise (B, H, d_a)."""
        validate_obs(self.cfg, obs)
        m, b = self.cfg.model, np.shape(obs["state"])[0]
        if np.shape(noise) != (b, m.horizon, m.action_dim):
            raise ValueError(f"noise: shape {np.shape(noise)}; expected {(b, m.horizon, m.action_dim)} (B, H, d_a)")
        return self.sample_with_noise_pruned((params, cache), obs, noise)


def make_sampler(cfg: Config, steps: int | None = None, solver: str | None = None,
                 max_traces: int | None = None, unroll: bool = False, fold: bool = True) -> Sampler:
    """Sampler with a fixed ODE step count and solver (defaults: cfg.flow).

    max_traces: if set, each jitted entry point raises (chex.assert_max_traces) when traced more
    often, which is how the tests prove that new support sets of one shape never recompile.
    unroll: inline the ODE steps instead of a loop (bench/latency.py measures both).
    fold: caches from encode_support carry the folded velocity context (api.fold_support: TP-Flow's
    gated blocks only, the same velocity in fewer, smaller matmuls per ODE step).
    """
    return Sampler(cfg, steps, solver, max_traces, unroll, fold)
