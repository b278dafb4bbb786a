"""The MJX path of the simulator against the C engine (tests/helpers/mjx_env_check.py).

The check runs in a subprocess with XLA's default optimisation (the session's fast-compile flags
leave MJX programs slow to run) but the session's older CPU fusion emitters, which compile it faster
(tests/helpers/common.py), pinned to one CPU core by envs/cpu_mjx.py: with jaxlib 0.10,
batched LAPACK calls (MJX's Newton solver factorises a Hessian per episode) can deadlock XLA's CPU
thread pool, which is what wedged this check in two attempts in a row on CI (2026-12-17). A pool of
one worker cannot deadlock that way. It starts right after collection and runs alongside the
other tests (tests/helpers/background.py); this test checks its result. As a safety net an attempt
that uses almost no CPU for STALL_S is still aborted (its Python stacks go to its stderr) and the
check runs again from scratch, with its own empty compilation cache and the same assertions, up
to ATTEMPTS times.
"""
from __future__ import annotations

import time

from tests.helpers import background
from tests.helpers.common import OPTIONAL_FAST_COMPILE_FLAGS, PYTHON, REPO, default_opt_env


ATTEMPTS = 3
ATTEMPT_S = 1500  # the check takes 2-4 min on one core of the CI machine; on a loaded 2-core machine (load
# average 7, 2026-12-20) its jit_reset alone compiled for 8 min, and a 900 s limit killed it
STALL_S = 120  # seconds with under a CPU second used: wedged


def _job(attempt: int = 0) -> tuple[str, list[str], dict]:
    env = default_opt_env(keep=OPTIONAL_FAST_COMPILE_FLAGS, PYTHONFAULTHANDLER="1")
    argv = [PYTHON, str(REPO / "tests" / "helpers" / "mjx_env_check.py")]
    if attempt:
        env["JAX_COMPILATION_CACHE_DIR"] = "{workdir}/jax_cache"
    return f"mjx_env_{attempt}", argv, env


def start_background_jobs():
    background.start(*_job())


def test_mjx_matches_host_and_mixes_tasks():
    """One jitted MJX reset + step serves a batch mixing every task and tracks the C engine."""
    stalls = []
    for attempt in range(ATTEMPTS):
        job = background.start(*_job(attempt))  # the first runs since collection: its clock started then
        budget = max(60.0, ATTEMPT_S - (time.monotonic() - job.started))
        code, out, err, _ = background.result(*_job(attempt), timeout=budget, stall_s=STALL_S)
        if not job.stalled:
            break
        stalls.append(f"attempt {attempt} wedged after {time.monotonic() - job.started:.0f} s; last output:\n"
                      + (out + err)[-1500:])
    assert code == 0 and "mjx check passed" in out, "\n".join(stalls) + out[-3000:] + err[-3000:]
