"""The MJX path of the simulator against the C engine (tests/helpers/mjx_env_check.py).

The check runs in a subprocess with XLA's default optimisation (the session's fast-compile flags
leave MJX programs slow to run) and with `envs.sim.CPU_MJX_XLA_FLAG` (XLA's CPU runtime can
deadlock on this program with its multi-threaded Eigen pool). It starts right after collection
and runs alongside the other tests (tests/helpers/background.py); this test checks its result.
The flag makes the wedge rare, not impossible: on the 2-core CI machine a clean clone's check
wedged in two attempts in a row (2026-12-17). A wedged process sleeps, so an attempt that uses
almost no CPU for STALL_S is aborted (its Python stacks go to its stderr) and the check runs
again from scratch, with its own empty compilation cache (nothing compiled by a wedged attempt is
reused) and the same assertions, up to ATTEMPTS times.
"""
from __future__ import annotations

import time

from envs.sim import CPU_MJX_XLA_FLAG
from tests.helpers import background
from tests.helpers.common import PYTHON, REPO, default_opt_env


ATTEMPTS = 3
ATTEMPT_S = 900  # the check takes 1.5-3.5 min on the 2-core CI machine (under the suite's load)
STALL_S = 120  # seconds with under a CPU second used: wedged


def _job(attempt: int = 0) -> tuple[str, list[str], dict]:
    env = default_opt_env(PYTHONFAULTHANDLER="1")
    env["XLA_FLAGS"] = (env["XLA_FLAGS"] + " " + CPU_MJX_XLA_FLAG).strip()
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
