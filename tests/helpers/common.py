"""The one state-only tiny training config the training tests share (one compiled train step).

Every test that trains the state-only model uses exactly STATE_OVERRIDES with train.steps=8:
the LR schedule's horizon (train.steps) is baked into the compiled step, while log_every and
checkpoint_every are not, so all those tests hit the same persistent-cache entry.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
STATE_OVERRIDES = ["model.obs.use_image=false", "train.steps=8", "train.log_every=2", "train.checkpoint_every=4"]


def state_cfg(*extra: str):
    from configs import get_config

    return get_config("tiny", [*STATE_OVERRIDES, *extra])


def subprocess_env(**extra: str) -> dict:
    """os.environ (so the compilation cache variables carry over) with the repo importable."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["TPFLOW_NO_PROGRESS"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


PYTHON = sys.executable


def leaves(tree) -> list[np.ndarray]:
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def assert_trees_equal(a, b) -> None:
    import jax

    assert jax.tree.structure(a) == jax.tree.structure(b)
    for i, (x, y) in enumerate(zip(leaves(a), leaves(b))):
        assert x.shape == y.shape and x.dtype == y.dtype, (i, x.shape, y.shape, x.dtype, y.dtype)
        assert np.array_equal(x, y), f"leaf {i} differs: max |diff| {np.max(np.abs(x.astype(np.float64) - y))}"
