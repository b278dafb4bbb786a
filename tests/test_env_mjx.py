"""The MJX path of the simulator against the C engine (tests/helpers/mjx_env_check.py).

The check runs in a subprocess with XLA's default optimisation (the session's fast-compile flags
leave MJX programs slow to run) and with `envs.sim.CPU_MJX_XLA_FLAG` (XLA's CPU runtime can
deadlock on this program with its multi-threaded Eigen pool). It starts right after collection
and runs alongside the other tests (tests/helpers/background.py); this test checks its result.
"""
from __future__ import annotations

from envs.sim import CPU_MJX_XLA_FLAG
from tests.helpers import background
from tests.helpers.common import PYTHON, REPO, default_opt_env


def _job() -> tuple[str, list[str], dict]:
    env = default_opt_env()
    env["XLA_FLAGS"] = (env["XLA_FLAGS"] + " " + CPU_MJX_XLA_FLAG).strip()
    return "mjx_env", [PYTHON, str(REPO / "tests" / "helpers" / "mjx_env_check.py")], env


def start_background_jobs():
    background.start(*_job())


def test_mjx_matches_host_and_mixes_tasks():
    """One jitted MJX reset + auto-resetting step serves a batch mixing every task and tracks the C engine."""
    code, out, err, _ = background.result(*_job(), timeout=1500)
    assert code == 0 and "mjx check passed" in out, out[-3000:] + err[-3000:]
