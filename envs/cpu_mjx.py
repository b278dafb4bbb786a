"""MJX on XLA:CPU with jaxlib < 0.11: run the process on one core, or it can deadlock.

jaxlib 0.10's CPU LAPACK kernels (Cholesky, LU, ...) split a batched call over XLA's intra-op
thread pool and then wait, on a worker of that same pool, for the pieces. When as many
independent batched calls run at once as the pool has workers, every worker waits for work that
no free worker is left to run, and the process sleeps forever. MJX's Newton solver factorises one
Hessian per episode with a batched Cholesky (`cho_factor` under vmap), so a batched MJX program on
a 2-core CPU meets this now and then: native stacks of a wedged `check-experts --backend mjx`
(2026-12-18) show both pool workers in `lapack_spotrf_ffi` -> `ParallelBatchMap` ->
`BlockingCounter::Wait`; `--xla_cpu_multi_thread_eigen=false` does not prevent it. Four
independent batched Cholesky factorisations (256 x 32 x 32) in one jitted function hang 3 runs of
3 on the 2-core CPU and finish 3 of 3 on one core.

XLA sizes that pool from the process's CPU affinity when the CPU client starts, and a pool of one
worker runs each LAPACK call inline: `pin_to_one_core()` before the first jax computation is the
fix. It is applied only where it is needed: jaxlib older than 0.11 (0.11 runs these kernels inline
in open-source builds) and no GPU, since an MJX run on a GPU does its LAPACK work on the GPU.
"""
from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import sys

FIXED_IN = (0, 11)


def _version(text: str) -> tuple[int, int]:
    parts = (text.split(".") + ["0"])[:2]
    return tuple(int("".join(ch for ch in p if ch.isdigit()) or 0) for p in parts)


def gpu_expected() -> bool:
    """Whether jax will pick a GPU, judged without starting jax's backends: JAX_PLATFORMS names
    one, or (when it is unset) a CUDA plugin is installed and an NVIDIA device node exists."""
    platforms = os.environ.get("JAX_PLATFORMS", "").lower()
    if platforms:
        return any(p in platforms for p in ("cuda", "gpu", "rocm"))
    plugin = any(importlib.util.find_spec(m) is not None for m in ("jax_cuda12_plugin", "jax_cuda13_plugin"))
    return plugin and os.path.exists("/dev/nvidia0")


def needs_pin(jaxlib_version: str | None = None, gpu: bool | None = None) -> bool:
    """True where MJX would run on XLA:CPU with a jaxlib that has the deadlock."""
    if jaxlib_version is None:
        try:
            jaxlib_version = importlib.metadata.version("jaxlib")
        except importlib.metadata.PackageNotFoundError:
            return False
    gpu = gpu_expected() if gpu is None else gpu
    return not gpu and _version(jaxlib_version) < FIXED_IN


def pin_to_one_core(reason: str = "MJX on the CPU", strict: bool = False) -> bool:
    """Restrict this process to one CPU core where `needs_pin()`; call it before jax runs anything.
    Returns whether it pinned. If jax's CPU client already exists it is too late to help: a warning
    (the process may hang), or RuntimeError with strict=True."""
    if not needs_pin() or not hasattr(os, "sched_setaffinity"):
        return False
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) == 1:
        return False
    xb = sys.modules.get("jax._src.xla_bridge")
    if xb is not None and getattr(xb, "_backends", None):
        msg = "jax's backends already started, too late to pin this process to one core"
        if strict:
            raise RuntimeError(f"pin_to_one_core: {msg}; call it before the first jax computation")
        print(f"warning: {reason}: {msg}; batched LAPACK calls may deadlock it (envs/cpu_mjx.py): if it stops "
              "using CPU, run it in a fresh process", file=sys.stderr)
        return False
    os.sched_setaffinity(0, {cores[os.getpid() % len(cores)]})  # by pid: pinned processes spread over the cores
    print(f"note: {reason} with jaxlib < 0.11: running on one CPU core (envs/cpu_mjx.py: its batched LAPACK "
          "kernels can deadlock XLA's CPU thread pool)", file=sys.stderr)
    return True
