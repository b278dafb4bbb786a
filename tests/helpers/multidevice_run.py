"""Subprocess for tests/test_multidevice.py: the shared state-only training on 8 host devices.

    XLA_FLAGS=--xla_force_host_platform_device_count=8 python tests/helpers/multidevice_run.py WORKDIR

Trains the shared state-only tiny config (tests/helpers/common.py) data-parallel over the 8
devices, params replicated (WORKDIR/eight) and fsdp-sharded (WORKDIR/fsdp), and prints one line
`RESULT <json>` with, per run: the logged steps and losses, the mesh size, a SHA-256 digest of the
final params, and its latest checkpoint restored on device 0 of this process (devices used, step,
max |difference| to the state in memory). The 1-device reference is the test session's own run
of the same config (the `state_run8` fixture), which the test compares with these runs and with
their checkpoints restored in its 1-device process.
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

from tests.helpers.common import state_cfg, tree_digest  # noqa: E402
from tpflow_jax.checkpoint import load_trained  # noqa: E402
from tpflow_jax.train import train  # noqa: E402

RUNS = {"eight": [], "fsdp": ["train.param_sharding=fsdp"]}


def max_diff(a, b) -> float:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and jax.tree.structure(a) == jax.tree.structure(b)
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) for x, y in zip(la, lb))


def main(root: Path) -> dict:
    out: dict = {"num_devices": jax.device_count()}
    for name, extra in RUNS.items():
        state, history = train(state_cfg(*extra), root / name, progress=False)
        leaves = jax.tree.leaves(state.params)
        out[f"losses_{name}"] = [h["loss"] for h in history]
        out[f"steps_{name}"] = [h["step"] for h in history]
        out[f"mesh_size_{name}"] = len(leaves[0].sharding.device_set)
        out[f"sharded_leaves_{name}"] = sum(1 for x in leaves if x.sharding.shard_shape(x.shape) != x.shape)
        out[f"num_param_leaves_{name}"] = len(leaves)
        out[f"digest_{name}"] = tree_digest(state.params)
        _, params, _, step = load_trained(root / name)
        out[f"restored_{name}_step"] = step
        out[f"restored_{name}_devices"] = sorted({d.id for x in jax.tree.leaves(params) for d in x.sharding.device_set})
        out[f"restored_{name}_vs_saved"] = max_diff(jax.device_get(params), jax.device_get(state.params))
    return out


if __name__ == "__main__":
    print("RESULT " + json.dumps(main(Path(sys.argv[1]))), flush=True)
