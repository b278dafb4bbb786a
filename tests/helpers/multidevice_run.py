"""Subprocess for tests/test_multidevice.py: the same training on 8 host devices and on 1.

    XLA_FLAGS=--xla_force_host_platform_device_count=8 python tests/helpers/multidevice_run.py WORKDIR

Prints one line `RESULT <json>` with the per-step losses of each run and the max |difference| of
the params (8 devices vs 1, fsdp vs 1, and each 8-device checkpoint restored on 1 device vs the
state that was saved).

XLA's CPU backend optimisations may be turned down through XLA_FLAGS by the caller to cut the
compile time; both sides of every comparison run in this process under the same flags.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

if "--xla_force_host_platform_device_count=8" not in os.environ.get("XLA_FLAGS", ""):
    raise SystemExit("set XLA_FLAGS=--xla_force_host_platform_device_count=8 before starting this script")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from tests.helpers.common import state_cfg  # noqa: E402
from tpflow_jax.checkpoint import load_trained  # noqa: E402
from tpflow_jax.train import init_state, train  # noqa: E402

OVERRIDES = ["train.num_tasks=8", "train.steps=5", "train.log_every=1", "train.checkpoint_every=5"]


def max_diff(a, b) -> float:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and jax.tree.structure(a) == jax.tree.structure(b)
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) for x, y in zip(la, lb))


def l2(a, b) -> float:
    """Global L2 norm of a - b over all leaves."""
    return float(np.sqrt(sum(np.sum((np.asarray(x, np.float64) - np.asarray(y, np.float64)) ** 2)
                             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))))


def main(root: Path) -> dict:
    out: dict = {"num_devices": jax.device_count()}
    runs = {}
    for name, extra, devices in (("one", [], jax.devices()[:1]), ("eight", [], None),
                                 ("fsdp", ["train.param_sharding=fsdp"], None)):
        cfg = state_cfg(*OVERRIDES, *extra)
        state, history = train(cfg, root / name, progress=False, devices=devices)
        runs[name] = state
        out[f"losses_{name}"] = [h["loss"] for h in history]
        out[f"steps_{name}"] = [h["step"] for h in history]
        out[f"mesh_size_{name}"] = len(jax.tree.leaves(state.params)[0].sharding.device_set)
    out["fsdp_sharded_leaves"] = sum(1 for x in jax.tree.leaves(runs["fsdp"].params)
                                     if x.sharding.shard_shape(x.shape) != x.shape)
    out["num_param_leaves"] = len(jax.tree.leaves(runs["fsdp"].params))
    one = jax.device_get(runs["one"].params)
    out["params_eight_vs_one"] = max_diff(jax.device_get(runs["eight"].params), one)
    out["params_fsdp_vs_one"] = max_diff(jax.device_get(runs["fsdp"].params), one)
    # how far training moved the params, to judge the size of the cross-device differences
    init = jax.device_get(jax.jit(lambda: init_state(state_cfg(*OVERRIDES)).params)())
    out["update_l2_one"] = l2(one, init)
    out["l2_eight_vs_one"] = l2(jax.device_get(runs["eight"].params), one)
    out["l2_fsdp_vs_one"] = l2(jax.device_get(runs["fsdp"].params), one)
    for name in ("eight", "fsdp"):
        _, params, _, step = load_trained(root / name)
        out[f"restored_{name}_step"] = step
        out[f"restored_{name}_devices"] = sorted({d.id for x in jax.tree.leaves(params) for d in x.sharding.device_set})
        out[f"restored_{name}_vs_saved"] = max_diff(jax.device_get(params), jax.device_get(runs[name].params))
        out[f"restored_{name}_vs_one"] = max_diff(jax.device_get(params), one)
    return out


if __name__ == "__main__":
    print("RESULT " + json.dumps(main(Path(sys.argv[1]))), flush=True)
