"""Data-parallel training on 8 (forced host) devices matches 1 device; checkpoints move between them.

Runs tests/helpers/multidevice_run.py in a subprocess, since the device count must be fixed by
XLA_FLAGS before jax is imported. XLA's CPU optimisation passes are turned down there to halve
the three compiles (8-device replicated, 8-device fsdp, 1-device); every comparison is between
runs of that one process, so the flags cannot hide a difference.
"""
from __future__ import annotations

import json
import os
import subprocess

import numpy as np

from tests.helpers.common import PYTHON, REPO, subprocess_env

HELPER = REPO / "tests" / "helpers" / "multidevice_run.py"
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def test_eight_devices_match_one(tmp_path):
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8 {FAST_COMPILE}".strip()
    proc = subprocess.run([PYTHON, str(HELPER), str(tmp_path)], cwd=REPO, env=subprocess_env(XLA_FLAGS=flags),
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    assert len(lines) == 1, proc.stdout[-2000:]
    r = json.loads(lines[0][len("RESULT "):])
    print(json.dumps(r))  # shown with -s or on failure

    assert r["num_devices"] == 8
    assert (r["mesh_size_one"], r["mesh_size_eight"], r["mesh_size_fsdp"]) == (1, 8, 8)
    assert r["steps_one"] == r["steps_eight"] == r["steps_fsdp"] == [1, 2, 3, 4, 5]
    one = np.asarray(r["losses_one"])
    assert np.all(np.isfinite(one))
    np.testing.assert_allclose(r["losses_eight"], one, rtol=1e-4)
    np.testing.assert_allclose(r["losses_fsdp"], one, rtol=1e-4)
    # fsdp really shards the params (all tiny-config leaves have a dimension divisible by 8)
    assert r["fsdp_sharded_leaves"] > 0.5 * r["num_param_leaves"]
    # params agree leaf by leaf to within Adam's amplification of reduction-order noise, and the
    # difference is a tiny fraction of how far training moved them
    for name in ("eight", "fsdp"):
        assert r[f"params_{name}_vs_one"] < 1e-3, r
        assert r[f"l2_{name}_vs_one"] < 1e-2 * r["update_l2_one"], r
    # an 8-device checkpoint (replicated or fsdp) restores on one device to exactly what was saved
    for name in ("eight", "fsdp"):
        assert r[f"restored_{name}_step"] == 5
        assert r[f"restored_{name}_devices"] == [0]
        assert r[f"restored_{name}_vs_saved"] == 0.0
        assert r[f"restored_{name}_vs_one"] < 1e-3
