"""TPFlowTorchPolicy: an exported policy folder (tpflow-jax export) run by torch, with the JAX
policy's interface (tpflow_jax/policy_io.py); needs no jax.

    policy = TPFlowTorchPolicy.from_pretrained("policies/sim")   # loads support.safetensors if present
    action = policy.select_action(batch)                           # (B, d_a) torch tensor, data units
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from configs.schema import Config
from configs.serialize import config_from_dict
from tpflow_jax import export_format as fmt
from tpflow_jax import safetensors_io
from tpflow_jax.policy_io import DEFAULT_CAMERA, PolicyBase
from tpflow_jax.torch_policy.model import TPFlowTorch
from tpflow_jax.torch_policy.weights import flax_weights, load_flax_weights

_TORCH_DTYPES = {np.dtype(np.float32): torch.float32, np.dtype(np.int32): torch.int32}


class TPFlowTorchPolicy(PolicyBase):
    """compile_mode: None (eager) or a `torch.compile` mode for the sampler (observation encoder + ODE);
    on CUDA "reduce-overhead" replays CUDA graphs (2.7 ms per chunk on an H200 at the paper's sizes,
    against 33 ms eager: bench/RESULTS.md). Compiling happens on the first chunk; `warmup(batch)` does
    it (and the graph recording) ahead of a control loop."""

    def __init__(self, model: TPFlowTorch, normalizer: dict | None = None, *, camera: str = DEFAULT_CAMERA,
                 n_action_steps: int | None = None, device: str | torch.device = "cpu", seed: int = 0,
                 export_config: dict | None = None, compile_mode: str | None = None):
        if compile_mode is not None and compile_mode not in fmt.TORCH_COMPILE_MODES:
            raise ValueError(f"compile_mode: {compile_mode!r}; expected None (eager) or one of {fmt.TORCH_COMPILE_MODES}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self._model_sample = model.sample if compile_mode is None else torch.compile(model.sample, mode=compile_mode)
        self.export_config = export_config
        self._generator = torch.Generator(device=self.device).manual_seed(seed)
        self._fingerprint = None
        with torch.inference_mode():
            self._init_common(model.cfg, normalizer, camera, n_action_steps)

    @classmethod
    def from_pretrained(cls, policy_dir: str | Path, *, device: str | torch.device = "cpu",
                        n_action_steps: int | None = None, load_support: bool = True, seed: int = 0,
                        compile_mode: str | None = None):
        """A folder written by `tpflow-jax export`; loads its support set (support.safetensors) if present."""
        policy_dir = Path(policy_dir)
        config = fmt.read_config(policy_dir)
        fmt.check_supported(config["tpflow_config"])
        cfg: Config = config_from_dict(config["tpflow_config"])
        model = TPFlowTorch(cfg)
        tensors, _ = safetensors_io.load_file(policy_dir / fmt.WEIGHTS_FILE)
        load_flax_weights(model, tensors, str(policy_dir / fmt.WEIGHTS_FILE))
        normalizer = None
        if config.get("normalization"):
            path = policy_dir / config["normalization"]["file"]
            normalizer = fmt.normalizer_from_tensors(safetensors_io.load_file(path)[0], str(path))
        policy = cls(model, normalizer, camera=config.get("camera", DEFAULT_CAMERA),
                     n_action_steps=config["n_action_steps"] if n_action_steps is None else n_action_steps,
                     device=device, seed=seed, export_config=config, compile_mode=compile_mode)
        policy._fingerprint = fmt.weights_fingerprint(tensors)
        if load_support and config.get("support"):
            policy.load_prototypes(policy_dir / config["support"]["file"])
        return policy

    # ---- PolicyBase hooks ----
    def _asarray(self, x, dtype):
        if isinstance(x, torch.Tensor):
            return x.to(self.device, dtype=None if dtype is None else _TORCH_DTYPES[np.dtype(dtype)])
        return torch.as_tensor(np.ascontiguousarray(np.asarray(x, dtype)), device=self.device)

    def _channels_last(self, x):
        return x.movedim(-3, -1)

    def _encode_support(self, support):
        with torch.inference_mode():
            tensors = None if support is None else {k: self._asarray(v, None) for k, v in support.items()}
            return self.model.encode_support(tensors)

    def _encode_text(self, tokens):
        with torch.inference_mode():
            return self.model.obs_encoder.encode_text({"text_tokens": tokens})

    def _sample(self, obs, noise):
        m = self.cfg.model
        with torch.inference_mode():
            if noise is None:
                b = obs["state"].shape[0]
                noise = torch.randn((b, m.horizon, m.action_dim), generator=self._generator, device=self.device)
            return self._model_sample(self._cache, obs, noise)

    def _cache_from_numpy(self, x):
        return self._asarray(x, None)

    def _cache_to_numpy(self, cache):
        def convert(x):
            if isinstance(x, dict):
                return {k: convert(v) for k, v in x.items()}
            if isinstance(x, tuple):
                return tuple(convert(v) for v in x)
            return x.detach().cpu().numpy()

        return convert(cache)

    def weights_fingerprint(self) -> str:
        if self._fingerprint is None:
            self._fingerprint = fmt.weights_fingerprint(flax_weights(self.model))
        return self._fingerprint

    def predict_action_chunk(self, batch: dict, noise=None) -> torch.Tensor:
        with torch.inference_mode():
            return super().predict_action_chunk(batch, noise)
