"""The MJX path of the simulator against the C engine (tests/helpers/mjx_env_check.py).

The check runs in a subprocess with XLA's default optimisation (the session's fast-compile flags
leave MJX programs slow to run) and with `envs.sim.CPU_MJX_XLA_FLAG` (XLA's CPU runtime can
deadlock on this program with its multi-threaded Eigen pool). It starts right after collection
and runs alongside the other tests (tests/helpers/background.py); this test checks its result.
The flag makes the wedge rare, not impossible (a longer MJX rollout still wedged once with it on
jax 0.10.2): an attempt that makes no progress for ATTEMPT_S is killed and the check runs once more,
from scratch, with the same assertions.
"""
from __future__ import annotations

import time

from envs.sim import CPU_MJX_XLA_FLAG
from tests.helpers import background
from tests.helpers.common import PYTHON, REPO, default_opt_env


ATTEMPT_S = 900  # the check takes 1.5-3.5 min on the 2-core CI machine


def _job(key: str = "mjx_env") -> tuple[str, list[str], dict]:
    env = default_opt_env()
    env["XLA_FLAGS"] = (env["XLA_FLAGS"] + " " + CPU_MJX_XLA_FLAG).strip()
    return key, [PYTHON, str(REPO / "tests" / "helpers" / "mjx_env_check.py")], env


def start_background_jobs():
    background.start(*_job())


def test_mjx_matches_host_and_mixes_tasks():
    """One jitted MJX reset + step serves a batch mixing every task and tracks the C engine."""
    job = background.start(*_job())  # running since collection: the attempt's clock started then
    code, out, err, _ = background.result(*_job(), timeout=max(60.0, ATTEMPT_S - (time.monotonic() - job.started)))
    if code == -9:  # killed after ATTEMPT_S: XLA's CPU runtime wedged (see the module docstring)
        code, out, err, _ = background.result(*_job("mjx_env_retry"), timeout=ATTEMPT_S)
    assert code == 0 and "mjx check passed" in out, out[-3000:] + err[-3000:]
