"""Full float32 matmuls for the simulator on GPUs.

JAX computes float32 dots on NVIDIA Ampere and later GPUs (A100, H100) with TF32 by default: 10
mantissa bits. MJX's constraint solver, the damped-least-squares IK and the scripted expert's pose
arithmetic are plain float32 code that expects full precision (mujoco_playground documents the same
for its MJX environments, issue 86). `full_precision` traces a function with
`jax.default_matmul_precision("highest")`: the precision is fixed per dot at trace time, so a policy
traced beside the environment in one jitted closed loop keeps the default. On a CPU it changes
nothing (XLA's CPU dots are full float32 either way).

The environment variable TPFLOW_SIM_MATMUL_PRECISION (read at import; default "highest") overrides it,
e.g. "default" to measure what the full precision costs (`bench/env_throughput.py` records it).
"""
from __future__ import annotations

import functools
import os
import re

import jax

PRECISION = os.environ.get("TPFLOW_SIM_MATMUL_PRECISION", "highest")
_CHOICES = ("default", "high", "highest", "float32", "tensorfloat32", "bfloat16")
if PRECISION not in _CHOICES:
    raise ValueError(f"TPFLOW_SIM_MATMUL_PRECISION={PRECISION!r}: expected one of {list(_CHOICES)}")


def full_precision(fn):
    """fn traced (and run) with float32 dots at PRECISION (HIGHEST unless overridden)."""
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision(PRECISION):
            return fn(*args, **kwargs)

    return wrapped


def dot_precisions(lowered_text: str) -> list[tuple[str, str]]:
    """(lhs, rhs) precision of every dot_general in the StableHLO text of `jax.jit(f).lower(...).as_text()`."""
    return re.findall(r"stablehlo\.dot_general[^\n]*?precision = \[(\w+), (\w+)\]", lowered_text)
