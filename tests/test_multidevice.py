"""Data-parallel training on 8 (forced host) devices matches 1 device; checkpoints move between them;
the evaluation's closed loop split over 8 devices rolls out the same episodes as on 1.

Runs tests/helpers/multidevice_run.py in a subprocess, since the device count must be fixed by
XLA_FLAGS before jax is imported: it trains the shared state-only tiny config on 8 devices with
the params replicated and fsdp-sharded. The 1-device reference is this session's own run of that
config (the `state_run8` fixture), and the 8-device checkpoints are restored here, in a 1-device
process. The subprocess inherits this process's XLA_FLAGS (tests/conftest.py turns XLA's CPU
optimisation down for compile time), so both sides of every comparison run under the same flags.
It starts right after collection and runs alongside the other tests (tests/helpers/background.py);
this test runs at the end of the session and checks its result.
"""
from __future__ import annotations

import json
import os

import jax
import numpy as np

from tests.helpers import background
from tests.helpers.common import PYTHON, REPO, state_cfg, subprocess_env
from tpflow_jax.checkpoint import load_trained, tree_digest
from tpflow_jax.train import initial_state

HELPER = REPO / "tests" / "helpers" / "multidevice_run.py"


def _max_diff(a, b) -> float:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _l2(a, b) -> float:
    """Global L2 norm of a - b over all leaves."""
    return float(np.sqrt(sum(np.sum((np.asarray(x, np.float64) - np.asarray(y, np.float64)) ** 2)
                             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))))


def _job() -> tuple[str, list[str], dict]:
    flags = " ".join([os.environ.get("XLA_FLAGS", ""), "--xla_force_host_platform_device_count=8"]).strip()
    return "multidevice", [PYTHON, str(HELPER), "{workdir}"], subprocess_env(XLA_FLAGS=flags)


def start_background_jobs():
    background.start(*_job())


def test_eight_devices_match_one(state_run8):
    r, workdir = background.json_result(*_job(), timeout=1800)
    print(json.dumps(r))  # shown with -s or on failure

    _, reference, history = state_run8  # the same config trained on this process's one device
    assert jax.device_count() == 1 and len(jax.tree.leaves(reference.params)[0].sharding.device_set) == 1
    assert r["num_devices"] == 8
    assert (r["mesh_size_eight"], r["mesh_size_fsdp"]) == (8, 8)
    steps_one = [h["step"] for h in history]
    assert steps_one == r["steps_eight"] == r["steps_fsdp"] == [2, 4, 6, 8]
    one_losses = np.asarray([h["loss"] for h in history])
    assert np.all(np.isfinite(one_losses))
    np.testing.assert_allclose(r["losses_eight"], one_losses, rtol=1e-4)
    np.testing.assert_allclose(r["losses_fsdp"], one_losses, rtol=1e-4)
    # replicated really replicates; fsdp really shards (all tiny-config leaves have a dimension divisible by 8)
    assert r["sharded_leaves_eight"] == 0
    assert r["sharded_leaves_fsdp"] > 0.5 * r["num_param_leaves_fsdp"]
    # an 8-device checkpoint (replicated or fsdp) restores on device 0 of the 8-device process to exactly
    # what was saved
    for name in ("eight", "fsdp"):
        assert r[f"restored_{name}_step"] == 8
        assert r[f"restored_{name}_devices"] == [0]
        assert r[f"restored_{name}_vs_saved"] == 0.0
    # how far training moved the params, to judge the size of the cross-device differences
    one = jax.device_get(reference.params)
    update_l2_one = _l2(one, jax.device_get(initial_state(state_cfg()).params))
    for name in ("eight", "fsdp"):
        # restored in this 1-device process: bit for bit what the 8-device run saved
        cfg, params, _, step = load_trained(workdir / name)
        assert step == 8 and cfg.train.num_tasks == 8
        assert tree_digest(params) == r[f"digest_{name}"]
        print(name, "max|diff|", _max_diff(params, one), "l2", _l2(params, one), "update l2", update_l2_one)
        # params agree leaf by leaf to within Adam's amplification of reduction-order noise, and the
        # difference is a tiny fraction of how far training moved them
        assert _max_diff(params, one) < 1e-3, (name, r)
        assert _l2(params, one) < 1e-2 * update_l2_one, (name, _l2(params, one), update_l2_one)
    # the evaluation's closed loop split over 8 devices: the same episodes as on one device
    assert (r["rollout_devices_one"], r["rollout_devices_eight"]) == (1, 8)
    assert 0 < r["rollout_successes"] < 16  # the episodes differ: some succeed, some do not
    diff = r["rollout_max_diff"]
    assert diff["success"] == diff["success_step"] == diff["active"] == diff["chunk_active"] == 0.0, diff
    assert diff["actions"] < 1e-4 and diff["chunks"] < 1e-4, diff
