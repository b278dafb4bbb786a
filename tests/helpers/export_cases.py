"""The variant configs of the export tests and their JAX/torch policy pairs (shared by test_export.py and
test_run_arm.py; cached per process so each variant's JAX programs compile once)."""
from __future__ import annotations

import functools

import numpy as np

from configs import apply_overrides, get_config, make_variant
from tests.helpers.checkpoints import random_normalizer, random_params

STATE_ONLY = ["model.obs.use_image=false"]
# Every inference path once; the image branch, the text modes, the solvers and the SO-101 joint
# action interface (d_a = 6, LeRobot units) spread over the variants.
CASES = {
    "tpflow": [],  # the full tiny config: RGB (ResNet-18) + state + byte text
    "cfm": STATE_ONLY,
    "pooled": STATE_ONLY + ["flow.solver=heun"],
    "incontext": STATE_ONLY + ["flow.solver=midpoint"],
    "no_structured": STATE_ONLY,
    "no_reverse": STATE_ONLY + ["model.obs.text_mode=embedding"],
    "no_prior": STATE_ONLY + ["model.obs.text_mode=none"],
    "no_gate": STATE_ONLY + ["model.action_dim=6"],
    "concat": STATE_ONLY,
    "narrow_prior": STATE_ONLY,  # the standard prior at a fixed scale other than 1
}
SAME_AS_TPFLOW = ("no_contrastive",)  # differs from tpflow only in its training loss


def variant_cfg(variant: str):
    return apply_overrides(make_variant(get_config("tiny"), variant, f"tiny_{variant}"), CASES[variant])


@functools.lru_cache(maxsize=None)
def policies(variant: str):
    """(JAX policy, torch policy) of one variant with the same random weights and normaliser."""
    from tpflow_jax import export_format as fmt
    from tpflow_jax.policy import TPFlowPolicy
    from tpflow_jax.torch_policy import TPFlowTorch, TPFlowTorchPolicy
    from tpflow_jax.torch_policy.weights import load_flax_weights

    cfg = variant_cfg(variant)
    params, stats = random_params(cfg, seed=len(variant)), random_normalizer(cfg)
    model = TPFlowTorch(cfg)
    load_flax_weights(model, fmt.flatten_params(params), variant)
    return TPFlowPolicy(cfg, params, stats), TPFlowTorchPolicy(model, stats)


def noise_for(cfg, b: int, seed: int = 0) -> np.ndarray:
    m = cfg.model
    return np.random.default_rng(seed).standard_normal((b, m.horizon, m.action_dim)).astype(np.float32)
