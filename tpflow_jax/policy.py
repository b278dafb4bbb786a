"""The trained JAX policy behind a LeRobot-style interface (the torch export has the same one).

    policy = TPFlowPolicy.from_checkpoint("runs/sim")        # work dir (latest step) or a step dir
    policy.set_support(demos)                                 # once per task: prototypes, prior, K/V
    chunk = policy.predict_action_chunk(batch)                # (B, H, d_a) numpy, training-data units
    action = policy.select_action(batch)                      # (B, d_a), queue of n_action_steps

Batches and demonstrations use LeRobot keys (tpflow_jax/policy_io.py). Inputs are normalised
with the statistics stored in the checkpoint and actions mapped back to the data's units.
"""
from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from configs.schema import Config
from tpflow_jax import export_format as fmt
from tpflow_jax.model import api
from tpflow_jax.policy_io import DEFAULT_CAMERA, PolicyBase
from tpflow_jax.sampling import make_sampler


class TPFlowPolicy(PolicyBase):
    """Wraps the jitted sampler: `encode_support` once per support set, `sample_actions[_with_noise]` per chunk."""

    def __init__(self, cfg: Config, params, normalizer: dict | None = None, *, camera: str = DEFAULT_CAMERA,
                 n_action_steps: int | None = None, seed: int = 0, step: int | None = None):
        self.params, self.step = params, step
        self.sampler = make_sampler(cfg)
        self._encode_text_jit = jax.jit(lambda p, tokens: api.encode_text(cfg, p, {"text_tokens": tokens}))
        self._rng = jax.random.PRNGKey(seed)
        self._init_common(cfg, normalizer, camera, n_action_steps)

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, use_ema: bool = True, **kwargs) -> "TPFlowPolicy":
        """A training work dir (its latest checkpoint) or one checkpoint step directory."""
        from tpflow_jax.checkpoint import load_trained

        cfg, params, normalizer, step = load_trained(path, use_ema=use_ema)
        return cls(cfg, params, normalizer, step=step, **kwargs)

    # host-side arithmetic stays in numpy; only the jitted sampler programs run in JAX
    def _asarray(self, x, dtype):
        return np.asarray(x, dtype)

    def _channels_last(self, x):
        return np.moveaxis(x, -3, -1)

    def _encode_support(self, support):
        return self.sampler.encode_support(self.params, None if support is None else jax.tree.map(jnp.asarray, support))

    def load_prototypes(self, path: str | Path) -> None:
        """PolicyBase.load_prototypes, the loaded cache then folded as the sampler's own caches are."""
        super().load_prototypes(path)
        self._cache = self.sampler.fold_support_jit(self.params, self._cache)

    def _encode_text(self, tokens):
        return self._encode_text_jit(self.params, tokens)

    def _sample(self, obs, noise):
        if noise is not None:
            return np.asarray(self.sampler.sample_actions_with_noise(self.params, self._cache, obs, noise))
        self._rng, key = jax.random.split(self._rng)
        return np.asarray(self.sampler.sample_actions(self.params, self._cache, obs, key))

    def _cache_from_numpy(self, x):
        return jnp.asarray(x)

    def _cache_to_numpy(self, cache):
        return jax.device_get(cache)

    @functools.cached_property
    def flat_params(self) -> dict[str, np.ndarray]:
        """Every weight as {flax path joined by '.': float32 array}: the export's model.safetensors."""
        return fmt.flatten_params(jax.device_get(self.params))

    def weights_fingerprint(self) -> str:
        return fmt.weights_fingerprint(self.flat_params)
