"""envs/cpu_mjx.py: where it pins, and that a pinned process runs the batched-LAPACK program that
deadlocks XLA's CPU pool on several cores (jaxlib 0.10) with a single pool worker."""
from __future__ import annotations

import os
import subprocess

import pytest

from envs import cpu_mjx
from tests.helpers.common import PYTHON, subprocess_env

# Four independent batched Cholesky factorisations in one program: on 2 cores with jaxlib 0.10.2 this
# hung 3 runs of 3 (both pool workers waiting in ParallelBatchMap); pinned it finishes.
PROGRAM = """
import os, sys
from envs.cpu_mjx import pin_to_one_core
pinned = pin_to_one_core("the test")
import jax, jax.numpy as jnp
keys = jax.random.split(jax.random.PRNGKey(0), 4)
def spd(k):
    a = jax.random.normal(k, (256, 32, 32))
    return a @ jnp.swapaxes(a, 1, 2) + 32 * jnp.eye(32)
f = jax.jit(lambda xs: [x + 1e-3 * jnp.linalg.cholesky(x) for x in xs])
xs = [spd(k) for k in keys]
for _ in range(20):
    xs = jax.block_until_ready(f(xs))
workers = [t for t in os.listdir("/proc/self/task") if open(f"/proc/self/task/{t}/comm").read().strip() == "tf_XLAEigen"]
print("RESULT", pinned, len(os.sched_getaffinity(0)), len(workers))
"""


def test_needs_pin_only_for_cpu_with_old_jaxlib():
    assert cpu_mjx.needs_pin("0.10.2", gpu=False)
    assert not cpu_mjx.needs_pin("0.11.2", gpu=False)
    assert not cpu_mjx.needs_pin("0.10.2", gpu=True)
    assert cpu_mjx.needs_pin("0.9.0rc1", gpu=False) and not cpu_mjx.needs_pin("1.0.0", gpu=False)


def test_gpu_expected_follows_jax_platforms(monkeypatch):
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert not cpu_mjx.gpu_expected()
    monkeypatch.setenv("JAX_PLATFORMS", "cuda,cpu")
    assert cpu_mjx.gpu_expected()


def test_pinned_process_runs_concurrent_batched_cholesky_on_one_pool_worker():
    if not cpu_mjx.needs_pin(gpu=False):
        pytest.skip("jaxlib >= 0.11 runs its LAPACK kernels inline: nothing to pin")
    env = subprocess_env(JAX_PLATFORMS="cpu")
    run = subprocess.run([PYTHON, "-c", PROGRAM], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    line = [l for l in run.stdout.splitlines() if l.startswith("RESULT")][-1].split()
    pinned, cores, workers = line[1] == "True", int(line[2]), int(line[3])
    assert cores == 1 and workers <= 1, line
    assert pinned == (len(os.sched_getaffinity(0)) > 1)


def test_pinning_after_jax_started_warns_or_is_refused(capsys):
    import jax

    jax.devices()  # this session's backends exist
    if not cpu_mjx.needs_pin(gpu=False) or len(os.sched_getaffinity(0)) == 1:
        pytest.skip("nothing to pin here")
    cores = os.sched_getaffinity(0)
    assert cpu_mjx.pin_to_one_core("eval --backend mjx") is False
    assert "too late to pin" in capsys.readouterr().err and os.sched_getaffinity(0) == cores
    with pytest.raises(RuntimeError, match="already started"):
        cpu_mjx.pin_to_one_core(strict=True)
