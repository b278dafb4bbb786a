"""The one state-only tiny training config the training tests share (one compiled train step).

Every test that trains the state-only model uses exactly STATE_OVERRIDES with train.steps=8:
the LR schedule's horizon (train.steps) is baked into the compiled step, while log_every and
checkpoint_every are not, so all those tests hit the same compiled program (in-process cache
of tpflow_jax.train, persistent cache across processes). train.num_tasks=8 so that the same
config also trains data-parallel on 8 devices (tests/test_multidevice.py), whose 1-device
reference is then the session's shared run of it.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
STATE_OVERRIDES = ["model.obs.use_image=false", "train.num_tasks=8", "train.steps=8", "train.log_every=2",
                   "train.checkpoint_every=4"]

# XLA CPU flags of the test session (tests/conftest.py adds them to XLA_FLAGS before jax starts, so
# subprocess tests inherit them and share its persistent cache): LLVM's optimisation turned down.
# The suite is compile-bound (dozens of distinct programs, each run for a few steps) and this
# cuts each compile by about 40% while the programs compute the same values, only more slowly.
# Tests bound by run time rather than compile time run their work in a subprocess with XLA's
# default optimisation instead: see default_opt_env().
FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")
# And XLA's older CPU fusion code generation instead of its MLIR fusion emitters. On this project's
# 2-core CPU (jax 0.10.2, 2026-12-25) it compiled the shared state-only train step in 2.9-4.0 s instead
# of 8.2-9.5 s and the full tiny one (images) in 5.6-8.4 s instead of 13.9-16.4 s, to the same loss.
# An XLA flag unknown to the installed jaxlib aborts the process, so these are added only where a
# subprocess started with them runs (supported_xla_flags): jax 0.11.2's did not (its session runs without it).
OPTIONAL_FAST_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def supported_xla_flags(flags: tuple[str, ...]) -> tuple[str, ...]:
    """flags if a CPU jax process started with them (added to XLA_FLAGS) runs, else ()."""
    if not flags:
        return ()
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=" ".join([os.environ.get("XLA_FLAGS", ""), *flags]))
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return tuple(flags) if probe.returncode == 0 else ()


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


def default_opt_env(keep: tuple[str, ...] = (), **extra: str) -> dict:
    """subprocess_env with the fast-compile flags but those in `keep` removed from XLA_FLAGS: XLA's default
    optimisation. keep=OPTIONAL_FAST_COMPILE_FLAGS keeps the older fusion emitters where the session uses them:
    the MJX check compiled in 89.5 instead of 161 CPU-s with them (2-core CPU, jax 0.10.2), where the
    run-time-bound jobs (trained arm, toy few-shot) took 15-19 % more CPU."""
    env = subprocess_env(**extra)
    fast = set(FAST_COMPILE_FLAGS + OPTIONAL_FAST_COMPILE_FLAGS) - set(keep)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if f not in fast]
    env["XLA_FLAGS"] = " ".join(flags)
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


def bench_module(name: str):
    """bench/<name>.py imported as a module (the bench scripts are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, REPO / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
