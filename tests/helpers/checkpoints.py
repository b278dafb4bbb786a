"""Checkpoints written without training, for tests of what reads them (export, policies).

`random_params` draws every weight at random in the model's exact parameter tree, so the
zero-initialised layers (AdaLN gate, prior head, text FiLM) are not zero and every weight counts.
"""
from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from configs.serialize import config_to_dict
from tpflow_jax.checkpoint import RunCheckpoints
from tpflow_jax.data.sources import normalizer_to_json
from tpflow_jax.model import api
from tpflow_jax.train import FORMAT_VERSION, TrainState, make_optimizer


def random_params(cfg, seed: int = 0) -> dict:
    """Random weights in the exact tree of api.init_params(cfg) (traced, not compiled): kernels
    N(0, 1/fan_in), biases N(0, 0.1^2), norm scales 1 + N(0, 0.1^2), embeddings N(0, 0.5^2).
    Nothing is zero, so the zero-initialised layers (AdaLN gate, prior head, text FiLM) take part."""
    shapes = jax.eval_shape(lambda k: api.init_params(cfg, k), jax.ShapeDtypeStruct((2,), np.uint32))
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = [getattr(p, "key", str(p)) for p in path]
        shape = leaf.shape
        if name[-1] == "kernel":
            if len(shape) == 4:  # conv (kh, kw, in, out)
                fan_in = shape[0] * shape[1] * shape[2]
            elif len(shape) == 3 and name[-2] == "out":  # attention output (heads, head_dim, out)
                fan_in = shape[0] * shape[1]
            else:  # dense (in, out), attention projections (in, heads, head_dim)
                fan_in = shape[0]
            std, mean = fan_in ** -0.5, 0.0
        elif name[-1] == "bias":
            std, mean = 0.1, 0.0
        elif name[-1] == "scale":
            std, mean = 0.1, 1.0
        else:
            std, mean = 0.5, 0.0
        return (mean + std * rng.standard_normal(shape)).astype(np.float32)

    return jax.tree_util.tree_map_with_path(draw, shapes)


def random_normalizer(cfg, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed + 1)
    m = cfg.model
    return {"state_mean": rng.normal(0, 1, m.obs.state_dim).astype(np.float32),
            "state_std": rng.uniform(0.5, 2, m.obs.state_dim).astype(np.float32),
            "action_mean": rng.normal(0, 1, m.action_dim).astype(np.float32),
            "action_std": rng.uniform(0.5, 2, m.action_dim).astype(np.float32)}


def write_checkpoint(cfg, workdir: str | Path, params: dict, normalizer: dict | None, step: int = 1,
                     meta_config: dict | None = None) -> Path:
    """WORKDIR/checkpoints/<step> holding params as a train state; meta_config overrides the stored config."""
    import jax.numpy as jnp

    state = TrainState(step=jnp.asarray(step, jnp.int32), params=params, opt_state=make_optimizer(cfg).init(params),
                       ema_params=None, rng=jax.random.PRNGKey(0), nonfinite_step=jnp.asarray(-1, jnp.int32))
    meta = {"format_version": FORMAT_VERSION, "config": meta_config or config_to_dict(cfg), "data_state": {},
            "normalizer": normalizer_to_json(normalizer), "jax_version": jax.__version__}
    ckpts = RunCheckpoints(workdir)
    try:
        ckpts.save(step, state, meta)
    finally:
        ckpts.close()
    return Path(workdir)


def write_demo_dataset(root: str | Path, demos: list[dict], action_mode: str, image_size: int | None,
                       task: str = "fake_task") -> Path:
    """A one-task tpflow-sim-demos dataset holding `demos` (the policies' demo format, equal lengths)."""
    from envs.dataset import DatasetMeta, DemoWriter, TaskMeta
    from envs.interface import ACTION_FIELDS, STATE_FIELDS

    meta = DatasetMeta(suite="test", action_mode=action_mode, control_hz=10.0, state_fields=STATE_FIELDS,
                       action_fields=ACTION_FIELDS[action_mode], image_size=image_size)
    n, t = len(demos), len(demos[0]["observation.state"])
    batch = {"state": np.stack([d["observation.state"] for d in demos]).astype(np.float32),
             "actions": np.stack([d["action"] for d in demos]).astype(np.float32),
             "lengths": np.full(n, t, np.int32), "phase": np.zeros((n, t), np.int8),
             "success": np.ones(n, bool), "seed": np.arange(n, dtype=np.int64)}
    images = [v for d in demos for k, v in d.items() if k.startswith("observation.images.")]
    if image_size:
        batch["image"] = np.stack(images)
    with DemoWriter(root, meta) as writer:
        writer.write_shard(TaskMeta(task, demos[0]["task"], "source"), batch, index=0)
    return Path(root)
